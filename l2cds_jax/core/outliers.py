"""Outlier scores: how far a state's latent code lies from a system's own codes.

At the end of training, `l2cds train` stores a reference of every system beside model.json
(reference.npz): per member, the codes of up to REFERENCE_SIZE of the system's training states,
and calibration distances that measure the system's own spread: the distance from each held-out
state's code to its nearest reference code, or, for a system with no held-out episodes, from each
reference code to its nearest reference code of another episode (a neighbour in time would make
the spread look smaller than a new episode's). Either way a calibration distance is what a new
state of that system shows.

It also stores each system's reconstruction errors (`reconstruction_error`: a state through its
own encoder and decoder, s -> E -> D, in the units of the run's scaler) of the same held-out
states, or of the reference states where none were held out (states it trained on: their errors
run smaller than a new state's, so the threshold is tighter), and their one-step dynamics
residuals (`dynamics_residual`: the RMS over coordinates of scale(s_next) - D(E(s) + τF(E(s))),
in the same units) of those transitions. `l2cds calibrate` replaces a system's residuals with
those of clean transitions of another seed (`write_dynamics`), the file's other keys unchanged.

A code's score in system B is its distance to B's nearest reference code over a threshold;
above 1, B has no counterpart for it. Five calibrations of the threshold:
  "combined" (the default), for states of a source system A: the largest of four scores, so a
            state is flagged when any holds. Novelty: its distance to A's own nearest
            reference code over the `quantile` (NOVELTY_QUANTILE) of A's calibration distances (a
            state new to the model, farther from A's codes than that fraction of A's held-out
            states: by default all of them).
            No counterpart: the "neighbour" score below at `factor` × the median (default
            NEIGHBOUR_FACTOR; the state is like A's training states, but those lie far from B),
            but of the median pair distance of A's NEIGHBOUR_K reference codes nearest to the
            code, not of the nearest one alone: a regime without counterpart must span more
            than half of them, so one training code far from B does not flag the clean states
            next to it. Where A is B it is "target".
            Reconstruction: the "reconstruction" score below (a state the encoder squashes onto
            the codes of A's own states, which the two code-space scores pass, comes back far
            from itself). A reference stored before it lacks the errors: combined then has its
            two code-space parts only (`l2cds train --resume` stores them).
            Dynamics, where the state's successor s_next is given: its one-step residual over
            the `DYNAMICS_QUANTILE` of A's stored residuals (a transition that A's learnt
            dynamics do not predict; small noise over every coordinate, which the other parts
            mostly pass, lands the successor off the predicted one). Without s_next, or with a
            reference stored before the residuals, it does not apply.
  "reconstruction" for states of A: its reconstruction error through A's own encoder and
            decoder over the `quantile` (RECONSTRUCTION_QUANTILE) of A's held-out errors.
  "target"  the `quantile` (QUANTILE) of B's calibration distances: the code lies farther from
            B's codes than that fraction of B's own states' codes do;
  "pair"    for codes of a source system A: the `quantile` of the distances of A's reference
            codes to B's nearest reference code, by default 1 − the run's loss.nn_trim (the
            fraction of A's training states the trimmed NN term let stay apart, so the ones it
            left out score above 1) or QUANTILE for an untrimmed run: the code lies farther from
            B than that fraction of A's own training states do. Where A's and B's codes are not
            fully fused, A's in-regime states sit farther from B than B's own do, and "target"
            flags many of them. It needs codes that are close to fused: where all of A's codes
            lie far from B's, a state outside A's regime is little farther than A's own, and only
            "target" tells it apart (the default).
            A run trained with loss.nn_trim_factor c left out of the NN term every state farther
            from B than c × the median distance; its "pair" threshold is that same rule, c × the
            median of A's reference codes' distances to B, unless a quantile is asked for.
  "neighbour" for codes of a source A: a code scores what its nearest reference code of A scores
            under "pair" (the same threshold), not what its own distance to B gives. The
            question becomes whether the training states of A most like it have a counterpart
            in B: a state of a regime A's training data held, but B's did not, scores high; a
            state new to A itself (far from all of A's training codes, and so from B's too)
            takes the verdict of the training state nearest to it, where "pair" would flag it.
            That is what makes it hold on new samples of A: its scores take the values of A's
            reference codes, so a held-out set that strays farther from the training data than
            the one the threshold was chosen on does not shift them. "target" is the one to use
            for novelties.
  Both "pair" and "neighbour" take a `factor` instead of a quantile: the threshold is then
  factor × the median of A's reference codes' distances to B.
Which to pick: "combined" needs no knowledge of which kind of outlier a set holds, and is right
on the kinds measured, small state noise only through its dynamics part, which needs the states'
successors (experiments/results/outliers.md); "reconstruction"
alone for states off the learnt ones in state space; "neighbour" or "pair" alone when only
states without a counterpart matter and the model may meet states new to it that still map well,
and "target" for a model whose codes are fused, where nearness to B's own codes is what counts.

Keys of reference.npz (M members, R reference codes, C calibration distances):
  codes_<system>          (M, R, latent) float32
  calibration_<system>    (M, C) float32, each row sorted
  reconstruction_<system> (M, C) float32, each row sorted: the errors of the same states as the
                          calibration distances (absent in references stored before it)
  dynamics_<system>       (M, C') float32, each row sorted: the one-step residuals of those states'
                          transitions, or of the clean transitions `l2cds calibrate` was given
                          (absent in references stored before it)
  dynamics_meta           JSON: {system: {"from": "holdout" | "training" | "calibrate", "transitions":
                          C', and for "calibrate" "input", "fingerprint", "seed"}}, where any
                          dynamics_<system> is stored
  meta                    JSON: step, members, systems, calibration {system: "holdout" | "training"},
                        nn_trim, nn_trim_factor (the run's loss.nn_trim and loss.nn_trim_factor;
                        the "pair" calibration's default)
"""

import dataclasses
import io
import json
import pathlib
import zipfile

import jax
import jax.numpy as jnp
import numpy as np

from l2cds_jax.errors import UserError
from l2cds_jax.io import writing
from l2cds_jax.runtime import sharding
from l2cds_jax.core import metrics, rundir
from l2cds_jax.core import model as model_lib
from l2cds_jax.core.outlier_defaults import (CALIBRATIONS, DEFAULT_CALIBRATION, DYNAMICS_QUANTILE, NEIGHBOUR_FACTOR,
                                             NEIGHBOUR_K, NOVELTY_QUANTILE, QUANTILE, RECONSTRUCTION_QUANTILE)

REFERENCE = rundir.REFERENCE
REFERENCE_SIZE = 2048   # codes per system: the file stays well under 1 MB per member
DYNAMICS_META = "dynamics_meta"  # the key saying where each system's dynamics residuals come from
MIN_THRESHOLD = 1e-6    # codes collapsed to a point still give finite scores


def _squared_distances(x, y, block):
  """(rows, d2) for each block of x's rows: their squared Euclidean distances to every row of y."""
  y_sq = np.sum(y ** 2, axis=1)
  for i in range(0, len(x), block):
    rows = slice(i, i + block)
    yield rows, np.sum(x[rows] ** 2, axis=1, keepdims=True) - 2.0 * x[rows] @ y.T + y_sq[None]


def nearest_other(x, groups, block=1024):
  """For each row of x, the Euclidean distance to its nearest row of another group (float64);
  with one group only, to its nearest other row (inf for a lone row)."""
  x, groups = np.asarray(x, np.float64), np.asarray(groups)
  if len(np.unique(groups)) < 2:
    groups = np.arange(len(x))
  out = np.empty(len(x))
  for rows, d2 in _squared_distances(x, x, block):
    d2[groups[rows, None] == groups[None]] = np.inf
    out[rows] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
  return out


def median_of_nearest(x, y, values, k, block=1024):
  """For each row of x, the median of `values` (one per row of y) over its k nearest rows of y
  (all of them where y has no more than k), blockwise (float64)."""
  x, y, values = np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(values, np.float64)
  k = min(int(k), len(y))
  out = np.empty(len(x))
  for rows, d2 in _squared_distances(x, y, block):
    index = np.argpartition(d2, k - 1, axis=1)[:, :k] if k < len(y) else np.broadcast_to(np.arange(len(y)), d2.shape)
    out[rows] = np.median(values[index], axis=1)
  return out


def reconstruction_error(spec, params, system, x):
  """Per scaled state of x (N, d): the root mean square over coordinates of x - D(E(x)), the
  system's own reconstruction, in its scaler's units (1: a coordinate's training spread)."""
  back = model_lib.decode(spec, params, system, model_lib.encode(spec, params, system, x))
  return jnp.sqrt(jnp.mean((back - x) ** 2, axis=-1))


def member_reconstruction(spec, states):
  """As member_encoder, for {system: (M, N)} reconstruction errors of the scaled `states`."""
  if not states:
    return lambda params: {}
  xs = {n: jnp.asarray(x) for n, x in states.items()}
  fn = jax.jit(jax.vmap(lambda p: {n: reconstruction_error(spec, p, n, x) for n, x in xs.items()}))
  return lambda params: {n: np.asarray(c) for n, c in sharding.to_host(fn(params)).items()}


def dynamics_residual(spec, params, system, x, x_next):
  """Per scaled transition (x, x_next), each (N, d): the root mean square over coordinates of
  x_next - D(E(x) + τ F(E(x))), the system's one-step prediction through the latent dynamics
  (τ: its tempo, 1 without model.tempo), in its scaler's units."""
  z = model_lib.encode(spec, params, system, x)
  step = model_lib.tempo(spec, params, system) * model_lib.dynamics(spec, params, z)
  return jnp.sqrt(jnp.mean((model_lib.decode(spec, params, system, z + step) - x_next) ** 2, axis=-1))


def member_dynamics(spec, transitions):
  """As member_encoder, for {system: (M, N)} dynamics residuals of the scaled `transitions`
  ({system: (x, x_next)})."""
  if not transitions:
    return lambda params: {}
  xs = {n: (jnp.asarray(x), jnp.asarray(y)) for n, (x, y) in transitions.items()}
  fn = jax.jit(jax.vmap(lambda p: {n: dynamics_residual(spec, p, n, x, y) for n, (x, y) in xs.items()}))
  return lambda params: {n: np.asarray(c) for n, c in sharding.to_host(fn(params)).items()}


def member_encoder(spec, states):
  """A function of stacked params giving {system: (M, N, latent)} codes of the scaled `states`
  under every member's params, on the host; compiled once, for calls at several steps. The
  states enter as constants of the program, not as arguments beside params placed over a mesh
  of devices or processes."""
  if not states:
    return lambda params: {}
  xs = {n: jnp.asarray(x) for n, x in states.items()}
  fn = jax.jit(jax.vmap(lambda p: {n: model_lib.encode(spec, p, n, x) for n, x in xs.items()}))
  return lambda params: {n: np.asarray(c) for n, c in sharding.to_host(fn(params)).items()}


def build(spec, params, scalers, train_sets, held_sets, step, member_names, loss, size=REFERENCE_SIZE):
  """The arrays of reference.npz for stacked `params`. train_sets / held_sets: {system: Dataset
  (held-out: or None)}, the parts the run trained on and held out; `loss`: the run's LossConfig,
  whose NN trim the pair calibration divides by. Every process calls it (the codes come back to
  the host by an all-gather)."""
  ref, episodes, held, steps = {}, {}, {}, {}
  for n in spec.systems:
    idx = metrics.subsample(np.arange(len(train_sets[n])), size)
    ref[n] = np.asarray(scalers[n].scale(train_sets[n].s[idx]), np.float32)
    episodes[n] = train_sets[n].episode[idx]
    data, rows = train_sets[n], idx
    if held_sets[n] is not None:
      data, rows = held_sets[n], metrics.subsample(np.arange(len(held_sets[n])), size)  # subsample(s)'s rows
      held[n] = np.asarray(scalers[n].scale(data.s[rows]), np.float32)
    steps[n] = (held.get(n, ref[n]), np.asarray(scalers[n].scale(data.s_next[rows]), np.float32))
  codes, held_codes = member_encoder(spec, ref)(params), member_encoder(spec, held)(params)
  # The reconstruction errors and dynamics residuals of the states the calibration distances come from.
  errors = member_reconstruction(spec, {n: held.get(n, ref[n]) for n in spec.systems})(params)
  residuals = member_dynamics(spec, steps)(params)
  out, source = {}, {}
  for n in spec.systems:
    c = np.asarray(codes[n], np.float32)
    if n in held_codes:
      cal = [metrics.min_dists(h, r) for h, r in zip(np.asarray(held_codes[n]), c)]
      source[n] = "holdout"
    else:
      cal = [nearest_other(r, episodes[n]) for r in c]
      source[n] = "training"
    out[f"codes_{n}"] = c
    out[f"calibration_{n}"] = np.sort(np.stack(cal), axis=1).astype(np.float32)
    out[f"reconstruction_{n}"] = np.sort(np.asarray(errors[n]), axis=1).astype(np.float32)
    out[f"dynamics_{n}"] = np.sort(np.asarray(residuals[n]), axis=1).astype(np.float32)
  out[DYNAMICS_META] = np.asarray(json.dumps({n: {"from": source[n], "transitions": int(out[f"dynamics_{n}"].shape[1])}
                                              for n in spec.systems}))
  out["meta"] = np.asarray(json.dumps({"step": int(step), "members": list(member_names),
                                       "systems": list(spec.systems), "calibration": source,
                                       "nn_trim": loss.nn_trim, "nn_trim_factor": loss.nn_trim_factor}))
  return out


def write(workdir, arrays):
  """reference.npz in `workdir`, atomically (a run killed mid-write leaves the old one or none)."""
  with writing.atomic_path(pathlib.Path(workdir) / REFERENCE, force=True) as tmp:
    with open(tmp, "wb") as f:
      np.savez(f, **arrays)


def _npy_bytes(array):
  """The .npy file of `array`, as np.savez writes it into an npz."""
  buf = io.BytesIO()
  np.lib.format.write_array(buf, np.asanyarray(array), allow_pickle=False)
  return buf.getvalue()


def write_dynamics(workdir, reference, system, residuals, info):
  """Replaces `system`'s dynamics residuals in workdir's reference.npz (read as `reference`,
  by `read`) with `residuals` (M, C), sorted here, and its entry of dynamics_meta with `info`,
  atomically (write_dynamics killed half-way leaves the old file). Every other member of the
  npz is copied byte for byte: the codes, calibration distances and errors stay the ones the
  other parts' constants were chosen on."""
  path = pathlib.Path(workdir) / REFERENCE
  new = {f"dynamics_{system}.npy": np.sort(np.asarray(residuals, np.float32), axis=1),
         f"{DYNAMICS_META}.npy": np.asarray(json.dumps({**reference.dynamics_meta, system: info}))}
  with zipfile.ZipFile(path) as old, writing.atomic_path(path, force=True) as tmp:
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as out:
      for member in old.infolist():
        if member.filename not in new:
          out.writestr(member, old.read(member.filename))
      for name, array in new.items():
        out.writestr(name, _npy_bytes(array))


def _finite_quantile(values, system, what, quantile):
  """A stored calibration's `quantile` over its finite values, at least MIN_THRESHOLD."""
  values = values[np.isfinite(values)]
  if not len(values):
    raise UserError(f"{REFERENCE}: system {system!r} has no finite {what}")
  return max(float(np.quantile(values.astype(np.float64), quantile)), MIN_THRESHOLD)


@dataclasses.dataclass(frozen=True)
class Reference:
  codes: dict          # {system: (M, R, latent)}
  calibration: dict    # {system: (M, C)}, rows sorted
  meta: dict
  reconstruction: dict = dataclasses.field(default_factory=dict)  # {system: (M, C)}, rows sorted; {}: not stored
  dynamics: dict = dataclasses.field(default_factory=dict)  # {system: (M, C')}, rows sorted; {}: not stored
  dynamics_meta: dict = dataclasses.field(default_factory=dict)  # {system: where its residuals come from}

  def threshold(self, system, member=0, quantile=QUANTILE):
    """The `quantile` of `system`'s calibration distances (the distance a score divides by)."""
    cal = self.calibration[system][member]
    cal = cal[np.isfinite(cal)]
    if not len(cal):
      raise UserError(f"{REFERENCE}: system {system!r} has no calibration distances "
                      "(fewer than 2 training states)")
    return max(float(np.quantile(cal.astype(np.float64), quantile)), MIN_THRESHOLD)

  def reconstruction_threshold(self, system, member=0, quantile=None):
    """The `quantile` (None: RECONSTRUCTION_QUANTILE) of `system`'s stored reconstruction errors."""
    if system not in self.reconstruction:
      raise UserError(f"{REFERENCE}: stored before it held reconstruction errors; `l2cds train --workdir "
                      "... --data ... --resume` with the run's data stores them without training further")
    return _finite_quantile(self.reconstruction[system][member], system, "reconstruction errors",
                            RECONSTRUCTION_QUANTILE if quantile is None else quantile)

  def dynamics_threshold(self, system, member=0, quantile=None):
    """The `quantile` (None: DYNAMICS_QUANTILE) of `system`'s stored dynamics residuals."""
    if system not in self.dynamics:
      raise UserError(f"{REFERENCE}: stored before it held dynamics residuals; `l2cds calibrate --workdir ... "
                      f"--system {system} --in CLEAN.npz` stores them from clean transitions")
    return _finite_quantile(self.dynamics[system][member], system, "dynamics residuals",
                            DYNAMICS_QUANTILE if quantile is None else quantile)

  def pair_quantile(self):
    """The "pair" calibration's default quantile: 1 − the run's nn_trim, or QUANTILE."""
    trim = float(self.meta.get("nn_trim", 0.0))
    return 1.0 - trim if trim > 0 else QUANTILE

  def pair_factor(self):
    """The run's loss.nn_trim_factor (0: it trimmed by a fraction or not at all)."""
    return float(self.meta.get("nn_trim_factor", 0.0))

  def pair_distances(self, source, target, member=0):
    """Each of `source`'s reference codes' distance to `target`'s nearest reference code."""
    if source == target:
      raise UserError(f"the pair and neighbour calibrations need two systems; source and target are "
                      f"both {source!r}")
    return metrics.min_dists(self.codes[source][member], self.codes[target][member])

  def pair_threshold(self, source, target, member=0, quantile=None, factor=None):
    """The "pair" threshold (module doc) from pair_distances: `factor` × their median, or their
    `quantile`; with neither, pair_factor() × their median for a run trained with
    nn_trim_factor, else their pair_quantile()."""
    if quantile is not None and factor is not None:
      raise ValueError("give a quantile or a factor, not both")
    d = self.pair_distances(source, target, member)
    if factor is None and quantile is None and self.pair_factor() > 0:
      factor = self.pair_factor()
    if factor is not None:
      return max(factor * float(np.median(d)), MIN_THRESHOLD)
    q = self.pair_quantile() if quantile is None else quantile
    return max(float(np.quantile(d, q)), MIN_THRESHOLD)

  def calibrated(self, system, member=0, quantile=None, calibration=DEFAULT_CALIBRATION, source=None,
                 factor=None):
    """(quantile, threshold) of `calibration` for scores in `system`: "target" at `quantile`
    (None: QUANTILE); "reconstruction", of `source`'s (None: `system`'s) stored errors at
    `quantile` (None: RECONSTRUCTION_QUANTILE); "pair" and "neighbour", for codes of system
    `source`, at `factor` × the median (quantile None) or at `quantile` (None: pair_quantile(),
    or None itself where the run's nn_trim_factor sets the threshold); "combined", for states
    of `source`, a dict of its thresholds: "novelty" (of `source`'s spread at `quantile`, None:
    NOVELTY_QUANTILE), where `source` is not `system` "neighbour" (at `factor`, None:
    NEIGHBOUR_FACTOR, × the median), where the reference holds `source`'s errors
    "reconstruction" (at RECONSTRUCTION_QUANTILE), and where it holds `source`'s residuals
    "dynamics" (at DYNAMICS_QUANTILE; `parts` leaves it out for states without successors)."""
    if calibration not in CALIBRATIONS:
      raise ValueError(f"calibration must be one of {CALIBRATIONS}, got {calibration!r}")
    if calibration in ("target", "reconstruction"):
      if factor is not None:
        raise ValueError(f"the {calibration} calibration takes a quantile, not a factor")
      if calibration == "reconstruction":
        q = RECONSTRUCTION_QUANTILE if quantile is None else quantile
        return q, self.reconstruction_threshold(source or system, member, q)
      q = QUANTILE if quantile is None else quantile
      return q, self.threshold(system, member, q)
    if source is None:
      raise ValueError(f"the {calibration} calibration scores codes of a source system: give source")
    if calibration == "combined":
      q = NOVELTY_QUANTILE if quantile is None else quantile
      thresholds = {"novelty": self.threshold(source, member, q)}
      if source != system:
        thresholds["neighbour"] = self.pair_threshold(source, system, member,
                                                      factor=NEIGHBOUR_FACTOR if factor is None else factor)
      if source in self.reconstruction:
        thresholds["reconstruction"] = self.reconstruction_threshold(source, member)
      if source in self.dynamics:
        thresholds["dynamics"] = self.dynamics_threshold(source, member)
      return q, thresholds
    if quantile is None and factor is None and self.pair_factor() == 0:
      quantile = self.pair_quantile()
    return quantile, self.pair_threshold(source, system, member, quantile, factor)

  def scores(self, system, z, member=0, quantile=None, calibration=DEFAULT_CALIBRATION, source=None,
             factor=None, errors=None, residuals=None):
    """Per state, its score over the threshold of `calibrated`: the largest of `parts`."""
    return np.max(np.stack(list(self.parts(system, z, member, quantile, calibration, source, factor,
                                           errors, residuals).values())), axis=0)

  def parts(self, system, z, member=0, quantile=None, calibration=DEFAULT_CALIBRATION, source=None,
            factor=None, errors=None, residuals=None):
    """{part: per-state scores} of `calibration` for codes z (N, latent), the states'
    reconstruction errors `errors` (N,) (reconstruction_error; needed by "reconstruction", and by
    "combined" where the reference holds the source's) and their transitions' dynamics residuals
    `residuals` (N,) (dynamics_residual; "combined" scores them where the reference holds the
    source's, and has no dynamics part without them). The parts: a code's distance to
    `system`'s nearest reference code ("target", "pair"); its nearest reference code of
    `source`'s pair distance ("neighbour"); its error ("reconstruction"); "combined": its
    novelty score (its distance to `source`'s nearest reference code), the neighbour score (the
    median pair distance of `source`'s NEIGHBOUR_K nearest reference codes), the
    reconstruction score and the dynamics score, where each applies. A code, error or residual
    that is not finite scores inf."""
    _, threshold = self.calibrated(system, member, quantile, calibration, source, factor)
    if calibration != "combined":
      threshold = {calibration: threshold}
    elif residuals is None:
      threshold.pop("dynamics", None)
    if "reconstruction" in threshold:
      if errors is None:
        raise ValueError("give the states' reconstruction errors (errors): the reconstruction score needs them")
      errors = np.asarray(errors, np.float64)
      out = {"reconstruction": np.where(np.isfinite(errors), errors, np.inf) / threshold["reconstruction"]}
    else:
      out = {}
    if calibration == "reconstruction":
      return out
    finite = np.isfinite(np.asarray(z)).all(axis=1)
    if calibration in ("target", "pair"):
      dist = metrics.min_dists(z, self.codes[system][member])
      return {calibration: np.where(finite, dist / threshold[calibration], np.inf)}
    dist, index = metrics.nearest(z, self.codes[source][member])
    code = {}
    if calibration == "neighbour":
      code["neighbour"] = self.pair_distances(source, system, member)[index] / threshold["neighbour"]
    else:  # combined: novelty, and where source is not system, neighbour over NEIGHBOUR_K codes
      code["novelty"] = dist / threshold["novelty"]
      if "neighbour" in threshold:
        pair = self.pair_distances(source, system, member)
        code["neighbour"] = median_of_nearest(z, self.codes[source][member], pair, NEIGHBOUR_K) / threshold["neighbour"]
    if "dynamics" in threshold:
      residuals = np.asarray(residuals, np.float64)
      out["dynamics"] = np.where(np.isfinite(residuals), residuals, np.inf) / threshold["dynamics"]
    return {**{k: np.where(finite, v, np.inf) for k, v in code.items()}, **out}


def read(run):
  """The Reference of a Run (rundir.load_run), checked against it: the same systems, members,
  latent size, and the step of the checkpoint the run loaded."""
  path = pathlib.Path(run.workdir) / REFERENCE
  if not path.is_file():
    raise UserError(f"{path}: missing (the reference codes that outlier scores need; runs trained "
                    "before they were stored lack it: `l2cds train --workdir ... --resume` with the run's --data "
                    "stores it without training further; or leave out --outliers)")
  try:
    with np.load(path, allow_pickle=False) as z:
      meta = json.loads(str(z["meta"]))
      codes = {n: np.asarray(z[f"codes_{n}"], np.float32) for n in run.spec.systems}
      cal = {n: np.asarray(z[f"calibration_{n}"], np.float32) for n in run.spec.systems}
      # A reference stored before the reconstruction errors lacks them (combined: two parts).
      recon = {n: np.asarray(z[f"reconstruction_{n}"], np.float32) for n in run.spec.systems
               if f"reconstruction_{n}" in z.files}
      # One stored before the dynamics residuals lacks them too (combined: no dynamics part).
      dyn = {n: np.asarray(z[f"dynamics_{n}"], np.float32) for n in run.spec.systems if f"dynamics_{n}" in z.files}
      dyn_meta = json.loads(str(z[DYNAMICS_META])) if DYNAMICS_META in z.files else {}
    m, latent = len(run.members), run.spec.latent_dim
    if meta["systems"] != list(run.spec.systems) or meta["members"] != [x.name for x in run.members]:
      raise ValueError(f"it lists systems {meta['systems']} and members {meta['members']}")
    for n in run.spec.systems:
      if codes[n].ndim != 3 or codes[n].shape[0] != m or codes[n].shape[2] != latent or not codes[n].shape[1]:
        raise ValueError(f"codes of {n} have shape {codes[n].shape}")
      if cal[n].ndim != 2 or cal[n].shape[0] != m:
        raise ValueError(f"calibration of {n} has shape {cal[n].shape}")
      if n in recon and (recon[n].ndim != 2 or recon[n].shape[0] != m):
        raise ValueError(f"reconstruction errors of {n} have shape {recon[n].shape}")
      if n in dyn and (dyn[n].ndim != 2 or dyn[n].shape[0] != m or not dyn[n].shape[1]):
        raise ValueError(f"dynamics residuals of {n} have shape {dyn[n].shape}")
      # Every score divides by or compares with these: a NaN gives a verdict without a warning.
      # (A calibration distance may be inf: a training state with no other episode to meet.)
      if not np.isfinite(codes[n]).all():
        raise ValueError(f"codes_{n} holds {np.size(codes[n]) - np.isfinite(codes[n]).sum()} value(s) "
                         "that are not finite")
      for key, a in ((f"calibration_{n}", cal[n]), (f"reconstruction_{n}", recon.get(n)),
                     (f"dynamics_{n}", dyn.get(n))):
        if a is not None and (np.isnan(a).any() or (a < 0).any()):
          raise ValueError(f"{key} holds NaN or negative distances")
    if not isinstance(dyn_meta, dict):
      raise ValueError(f"{DYNAMICS_META} is not a JSON object")
    step = int(meta["step"])
    if "nn_trim" not in meta:  # written before the reference recorded it: the run's config has it
      meta["nn_trim"] = float(rundir.read_json(pathlib.Path(run.workdir) / "config.json",
                                               "the run's config").get("loss", {}).get("nn_trim", 0.0))
    for key in ("nn_trim", "nn_trim_factor"):  # the pair calibration divides by what they give
      meta[key] = float(meta.get(key, 0.0))
      if not np.isfinite(meta[key]) or meta[key] < 0:
        raise ValueError(f"meta {key} is {meta[key]}")
  except Exception as e:  # np.load raises many types for a damaged file
    raise UserError(f"{path}: damaged or from another run ({type(e).__name__}: {e})") from None
  if step != run.step:
    raise UserError(f"{path}: holds the codes of step {step}, but the run's checkpoint is step "
                    f"{run.step} (a run stores them when its training ends: finish it with --resume)")
  return Reference(codes=codes, calibration=cal, meta=meta, reconstruction=recon, dynamics=dyn,
                   dynamics_meta=dyn_meta)
