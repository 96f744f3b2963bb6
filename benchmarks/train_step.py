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
  5. the match term (loss.weights.match, at the default loss.match_points), where training
     spends its time: the step with the Sinkhorn term against the same step without it, on the
     states the shipped model's decoders make of its reference codes (reference.npz of
     experiments/models/walker_ostrich, so its encoders give the trained codes), at
     initialisation (fresh parameters, FD and PV off as in the recipe's first half) and at the
     shipped model's trained parameters (FD, PV and the speed term on, as late in training),
     with the Sinkhorn iterations each step took; 5 members with the term vmapped against the same 5
     one after another, at the trained parameters and the main job's batch (`--members-batch`,
     2048: its SEEDS=5); the Sinkhorn term alone on the trained codes
     against ott-jax's `sinkdiv` (the solver it replaced), the MMD term and the NN term.
Every figure is the median of `--repeats` timed rounds after a warm-up, the runners interleaved
round-robin so that load from other processes falls on all alike; ratios are of medians. The
figures are printed and written to `--json` (default runs/bench/train_step.json).
"""

import l2cds_jax  # noqa: F401  (first: quiets XLA's C++ log before jax loads)
import argparse
import dataclasses
import functools
import os
import re
import sys

import jax
import jax.numpy as jnp
import numpy as np

from l2cds_jax.io import paths
from l2cds_jax.config import schema
from l2cds_jax.config import loader as config_lib
from l2cds_jax.core import losses, rundir, train_step
from l2cds_jax.core import model as model_lib
from l2cds_jax.pipeline.artefacts import save_json
from timing import chunk_runner, round_robin, warm

SIZES = {"walker2d": 17, "ostrich2d": 21}
LATENT, HIDDEN = 8, (256, 256)
WEIGHTS = dict(ae=1.0, nn=1.0, fd=1e3, pv=1e3, speed=0.0, match=0.0)  # match 0: the experiment weighs it
NOISE = 5e-3
N_DATA = 100_000
SHIPPED = paths.EXPERIMENTS_DIR / "models" / "walker_ostrich"


def synthetic_data(seed=0):
  rng = np.random.default_rng(seed)
  out = {}
  for name, d in SIZES.items():
    s = rng.normal(size=(N_DATA, d)).astype(np.float32)
    out[name] = (s, (0.95 * s + 0.05 * rng.normal(size=s.shape)).astype(np.float32))
  return out


def jax_setup(batch, seeds, match=None, trained=None, phase=None):
  """(state, hyper, step kwargs) for members `seeds`: with the match term of kind `match` at
  weight 1 when given; `trained`: one member's parameters that every member starts from;
  `phase` the main job's recipe (the speed term on) before FD and PV start ("early") or after
  ("late"); None: WEIGHTS as they are."""
  config = config_lib.from_file("walker_ostrich")
  config.train.batch_size = batch
  weights = WEIGHTS
  if phase is not None:
    weights = dict(weights, speed=1.0)
    config.loss.dynamics_start = 0 if phase == "late" else 10 ** 6
  if match is not None:
    weights, config.loss.match = dict(weights, match=1.0), match
  config.members = [dict(name=f"s{s}", seed=s, weights=weights, noise=NOISE) for s in seeds]
  state, hp, kw = train_step.setup(config_lib.validate(config))
  if trained is not None:
    state = state.replace(params=jax.tree_util.tree_map(
        lambda stacked, one: jnp.broadcast_to(one, stacked.shape).astype(stacked.dtype), state.params, trained))
  return state, hp, kw


def jax_runner(data, batch, steps, seeds, match=None, trained=None, phase=None, out=None):
  """A callable running `steps` steps of the members `seeds` in one jitted, donating call
  (jax_setup says what the other arguments do); `out`, a dict, gets its last metrics."""
  state, hp, kw = jax_setup(batch, seeds, match, trained, phase)
  return chunk_runner(train_step.make_chunk(steps, **kw), state, data, hp, out)


def trained_case():
  """(member 0's parameters of the shipped main-job model, {system: (s, s_next)} scaled): the
  states its decoders make of the reference codes in reference.npz and of one step of F from
  them, so its encoders give codes where the trained ones lie."""
  run = rundir.load_run(SHIPPED)
  params = rundir.member_params(run, 0)
  with np.load(SHIPPED / "reference.npz") as ref:
    codes = {n: jnp.asarray(ref[f"codes_{n}"][0]) for n in run.spec.systems}
  data = {}
  for n, z in codes.items():
    z_next = z + model_lib.dynamics(run.spec, params, z)
    data[n] = (model_lib.decode(run.spec, params, n, z), model_lib.decode(run.spec, params, n, z_next))
  return params, data, codes


def term_runner(term, za, zb):
  """A callable computing one cross-system term and its gradient on the codes za, zb."""
  grad = jax.jit(jax.value_and_grad(lambda a, b: term(a, b)[0], argnums=(0, 1)))

  def go():
    jax.block_until_ready(grad(za, zb))
  return warm(go)


def random_codes(batch):
  """Random codes of `batch` rows per system (latent LATENT, inside the encoder's (-1, 1) box)."""
  k1, k2 = jax.random.split(jax.random.PRNGKey(0))
  return jnp.tanh(jax.random.normal(k1, (batch, LATENT))), jnp.tanh(0.5 * jax.random.normal(k2, (batch, LATENT)) + 0.2)


def ott_sinkhorn(x, y, *, blur, points):
  """The match term as it was before sinkhorn.py: ott-jax's debiased divergence, at most 500
  iterations, gradients by its implicit differentiation (Danskin's)."""
  from ott.tools import sinkhorn_divergence as ott_divergence
  x, y = x[:points], y[:points]
  return ott_divergence.sinkdiv(x, y, epsilon=blur ** 2, solve_kwargs=dict(max_iterations=500))


def step_flops(data, batch):
  """FLOPs of one training step from XLA's cost analysis. Taken from a single step without
  loops (nn_block = batch), since XLA counts a loop body once whatever its trip count."""
  state, hp, kw = jax_setup(batch, (0,))
  kw = dict(kw, loss=dataclasses.replace(kw["loss"], nn_block=batch))
  lowered = jax.jit(functools.partial(train_step.batched_step, **kw)).lower(state, data, hp)
  cost = lowered.compile().cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  return float(cost.get("flops", 0.0)) or None


# Batching dims are absent where a lone member is stepped without vmap (train_step.batched_step).
_DOT = re.compile(r"stablehlo\.dot_general .*?(?:batching_dims = \[([\d, ]*)\] x \[([\d, ]*)\], )?"
                  r"contracting_dims = \[([\d, ]*)\] x \[([\d, ]*)\].*?: \(tensor<([\dx]+)xf32>, "
                  r"tensor<([\dx]+)xf32>\)")


def step_gemms(data, batch):
  """The training step's own matrix products (forward and backward), read from its lowered
  program: a list of (lhs shape, rhs shape, dimension numbers, FLOPs)."""
  state, hp, kw = jax_setup(batch, (0,))
  kw = dict(kw, loss=dataclasses.replace(kw["loss"], nn_block=batch))
  text = jax.jit(functools.partial(train_step.batched_step, **kw)).lower(state, data, hp).as_text()
  ints = lambda g: tuple(int(v) for v in (g or "").replace(" ", "").split(",") if v)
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


def match_runners(args, defaults):
  """The match term's runners (section 5 of the module doc), and the dicts that get their metrics."""
  params, trained, codes = trained_case()
  out = {k: {} for k in ("init", "trained")}
  one = functools.partial(jax_runner, batch=args.batch, steps=args.steps, seeds=(0,), phase="late")
  init = functools.partial(one, trained, phase="early")
  runners = {"plain_init": init(), "match_init": init(match="sinkhorn", out=out["init"]),
             "plain_trained": one(trained, trained=params),
             "match_trained": one(trained, match="sinkhorn", trained=params, out=out["trained"])}
  seeds = tuple(range(args.seeds))
  lone = [jax_runner(trained, args.members_batch, args.steps, (s,), "sinkhorn", params, "late") for s in seeds]
  runners["sequential_match"] = lambda: [go() for go in lone]
  runners["vmapped_match"] = jax_runner(trained, args.members_batch, args.steps, seeds, "sinkhorn", params, "late")
  za, zb = (codes[n] for n in SIZES)
  blur, points = defaults.match_blur, defaults.match_points
  runners["term_sinkhorn"] = term_runner(functools.partial(
      losses.match_loss, kind="sinkhorn", blur=blur, points=points), za, zb)
  runners["term_ott"] = term_runner(functools.partial(ott_sinkhorn, blur=blur, points=points), za, zb)
  runners["term_mmd"] = term_runner(functools.partial(losses.match_loss, kind="mmd", blur=blur, points=points), za, zb)
  runners["term_nn"] = term_runner(functools.partial(losses.nn_loss, block=int(defaults.nn_block)), za, zb)
  return runners, out


def report_match(t, out, args, defaults):
  """Prints the match section and returns its figures."""
  ms = lambda k: 1e3 * t[k] / args.steps
  iterations = {k: float(np.asarray(v["metrics"]["match_iterations"])[0]) for k, v in out.items()}
  fig = {"plain_init_steps_per_s": args.steps / t["plain_init"], "match_init_steps_per_s": args.steps / t["match_init"],
         "plain_trained_steps_per_s": args.steps / t["plain_trained"],
         "match_trained_steps_per_s": args.steps / t["match_trained"],
         "match_over_plain_init": t["plain_init"] / t["match_init"],
         "match_over_plain_trained": t["plain_trained"] / t["match_trained"],
         "sinkhorn_iterations_init": iterations["init"], "sinkhorn_iterations_trained": iterations["trained"],
         "members_vmap_ms_per_step_match": ms("vmapped_match"),
         "members_sequential_ms_per_step_match": ms("sequential_match"),
         "members_vmap_over_sequential_match": t["sequential_match"] / t["vmapped_match"],
         **{f"{k}_ms": 1e3 * t[k] for k in ("term_sinkhorn", "term_ott", "term_mmd", "term_nn")}}
  print(f"match term (Sinkhorn, loss.match_points {defaults.match_points}, blur {defaults.match_blur}), "
        f"on the shipped model's decoded reference codes:")
  for where in ("init", "trained"):
    label = "initialisation (FD, PV off)" if where == "init" else "the trained parameters (FD, PV on)"
    print(f"  at {label}: plain step "
          f"{ms(f'plain_{where}'):.0f} ms, with the term {ms(f'match_{where}'):.0f} ms "
          f"-> {fig[f'match_over_plain_{where}']:.2f}x the plain step's speed; "
          f"{iterations[where]:.0f} Sinkhorn iterations a step (its three solves)")
  fig["members_batch"] = args.members_batch
  print(f"  {args.seeds} members with the term, trained parameters, batch {args.members_batch}: "
        f"vmapped {fig['members_vmap_ms_per_step_match']:.0f} "
        f"ms/step, one after another {fig['members_sequential_ms_per_step_match']:.0f} ms/step -> "
        f"vmapped at {fig['members_vmap_over_sequential_match']:.2f}x the speed")
  print(f"  each term alone on the trained codes (value and gradient): Sinkhorn {fig['term_sinkhorn_ms']:.1f} ms, "
        f"ott-jax's sinkdiv {fig['term_ott_ms']:.1f} ms ({t['term_ott'] / t['term_sinkhorn']:.1f}x), "
        f"MMD {fig['term_mmd_ms']:.1f} ms, NN (2048 codes a side) {fig['term_nn_ms']:.1f} ms")
  return fig


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--batch", type=int, default=4096)
  p.add_argument("--steps", type=int, default=5, help="steps per timed repeat")
  p.add_argument("--repeats", type=int, default=5)
  p.add_argument("--matmul", type=int, default=2048, help="size n of the n×n matmul")
  p.add_argument("--seeds", type=int, default=5)
  p.add_argument("--members-batch", type=int, default=2048,
                 help="batch of the members runs with the match term (the main job's: its SEEDS=5)")
  p.add_argument("--json", default="runs/bench/train_step.json", help="where the figures go (replaced)")
  args = p.parse_args(argv)
  print(f"jax {jax.__version__} on {jax.devices()[0].platform} ({os.cpu_count()} cores); batch {args.batch}, "
        f"walker2d {SIZES['walker2d']} + ostrich2d {SIZES['ostrich2d']}, latent {LATENT}, MLP {HIDDEN}; "
        f"medians of {args.repeats} repeats of {args.steps} steps", flush=True)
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
  defaults = schema.LossConfig()
  more, out = match_runners(args, defaults)
  runners.update(more)
  # PyTorch at 1 thread and at all cores: OpenMP threads on cores shared with other jobs can
  # be slower than one; the faster of the two is the peer.
  for threads in sorted({1, os.cpu_count() or 1}):
    torch_go = torch_runner(data_np, args.batch, args.steps, threads)
    if torch_go is not None:
      runners[f"torch{threads}"] = torch_go
  t = round_robin(runners, args.repeats)

  jax_rate = args.steps / t["jax"]
  fig = {"batch": args.batch, "repeats": args.repeats, "steps_per_repeat": args.steps, "jax_steps_per_s": jax_rate}
  print(f"JAX step (jit, scan of {args.steps}): {jax_rate:.2f} steps/s ({1e3 * t['jax'] / args.steps:.0f} ms/step)")
  rate = 2.0 * args.matmul ** 3 / t["matmul"]
  fig["matmul_gflops"] = rate / 1e9
  print(f"matmul {args.matmul}x{args.matmul} f32 (jit): {rate / 1e9:.1f} GFLOP/s")
  flops = step_flops(data, args.batch)
  if flops:
    achieved = flops * jax_rate
    fig["step_gflop"], fig["step_over_matmul_rate"] = flops / 1e9, achieved / rate
    print(f"step FLOPs (XLA cost analysis): {flops / 1e9:.2f} GFLOP/step -> {achieved / 1e9:.1f} GFLOP/s "
          f"= {achieved / rate:.2f} of the matmul rate (bound at that rate: {rate / flops:.1f} steps/s)")
  gemm_flops = sum(g[3] for g in gemms)
  gemm_rate = gemm_flops / t["gemms"]
  fig["gemm_limit_fraction"] = t["gemms"] * jax_rate
  print(f"the step's own {len(gemms)} matrix products (forward and backward, {gemm_flops / 1e9:.2f} GFLOP), "
        f"alone in one program: {1e3 * t['gemms']:.0f} ms = {gemm_rate / 1e9:.1f} GFLOP/s")
  print(f"-> step time at its products' rate / step time = {t['gemms'] * jax_rate:.2f} of the GEMM limit "
        f"({1e3 / jax_rate - 1e3 * t['gemms']:.0f} ms/step outside the products' time)")
  torch_times = {k: v for k, v in t.items() if k.startswith("torch")}
  if torch_times:
    import torch
    for k, v in sorted(torch_times.items()):
      print(f"PyTorch {torch.__version__} eager, {k[5:]} thread(s): {args.steps / v:.2f} steps/s")
      fig[f"torch_{k[5:]}_threads_steps_per_s"] = args.steps / v
    best = min(torch_times.values())
    fig["jax_over_torch"] = best / t["jax"]
    print(f"-> JAX / PyTorch (its faster setting) = {best / t['jax']:.2f}x")
  else:
    print("PyTorch: not installed, skipped (`make bench-train` installs torch==2.13.0)")
  fig["members_vmap_over_sequential"] = t["sequential"] / t["vmapped"]
  print(f"{args.seeds} seeds vmapped in one program: {1e3 * t['vmapped'] / args.steps:.0f} ms/step; "
        f"{args.seeds} lone runs in sequence: {1e3 * t['sequential'] / args.steps:.0f} ms/step "
        f"-> vmapped/sequential speed-up {t['sequential'] / t['vmapped']:.2f}x")
  fig.update(report_match(t, out, args, defaults))
  save_json(args.json, fig)
  print(f"figures written to {args.json}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
