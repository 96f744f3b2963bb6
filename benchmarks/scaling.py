"""Scaling over devices: the ablation's members and a lone run's batch, on 1 and on N forced
host devices (XLA_FLAGS=--xla_force_host_platform_device_count=N), measured in this run.

  .venv/bin/python benchmarks/scaling.py [--devices 1 2] [--steps 20] [--repeats 3]

Each device count runs in its own child process (the count is fixed when JAX starts). Prints
training steps/s of (a) 30 members at batch 256 (the ablation's CPU default), (b) one member
at batch 4096 (the main job's model), both walker2d (17) + ostrich2d (21), latent 8, MLPs
[256, 256], on synthetic data; and the ratio against one device. On a CPU the forced devices
share the same cores, so the ratio says what the partitioning costs or saves there, not what
a machine with N real devices would give (see docs/scaling.md).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import time


def child(n_members, batch, steps, repeats):
  # jax here, not at the top: the parent only spawns children, each with its own XLA_FLAGS
  import l2cds_jax  # noqa: F401
  import jax
  import numpy as np

  from l2cds_jax.runtime import compile_cache, sharding
  from l2cds_jax.core import train_step
  from l2cds_jax.config import loader as config_lib

  compile_cache.enable()
  config = config_lib.from_file("walker_ostrich")
  config.train.batch_size = batch
  config.members = [dict(name=f"s{s}", seed=s) for s in range(n_members)]
  config = config_lib.validate(config)
  mesh = sharding.mesh_for(n_members, batch)
  state, hp, kw = train_step.setup(config, mesh)
  rng = np.random.default_rng(0)
  data = {}
  for name, d in (("walker2d", 17), ("ostrich2d", 21)):
    s = rng.normal(size=(100_000, d)).astype(np.float32)
    data[name] = (s, (0.95 * s + 0.05 * rng.normal(size=s.shape)).astype(np.float32))
  data = sharding.put(data, sharding.replicated(mesh))
  chunk = train_step.make_chunk(steps, **kw)
  state, m = chunk(state, data, hp)
  jax.block_until_ready(m)
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    state, m = chunk(state, data, hp)
    jax.block_until_ready(m)
    times.append(time.perf_counter() - start)
  return {"steps_per_s": steps / statistics.median(times), "mesh": dict(mesh.shape)}


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--devices", type=int, nargs="+", default=[1, 2])
  p.add_argument("--steps", type=int, default=20)
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--child", nargs=2, type=int, metavar=("MEMBERS", "BATCH"), help=argparse.SUPPRESS)
  args = p.parse_args()
  if args.child:
    print("RESULT " + json.dumps(child(*args.child, args.steps, args.repeats)), flush=True)
    return 0
  cases = {"ablation (30 members, batch 256)": (30, 256), "lone run (batch 4096)": (1, 4096)}
  print(f"{'case':36s} {'devices':>7s} {'mesh':>22s} {'steps/s':>9s} {'vs 1 device':>12s}")
  for label, (members, batch) in cases.items():
    base = None
    for n in args.devices:
      env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}")
      out = subprocess.run([sys.executable, __file__, "--child", str(members), str(batch),
                            "--steps", str(args.steps), "--repeats", str(args.repeats)],
                           capture_output=True, text=True, env=env, check=True).stdout
      r = json.loads([l for l in out.splitlines() if l.startswith("RESULT ")][-1][7:])
      base = base or r["steps_per_s"]
      mesh = " x ".join(f"{k} {v}" for k, v in r["mesh"].items())
      print(f"{label:36s} {n:>7d} {mesh:>22s} {r['steps_per_s']:>9.2f} {r['steps_per_s'] / base:>11.2f}x",
            flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
