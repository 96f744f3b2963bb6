"""Which policy drives a system (`--policy` of collect and policy evaluate, the pipeline's), and
on which reference (`--reference`)."""

import json
import pathlib
import sys

from l2cds_jax import systems
from l2cds_jax.errors import UserError
from l2cds_jax.io import paths
from l2cds_jax.systems import reference
from l2cds_jax.systems.biped import Biped


def trained_reference(policy_arg):
  """The copy of the reference file a policy directory was trained on (its config records the
  file's sha256), or None: no directory, or one trained on the built reference."""
  if policy_arg in (None, "reference"):
    return None
  try:
    cfg = json.loads((pathlib.Path(policy_arg) / "config.json").read_text())
  except (OSError, ValueError):  # no policy there, or a damaged one: loading it says so
    return None
  return pathlib.Path(policy_arg) / reference.POLICY_COPY if isinstance(cfg, dict) and cfg.get("reference_sha256") else None


def system_for(name, policy_arg, reference_arg):
  """The system `--policy` drives: biped `name` on the reference file `--reference`, else on
  the one the policy directory was trained on (its copy), else the system as registered (a
  biped on its built reference). load_policy refuses a policy trained on another reference."""
  reference_arg = reference_arg or trained_reference(policy_arg)
  if reference_arg is None:
    return systems.get(name)
  return reference.system(name, reference_arg)


def resolve_policy(system, policy_arg):
  """(policy function, name) for `--policy`: None = the shipped policy of a biped if there
  is one, else the system's own controller; 'reference' = a biped's open-loop PD tracking of
  its reference; else a policy directory. The name is repository-relative where it can be."""
  if not isinstance(system, Biped):
    if policy_arg is not None:
      raise UserError(f"--policy {policy_arg}: {system.name} has no learned policy (it uses its own controller)")
    return system.controller, "controller"
  if policy_arg == "reference":
    return system.controller, "reference"
  # brax (under inference) is imported only when a learned policy is loaded: a controller or
  # the reference does without it.
  from l2cds_jax.policies import inference
  if policy_arg is None:
    try:
      policy_arg = inference.default_policy_dir(system.name)
    except UserError:  # no shipped checkpoint
      sys.stderr.write(f"l2cds collect: no shipped policy for {system.name}; tracking the reference "
                       "open loop with PD (the biped will fall)\n")
      return system.controller, "reference"
  return inference.load_policy(system.name, policy_arg, system), paths.display(policy_arg)
