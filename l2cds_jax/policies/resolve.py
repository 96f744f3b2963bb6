"""Which policy drives a system (`--policy` of collect and policy evaluate, the pipeline's)."""

import sys

from l2cds_jax.errors import UserError
from l2cds_jax.io import paths
from l2cds_jax.systems.biped import Biped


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
  return inference.load_policy(system.name, policy_arg), paths.display(policy_arg)
