"""Writes that leave either the complete new output or the previous one, never half of either.

Every output file of a run (reports, manifests, metrics, cache entries, the exported extractor) is
written to a temporary sibling and renamed over its final name (`os.replace`, atomic on POSIX), and
output folders are staged the same way (`staged_folder`). When a write fails, for lack of space for
instance, the temporary file or folder is removed, the previous complete version (if any) stays in
place, and the error is a `WriteError` naming what could not be written.

Temporary names carry the writer's process id (`.NAME.<pid>.<random>.tmp`), so that leftovers of a
process killed mid-write (kill -9 runs no clean-up) are recognised and removed by the next write of
the same output, and never mistaken for a live writer's file.
"""

from __future__ import annotations

import contextlib
import errno as errno_lib
import hashlib
import os
import pathlib
import re
import shutil
import tempfile
from collections.abc import Iterator


class WriteError(OSError):
    """An output could not be written; nothing half-written was left, the previous version is kept."""

    def __init__(self, path: str | pathlib.Path, cause: BaseException, kept_previous: bool,
                 detail: str = "", kept: str | None = None):
        code = getattr(cause, "errno", None)
        # The cause's own message first (it may carry a hint), else the errno's text, else the exception.
        reason = getattr(cause, "strerror", None) or (os.strerror(code) if code else "") or str(cause) \
            or type(cause).__name__
        super().__init__(code, reason)
        self.path = pathlib.Path(path)
        self.kept_previous = kept_previous
        self.detail = detail
        self.kept = kept

    def __str__(self) -> str:
        kept = self.kept or ("the previous version is kept" if self.kept_previous
                             else "nothing was left in its place")
        detail = f", while writing {self.detail}" if self.detail else ""
        return f"{self.path}: could not be written ({self.strerror}{detail}); {kept}"


# errno values of a write that failed for want of space or of a writable, working disk.
WRITE_ERRNOS = frozenset({errno_lib.ENOSPC, errno_lib.EDQUOT, errno_lib.EFBIG, errno_lib.EIO, errno_lib.EROFS})


def is_write_failure(error: BaseException) -> bool:
    """True for an OSError raised because the data could not be stored (full disk, quota, I/O error)."""
    return isinstance(error, OSError) and getattr(error, "errno", None) in WRITE_ERRNOS


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove(path: pathlib.Path) -> None:
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    except FileNotFoundError:
        pass


def remove_stale_temporaries_in(folder: str | pathlib.Path, name: str | None = None) -> list[pathlib.Path]:
    """Removes the temporaries in `folder` left by writers that are no longer running: those of every
    output (temporary files), or with `name` those of the output NAME (its temporary files and folders).

    Returns the removed paths. Temporaries of live processes (this one included) are kept.
    """
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        return []
    if name is None:
        pattern = re.compile(r"^\..+\.(\d+)\.[a-z0-9_]{8}\.tmp")
    else:
        pattern = re.compile(rf"^\.{re.escape(name)}\.(\d+)\.[a-z0-9_]{{8}}(\.tmp.*)?$")  # tempfile's names
    removed = []
    for candidate in folder.iterdir():
        match = pattern.match(candidate.name)
        if match and not _pid_alive(int(match.group(1))):
            _remove(candidate)
            removed.append(candidate)
    return removed


def remove_stale_temporaries(path: str | pathlib.Path) -> list[pathlib.Path]:
    """Removes the temporary siblings of `path` left by writers that are no longer running.

    Returns the removed paths. Temporaries of live processes (this one included) are kept.
    """
    path = pathlib.Path(path)
    return remove_stale_temporaries_in(path.parent, path.name)


def temporary_name(path: pathlib.Path) -> str:
    """Prefix for a temporary sibling of `path` owned by this process."""
    return f".{path.name}.{os.getpid()}."


@contextlib.contextmanager
def atomic_path(path: str | pathlib.Path, suffix: str = "", clean: bool = True) -> Iterator[pathlib.Path]:
    """A temporary file path next to `path`, renamed onto `path` when the block succeeds.

    The caller writes the temporary file (any writer: numpy, OpenCV, open()). On any error the
    temporary file is removed and `path` keeps its previous content; an `OSError` from a failed
    write becomes a `WriteError` naming `path`. `suffix` ends the temporary name (np.savez needs
    '.npz'). `clean` first removes `path`'s temporaries left by killed writers (it lists the folder:
    cache folders with many entries call `remove_stale_temporaries_in` once instead).

        with atomic_path(out / "frames.npz", suffix=".npz") as tmp:
            np.savez(tmp, **arrays)
    """
    path = pathlib.Path(path)
    existed = path.exists()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if clean:
            remove_stale_temporaries(path)
        fd, name = tempfile.mkstemp(prefix=temporary_name(path), suffix=f".tmp{suffix}", dir=path.parent)
        os.close(fd)
    except OSError as e:
        raise WriteError(path, e, existed) from e
    tmp = pathlib.Path(name)
    try:
        try:
            yield tmp
        except WriteError as e:  # the writer named the temporary file; the error names the output
            raise WriteError(path, e, existed, e.detail) from e
        except OSError as e:
            if not is_write_failure(e):
                raise
            raise WriteError(path, e, existed) from e
        try:
            os.replace(tmp, path)
        except OSError as e:
            raise WriteError(path, e, existed) from e
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def atomic_write_bytes(path: str | pathlib.Path, data: bytes) -> pathlib.Path:
    """Writes `data` to `path` through a temporary sibling and a rename."""
    path = pathlib.Path(path)
    with atomic_path(path) as tmp:
        write_bytes(tmp, data, name=path)
    return path


def atomic_write_text(path: str | pathlib.Path, text: str) -> pathlib.Path:
    """Writes UTF-8 `text` to `path` through a temporary sibling and a rename."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def write_bytes(path: str | pathlib.Path, data: bytes, name: str | pathlib.Path | None = None) -> None:
    """Writes a new file in one go; on failure the partial file is removed and `WriteError` names it.

    For files inside a folder that is itself staged (`staged_folder`), where the rename is the folder's.
    `name` is the path the error reports (default `path`).
    """
    path = pathlib.Path(path)
    try:
        with open(path, "wb") as f:
            f.write(data)
    except OSError as e:
        with contextlib.suppress(OSError):
            path.unlink()
        raise WriteError(name or path, e, False) from e


@contextlib.contextmanager
def naming(path: str | pathlib.Path) -> Iterator[None]:
    """Turns a failed write inside the block into a `WriteError` naming `path` (the partial file is
    removed): for writers that raise a bare OSError, such as numpy's savez. Inside a staged folder."""
    path = pathlib.Path(path)
    try:
        yield
    except WriteError:
        raise
    except OSError as e:
        if not is_write_failure(e):
            raise
        with contextlib.suppress(OSError):
            path.unlink()
        raise WriteError(path, e, False) from e


def write_text(path: str | pathlib.Path, text: str, name: str | pathlib.Path | None = None) -> None:
    """`write_bytes` of UTF-8 text."""
    write_bytes(path, text.encode("utf-8"), name)


def refuse_existing(out_dir: pathlib.Path, overwrite: bool,
                    hint: str = "pass --overwrite to replace it") -> None:
    """FileExistsError naming `out_dir` when it exists and `overwrite` is off."""
    if out_dir.exists() and not overwrite:
        raise FileExistsError(f"{out_dir}: already exists ({hint})")


def _recover_swap(out_dir: pathlib.Path) -> None:
    """Puts back an output a killed writer had moved aside (`.NAME.old-<pid>`) and not replaced."""
    pattern = re.compile(rf"^\.{re.escape(out_dir.name)}\.old-(\d+)$")
    if not out_dir.parent.is_dir():
        return
    for candidate in out_dir.parent.iterdir():
        match = pattern.match(candidate.name)
        if not match or _pid_alive(int(match.group(1))):
            continue
        if out_dir.exists():
            _remove(candidate)
        else:
            os.replace(candidate, out_dir)


@contextlib.contextmanager
def staged_folder(out_dir: str | pathlib.Path, overwrite: bool = False,
                  hint: str = "pass --overwrite to replace it") -> Iterator[pathlib.Path]:
    """A temporary sibling folder that replaces `out_dir` only when the block completes.

    Refuses an existing `out_dir` unless `overwrite` (checked on entry and again before the swap, since
    another writer may have created it meanwhile). On success the folder is renamed into place; an old
    `out_dir` is moved aside first and restored if the rename fails. On error the temporary folder is
    removed and any old `out_dir` is left as it was: no half-written output is ever left at `out_dir`.
    An `OSError` inside the block (a full disk) becomes a `WriteError` naming `out_dir` and the file
    being written when the writer says which. Leftovers of writers killed mid-way are cleaned up (or,
    for an old output moved aside just before a kill, put back) on entry.

        with staged_folder(out, overwrite) as tmp:
            (tmp / "report.json").write_text(...)
    """
    out_dir = pathlib.Path(out_dir)
    _recover_swap(out_dir)
    refuse_existing(out_dir, overwrite, hint)
    existed = out_dir.exists()
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(out_dir)
        tmp = pathlib.Path(tempfile.mkdtemp(prefix=temporary_name(out_dir), dir=out_dir.parent))
    except OSError as e:
        raise WriteError(out_dir, e, existed) from e
    try:
        try:
            yield tmp
        except WriteError as e:
            detail = e.detail
            with contextlib.suppress(ValueError):
                detail = str(pathlib.Path(e.path).relative_to(tmp))
            raise WriteError(out_dir, e, existed, detail or e.detail) from e
        except OSError as e:
            if not is_write_failure(e):
                raise
            detail = ""
            if getattr(e, "filename", None):
                with contextlib.suppress(ValueError):
                    detail = str(pathlib.Path(e.filename).relative_to(tmp))
            raise WriteError(out_dir, e, existed, detail) from e
        refuse_existing(out_dir, overwrite, hint)
        try:
            if out_dir.exists():
                old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
                _remove(old)
                os.replace(out_dir, old)
                try:
                    os.replace(tmp, out_dir)
                except OSError:
                    os.replace(old, out_dir)
                    raise
                shutil.rmtree(old)
            else:
                os.replace(tmp, out_dir)
        except OSError as e:
            raise WriteError(out_dir, e, existed) from e
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def file_record(path: str | pathlib.Path) -> dict:
    """{'size': bytes, 'blake2b': 128-bit hex digest} of a file, read in 1 MiB blocks: what the
    checkpoints' CHECKSUMS.json and an exported extractor's JSON record to tell a complete output from
    a cut or changed one."""
    path = pathlib.Path(path)
    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return {"size": path.stat().st_size, "blake2b": digest.hexdigest()}
