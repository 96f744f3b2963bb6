"""Batched collection of transition datasets: `jax.vmap` over episodes of one `lax.scan`.

Protocol (the original's, protocol.py): each episode starts from `reset`, runs `burn_in` steps
that are not recorded, then records `horizon` transitions <s_t, s_t+1>. Gaussian noise σ is
added to every action; every `push_every` steps the pushed velocity changes by the protocol's
push. A push is applied before s_t is recorded, so every recorded pair is a pure step of the
dynamics and no pair spans a reset.

Episodes are independent: episode e uses the key fold_in(seed, e), so a dataset does not
depend on how the episodes are chunked; chunks of `chunk` episodes give a progress bar and
bound memory, and share one compiled program (the last chunk is padded).
"""

import dataclasses
import functools
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from l2cds_jax import __version__, dataset, paths, protocol, resources, sharding, systems
from l2cds_jax.errors import UserError
from l2cds_jax.systems.base import CONTROL_DT, CYCLE_STEPS


@dataclasses.dataclass(frozen=True)
class Protocol:
  episodes: int = protocol.EPISODES
  horizon: int = protocol.HORIZON
  burn_in: int = protocol.BURN_IN
  action_noise: float | None = None  # None: the system's default
  push_every: int = protocol.PUSH_EVERY  # 0: no pushes
  push_scale: float | None = None    # None: the system's default
  seed: int = 0

  def resolved(self, system):
    """The protocol with the system's defaults filled in, checked."""
    p = dataclasses.replace(
        self,
        action_noise=system.action_noise if self.action_noise is None else self.action_noise,
        push_scale=system.push_scale if self.push_scale is None else self.push_scale)
    for field, low in (("episodes", 1), ("horizon", 1), ("burn_in", 0), ("push_every", 0)):
      if getattr(p, field) < low:
        raise UserError(f"--{field.replace('_', '-')} must be at least {low}, got {getattr(p, field)}")
    for field in ("action_noise", "push_scale"):
      if not np.isfinite(getattr(p, field)) or getattr(p, field) < 0:
        raise UserError(f"--{field.replace('_', '-')} must be a finite number >= 0, got {getattr(p, field)}")
    if not 0 <= p.seed <= 2 ** 32 - 1:
      raise UserError(f"--seed must lie in [0, 2^32 - 1] (a PRNG key holds 32 bits), got {p.seed}")
    if p.episodes * p.horizon > 2 ** 31 - 1:
      raise UserError(f"--episodes x --horizon = {p.episodes * p.horizon} transitions: too many for one file")
    return p


def episode(system, policy, rng, *, steps, action_noise, push_every, push_scale):
  """One episode of `steps` control steps from reset: returns (s, s_next, phase, fallen),
  each with a leading time axis. Pure; vmap it over episode keys."""
  k_reset, k_run = jax.random.split(rng)
  state = system.reset(k_reset)

  def body(state, t):
    k_noise, k_push = jax.random.split(jax.random.fold_in(k_run, t))
    if push_every > 0:
      pushed = system.push(state, protocol.push_delta(k_push, push_scale))
      do_push = protocol.push_due(t, push_every)
      state = jax.tree.map(lambda a, b: jnp.where(do_push, a, b), pushed, state)
    action = policy(state)
    action = action + action_noise * jax.random.normal(k_noise, action.shape, action.dtype)
    nxt = system.step(state, action)
    return nxt, (state.s, nxt.s, state.phase, system.fallen(nxt))

  _, out = jax.lax.scan(body, state, jnp.arange(steps))
  return out


@functools.partial(jax.jit, static_argnames=("system", "policy", "steps", "push_every"))
def _run_chunk(keys, action_noise, push_scale, *, system, policy, steps, push_every):
  run = functools.partial(episode, system, policy, steps=steps, action_noise=action_noise,
                          push_every=push_every, push_scale=push_scale)
  return jax.vmap(run)(keys)


def collect(system, policy, protocol: Protocol, chunk=256, policy_name="controller",
            progress=True) -> dataset.Dataset:
  """Runs `protocol` for `system` under `policy` (State -> action) and returns the dataset."""
  p = protocol.resolved(system)
  steps = p.burn_in + p.horizon
  chunk = min(chunk, p.episodes)
  n_dev = jax.device_count()
  chunk = -(-chunk // n_dev) * n_dev  # episodes split evenly over every device (sharding.py)
  placement = sharding.episode_sharding(chunk)
  base = jax.random.PRNGKey(p.seed)
  parts, fell, diverged = [], 0, []
  n_chunks = -(-p.episodes // chunk)
  bar = tqdm.tqdm(total=n_chunks, desc=f"collect {system.name}", unit="chunk",
                  disable=not (progress and n_chunks > 1))
  for c in range(n_chunks):
    ids = np.arange(c * chunk, (c + 1) * chunk)
    keys = jax.vmap(lambda e: jax.random.fold_in(base, e))(jnp.asarray(ids))
    if placement is not None:
      keys = sharding.put(np.asarray(keys), placement)
    s, s_next, phase, fallen = sharding.to_host(_run_chunk(
        keys, jnp.float32(p.action_noise), jnp.float32(p.push_scale), system=system,
        policy=policy, steps=steps, push_every=p.push_every))
    keep = ids < p.episodes  # the last chunk is padded to the compiled size
    fell += int(fallen[keep].any(axis=1).sum())
    # A biped that fell through the floor (only its feet collide) can drive the solver to
    # infinity; such an episode is dropped whole, so the data stay finite and pair-consistent.
    finite = np.isfinite(s).all(axis=(1, 2)) & np.isfinite(s_next).all(axis=(1, 2))
    diverged.extend(int(e) for e in ids[keep & ~finite])
    keep &= finite
    sl = slice(p.burn_in, None)
    parts.append((s[keep, sl], s_next[keep, sl], phase[keep, sl], ids[keep]))
    bar.update()
  bar.close()
  s, s_next, phase, ids = (np.concatenate(x) for x in zip(*parts))
  d = system.state_dim
  episode = np.repeat(ids, p.horizon)
  if not len(ids):
    raise UserError(f"every episode of {system.name} diverged (non-finite states); nothing to write")
  meta = {
      "system": system.name, "dt": CONTROL_DT, "cycle_steps": CYCLE_STEPS, "seed": p.seed,
      "episodes": p.episodes, "horizon": p.horizon, "burn_in": p.burn_in,
      "action_noise": p.action_noise, "push_every": p.push_every, "push_scale": p.push_scale,
      "policy": policy_name, "fallen_episodes": fell, "dropped_episodes": diverged,
      "version": __version__,
  }
  if diverged:
    sys.stderr.write(f"collect {system.name}: dropped {len(diverged)} episode(s) whose simulation "
                     f"diverged (non-finite states): {diverged[:10]}\n")
  return dataset.Dataset(
      s=s.reshape(-1, d), s_next=s_next.reshape(-1, d), phase=phase.reshape(-1),
      episode=episode, state_names=system.state_names, meta=meta)


def resolve_policy(system, policy_arg):
  """(policy function, name) for `--policy`: None = the shipped policy of a biped if there
  is one, else the system's own controller; 'reference' = a biped's open-loop PD tracking of
  its reference; else a policy directory. The name is repository-relative where it can be."""
  from l2cds_jax.systems.biped import Biped

  if not isinstance(system, Biped):
    if policy_arg is not None:
      raise UserError(f"--policy {policy_arg}: {system.name} has no learned policy (it uses its own controller)")
    return system.controller, "controller"
  if policy_arg == "reference":
    return system.controller, "reference"
  from l2cds_jax.policies import inference
  if policy_arg is None:
    try:
      policy_arg = inference.default_policy_dir(system.name)
    except UserError:  # no shipped checkpoint
      sys.stderr.write(f"l2cds collect: no shipped policy for {system.name}; tracking the reference "
                       "open loop with PD (the biped will fall)\n")
      return system.controller, "reference"
  return inference.load(system.name, policy_arg), paths.display(policy_arg)


def add_cli(subparsers):
  p = subparsers.add_parser("collect", help="collect a transition dataset (npz) by batched rollouts",
                            description=__doc__.split("\n\n")[0])
  p.add_argument("--system", required=True, help=f"one of {', '.join(systems.NAMES)}")
  p.add_argument("--episodes", type=int, default=Protocol.episodes, help="episodes R (resets)")
  p.add_argument("--horizon", type=int, default=Protocol.horizon, help="recorded steps H per episode")
  p.add_argument("--seed", type=int, default=Protocol.seed)
  p.add_argument("--out", required=True, help="output .npz file")
  p.add_argument("--policy", default=None,
                 help="policy directory, or 'reference' for open-loop PD tracking (default: the shipped policy)")
  p.add_argument("--action-noise", type=float, default=None, help="σ of Gaussian action noise (default: per system)")
  p.add_argument("--push-every", type=int, default=Protocol.push_every, help="steps between pushes (0: none)")
  p.add_argument("--push-scale", type=float, default=None, help="push scale p (default: per system)")
  p.add_argument("--burn-in", type=int, default=Protocol.burn_in, help="unrecorded steps after each reset")
  p.add_argument("--chunk", type=int, default=256, help="episodes per compiled batch")
  p.add_argument("--force", action="store_true", help="overwrite an existing --out")
  sharding.add_cli_flags(p)
  p.set_defaults(func=run)


def run(args):
  import pathlib

  out = pathlib.Path(args.out)
  if out.suffix != ".npz":
    raise UserError(f"--out {out}: a dataset file must end in .npz")
  if out.exists() and not args.force:
    raise UserError(f"{out} exists; pass --force to overwrite it")
  if args.chunk < 1:
    raise UserError(f"--chunk must be at least 1, got {args.chunk}")
  sharding.initialize_from(args)
  system = systems.get(args.system)
  plan = Protocol(episodes=args.episodes, horizon=args.horizon, burn_in=args.burn_in,
                  action_noise=args.action_noise, push_every=args.push_every,
                  push_scale=args.push_scale, seed=args.seed).resolved(system)
  steps, chunk = plan.burn_in + plan.horizon, min(args.chunk, plan.episodes)
  floats = 2 * system.state_dim + 2
  resources.check(4 * floats * (plan.episodes * plan.horizon * 2 + chunk * steps * 3),
                  f"collect --episodes {plan.episodes} --horizon {plan.horizon}",
                  "ask for fewer episodes or a shorter horizon (or a smaller --chunk)")
  policy, name = resolve_policy(system, args.policy)
  start = time.time()
  data = collect(system, policy, plan, chunk=args.chunk, policy_name=name)
  if not sharding.is_writer():  # every process collected its share; process 0 writes
    return 0
  dataset.save(out, data, force=args.force)
  fell = data.meta["fallen_episodes"]
  print(f"wrote {out}: {len(data)} transitions of {system.name} (state size {system.state_dim}), "
        f"{plan.episodes} episodes, {fell} fell, {time.time() - start:.1f} s")
  return 0
