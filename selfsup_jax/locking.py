"""One run per work directory: an advisory lock file that a killed run cannot leave held.

    with WorkdirLock(workdir, "train"):
        ...

The lock is `flock` on WORKDIR/.lock (or, for an output folder that is created only at the end,
`.NAME.lock` beside it). The kernel releases it when the process ends, however it ends, so the file
a killed run leaves behind blocks nothing: the next run takes the lock and says so. The file holds
the holder's pid, host, start time and command, which a refused run reports; a run that ends
normally removes it (a taker checks that the file it locked is still the one at the path).

On a file system where `flock` does not work at all (ENOLCK on NFS without a lock service, ENOTSUP),
the run refuses to start with `LockUnavailable`, naming the lock file and asking for a work directory
on a local disk: running without the lock would let two runs write the same folder.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import pathlib
import socket
import sys
import time

LOCK_FILE = ".lock"


class WorkdirInUse(RuntimeError):
    """Another live process holds the work directory's lock."""


class LockUnavailable(OSError):
    """The lock file cannot be locked at all (not because another run holds it): e.g. `flock` is not
    supported (ENOTSUP) or the lock service is missing (ENOLCK), as on some network file systems."""

    def __str__(self) -> str:
        return self.strerror or super().__str__()


def lock_path_for(folder: str | pathlib.Path, inside: bool = True) -> pathlib.Path:
    """WORKDIR/.lock, or .NAME.lock next to a folder that does not exist until its writer finishes."""
    folder = pathlib.Path(folder)
    return folder / LOCK_FILE if inside else folder.with_name(f".{folder.name}.lock")


def _describe(holder: dict) -> str:
    if not holder:
        return "another process"
    parts = [f"pid {holder.get('pid', '?')}"]
    if holder.get("host") and holder.get("host") != socket.gethostname():
        parts.append(f"on {holder['host']}")
    if holder.get("started"):
        parts.append(f"since {holder['started']}")
    if holder.get("what"):
        parts.append(f"running {holder['what']}")
    if holder.get("command"):
        parts.append(f"command: {holder['command']}")
    return ", ".join(parts)


def _read_holder(fd: int) -> dict:
    try:
        data = os.pread(fd, 65536, 0)
        holder = json.loads(data.decode("utf-8")) if data.strip() else {}
        return holder if isinstance(holder, dict) else {}
    except (OSError, ValueError):
        return {}


class WorkdirLock:
    """Exclusive lock of a work directory for the duration of a `with` block (or acquire/release).

    Args:
      folder: the work directory (created if `inside` and missing).
      what: what the holder runs ('train', 'build_pairs', 'run'), shown to a refused run.
      inside: the lock file is FOLDER/.lock; else .NAME.lock beside FOLDER.
    """

    def __init__(self, folder: str | pathlib.Path, what: str = "", inside: bool = True):
        self.folder = pathlib.Path(folder)
        self.path = lock_path_for(self.folder, inside)
        self.what = what
        self._fd: int | None = None
        self.previous_holder: dict = {}

    def acquire(self) -> "WorkdirLock":
        if self._fd is not None:
            raise RuntimeError(f"{self.path}: already held by this lock object")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                holder = _read_holder(fd)
                os.close(fd)
                if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise WorkdirInUse(
                        f"{self.folder}: in use by another run ({_describe(holder)}); wait for it to finish "
                        f"or use another work directory (lock file {self.path})") from None
                raise LockUnavailable(
                    e.errno, f"{self.path}: cannot be locked ({e.strerror or e}); the file system of "
                             f"{self.folder} does not support the file locks that keep two runs apart (a "
                             f"network file system?): use a work directory on a local disk") from e
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # the holder removed the file between our open and flock: take the new one
        self.previous_holder = _read_holder(fd)
        if self.previous_holder:
            # A run that ended normally removes the file; content means it was killed (or crashed hard).
            print(f"{self.folder}: taking over the lock left by an earlier run that is no longer running "
                  f"({_describe(self.previous_holder)})", file=sys.stderr, flush=True)
        record = {"pid": os.getpid(), "host": socket.gethostname(),
                  "started": time.strftime("%Y-%m-%d %H:%M:%S"), "what": self.what,
                  "command": " ".join(sys.argv)[:500]}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(record) + "\n").encode("utf-8"), 0)
        except OSError:
            pass  # the lock holds without its description (e.g. a full disk)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            os.unlink(self.path)  # while still holding the lock (see acquire)
        except OSError:
            try:
                os.ftruncate(fd, 0)  # at least no stale description
            except OSError:
                pass
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> "WorkdirLock":
        return self.acquire()

    def __exit__(self, exc_type, exc, tb) -> None:
        self.release()
