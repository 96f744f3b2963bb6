"""Map states of one system to the corresponding states of another (`l2cds correspond`).

s_B = unscale_B(D_B(E_A(scale_A(s_A)))): any file holding A's states under key `s` (a dataset,
or a bare npz with just `s`), in the same order, including states the model never saw.

With --outliers, each state also gets an outlier score (outliers.py). The default ("combined")
is the largest of four: its code E_A(s_A) over A's own spread (a state new to the model), the
"neighbour" score (the A training states nearest to it, most of outlier_defaults.NEIGHBOUR_K, lie
far from B's codes: a regime A's data held and B's did not), its reconstruction error through A's own encoder and decoder over
that of A's held-out states ("reconstruction" alone: a state the encoder squashes onto A's
codes) and, where the input holds each state's successor (`s_next`), the transition's one-step
dynamics residual over A's clean calibration transitions' (a step A's dynamics do not predict).
The others are "target" (the distance to the nearest of B's training
codes, over B's own spread), "pair" (that distance over A's own training states' typical
distance to B's codes) and "neighbour" alone. Above 1, B has no counterpart for it. "report"
writes the scores beside every mapped state (keys `outlier_score` and `outlier`, score > 1);
"drop" leaves those states out of `s` and writes the kept ones' rows of the input under
`index` (and their scores).
"""

import jax
import numpy as np

from l2cds_jax.core import outlier_defaults, outliers, rundir
from l2cds_jax.core import model as model_lib


def correspond(run, source, target, s, member=0):
  """The `target` states (N, d_target) of raw `source` states s (N, d_source), mapped a block
  at a time (model.in_blocks: memory_bytes holds however many states there are)."""
  params = rundir.member_params(run, member)
  fn = jax.jit(lambda p, x: model_lib.map_along(run.spec, p, run.scalers, (source, target), x))
  return model_lib.in_blocks(lambda x: fn(params, x), np.asarray(s, np.float32))


def memory_bytes(spec, source, target, n_states, scored=False):
  """What mapping n_states states holds at its peak, in bytes, beside the input states
  themselves: the mapped states and one block's activations of the encoder and decoder; with
  `scored` (outlier scores), the codes of every state (float32 and the scores' float64 copy),
  their nearest neighbours' indices and distances, the reconstruction errors, the dynamics
  residuals and each part's scores."""
  widest = max(*spec.hidden, spec.latent_dim, spec.dim(source), spec.dim(target))
  block = 4 * min(model_lib.BLOCK, n_states) * 2 * (len(spec.hidden) + 1) * widest
  per_state = 4 * spec.dim(target)
  if scored:
    per_state += 12 * spec.latent_dim + 10 * 8
  return n_states * per_state + block


def outlier_scores(run, source, target, s, member=0, quantile=None, reference=None,
                   calibration=outlier_defaults.DEFAULT_CALIBRATION, factor=None, s_next=None):
  """Per raw `source` state of s (N, d): its outlier score in `target` under `calibration` at
  `quantile` or `factor` (outliers.py; None: each one's default; reference: outliers.read(run),
  read here when None), the largest of outlier_parts. Above 1: no counterpart in `target`.
  s_next: each state's successor (N, d), for combined's dynamics part (None: no such part)."""
  parts = outlier_parts(run, source, target, s, member, quantile, reference, calibration, factor, s_next)
  return np.max(np.stack(list(parts.values())), axis=0)


def outlier_parts(run, source, target, s, member=0, quantile=None, reference=None,
                  calibration=outlier_defaults.DEFAULT_CALIBRATION, factor=None, s_next=None):
  """{part: per-state scores} of outlier_scores (Reference.parts: which score flags a state)."""
  reference = outliers.read(run) if reference is None else reference
  errors = residuals = None
  if calibration == "reconstruction" or (calibration == "combined" and source in reference.reconstruction):
    errors = reconstruction_errors(run, source, s, member)
  if calibration == "combined" and source in reference.dynamics and s_next is not None:
    residuals = dynamics_residuals(run, source, s, s_next, member)
  z = None if calibration == "reconstruction" else encode(run, source, s, member)
  return reference.parts(target, z, member=member, quantile=quantile, calibration=calibration, source=source,
                         factor=factor, errors=errors, residuals=residuals)


def encode(run, source, s, member=0):
  """The latent codes (N, latent) of raw `source` states s under member `member`'s encoder."""
  params = rundir.member_params(run, member)
  fn = jax.jit(lambda p, x: model_lib.encode(run.spec, p, source, run.scalers[source].scale(x)))
  return model_lib.in_blocks(lambda x: fn(params, x), np.asarray(s, np.float32))


def reconstruction_errors(run, source, s, member=0):
  """Per raw `source` state of s (N, d): its error through `source`'s own encoder and decoder,
  in the scaler's units (outliers.reconstruction_error)."""
  params = rundir.member_params(run, member)
  fn = jax.jit(lambda p, x: outliers.reconstruction_error(run.spec, p, source, run.scalers[source].scale(x)))
  return model_lib.in_blocks(lambda x: fn(params, x), np.asarray(s, np.float32))


def dynamics_residuals(run, source, s, s_next, member=0):
  """Per raw `source` transition (s, s_next), each (N, d): its one-step residual through the
  latent dynamics, in the scaler's units (outliers.dynamics_residual)."""
  params, scaler, d = rundir.member_params(run, member), run.scalers[source], run.spec.dim(source)
  fn = jax.jit(lambda p, x: outliers.dynamics_residual(run.spec, p, source, scaler.scale(x[:, :d]),
                                                       scaler.scale(x[:, d:])))
  pairs = np.concatenate([np.asarray(s, np.float32), np.asarray(s_next, np.float32)], axis=1)
  return model_lib.in_blocks(lambda x: fn(params, x), pairs)
