"""Where the repository's shipped files live, and atomic writes."""

import contextlib
import os
import pathlib
import tempfile

PACKAGE_DIR = pathlib.Path(__file__).resolve().parent
REPO_DIR = PACKAGE_DIR.parent
XML_DIR = pathlib.Path(os.environ.get("L2CDS_XML_DIR", REPO_DIR / "envs_xml"))
DATA_DIR = PACKAGE_DIR / "data"
EXPERIMENTS_DIR = REPO_DIR / "experiments"


def display(path) -> str:
  """`path` relative to the repository when it lies inside it (so that files written here hold
  no path of the machine they were made on), else as given."""
  p = pathlib.Path(path)
  try:
    return str(p.resolve().relative_to(REPO_DIR))
  except ValueError:
    return str(path)


def _umask():
  mask = os.umask(0)
  os.umask(mask)
  return mask


@contextlib.contextmanager
def atomic_path(path, force=False):
  """Yields a temporary path beside `path`; renames it onto `path` only on success.

  Refuses an existing `path` unless `force`, so nothing a user had is lost by accident, and a
  failure half-way leaves no partial file behind. A place that cannot be written (read-only,
  full, not a directory) is a UserError naming the path.
  """
  from l2cds_jax.errors import UserError

  path = pathlib.Path(path)
  if path.exists() and not force:
    raise UserError(f"{path} exists; pass --force to overwrite it")
  if path.is_dir():
    raise UserError(f"{path} is a directory, not a file")
  existing = next(p for p in path.parents if p.exists())  # "/" at the latest
  if not existing.is_dir():
    raise UserError(f"{path}: cannot write it ({existing} is a file, not a directory)")
  tmp = None
  try:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    yield pathlib.Path(tmp)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual mode
    os.replace(tmp, path)
  except OSError as e:
    raise UserError(f"{path}: cannot write it ({e.strerror or e})") from None
  finally:
    if tmp is not None and os.path.exists(tmp):
      os.remove(tmp)


def writable_dir(path):
  """Creates directory `path` (and parents) or raises a UserError naming it."""
  from l2cds_jax.errors import UserError

  path = pathlib.Path(path)
  try:
    path.mkdir(parents=True, exist_ok=True)
    probe = tempfile.NamedTemporaryFile(dir=path, prefix=".write-check.")
    probe.close()
  except OSError as e:
    raise UserError(f"{path}: cannot write there ({e.strerror or e})") from None
  return path
