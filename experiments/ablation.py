"""The paper's Table 1 for walker2d <-> ostrich2d: full model, without FD+PV, without NN, each
with and without decoder/dynamics noise, 5 seeds each: 30 members trained together in one
vmapped program (`make ablation`)."""

import importlib.util
import pathlib

_spec = importlib.util.spec_from_file_location(
    "_l2cds_walker_ostrich", pathlib.Path(__file__).with_name("walker_ostrich.py"))
walker_ostrich = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(walker_ostrich)


def get_config():
  c = walker_ostrich.get_config()
  c.members = walker_ostrich.ablation_members(seeds=(0, 1, 2, 3, 4))
  return c
