"""Where the repository's shipped files live, and atomic writes."""

import contextlib
import os
import pathlib
import shutil
import socket
import tempfile

from l2cds_jax.errors import UserError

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
  path = pathlib.Path(path)
  refuse_existing([path], force)
  if path.is_symlink():  # write where the link points, and keep the link
    path = path.resolve()
  if path.is_dir():
    raise UserError(f"{path} is a directory, not a file")
  existing = next(p for p in path.parents if p.exists())  # "/" at the latest
  if not existing.is_dir():
    raise UserError(f"{path}: cannot write it ({existing} is a file, not a directory)")
  tmp = None
  try:
    path.parent.mkdir(parents=True, exist_ok=True)
    # The temporary's name holds the target's where it fits in a name's 255 bytes, with the
    # random part and the suffix (a legal long --out name must not be refused for its temporary).
    prefix = f".{path.name}." if len(os.fsencode(path.name)) <= 200 else ".l2cds-tmp."
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=prefix, suffix=path.suffix)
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
  path = pathlib.Path(path)
  try:
    path.mkdir(parents=True, exist_ok=True)
    probe = tempfile.NamedTemporaryFile(dir=path, prefix=".write-check.")
    probe.close()
  except OSError as e:
    raise UserError(f"{path}: cannot write there ({e.strerror or e})") from None
  return path


def refuse_existing(outputs, force):
  """The one rule for a verb's output files, checked before any work: one that exists (a
  link, even a dangling one, included) is refused unless `force`."""
  for path in map(pathlib.Path, filter(None, outputs)):
    if (path.exists() or path.is_symlink()) and not force:
      raise UserError(f"{path} exists; pass --force to overwrite it")


def claim_dir(path, force, ours, verb, hint="pass --force to start over"):
  """Checks output directory `path` before anything is written there, and returns the entries
  that `force` is to remove. A file (or a path below one) is refused; a non-empty directory
  needs `force`; and `force` removes only what `ours(entry)` says the verb wrote, so a
  directory holding anything else is refused whole."""
  path = pathlib.Path(path)
  blocker = next((p for p in (path, *path.parents) if p.exists() or p.is_symlink()), None)
  if blocker is not None and not blocker.is_dir():
    where = "is a file" if blocker == path else f"lies below {blocker}, a file"
    raise UserError(f"{path}: {where}, not a directory; choose another directory")
  if not path.is_dir():
    return []
  entries = sorted(p for p in path.iterdir() if p.name != LOCK)
  if entries and not force:
    raise UserError(f"{path}: not empty; {hint}")
  foreign = [p for p in entries if not ours(p)]
  if foreign:
    raise UserError(f"{path}: holds {foreign[0].name}, which {verb} did not write; --force "
                    f"removes only what {verb} wrote, so move it away or choose another directory")
  return entries


def remove(entries):
  """Removes the files and directories `entries` (as claim_dir returned them)."""
  for p in entries:
    if p.is_dir() and not p.is_symlink():
      shutil.rmtree(p)
    else:
      p.unlink(missing_ok=True)


LOCK = ".lock"  # in a directory a verb writes: held while it writes there


@contextlib.contextmanager
def locked(directory, verb):
  """Holds an exclusive lock on `directory` (created) while the body runs, so a second writer
  is refused instead of interleaving its files with the first's. The kernel drops the lock
  when the holder ends, by a crash or a kill too, so a dead process's lock file is no obstacle."""
  import fcntl  # POSIX only: imported where a lock is taken

  directory = writable_dir(directory)
  path = directory / LOCK
  while True:
    handle = open(path, "a+")
    try:
      fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      handle.seek(0)
      holder = handle.read().strip() or "another process"
      handle.close()
      raise UserError(f"{directory}: in use by another {verb} ({holder}); wait for it to end "
                      "or choose another directory") from None
    try:  # still the file at `path`? (a holder that was releasing may have just removed it)
      if os.path.samestat(os.fstat(handle.fileno()), os.stat(path)):
        break
    except FileNotFoundError:
      pass
    handle.close()
  handle.truncate(0)
  handle.write(f"process {os.getpid()} on {socket.gethostname()}\n")
  handle.flush()
  try:
    yield directory
  finally:
    os.unlink(path)  # before the unlock, so no one locks a file that is going away
    handle.close()


def write_text(path, text):
  """Atomic: a process killed mid-write leaves the old file or none, never half of one."""
  with atomic_path(path, force=True) as tmp:
    tmp.write_text(text)
