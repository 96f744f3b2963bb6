"""The L2CDS networks: a standard scaler, an encoder and a decoder per system, one shared F.

Flax linen, not nnx: linen keeps parameters as plain pytrees outside the modules, so a batch of
runs is just the same pytree with a leading member axis, and `jax.vmap` over seeds and loss
configurations (train.py) needs no module surgery, and orbax saves it as it is.

Layout of `params`: {"encoders": {system: mlp}, "decoders": {system: mlp}, "dynamics": mlp}.
The networks work in standard-scaled state space; `Scaler` converts at the edges.

Output squashing (config.model.*_out): the paper applies Tanh "at the output" of its MLPs. We put
it on the encoder (the shared latent is bounded in (-1, 1)) and on F (a displacement within a
bounded latent), but leave the decoder linear: it emits standard-scaled states, and a Tanh there
would clip every state more than one standard deviation from the mean (the original code's
decoders were linear too).
"""

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

_ACTIVATIONS = {
    "relu": nn.relu, "leaky_relu": nn.leaky_relu, "tanh": jnp.tanh,
    "elu": nn.elu, "gelu": nn.gelu, "silu": nn.silu,
}
_SQUASH = {"tanh": jnp.tanh, "none": lambda x: x}


class MLP(nn.Module):
  hidden: Sequence[int]
  out: int
  activation: str = "relu"
  out_squash: str = "none"

  @nn.compact
  def __call__(self, x):
    act = _ACTIVATIONS[self.activation]
    for width in self.hidden:
      x = act(nn.Dense(width)(x))
    return _SQUASH[self.out_squash](nn.Dense(self.out)(x))


@struct.dataclass
class Scaler:
  """Standard scaling fit on a system's training states; std floored so constants pass."""
  mean: jax.Array
  std: jax.Array

  @classmethod
  def fit(cls, s, eps=1e-6):
    s = np.asarray(s, np.float64)
    return cls(mean=np.asarray(s.mean(0), np.float32),
               std=np.asarray(np.maximum(s.std(0), eps), np.float32))

  def scale(self, s):
    return (s - self.mean) / self.std

  def unscale(self, x):
    return x * self.std + self.mean

  def to_dict(self):
    return {"mean": np.asarray(self.mean).tolist(), "std": np.asarray(self.std).tolist()}

  @classmethod
  def from_dict(cls, d):
    return cls(mean=np.asarray(d["mean"], np.float32), std=np.asarray(d["std"], np.float32))


@dataclasses.dataclass(frozen=True)
class Spec:
  """Static shape of a model: which systems, their sizes, the latent and the MLPs."""
  systems: tuple[str, ...]
  state_dims: tuple[int, ...]
  latent_dim: int
  hidden: tuple[int, ...] = (256, 256)
  activation: str = "relu"
  encoder_out: str = "tanh"
  decoder_out: str = "none"
  dynamics_out: str = "tanh"
  tempo: bool = False  # a learnt step size on F per system (`tempo`)

  @classmethod
  def from_config(cls, config):
    m = config.model
    return cls(systems=tuple(config.systems),
               state_dims=tuple(int(config.state_dims[s]) for s in config.systems),
               latent_dim=int(m.latent_dim), hidden=tuple(int(h) for h in m.hidden),
               activation=m.activation, encoder_out=m.encoder_out, decoder_out=m.decoder_out,
               dynamics_out=m.dynamics_out, tempo=m.tempo)

  def dim(self, system):
    return self.state_dims[self.systems.index(system)]

  @property
  def dims(self):
    """{system: state size}, in the model's order."""
    return dict(zip(self.systems, self.state_dims))

  def encoder(self, system):
    return MLP(self.hidden, self.latent_dim, self.activation, self.encoder_out)

  def decoder(self, system):
    return MLP(self.hidden, self.dim(system), self.activation, self.decoder_out)

  def dynamics(self):
    return MLP(self.hidden, self.latent_dim, self.activation, self.dynamics_out)


def init(spec: Spec, key, log_tempo=None) -> dict:
  """Fresh parameters; each network's key is folded from `key` by a fixed index. `log_tempo`
  ({system: log τ}, with `spec.tempo`): where the learnt rates start (default 0, equal tempo)."""
  params = {"encoders": {}, "decoders": {}}
  for i, name in enumerate(spec.systems):
    d = spec.dim(name)
    params["encoders"][name] = spec.encoder(name).init(
        jax.random.fold_in(key, 2 * i), jnp.zeros((1, d)))["params"]
    params["decoders"][name] = spec.decoder(name).init(
        jax.random.fold_in(key, 2 * i + 1), jnp.zeros((1, spec.latent_dim)))["params"]
  params["dynamics"] = spec.dynamics().init(
      jax.random.fold_in(key, 2 * len(spec.systems)), jnp.zeros((1, spec.latent_dim)))["params"]
  if spec.tempo:
    # log τ of every system, by default 0 (equal tempo) at the start. The speed term asks ‖F‖ = its target
    # on every code, which fixes F's scale, so each system's τ is its own latent step over it;
    # fixing one system's τ at 1 instead would pull F's scale two ways there. Without the
    # speed term τ·F has a free scale and only the ratios (tempo_ratio) mean something.
    log_tempo = log_tempo or {}
    params["tempo"] = {name: jnp.asarray(log_tempo.get(name, 0.0), jnp.float32) for name in spec.systems}
  return params


def encode(spec, params, system, x):
  """Scaled states of `system` -> latent codes."""
  return spec.encoder(system).apply({"params": params["encoders"][system]}, x)


def decode(spec, params, system, z):
  """Latent codes -> scaled states of `system`."""
  return spec.decoder(system).apply({"params": params["decoders"][system]}, z)


def dynamics(spec, params, z):
  """F(z): the latent displacement over one control step, s'_{t+1} = s'_t + F(s'_t)."""
  return spec.dynamics().apply({"params": params["dynamics"]}, z)


def tempo(spec, params, system):
  """τ of `system`: how far it advances along F in one control step (1 without `spec.tempo`)."""
  if not spec.tempo:
    return jnp.asarray(1.0)
  return jnp.exp(params["tempo"][system])


def tempo_ratio(spec, params, system):
  """τ of `system` over the first system's: for cycles of T_1 and T_k steps the right value is
  T_1 / T_k (> 1 for a system whose cycle takes fewer steps than the first's)."""
  return tempo(spec, params, system) / tempo(spec, params, spec.systems[0])


def map_along(spec, params, scalers, path, s):
  """Raw states of path[0] through latent and decoders along `path` -> raw states of path[-1].

  path ("a", "b") is s -> E_a -> D_b; ("a", "b", "a") re-encodes with E_b and decodes D_a;
  ("a", "a") is the autoencoder reconstruction.
  """
  x = scalers[path[0]].scale(s)
  for src, dst in zip(path[:-1], path[1:]):
    x = decode(spec, params, dst, encode(spec, params, src, x))
  return scalers[path[-1]].unscale(x)


def latent_rollout(spec, params, z0, steps, system=None):
  """Latent trajectory of `steps` steps from z0: (steps + 1, latent), at the tempo of `system`
  (default: the first system's)."""
  rate = tempo(spec, params, system or spec.systems[0])

  def body(z, _):
    z_next = z + rate * dynamics(spec, params, z)
    return z_next, z_next
  _, zs = jax.lax.scan(body, z0, None, length=steps)
  return jnp.concatenate([z0[None], zs], axis=0)


BLOCK = 65536  # rows a blockwise map (in_blocks) runs at a time


def in_blocks(fn, x, block=BLOCK):
  """fn, a jitted map of rows (N, ...) -> (N, ...), applied to `x` a block of rows at a time, on
  the host: its temporaries (every layer's activations) stay one block's however many rows
  there are, and every block has one shape (the last is padded), so fn compiles once."""
  x = np.asarray(x)
  n = len(x)
  block = max(1, min(block, n))
  out = None
  for i in range(0, max(n, 1), block):
    part = x[i:i + block]
    part = np.pad(part, ((0, block - len(part)),) + ((0, 0),) * (x.ndim - 1))
    y = np.asarray(fn(part))[:max(0, min(block, n - i))]
    if out is None:
      out = np.empty((n, *y.shape[1:]), y.dtype)
    out[i:i + len(y)] = y
  return out
