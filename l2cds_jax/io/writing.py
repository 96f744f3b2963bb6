"""Writing files: atomic outputs that never overwrite what appeared meanwhile, our temporaries,
claimed and locked directories, and the digests of a directory's files. (Where the shipped files
live: paths.py.)"""

import contextlib
import errno
import hashlib
import os
import pathlib
import re
import shutil
import socket
import tempfile

from l2cds_jax.errors import UserError


def _umask():
  mask = os.umask(0)
  os.umask(mask)
  return mask


# Our temporaries: atomic_path's ".NAME.XXXXXXXX.l2cds-tmp.SUFFIX" (".XXXXXXXX.l2cds-tmp.SUFFIX"
# for a long NAME) and writable_dir's ".write-check.XXXXXXXX". A kill -9 can leave one behind;
# is_temporary tells them from the user's files, so that they never block --force, --resume or
# the pipeline (claim_dir removes them). Earlier versions named atomic_path's ".NAME.XXXXXXXX.SUFFIX".
TEMP_MARK = "l2cds-tmp"
_RANDOM = "[a-z0-9_]{8}"  # tempfile's random part
_TEMPORARY = re.compile(rf"\.(?:.+\.)?{_RANDOM}\.{TEMP_MARK}(?:\.[^.]*)?|\.write-check\.{_RANDOM}")
_EARLIER = re.compile(rf"\.(?P<name>.+)\.{_RANDOM}")


def is_temporary(path) -> bool:
  """Whether `path` names a temporary of ours (a kill -9 left it: no writer holds it once the
  directory's lock is ours)."""
  name = pathlib.Path(path).name
  if _TEMPORARY.fullmatch(name):
    return True
  suffix = pathlib.Path(name).suffix  # an earlier version's ".NAME.XXXXXXXX.SUFFIX"
  earlier = _EARLIER.fullmatch(name[: len(name) - len(suffix)]) if suffix else None
  return earlier is not None and earlier["name"].endswith(suffix)


class WriteError(UserError):
  """An output that could not be written (a full disk, a permission): the message names it."""


def cannot_write(path, e):
  """The WriteError for OSError `e` while writing `path`."""
  return WriteError(f"{path}: cannot write it ({e.strerror or e or type(e).__name__})")


def _looping_link(path):
  """The first component of `path` that is a symbolic link which loops (ELOOP), else None."""
  path = pathlib.Path(path)
  try:
    os.stat(path)
    return None
  except OSError as e:
    if e.errno != errno.ELOOP:
      return None
  for p in (*reversed(path.parents), path):
    try:
      os.stat(p)
    except OSError as e:
      if e.errno == errno.ELOOP:
        return p
  return path


def refuse_loop(path, what):
  """A UserError when `path`, or a directory on the way to it, is a symbolic link that loops."""
  loop = _looping_link(path)
  if loop is not None:
    where = "a symbolic link" if loop == pathlib.Path(path) else f"{loop} is a symbolic link"
    raise UserError(f"{path}: {where} that loops (to itself or through others); remove it or "
                    f"choose another {what}")


def check_output(path, force=False):
  """The one check of an output file, before any work: where writing `path` would write (a
  link's target: the link is kept). Refuses an existing one unless `force` (a link, even a
  dangling one, counts), a link that loops, a directory, a place below a file."""
  path = pathlib.Path(path)
  refuse_loop(path, "path")
  if (path.exists() or path.is_symlink()) and not force:
    raise UserError(f"{path} exists; pass --force to overwrite it")
  if path.is_symlink():  # write where the link points, and keep the link
    path = pathlib.Path(os.path.realpath(path))
  if path.is_dir():
    raise UserError(f"{path} is a directory, not a file")
  existing = next(p for p in path.parents if p.exists())  # "/" at the latest
  if not existing.is_dir():
    raise UserError(f"{path}: cannot write it ({existing} is a file, not a directory)")
  return path


@contextlib.contextmanager
def atomic_path(path, force=False):
  """Yields a temporary path beside `path`; puts it at `path` only on success.

  Refuses an existing `path` unless `force` (check_output), so nothing a user had is lost by
  accident, and a failure half-way leaves no partial file behind. Without `force` the file is
  put in place only if `path` is still free then (a file that appeared there meanwhile is kept:
  a hard link cannot replace one). A place that cannot be written (read-only, full, not a
  directory) is a UserError naming the path.
  """
  path = check_output(path, force)
  tmp = None
  try:
    path.parent.mkdir(parents=True, exist_ok=True)
    # The temporary's name holds the target's where it fits in a name's 255 bytes, with the
    # random part and the suffix (a legal long --out name must not be refused for its temporary);
    # it ends in the target's suffix, by which some writers (ffmpeg) pick the format.
    fits = len(os.fsencode(path.name + path.suffix)) <= 200
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}." if fits else ".",
                               suffix=f".{TEMP_MARK}{path.suffix}")
    os.close(fd)
    yield pathlib.Path(tmp)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual mode
    _publish(tmp, path, force)
  except OSError as e:
    raise cannot_write(path, e) from None
  finally:
    if tmp is not None and os.path.lexists(tmp):
      os.remove(tmp)


def _publish(tmp, path, force):
  """Puts the finished `tmp` at `path`: with `force` over what is there; else only where
  nothing is, checked by the kernel at the moment of the link, so no file that appeared since
  check_output is overwritten."""
  if not force:
    appeared = UserError(f"{path}: appeared while this ran (it was not there at the start); left "
                         "it as it is and wrote nothing (pass --force to overwrite it)")
    try:
      os.link(tmp, path)
    except FileExistsError:
      raise appeared from None
    except OSError as e:
      if e.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EMLINK, errno.EXDEV):
        raise
      if os.path.lexists(path):  # no hard links here: the same check, a moment before the rename
        raise appeared from None
      os.replace(tmp, path)
    return
  os.replace(tmp, path)


def writable_dir(path):
  """Creates directory `path` (and parents) or raises a UserError naming it."""
  path = pathlib.Path(path)
  refuse_loop(path, "directory")
  try:
    path.mkdir(parents=True, exist_ok=True)
    probe = tempfile.NamedTemporaryFile(dir=path, prefix=".write-check.")
    probe.close()
  except OSError as e:
    raise UserError(f"{path}: cannot write there ({e.strerror or e})") from None
  return path


def refuse_existing(outputs, force):
  """The one rule for a verb's output files, checked before any work (check_output): one that
  exists (a link, even a dangling one, included) is refused unless `force`."""
  for path in filter(None, outputs):
    check_output(path, force)


def _first_foreign(top, root, ours):
  """The first file or link under entry `top` of `root` (itself, if it is not a directory),
  by its path relative to `root`, that is neither ours(relative path) nor a temporary of ours;
  None when there is none. Directories are not judged: only what they hold."""
  if top.is_symlink() or not top.is_dir():
    rel = top.relative_to(root)
    return None if ours(rel) or is_temporary(top) else rel
  for here, dirs, names in os.walk(top):  # links to directories are listed, not followed
    dirs.sort()
    links = [d for d in dirs if os.path.islink(os.path.join(here, d))]
    for name in sorted(names + links):
      full = pathlib.Path(here) / name
      if not (ours(full.relative_to(root)) or is_temporary(full)):
        return full.relative_to(root)
  return None


def claim_dir(path, force, ours, verb, hint="pass --force to start over"):
  """Checks output directory `path` before anything is written there, and returns the entries
  that `force` is to remove. A file (or a path below one) is refused; a non-empty directory
  needs `force`; and `force` removes only what the verb wrote: `ours(relative path)` judges
  every file at every depth (a path relative to `path`), and one it does not claim, anywhere,
  refuses the directory whole, by name. Our temporaries (is_temporary) are returned to be
  removed either way."""
  path = pathlib.Path(path)
  refuse_loop(path, "directory")
  blocker = next((p for p in (path, *path.parents) if p.exists() or p.is_symlink()), None)
  if blocker is not None and not blocker.is_dir():
    where = "is a file" if blocker == path else f"lies below {blocker}, a file"
    raise UserError(f"{path}: {where}, not a directory; choose another directory")
  if not path.is_dir():
    return []
  entries = sorted(p for p in path.iterdir() if p.name != LOCK)
  # A temporary of ours is no one's content: removed (once the lock is held), never refused.
  if [p for p in entries if not is_temporary(p)] and not force:
    raise UserError(f"{path}: not empty; {hint}")
  for entry in entries:
    foreign = _first_foreign(entry, path, ours)
    if foreign is not None:
      raise UserError(f"{path}: holds {foreign}, which {verb} did not write; --force removes only "
                      f"what {verb} wrote, so move it away or choose another directory")
  return entries


def temporaries(directory):
  """The temporaries of ours in `directory` (is_temporary), which a kill -9 left: remove() them
  once the directory's lock is held."""
  directory = pathlib.Path(directory)
  return sorted(p for p in directory.iterdir() if is_temporary(p)) if directory.is_dir() else []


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
    try:
      handle = open(path, "a+")
    except OSError as e:
      raise cannot_write(path, e) from None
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
  try:  # who holds it, for the refusal above (unbuffered: a full disk leaves it empty, no matter)
    os.ftruncate(handle.fileno(), 0)
    os.write(handle.fileno(), f"process {os.getpid()} on {socket.gethostname()}\n".encode())
  except OSError:
    pass
  try:
    yield directory
  finally:
    os.unlink(path)  # before the unlock, so no one locks a file that is going away
    handle.close()


def write_text(path, text):
  """Atomic: a process killed mid-write leaves the old file or none, never half of one."""
  with atomic_path(path, force=True) as tmp:
    tmp.write_text(text)


def append_text(path, text):
  """Appends `text` to `path` (a log); a failure (a full disk) is a WriteError naming it."""
  try:
    with open(path, "a") as f:
      f.write(text)
  except OSError as e:
    raise cannot_write(path, e) from None


def file_digests(directory):
  """{relative path: sha256} of every file under `directory`: what a checkpoint's integrity
  check compares (a run's, core/checkpoint.py; a policy's, policies/checkpoint.py)."""
  directory = pathlib.Path(directory)
  return {str(f.relative_to(directory)): hashlib.sha256(f.read_bytes()).hexdigest()
          for f in sorted(p for p in directory.rglob("*") if p.is_file())}
