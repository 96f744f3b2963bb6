"""The typed run config: every setting documented and checked where it is declared, a config's
dict given back as it came (config.json and the pipeline's fingerprint read it), and bad values
named by their key, whether they come from a ConfigDict or are set by hand."""

import dataclasses
import json

import pytest

from l2cds_jax import systems
from l2cds_jax.errors import UserError
from l2cds_jax.config import schema
from l2cds_jax.config import loader as config_lib


def test_every_setting_has_a_doc_and_every_leaf_a_check():
  for cls in (*schema.SECTIONS.values(), schema.Config):
    for f in dataclasses.fields(cls):
      if not f.init or f.name in schema.SECTIONS:
        continue
      assert f.metadata.get("doc"), f"{cls.__name__}.{f.name} has no doc"
      if cls is not schema.Config:  # systems and members are checked by Config.check
        assert f.metadata.get("check"), f"{cls.__name__}.{f.name} has no check"


@pytest.mark.parametrize("name", config_lib.experiment_names())
def test_every_experiment_round_trips_through_its_dict_and_json(name):
  for scale in schema.SCALES:
    raw = config_lib.from_file(name, scale)
    typed = config_lib.validate(raw)
    # the dict as the ConfigDict held it, but for the state sizes: the systems' own, theirs only
    held = {**raw.to_dict(), "state_dims": {n: systems.get(n).state_dim for n in typed.systems}}
    assert json.loads(schema.dict_to_json(schema.to_dict(typed))) == json.loads(
        schema.dict_to_json(held))
    assert schema.from_json(schema.to_json(typed)) == typed


def test_a_bad_value_names_its_key():
  with pytest.raises(UserError, match=r"config loss\.nn_block: must be \[1, "):
    schema.from_dict({"loss": {"nn_block": 0}})
  with pytest.raises(UserError, match=r"config train\.eval_every \(150\) must be a positive multiple"):
    schema.from_dict({"train": {"eval_every": 150}})
  with pytest.raises(UserError, match=r"config loss\.nn_trimm: no such key \(did you mean 'nn_trim'\?\)"):
    schema.from_dict({"loss": {"nn_trimm": 0.1}})
  with pytest.raises(UserError, match=r"config members\[1\]\.seed: expected an integer"):
    schema.from_dict({"members": [{"name": "a"}, {"name": "b", "seed": 1.5}]})


def test_a_section_set_by_hand_is_checked_too():
  with pytest.raises(UserError, match=r"config loss\.nn_trim: must be in \[0, 1\)"):
    schema.LossConfig(nn_trim=1.0)
  with pytest.raises(UserError, match="config model.activation: 'swish' is not one of"):
    schema.ModelConfig(activation="swish")
  loss = schema.LossConfig(nn_block=64)  # an int where an int belongs, kept as such
  assert loss.nn_block == 64 and isinstance(loss.nn_block, int)
  with pytest.raises(dataclasses.FrozenInstanceError):
    loss.nn_block = 32
  with pytest.raises(TypeError):  # nor can a dict inside it change
    loss.weights["nn"] = 2.0
  # nor one inside a member, which the ConfigDict it came from shares no more
  source = config_lib.from_file("wedges")
  config = config_lib.validate(source)
  source.members[3]["weights"]["speed"] = 5.0
  assert config.members[3]["weights"]["speed"] == 1.0
  with pytest.raises(TypeError):
    config.members[3]["weights"]["speed"] = 5.0


def test_a_configs_dict_is_its_own():
  """to_dict gives a new dict: the pipeline's fingerprint, which drops keys from it, leaves the
  config whole (it once took the match weight out of the config that training then wrote)."""
  config = config_lib.validate(config_lib.from_file("wedges", "smoke"))
  d = schema.to_dict(config)
  del d["loss"]["weights"]["match"]
  d["members"].clear()
  assert config.loss.weights["match"] == 0.0 and config.members
  from l2cds_jax.pipeline import stage_cache
  stage_cache.fingerprint(config)
  assert json.loads(schema.to_json(config))["loss"]["weights"]["match"] == 0.0


def test_members_expand_once_over_the_loss_defaults():
  config = schema.from_dict({"loss": {"noise": 0.1}, "members": [
      {"name": "a", "seed": 3}, {"name": "b", "weights": {"nn": 0.0}, "noise": 0.0}]})
  a, b = config.runs
  assert (a.seed, a.noise, a.weights["nn"]) == (3, 0.1, 1.0)
  assert (b.seed, b.noise, b.weights["nn"], b.weights["ae"]) == (0, 0.0, 0.0, 1.0)
  assert schema.to_dict(config)["members"][1] == {"name": "b", "weights": {"nn": 0.0}, "noise": 0.0}
  lone = schema.Config()
  assert [m.name for m in lone.runs] == ["run"] and not lone.matches


def test_state_sizes_come_from_the_systems_unless_given():
  config = schema.from_dict({"systems": ("wedges_a", "pendulum")})
  assert dict(config.state_dims) == {"wedges_a": 2, "pendulum": 2}
  given = schema.from_dict({"systems": ("wedges_a", "wedges_b"), "state_dims": {"wedges_a": 3}})
  assert dict(given.state_dims) == {"wedges_a": 3, "wedges_b": 2}  # a size given is kept
  with pytest.raises(UserError, match="config state_dims.wedges_a: expected an integer"):
    schema.from_dict({"state_dims": {"wedges_a": "two"}})
  with pytest.raises(UserError, match="config state_dims: 'walker2D' is not one of the systems"):
    schema.from_dict({"systems": ("walker2d", "pendulum"), "state_dims": {"walker2D": 17}})
  # an experiment's file gives every system its key, so one size can be overridden
  c = config_lib.apply_overrides(config_lib.from_file("walker_ostrich"), ["--config.state_dims.walker2d=18"])
  assert dict(config_lib.validate(c).state_dims) == {"walker2d": 18, "ostrich2d": 21}


def test_a_config_json_of_an_older_run_reads_back_or_says_why():
  text = schema.to_json(schema.Config())
  d = json.loads(text)
  d["loss"]["speed_systems"] = "all"  # a setting since retired, at the value that behaves as today
  assert schema.from_json(json.dumps(d)) == schema.Config()
  d["loss"]["speed_systems"] = "first"
  with pytest.raises(UserError, match=r"config.json: loss.speed_systems='first': a setting l2cds no longer has"):
    schema.from_json(json.dumps(d))
  d["loss"].pop("speed_systems")
  d["loss"]["nn_block"] = 0
  with pytest.raises(UserError, match=r"config.json: config loss.nn_block: must be"):
    schema.from_json(json.dumps(d))


def test_later_keys_are_the_settings_marked_later():
  later = schema.later_keys()
  assert later[("loss", "nn_trim_factor")] == 0.0 and later[("loss", "decoder_noise_scale")] == {}
  assert later[("loss", "weights", "match")] == 0.0 and later[("model", "tempo")] is False
  # the paper's own settings were fingerprinted from the start
  assert ("loss", "noise") not in later and ("train", "steps") not in later


def test_tempo_init_other_than_equal_needs_the_tempo():
  with pytest.raises(UserError, match="model.tempo_init: 'data' starts the learnt rates"):
    schema.ModelConfig(tempo_init="data")
  assert schema.ModelConfig(tempo=True, tempo_init="data").tempo_init == "data"
  with pytest.raises(UserError, match="model.tempo_init"):
    schema.ModelConfig(tempo=True, tempo_init="measured")
