"""What a pipeline workdir already holds, so that an interrupted run continues where it stopped.

A stage is done only when all its outputs are there and whole; one that runs again makes every
later one run again. The workdir records what made it (pipeline.json: a run made otherwise is
refused) and what the pipeline wrote there (MANIFEST: all that --force may remove).
"""

import contextlib
import hashlib
import json
import os
import pathlib
import zipfile

from l2cds_jax.errors import UserError
from l2cds_jax.io import writing
from l2cds_jax.runtime import hosts
from l2cds_jax.data import dataset
from l2cds_jax.config import schema
from l2cds_jax.core import rundir
from l2cds_jax.pipeline.artefacts import Files, names_an_entry
from l2cds_jax.pipeline.progress import log

MANIFEST = ".pipeline-manifest"
STAGES = ".pipeline-stages.json"  # {stage: {file: sha256}} of what each finished stage wrote


class Manifest:
  """What the pipeline wrote in a workdir, one path a line in MANIFEST: all that --force may
  remove. Each file is recorded by its path relative to the workdir when it appears during a
  run (which holds the workdir's lock), so what the user put there, at any depth and at any
  time, is never taken for the pipeline's. A stage about to write records its outputs first as
  PATH/** (everything below PATH, until the stage's files are recorded), so that a run killed
  mid-stage (kill -9) still owns what it began. A line naming a directory claims what is below
  it (manifests of earlier versions named only top-level entries)."""

  def __init__(self, workdir):
    self.workdir, self.path = workdir, workdir / MANIFEST
    if self.path.is_file():
      lines = set(self.path.read_text(errors="replace").splitlines()) - {""}
    elif Files(workdir).record.is_file():  # made before the manifest: adopt what is ours
      lines = {p.parts[0] for p in self._files() if names_an_entry(p.parts[0])}
    else:
      lines = set()
    self.lines = lines  # as on disk: a pending claim keeps its /** until it is recorded
    self.claims = {line[:-3] if line.endswith("/**") else line for line in lines}
    self.found = {p for p in self._files() if not self._claimed(p)}  # the user's, as the run found them

  def _files(self):
    """Every file and link under the workdir (relative paths), but the manifest's own files,
    the lock and temporaries."""
    if not self.workdir.is_dir():
      return set()
    out = set()
    for here, dirs, names in os.walk(self.workdir):
      links = [d for d in dirs if os.path.islink(os.path.join(here, d))]
      for name in names + links:
        full = pathlib.Path(here) / name
        rel = full.relative_to(self.workdir)
        if not writing.is_temporary(full) and str(rel) not in (MANIFEST, STAGES, writing.LOCK):
          out.add(pathlib.PurePosixPath(rel.as_posix()))
    return out

  def _claimed(self, rel):
    rel = pathlib.PurePosixPath(pathlib.PurePath(rel).as_posix())
    return any(str(p) in self.claims for p in (rel, *list(rel.parents)[:-1]))

  def ours(self, rel):
    """Whether the pipeline wrote the file at `rel` (a path inside the workdir)."""
    rel = pathlib.PurePath(rel)
    if str(rel.as_posix()) in (MANIFEST, STAGES):
      return True
    # A temporary that a killed run left beside a file of ours (".NAME.xxxx").
    if rel.name.startswith("."):
      for claim in map(pathlib.PurePosixPath, self.claims):
        if claim.parent == pathlib.PurePosixPath(rel.parent.as_posix()) and rel.name.startswith(f".{claim.name}."):
          return True
    return self._claimed(rel)

  def record(self):
    """Records each file the workdir now holds that the user did not put there; what a stage
    expected is now recorded file by file."""
    self._write({str(p) for p in self._files() - self.found})

  def expect(self, *entries):
    """Records `entries` (paths in the workdir) as PATH/** before a stage writes them."""
    new = {pathlib.Path(e).relative_to(self.workdir).as_posix() for e in entries}
    self._write(self.claims | new, pending=new)

  def _write(self, claims, pending=()):
    lines = {f"{c}/**" if c in pending else c for c in claims}
    # Compared as written: a pending PATH/** that is now recorded as the file PATH changes no
    # claim, but its line must lose the /**.
    if lines != self.lines or not self.path.is_file():
      self.claims, self.lines = set(claims), lines
      writing.write_text(self.path, "".join(f"{line}\n" for line in sorted(lines)))


def intact(files):
  """Whether every file is there and whole (a JSON parses, an .npz is a zip; a DONE marker is
  empty, anything else is not)."""
  for f in map(pathlib.Path, files):
    if not f.is_file() or (f.stat().st_size == 0) != (f.name == "DONE"):
      return False
    if f.suffix == ".npz" and not zipfile.is_zipfile(f):
      return False
    if f.suffix == ".json":
      try:
        json.loads(f.read_text())
      except (json.JSONDecodeError, UnicodeDecodeError, OSError):
        return False
  return True


def stage_outputs(config, files):
  """{stage: the files that make it done}, for the stages after training, in their order."""
  from l2cds_jax.evaluation import analysis  # scipy (~0.4 s of import): not for a refused command line

  keys = [f"{src}>{dst}" for src, dst in analysis.ordered_pairs(config.systems)]
  out = {"evaluate": [files.eval]}
  if config.outputs.figures:  # before the analysis, which decodes its latent rollout
    out["export"] = [files.latents]
  if config.outputs.figures or config.outputs.ablation_table:
    out["analysis"] = files.analysis_outputs(keys)
  if config.outputs.figures:
    out["figures"] = files.figures(tuple(config.systems))
  if config.outputs.mirror:
    out["mirror"] = [files.mirror, files.mirror_plot]
  return out


def _digests(files, root):
  """{path relative to root: sha256} of `files`."""
  return {str(pathlib.Path(f).relative_to(root)): hashlib.sha256(pathlib.Path(f).read_bytes()).hexdigest()
          for f in files}


class Plan:
  """Which stages after training run. A stage is reused only when all its outputs are intact,
  are the very files it wrote (their digests, recorded in STAGES under `root` when it
  finished: a file that parses but was changed or copied over, `{}` for an evaluation, is
  not reused) and no stage before it ran; one that runs first removes its outputs and every
  later stage's (so a rerun interrupted half-way cannot take a stale output for a finished
  one). A stage that ran is recorded when the next is asked for, and the last by finish()."""

  def __init__(self, outputs, retrained, root):
    self.outputs, self.redo, self.root = outputs, False, pathlib.Path(root)
    self.path, self.ran = self.root / STAGES, []
    try:
      self.record = json.loads(self.path.read_text()) if self.path.is_file() else {}
    except (json.JSONDecodeError, UnicodeDecodeError, OSError):
      self.record = {}
    if not isinstance(self.record, dict):
      self.record = {}
    if retrained:
      self._invalidate(0)

  def _invalidate(self, start):
    for stage in list(self.outputs)[start:]:
      for f in self.outputs[stage]:
        f.unlink(missing_ok=True)
      self.record.pop(stage, None)
    self._write()
    self.redo = True

  def _write(self):
    writing.write_text(self.path, json.dumps(self.record, indent=1, sort_keys=True) + "\n")

  def _unchanged(self, stage):
    files = self.outputs[stage]
    return intact(files) and self.record.get(stage) == _digests(files, self.root)

  def reuse(self, stage):
    self.finish()
    if not self.redo and self._unchanged(stage):
      return True
    if not self.redo:
      if intact(self.outputs[stage]):  # there and whole, but not (or no longer) what the stage wrote
        log(f"{stage}: {', '.join(str(f) for f in self.outputs[stage])}: not as this stage wrote "
            "them (or from a version that did not record them); running it again")
      self._invalidate(list(self.outputs).index(stage))
    self.ran.append(stage)
    return False

  def finish(self):
    """Records the stages that ran and wrote all their outputs."""
    done = [stage for stage in self.ran if intact(self.outputs[stage])]
    for stage in done:
      self.record[stage] = _digests(self.outputs[stage], self.root)
    self.ran = [stage for stage in self.ran if stage not in done]
    if done:
      self._write()


def reusable_data(path, system, plan):
  """The dataset at `path` if it is there, whole and collected as `plan` (a Protocol) says, for
  `system`, else None (what is wrong is said: a file of another system, seed or size copied
  there is collected again)."""
  if not path.exists():
    return None
  try:
    data = dataset.load(path, expect_dim=system.state_dim, expect_system=system.name)
  except UserError as e:
    log(f"data: {e}; collecting it again")
    return None
  want = plan.resolved(system)
  differ = [k for k in ("seed", "episodes", "horizon", "burn_in", "push_every")
            if k in data.meta and data.meta[k] != getattr(want, k)]
  kept = want.episodes - len(data.meta.get("dropped_episodes", []))
  if differ or len(data) != kept * want.horizon:
    what = (f"meta {differ[0]} {data.meta[differ[0]]!r}, not {getattr(want, differ[0])!r}" if differ
            else f"{len(data)} transitions, not {kept * want.horizon}")
    log(f"data: {path}: not what this experiment collects ({what}); collecting it again")
    return None
  return data


def trained_on(model_dir, datasets):
  """Whether the run in `model_dir` was trained on exactly these datasets."""
  try:
    saved = rundir.read_json(model_dir / "model.json", "the run's model description").get("data", {})
  except (UserError, AttributeError):
    return False
  return all(saved.get(n) == dataset.fingerprint(d) for n, d in datasets.items())


def fingerprint(config):
  """The config's digest, as `pipeline.json` records it. Settings added after workdirs were first
  fingerprinted (run_config's `later` ones) are left out at their defaults, so a workdir made
  before they existed is still its own."""
  d = schema.to_dict(config)
  for (*parents, key), default in schema.later_keys().items():
    node = d
    for part in parents:
      node = node.get(part, {})
    if node.get(key, default) == default:
      node.pop(key, None)
  return hashlib.sha1(schema.dict_to_json(d).encode()).hexdigest()[:12]


def check_provenance(name, files, config, policies):
  """Records what a workdir is made of (experiment, scale, the config's fingerprint, policies);
  refuses to reuse one made otherwise, since every stage reuses the outputs it finds."""
  digest = fingerprint(config)
  wanted = {"experiment": name, "scale": config.scale, "config": digest,
            "policies": dict(sorted(policies.items()))}
  if files.record.exists():
    had = rundir.read_json(files.record, "the pipeline's record of this workdir")
    if had != wanted:
      raise UserError(f"{files.root} was made with {json.dumps(had)}, not {json.dumps(wanted)}; "
                      "pass --force to start it over, or choose another --workdir")
  else:
    writing.write_text(files.record, json.dumps(wanted, indent=1) + "\n")


def claim(workdir, force):
  """What --force is to remove from `workdir`: only what the pipeline wrote there (a workdir
  holding anything else is refused); a non-empty folder that is no pipeline's workdir is
  refused too, so that the pipeline never writes among the user's files."""
  if Files(workdir).record.is_file() and not force:
    return []
  return writing.claim_dir(workdir, force, Manifest(workdir).ours, "the pipeline",
                         hint="it holds no pipeline run (no pipeline.json); choose a new or empty --workdir")


class _Unrecorded:
  """The manifest of a process other than the writer: the writer records the workdir."""

  def record(self):
    pass

  def expect(self, *entries):
    pass


@contextlib.contextmanager
def opened(name, files, config, policies, force):
  """The workdir, claimed (--force: started over), locked and checked against what made it,
  while the body runs; yields its Manifest, recorded again when the body ends. The processes
  other than the writer touch nothing (their manifest records nothing)."""
  if not hosts.is_writer():
    yield _Unrecorded()
    return
  stale = claim(files.root, force)
  with writing.locked(files.root, "pipeline run"):
    writing.remove(stale)
    manifest = Manifest(files.root)
    try:
      check_provenance(name, files, config, policies)
      manifest.record()
      yield manifest
    finally:
      manifest.record()
