"""Throughput of the L2CDS training step at walker–ostrich sizes, against its peers.

  .venv/bin/python benchmarks/train_step.py [--batch 4096] [--repeats 5] [--steps 5]

Measures, in one run on this machine:
  1. JAX: steps/s of the training step (train.make_chunk: `--steps` steps in one lax.scan, one
     jitted, buffer-donating call), walker2d (17) + ostrich2d (21), latent 8, MLPs [256, 256],
     AE/NN/FD/PV = 1/1/1e3/1e3, σ 5e-3, RAdam;
  2. PyTorch eager: the same step (same networks, losses, noise, RAdam, sampling) if torch is
     installed (`make bench-train` installs it), else skipped with a message;
  3. the step's FLOPs (XLA cost analysis of the compiled step) against the FLOP/s of a large
     jitted float32 matmul, measured here: the fraction of the matmul rate the step reaches;
  4. 5 seeds in one vmapped program against 5 lone runs one after another.
Every figure is the median of `--repeats` timed repeats after a warm-up; ratios are of medians.
"""

import argparse
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from l2cds_jax import config as config_lib
from l2cds_jax import model as model_lib
from l2cds_jax import train

SIZES = {"walker2d": 17, "ostrich2d": 21}
LATENT, HIDDEN = 8, (256, 256)
WEIGHTS = dict(ae=1.0, nn=1.0, fd=1e3, pv=1e3, speed=0.0)
NOISE = 5e-3
N_DATA = 100_000


def median_time(fn, repeats):
  fn()  # warm-up (compiles)
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    fn()
    times.append(time.perf_counter() - t)
  return statistics.median(times)


def synthetic_data(seed=0):
  rng = np.random.default_rng(seed)
  out = {}
  for name, d in SIZES.items():
    s = rng.normal(size=(N_DATA, d)).astype(np.float32)
    out[name] = (s, (0.95 * s + 0.05 * rng.normal(size=s.shape)).astype(np.float32))
  return out


def jax_setup(batch, seeds):
  config = config_lib.load("walker_ostrich")
  config.train.batch_size = batch
  config.members = [dict(name=f"s{s}", seed=s, weights=WEIGHTS, noise=NOISE) for s in seeds]
  spec = model_lib.Spec.from_config(config)
  mems = config_lib.members(config)
  opt = train.optimizer(config)
  kw = dict(spec=spec, opt=opt, batch_size=batch, nn_block=int(config.loss.nn_block))
  return train.init_state(spec, mems, opt), train.hyper(mems), kw


def bench_jax(data, batch, steps, repeats, seeds=(0,)):
  """Seconds per chunk of `steps` steps, and the chunk's compiled FLOPs."""
  state, hp, kw = jax_setup(batch, seeds)
  chunk = train.make_chunk(steps, **kw)
  box = [state]

  def go():
    box[0], m = chunk(box[0], data, hp)
    jax.block_until_ready(m)

  t = median_time(go, repeats)
  flops = None
  try:
    state2, _, _ = jax_setup(batch, seeds)
    cost = chunk.lower(state2, data, hp).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", 0.0)) or None
  except Exception as e:  # cost analysis is best effort
    print(f"  (no XLA cost analysis: {type(e).__name__}: {e})")
  return t, flops


def bench_matmul(n, repeats):
  a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
  b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float32)
  f = jax.jit(lambda a, b: a @ b)
  t = median_time(lambda: f(a, b).block_until_ready(), repeats)
  return 2.0 * n ** 3 / t


def bench_torch(data_np, batch, steps, repeats):
  try:
    import torch
  except ImportError:
    return None
  torch.manual_seed(0)
  torch.set_num_threads(os.cpu_count() or 1)

  def mlp(i, o, tanh):
    layers = [torch.nn.Linear(i, HIDDEN[0]), torch.nn.ReLU(), torch.nn.Linear(HIDDEN[0], HIDDEN[1]),
              torch.nn.ReLU(), torch.nn.Linear(HIDDEN[1], o)]
    return torch.nn.Sequential(*layers, *([torch.nn.Tanh()] if tanh else []))

  enc = {n: mlp(d, LATENT, True) for n, d in SIZES.items()}
  dec = {n: mlp(LATENT, d, False) for n, d in SIZES.items()}
  dyn = mlp(LATENT, LATENT, True)
  params = [p for m in (*enc.values(), *dec.values(), dyn) for p in m.parameters()]
  opt = torch.optim.RAdam(params, lr=3e-4)
  data = {n: (torch.from_numpy(s), torch.from_numpy(sn)) for n, (s, sn) in data_np.items()}
  k = LATENT // 2

  def step():
    codes, total = [], 0.0
    for n, (s_all, sn_all) in data.items():
      idx = torch.randint(0, s_all.shape[0], (batch,))
      s, sn = s_all[idx], sn_all[idx]
      zz = enc[n](torch.cat([s, sn]))
      z, zn = zz[:batch], zz[batch:]
      s_hat = dec[n](z + NOISE * torch.randn_like(z))
      dz = dyn(z + NOISE * torch.randn_like(z))
      ae = ((s_hat - s) ** 2).sum(-1).mean()
      fd = ((z + dz - zn) ** 2).sum(-1).mean()
      pv = ((z[:, :k] + z[:, k:] - zn[:, :k]) ** 2).sum(-1).mean()
      total = total + WEIGHTS["ae"] * ae + WEIGHTS["fd"] * fd + WEIGHTS["pv"] * pv
      codes.append(z)
    d2 = torch.cdist(codes[0], codes[1]) ** 2  # the original's dense pairwise distances
    total = total + WEIGHTS["nn"] * (d2.min(1).values.mean() + d2.min(0).values.mean())
    opt.zero_grad(set_to_none=True)
    total.backward()
    opt.step()
    return total

  def go():
    for _ in range(steps):
      step()

  return median_time(go, repeats)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--batch", type=int, default=4096)
  p.add_argument("--steps", type=int, default=5, help="steps per timed repeat")
  p.add_argument("--repeats", type=int, default=5)
  p.add_argument("--matmul", type=int, default=2048, help="size n of the n×n matmul")
  p.add_argument("--seeds", type=int, default=5)
  args = p.parse_args(argv)
  print(f"jax {jax.__version__} on {jax.devices()[0].platform} ({os.cpu_count()} cores); batch {args.batch}, "
        f"walker2d {SIZES['walker2d']} + ostrich2d {SIZES['ostrich2d']}, latent {LATENT}, MLP {HIDDEN}; "
        f"medians of {args.repeats} repeats of {args.steps} steps")
  data_np = synthetic_data()
  data = {n: (jnp.asarray(s), jnp.asarray(sn)) for n, (s, sn) in data_np.items()}

  t_jax, flops = bench_jax(data, args.batch, args.steps, args.repeats)
  jax_rate = args.steps / t_jax
  print(f"JAX step (jit, scan of {args.steps}): {jax_rate:.2f} steps/s ({1e3 * t_jax / args.steps:.1f} ms/step)")

  rate = bench_matmul(args.matmul, args.repeats)
  print(f"matmul {args.matmul}x{args.matmul} f32 (jit): {rate / 1e9:.1f} GFLOP/s")
  if flops:
    per_step = flops / args.steps
    achieved = per_step * jax_rate
    print(f"step FLOPs (XLA cost analysis): {per_step / 1e9:.2f} GFLOP/step -> {achieved / 1e9:.1f} GFLOP/s "
          f"= {achieved / rate:.2f} of the matmul rate (bound: {rate / per_step:.1f} steps/s)")

  t_torch = bench_torch(data_np, args.batch, args.steps, args.repeats)
  if t_torch is None:
    print("PyTorch: not installed, skipped (`make bench-train` installs torch==2.13.0)")
  else:
    import torch
    torch_rate = args.steps / t_torch
    print(f"PyTorch {torch.__version__} eager ({torch.get_num_threads()} threads): {torch_rate:.2f} steps/s "
          f"-> JAX/PyTorch = {jax_rate / torch_rate:.2f}x")

  seeds = tuple(range(args.seeds))
  t_vmap, _ = bench_jax(data, args.batch, args.steps, args.repeats, seeds=seeds)
  t_seq = args.seeds * t_jax  # the lone-run time measured above, once per seed
  print(f"{args.seeds} seeds vmapped in one program: {t_vmap / args.steps * 1e3:.0f} ms/step "
        f"vs {args.seeds} lone runs in sequence: {t_seq / args.steps * 1e3:.0f} ms/step "
        f"-> {t_seq / t_vmap:.2f}x")
  return 0


if __name__ == "__main__":
  sys.exit(main())
