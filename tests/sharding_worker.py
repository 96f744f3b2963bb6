"""Runs in a child process with several (forced) host devices, or as one of several processes:
trains tiny runs on one device and on all, and prints how far their parameters differ.

  python tests/sharding_worker.py OUT_DIR [--coordinator HOST:PORT --num-processes N --process-id I]
"""

import argparse
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))

import l2cds_jax  # noqa: F401,E402
from l2cds_jax.runtime import hosts  # noqa: E402


def main():
  p = argparse.ArgumentParser()
  p.add_argument("out", type=pathlib.Path)
  p.add_argument("--coordinator")
  p.add_argument("--num-processes", type=int)
  p.add_argument("--process-id", type=int)
  args = p.parse_args()
  hosts.initialize(args.coordinator, args.num_processes, args.process_id)

  import jax
  import numpy as np

  import core_helpers
  from l2cds_jax.core import rundir, train

  data = {n: core_helpers.wedges_dataset(n, seed=i) for i, n in enumerate(("wedges_a", "wedges_b"))}
  result = {"devices": jax.device_count(), "processes": jax.process_count()}

  def params_of(workdir):
    run = rundir.load_run(workdir)
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(run.params)]

  def diff(a, b):
    return max(float(np.max(np.abs(x - y) / (np.abs(y) + 1e-3))) for x, y in zip(a, b))

  cases = {"members": [dict(name=f"s{s}", seed=s) for s in range(4)], "lone": []}
  for name, members in cases.items():
    config = core_helpers.tiny_config(steps=20, batch_size=64)
    config.members = members
    outputs = {}
    for label, devices in (("one", jax.local_devices()[:1]), ("all", None)):
      if jax.process_count() > 1 and label == "one":
        continue  # the one-device reference is computed by a single-process run
      workdir = args.out / f"{name}_{label}"
      train.train(config, workdir, data, force=True, progress=False, devices=devices)
      hosts.barrier(f"{name}_{label}")
      outputs[label] = workdir
    if "one" in outputs:
      result[f"{name}_max_rel_diff"] = diff(params_of(outputs["all"]), params_of(outputs["one"]))
    result[f"{name}_runtime"] = json.loads((outputs["all"] / "config.json").read_text())["runtime"]
  if hosts.is_writer():
    print("RESULT " + json.dumps(result), flush=True)


if __name__ == "__main__":
  main()
