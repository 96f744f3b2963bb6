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


def _umask():
  mask = os.umask(0)
  os.umask(mask)
  return mask


@contextlib.contextmanager
def atomic_path(path, force=False):
  """Yields a temporary path beside `path`; renames it onto `path` only on success.

  Refuses an existing `path` unless `force`, so nothing a user had is lost by accident,
  and a failure half-way leaves no partial file behind.
  """
  from l2cds_jax.errors import UserError

  path = pathlib.Path(path)
  if path.exists() and not force:
    raise UserError(f"{path} exists; pass --force to overwrite it")
  path.parent.mkdir(parents=True, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
  os.close(fd)
  try:
    yield pathlib.Path(tmp)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual mode
    os.replace(tmp, path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)
