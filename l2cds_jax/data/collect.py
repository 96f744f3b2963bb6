"""Batched collection of transition datasets: `jax.vmap` over episodes of one loop.

The protocol (protocol.py, the original's): each episode starts from `reset`, runs `burn_in`
steps that are not recorded, then records `horizon` transitions <s_t, s_t+1>. Gaussian noise σ is
added to every action (an independent draw per joint, or the original's one scalar draw for all
joints); every `push_every` steps since the last reset the pushed velocity changes by the
protocol's push. A push is applied before s_t is recorded, so every recorded pair is a pure step
of the dynamics and no pair spans a reset.

Walking only, as the original recorded: a fall (`System.fallen`) ends the recording of the
current stretch; the episode is reset, burnt in again for `burn_in` steps, and recording goes
on until its `horizon` transitions are filled, so no fallen state is recorded and an episode's
rows stay one contiguous run between resets. An episode that falls more than `max_resets`
times is dropped (and named in the metadata). `reset_on_fall=False` records through falls.

Episodes are independent: episode e uses the key fold_in(seed, e), so a dataset does not
depend on how the episodes are chunked; chunks of `chunk` episodes give a progress bar and
bound memory, and share one compiled program (the last chunk is padded).
"""

import functools
import sys

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from l2cds_jax import __version__
from l2cds_jax.errors import UserError
from l2cds_jax.runtime import sharding
from l2cds_jax.systems.base import CONTROL_DT
from l2cds_jax.data import dataset, protocol



def _pick(tree, i):
  return jax.tree.map(lambda a: a[i], tree)


def _where(cond, a, b):
  return jax.tree.map(lambda x, y: jnp.where(cond, x, y), a, b)


def episode(system, policy, rng, *, burn_in, horizon, action_noise, push_every, push_scale,
            noise_shape="joint", reset_on_fall=True, max_resets=protocol.MAX_RESETS):
  """One episode: `horizon` recorded transitions after a `burn_in` from reset, restarted (reset,
  burn-in) after every fall. Pure; vmap it over episode keys.

  Returns (s, s_next, phase) with a leading axis of `horizon`, the number of fall resets, and
  `ok`: False if the episode diverged (a non-finite state) or fell more than `max_resets` times,
  in which case its rows are incomplete."""
  k_reset, k_run = jax.random.split(rng)
  # Every start state the episode may need, drawn up front: the first reset's key is the one a
  # plain episode uses, so an episode that never falls is the same with or without resets.
  spare = max_resets if reset_on_fall else 0  # recording through falls never restarts
  starts = jax.vmap(system.reset)(jnp.concatenate(
      [k_reset[None], jax.random.split(jax.random.fold_in(k_reset, 1), spare)]))
  first = _pick(starts, 0)
  d = first.s.shape[-1]
  buf = (jnp.zeros((horizon, d), first.s.dtype), jnp.zeros((horizon, d), first.s.dtype),
         jnp.zeros((horizon,), jnp.int32))

  def running(c):
    _, _, n, resets, bad, _ = c
    return (n < horizon) & (resets <= max_resets) & ~bad

  def body(c):
    state, step, n, resets, bad, (b_s, b_next, b_phase) = c
    k_noise, k_push = jax.random.split(jax.random.fold_in(k_run, step))
    if push_every > 0:
      pushed = system.push(state, protocol.push_delta(k_push, push_scale))
      state = _where(protocol.push_due(state.t, push_every), pushed, state)
    action = policy(state)
    dims = () if noise_shape == "scalar" else action.shape
    action = action + action_noise * jax.random.normal(k_noise, dims, action.dtype)
    nxt = system.step(state, action)
    fell = system.fallen(nxt) & reset_on_fall
    bad = bad | ~jnp.all(jnp.isfinite(nxt.s))
    record = (state.t >= burn_in) & ~fell & ~bad
    i = jnp.minimum(n, horizon - 1)
    b_s = b_s.at[i].set(jnp.where(record, state.s, b_s[i]))
    b_next = b_next.at[i].set(jnp.where(record, nxt.s, b_next[i]))
    b_phase = b_phase.at[i].set(jnp.where(record, state.phase, b_phase[i]))
    resets = resets + fell
    restart = _pick(starts, jnp.minimum(resets, spare))
    state = _where(fell, restart, nxt)
    return state, step + 1, n + record, resets, bad, (b_s, b_next, b_phase)

  zero = jnp.zeros((), jnp.int32)
  init = (first, zero, zero, zero, jnp.asarray(False), buf)
  _, _, n, resets, bad, (s, s_next, phase) = jax.lax.while_loop(running, body, init)
  return s, s_next, phase, resets, (n == horizon) & ~bad


@functools.partial(jax.jit, static_argnames=("system", "policy", "burn_in", "horizon", "push_every",
                                             "noise_shape", "reset_on_fall", "max_resets"))
def run_chunk(keys, action_noise, push_scale, *, system, policy, **static):
  """The episodes of `keys` (one per episode), vmapped and compiled once per shape and
  protocol; collect() runs the chunks, benchmarks/collect.py times one."""
  run = functools.partial(episode, system, policy, action_noise=action_noise,
                          push_scale=push_scale, **static)
  return jax.vmap(run)(keys)


def collect(system, policy, plan: protocol.Protocol, chunk=protocol.CHUNK, policy_name="controller",
            progress=True, pad=False) -> dataset.Dataset:
  """Runs the protocol `plan` for `system` under `policy` (State -> action) and returns the
  dataset. `pad`: a collection of fewer than `chunk` episodes runs a padded chunk all the same,
  so that it shares the compiled program of a larger one (the pipeline's test split reuses the
  training split's: tracing a biped's episode costs more than running a chunk)."""
  p = plan.resolved(system)
  chunk = chunk if pad else min(chunk, p.episodes)
  n_dev = jax.device_count()
  chunk = -(-chunk // n_dev) * n_dev  # episodes split evenly over every device (sharding.py)
  placement = sharding.episode_sharding(chunk)
  base = jax.random.PRNGKey(p.seed)
  parts, resets, dropped = [], [], []
  n_chunks = -(-p.episodes // chunk)
  bar = tqdm.tqdm(total=n_chunks, desc=f"collect {system.name}", unit="chunk",
                  disable=not (progress and n_chunks > 1))
  for c in range(n_chunks):
    ids = np.arange(c * chunk, (c + 1) * chunk)
    keys = jax.vmap(lambda e: jax.random.fold_in(base, e))(jnp.asarray(ids))
    if placement is not None:
      keys = sharding.put(np.asarray(keys), placement)
    s, s_next, phase, n_resets, ok = sharding.to_host(run_chunk(
        keys, jnp.float32(p.action_noise), jnp.float32(p.push_scale), system=system,
        policy=policy, burn_in=p.burn_in, horizon=p.horizon, push_every=p.push_every,
        noise_shape=p.noise_shape, reset_on_fall=p.reset_on_fall, max_resets=p.max_resets))
    keep = ids < p.episodes  # the last chunk is padded to the compiled size
    # An episode that diverged (a biped through the floor can drive the solver to infinity) or
    # kept falling is dropped whole, so the data stay finite, walking and pair-consistent.
    ok = ok & np.isfinite(s).all(axis=(1, 2)) & np.isfinite(s_next).all(axis=(1, 2))
    dropped.extend(int(e) for e in ids[keep & ~ok])
    resets.extend(int(r) for r in n_resets[keep])
    keep &= ok
    parts.append((s[keep], s_next[keep], phase[keep], ids[keep]))
    bar.update()
  bar.close()
  s, s_next, phase, ids = (np.concatenate(x) for x in zip(*parts))
  d = system.state_dim
  episode_ids = np.repeat(ids, p.horizon)
  if not len(ids):
    raise UserError(f"every episode of {system.name} was dropped (non-finite states, or more than "
                    f"{p.max_resets} falls each); nothing to write")
  resets = np.asarray(resets)
  meta = {
      "system": system.name, "dt": CONTROL_DT, "cycle_steps": system.cycle_steps, "seed": p.seed,
      "episodes": p.episodes, "horizon": p.horizon, "burn_in": p.burn_in,
      "action_noise": p.action_noise, "noise_shape": p.noise_shape, "push_every": p.push_every,
      "push_scale": p.push_scale, "reset_on_fall": p.reset_on_fall, "max_resets": p.max_resets,
      "policy": policy_name,
      # Episodes that fell at least once (reset and burnt in again when reset_on_fall), and
      # the falls in all.
      "fallen_episodes": int((resets > 0).sum()), "fall_resets": int(resets.sum()),
      "dropped_episodes": dropped, "version": __version__,
  }
  if dropped:
    sys.stderr.write(f"collect {system.name}: dropped {len(dropped)} episode(s) that diverged "
                     f"(non-finite states) or fell more than {p.max_resets} times: {dropped[:10]}\n")
  return dataset.Dataset(
      s=s.reshape(-1, d), s_next=s_next.reshape(-1, d), phase=phase.reshape(-1),
      episode=episode_ids, state_names=system.state_names, meta=meta)
