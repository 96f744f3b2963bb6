"""A policy directory on disk: `checkpoint/` (brax's orbax PPO checkpoint: normaliser, policy
and value params, plus the network config), `checksums.json` (the sha256 of each of its files,
by which every reader tells an intact checkpoint from a damaged or edited one) and `config.json`
(the training config). Writing goes to a temporary sibling that is renamed into place, so a
reader never sees half a checkpoint."""

import functools
import json
import pathlib
import shutil

import ml_collections
from brax.training.acme import running_statistics
from brax.training.agents.ppo import checkpoint as ppo_checkpoint
from brax.training.agents.ppo import networks as ppo_networks

from l2cds_jax.errors import UserError
from l2cds_jax.io import writing

CKPT = "checkpoint"
CHECKSUMS = "checksums.json"


def network_factory(cfg):
  """brax's PPO networks with our sizes: a Gaussian policy with a learned state-independent
  log-std (DeepMimic-like exploration, starting at cfg.init_noise_std) and a separate critic."""
  return functools.partial(
      ppo_networks.make_ppo_networks,
      policy_hidden_layer_sizes=tuple(cfg.policy_hidden),
      value_hidden_layer_sizes=tuple(cfg.value_hidden),
      distribution_type="normal",
      noise_std_type="log",
      init_noise_std=float(cfg.init_noise_std),
  )


def save(policy_dir, params, step, obs_size, action_size, cfg):
  policy_dir = pathlib.Path(policy_dir).resolve()  # orbax wants absolute paths
  policy_dir.mkdir(parents=True, exist_ok=True)
  net_cfg = ppo_checkpoint.network_config(obs_size, action_size, cfg.normalize_observations,
                                          network_factory(cfg))
  tmp = policy_dir / f".{CKPT}.tmp"
  shutil.rmtree(tmp, ignore_errors=True)
  ppo_checkpoint.save(tmp, step, params, net_cfg)  # writes tmp/<step:012d>/
  old = policy_dir / f".{CKPT}.old"
  shutil.rmtree(old, ignore_errors=True)
  if (policy_dir / CKPT).exists():
    (policy_dir / CKPT).rename(old)
  (tmp / f"{step:012d}").rename(policy_dir / CKPT)
  shutil.rmtree(tmp, ignore_errors=True)
  shutil.rmtree(old, ignore_errors=True)
  record_checksums(policy_dir)
  (policy_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2, default=str) + "\n")


def record_checksums(policy_dir):
  """Writes checksums.json for the checkpoint in `policy_dir` (policy train does, after saving)."""
  writing.write_text(pathlib.Path(policy_dir) / CHECKSUMS,
                   json.dumps(writing.file_digests(pathlib.Path(policy_dir) / CKPT), indent=1) + "\n")


def check_intact(policy_dir):
  """A UserError naming the first file of the checkpoint that is missing or differs from
  checksums.json; a policy saved before checksums were kept (no file) is not checked."""
  sums = pathlib.Path(policy_dir) / CHECKSUMS
  if not sums.is_file():
    return
  try:
    want = json.loads(sums.read_text())
  except (json.JSONDecodeError, OSError, UnicodeDecodeError) as e:
    raise UserError(f"{sums}: damaged ({type(e).__name__}); retrain the policy or restore the file") from None
  have = writing.file_digests(pathlib.Path(policy_dir) / CKPT)
  bad = sorted(set(want) - set(have)) or sorted(k for k in want if have[k] != want[k])
  if bad:
    what = "is missing" if bad[0] not in have else "differs from its checksum"
    raise UserError(f"{policy_dir}: damaged policy: {CKPT}/{bad[0]} {what} ({CHECKSUMS}); "
                    "retrain it or pick another")


def restore(policy_dir):
  """(params, ppo_networks, train config dict) of a saved policy, its checksums checked; a
  UserError if absent or damaged."""
  path = pathlib.Path(policy_dir).resolve() / CKPT
  if not path.is_dir():
    raise UserError(f"{policy_dir}: no policy checkpoint (expected {path})")
  check_intact(policy_dir)
  # The networks are rebuilt from our own config: brax 0.14.2's load_config fails on the
  # None-valued kernel-init entries that its own save writes.
  try:
    net_cfg = json.loads((path / "ppo_network_config.json").read_text())
    train_cfg = json.loads((pathlib.Path(policy_dir) / "config.json").read_text())
    params = ppo_checkpoint.load(path)
    normalize = running_statistics.normalize if net_cfg["normalize_observations"] else (
        lambda x, y: x)
    nets = network_factory(ml_collections.ConfigDict(train_cfg))(
        net_cfg["observation_size"], net_cfg["action_size"], preprocess_observations_fn=normalize)
  except Exception as e:  # a missing file, torn JSON, a truncated array: orbax raises many types
    raise UserError(f"{policy_dir}: damaged or incomplete policy ({type(e).__name__}: "
                    f"{str(e).splitlines()[0][:160] if str(e) else ''}); retrain it or pick another") from None
  return params, nets, train_cfg
