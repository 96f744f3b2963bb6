"""Throughput of the L2CDS training step at walker–ostrich sizes, against its peers.

  .venv/bin/python benchmarks/train_step.py [--batch 4096] [--repeats 5] [--steps 5]

Measures, in one run on this machine:
  1. JAX: steps/s of the training step (train_step.make_chunk: `--steps` steps in one lax.scan, one
     jitted, buffer-donating call), walker2d (17) + ostrich2d (21), latent 8, MLPs [256, 256],
     AE/NN/FD/PV = 1/1/1e3/1e3, σ 5e-3, RAdam;
  2. PyTorch eager: the same step (same networks, losses, noise, RAdam, sampling, the same
     nearest-index-then-distance NN) at 1 thread and at all cores, the faster as the peer, if
     torch is installed (`make bench-train` installs it), else skipped with a message;
  3. the step's FLOPs (XLA cost analysis of the compiled step) against the FLOP/s of a large
     jitted float32 matmul, measured here: the fraction of the matmul rate the step reaches;
     and the GEMM limit: the step's own matrix products (every dot_general of its lowered
     program, forward and backward, at their shapes) timed alone in one program, interleaved
     with the step: their time over the step's time is the fraction of the limit it reaches;
  4. 5 seeds in one vmapped program against 5 lone runs one after another;
  5. the match term (loss.weights.match, Sinkhorn and MMD at the default loss.match_points): the
     step with it on against the plain step, and each term alone (value and gradient on random
     codes of the batch's size) beside the NN term alone.
Every figure is the median of `--repeats` timed rounds after a warm-up, the runners interleaved
round-robin so that load from other processes falls on all alike; ratios are of medians.
"""

import l2cds_jax  # noqa: F401  (first: quiets XLA's C++ log before jax loads)
import argparse
import functools
import os
import re
import sys

import jax
import jax.numpy as jnp
import numpy as np

from l2cds_jax import config as config_lib
from l2cds_jax import losses, run_config, train_step
from timing import chunk_runner, round_robin, warm

SIZES = {"walker2d": 17, "ostrich2d": 21}
LATENT, HIDDEN = 8, (256, 256)
WEIGHTS = dict(ae=1.0, nn=1.0, fd=1e3, pv=1e3, speed=0.0, match=0.0)  # match 0: the experiment weighs it
NOISE = 5e-3
N_DATA = 100_000


def synthetic_data(seed=0):
  rng = np.random.default_rng(seed)
  out = {}
  for name, d in SIZES.items():
    s = rng.normal(size=(N_DATA, d)).astype(np.float32)
    out[name] = (s, (0.95 * s + 0.05 * rng.normal(size=s.shape)).astype(np.float32))
  return out


def jax_setup(batch, seeds, match=None):
  config = config_lib.from_file("walker_ostrich")
  config.train.batch_size = batch
  weights = WEIGHTS
  if match is not None:
    weights, config.loss.match = dict(WEIGHTS, match=1.0), match
  config.members = [dict(name=f"s{s}", seed=s, weights=weights, noise=NOISE) for s in seeds]
  return train_step.setup(config_lib.validate(config))


def jax_runner(data, batch, steps, seeds, match=None):
  """A callable running `steps` steps of the members `seeds` in one jitted, donating call
  (with the match term of that kind when `match` is given)."""
  state, hp, kw = jax_setup(batch, seeds, match)
  return chunk_runner(train_step.make_chunk(steps, **kw), state, data, hp)


def term_runner(term, batch):
  """A callable computing one cross-system term and its gradient on random codes of `batch`
  rows per system (latent LATENT, inside the encoder's (-1, 1) box)."""
  k1, k2 = jax.random.split(jax.random.PRNGKey(0))
  za = jnp.tanh(jax.random.normal(k1, (batch, LATENT)))
  zb = jnp.tanh(0.5 * jax.random.normal(k2, (batch, LATENT)) + 0.2)
  grad = jax.jit(jax.value_and_grad(lambda a, b: term(a, b)[0], argnums=(0, 1)))

  def go():
    jax.block_until_ready(grad(za, zb))
  return go


def step_flops(data, batch):
  """FLOPs of one training step from XLA's cost analysis. Taken from a single step without
  loops (nn_block = batch), since XLA counts a loop body once whatever its trip count."""
  state, hp, kw = jax_setup(batch, (0,))
  kw = dict(kw, nn_block=batch)
  lowered = jax.jit(functools.partial(train_step.batched_step, **kw)).lower(state, data, hp)
  cost = lowered.compile().cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  return float(cost.get("flops", 0.0)) or None


_DOT = re.compile(r"stablehlo\.dot_general .*?batching_dims = \[([\d, ]*)\] x \[([\d, ]*)\], "
                  r"contracting_dims = \[([\d, ]*)\] x \[([\d, ]*)\].*?: \(tensor<([\dx]+)xf32>, "
                  r"tensor<([\dx]+)xf32>\)")


def step_gemms(data, batch):
  """The training step's own matrix products (forward and backward), read from its lowered
  program: a list of (lhs shape, rhs shape, dimension numbers, FLOPs)."""
  state, hp, kw = jax_setup(batch, (0,))
  kw = dict(kw, nn_block=batch)
  text = jax.jit(functools.partial(train_step.batched_step, **kw)).lower(state, data, hp).as_text()
  ints = lambda g: tuple(int(v) for v in g.replace(" ", "").split(",") if v)
  gemms = []
  for m in _DOT.finditer(text):
    lb, rb, lc, rc = (ints(m.group(i)) for i in range(1, 5))
    lhs, rhs = (tuple(int(v) for v in m.group(i).split("x")) for i in (5, 6))
    free = [d for i, d in enumerate(lhs) if i not in lb + lc] + [d for i, d in enumerate(rhs) if i not in rb + rc]
    flops = 2 * np.prod([lhs[i] for i in lb]) * np.prod([lhs[i] for i in lc]) * np.prod(free)
    gemms.append((lhs, rhs, ((lc, rc), (lb, rb)), float(flops)))
  if not gemms:
    raise SystemExit("found no dot_general in the step's program: the benchmark's parser needs updating")
  return gemms


def gemm_runner(gemms):
  """All of the step's products in one jitted program, each on its own operands."""
  keys = jax.random.split(jax.random.PRNGKey(2), 2 * len(gemms))
  operands = [(jax.random.normal(keys[2 * i], lhs), jax.random.normal(keys[2 * i + 1], rhs))
              for i, (lhs, rhs, _, _) in enumerate(gemms)]
  dims = [d for _, _, d, _ in gemms]
  f = jax.jit(lambda ops: [jax.lax.dot_general(a, b, d) for (a, b), d in zip(ops, dims)])
  return warm(lambda: jax.block_until_ready(f(operands)))


def matmul_runner(n):
  a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
  b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float32)
  f = jax.jit(lambda a, b: a @ b)
  return warm(lambda: f(a, b).block_until_ready())


def torch_runner(data_np, batch, steps, threads):
  try:
    import torch
  except ImportError:
    return None
  torch.manual_seed(0)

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
    za, zb = codes
    with torch.no_grad():  # the same algorithm as ours: nearest index without gradient, ...
      d2 = (za * za).sum(1)[:, None] + (zb * zb).sum(1)[None] - 2 * za @ zb.T
      i, j = d2.argmin(1), d2.argmin(0)
    # ... then the distance to it (faster in torch than cdist + min: measured 355 vs 627 ms)
    nn = ((za - zb[i]) ** 2).sum(1).mean() + ((zb - za[j]) ** 2).sum(1).mean()
    total = total + WEIGHTS["nn"] * nn
    opt.zero_grad(set_to_none=True)
    total.backward()
    opt.step()
    return total

  def go():
    torch.set_num_threads(threads)
    for _ in range(steps):
      step()

  return warm(go)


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
  seeds = tuple(range(args.seeds))
  gemms = step_gemms(data, args.batch)
  runners = {"jax": jax_runner(data, args.batch, args.steps, (0,)),
             "gemms": gemm_runner(gemms), "matmul": matmul_runner(args.matmul)}
  # 5 lone runs, each its own state, one after another; and the same 5 in one vmapped program
  lone = [jax_runner(data, args.batch, args.steps, (s,)) for s in seeds]
  runners["sequential"] = lambda: [go() for go in lone]
  runners["vmapped"] = jax_runner(data, args.batch, args.steps, seeds)
  defaults = run_config.LossConfig()
  for kind in run_config.MATCHES:
    runners[f"step_{kind}"] = jax_runner(data, args.batch, args.steps, (0,), match=kind)
    runners[f"term_{kind}"] = term_runner(functools.partial(
        losses.match_loss, kind=kind, blur=defaults.match_blur, points=defaults.match_points), args.batch)
  runners["term_nn"] = term_runner(functools.partial(losses.nn_loss, block=int(defaults.nn_block)), args.batch)
  # PyTorch at 1 thread and at all cores: OpenMP threads on cores shared with other jobs can
  # be slower than one; the faster of the two is the peer.
  for threads in sorted({1, os.cpu_count() or 1}):
    torch_go = torch_runner(data_np, args.batch, args.steps, threads)
    if torch_go is not None:
      runners[f"torch{threads}"] = torch_go
  t = round_robin(runners, args.repeats)

  jax_rate = args.steps / t["jax"]
  print(f"JAX step (jit, scan of {args.steps}): {jax_rate:.2f} steps/s ({1e3 * t['jax'] / args.steps:.0f} ms/step)")
  rate = 2.0 * args.matmul ** 3 / t["matmul"]
  print(f"matmul {args.matmul}x{args.matmul} f32 (jit): {rate / 1e9:.1f} GFLOP/s")
  flops = step_flops(data, args.batch)
  if flops:
    achieved = flops * jax_rate
    print(f"step FLOPs (XLA cost analysis): {flops / 1e9:.2f} GFLOP/step -> {achieved / 1e9:.1f} GFLOP/s "
          f"= {achieved / rate:.2f} of the matmul rate (bound at that rate: {rate / flops:.1f} steps/s)")
  gemm_flops = sum(g[3] for g in gemms)
  gemm_rate = gemm_flops / t["gemms"]
  print(f"the step's own {len(gemms)} matrix products (forward and backward, {gemm_flops / 1e9:.2f} GFLOP), "
        f"alone in one program: {1e3 * t['gemms']:.0f} ms = {gemm_rate / 1e9:.1f} GFLOP/s")
  print(f"-> step time at its products' rate / step time = {t['gemms'] * jax_rate:.2f} of the GEMM limit "
        f"({1e3 / jax_rate - 1e3 * t['gemms']:.0f} ms/step outside the products' time)")
  torch_times = {k: v for k, v in t.items() if k.startswith("torch")}
  if torch_times:
    import torch
    for k, v in sorted(torch_times.items()):
      print(f"PyTorch {torch.__version__} eager, {k[5:]} thread(s): {args.steps / v:.2f} steps/s")
    best = min(torch_times.values())
    print(f"-> JAX / PyTorch (its faster setting) = {best / t['jax']:.2f}x")
  else:
    print("PyTorch: not installed, skipped (`make bench-train` installs torch==2.13.0)")
  print(f"{args.seeds} seeds vmapped in one program: {1e3 * t['vmapped'] / args.steps:.0f} ms/step; "
        f"{args.seeds} lone runs in sequence: {1e3 * t['sequential'] / args.steps:.0f} ms/step "
        f"-> vmapped/sequential speed-up {t['sequential'] / t['vmapped']:.2f}x")
  print(f"NN term alone (value and gradient, {args.batch} codes per system): {1e3 * t['term_nn']:.1f} ms")
  for kind in run_config.MATCHES:
    extra = t[f"step_{kind}"] / args.steps - t["jax"] / args.steps
    print(f"match term {kind} (loss.match_points {defaults.match_points}, blur {defaults.match_blur}): "
          f"alone {1e3 * t[f'term_{kind}']:.1f} ms = {t[f'term_{kind}'] / t['term_nn']:.2f}x the NN term's; "
          f"step with it {1e3 * t[f'step_{kind}'] / args.steps:.0f} ms/step, +{1e3 * extra:.0f} ms "
          f"({t[f'step_{kind}'] / t['jax']:.2f}x the plain step)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
