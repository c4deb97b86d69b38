"""Atomic output files: a file appears complete under its final name, or not at all.

Each writer writes to a temporary file in the destination folder and renames it into place
(``os.replace`` is atomic on POSIX file systems), so a killed job never leaves a half-written file
that a rerun would mistake for a finished one, and an earlier complete file is never clobbered by
a failed write.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import functools
import inspect
import json
import os
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar

import numpy as np
import trimesh

from ..errors import ClothCapError
from ..timing import timed


class OutputError(ClothCapError, OSError):
    """An output could not be written (read-only folder, disk full, ...)."""


class OutputLockedError(ClothCapError):
    """Another process is writing the same output folder."""


_UMASK = os.umask(0o022)   # read once (os.umask can only be read by setting it) ...
os.umask(_UMASK)           # ... and put back: outputs get the usual 0o666 & ~umask mode

LOCK_NAME = ".clothcap.lock"
_held: dict[Path, int] = {}   # lock files this process holds, with their nesting depth


@contextlib.contextmanager
def output_lock(out: str | os.PathLike) -> Iterator[Path]:
    """Hold the exclusive lock of output folder ``out`` (``OUT/.clothcap.lock``) for the block.

    A second process (another array task, a second ``clothcap run``) pointed at the same folder
    gets :class:`OutputLockedError` naming the holder instead of writing over its outputs. The
    lock is a POSIX record lock (``fcntl.lockf``, which also works on NFS): the kernel frees it
    when the holder exits, even by SIGKILL, so a killed run never leaves a stale lock, and the
    holder's frame-loading worker processes do not inherit it (an ``flock`` would outlive a
    killed run in its orphaned workers). Nested use in one process (the pipeline holding it
    while each stage takes it again) is allowed. The lock file is deleted when the outermost
    hold ends (a killed run leaves it behind, unlocked: the next run takes it). Taking the lock removes the temporary files
    (``.*.tmp``, see :func:`atomic_path`) that a writer killed mid-write left in the folder.
    """
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        path = (out / LOCK_NAME).resolve()
        if path in _held:
            _held[path] += 1
            fd = None
        else:
            fd = _take_lock(out, path)
    except OSError as exc:
        raise _output_error(out / LOCK_NAME, exc) from exc
    if fd is not None:
        for stale in out.rglob(".*.tmp"):    # temporaries of a writer killed mid-write
            stale.unlink(missing_ok=True)       # (the lock says no writer is at work now)
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                  "since": time.strftime("%Y-%m-%dT%H:%M:%S"),
                                  "command": " ".join(sys.argv)[:300]}).encode(), 0)
        _held[path] = 1
    try:
        yield path
    finally:
        _held[path] -= 1
        if _held[path] == 0:
            del _held[path]
            path.unlink(missing_ok=True)    # while still held: no lock file after a clean exit
            fcntl.lockf(fd, fcntl.LOCK_UN)
            os.close(fd)


def _take_lock(out: Path, path: Path) -> int:
    """Open and lock ``path``, the lock file of ``out``; its descriptor. A holder that ends
    deletes the file before it unlocks it, so a lock taken on a file that is no longer at
    ``path`` (opened just before that) is let go and taken again on the new file."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EACCES, errno.EAGAIN):
                os.close(fd)
                raise
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise OutputLockedError(f"{out} is being written by another process",
                                    got=f"the lock {path} held by {holder}",
                                    fix="wait for that run to end, or give this one another "
                                    "--out (array tasks each need their own output folder)"
                                    ) from None
        opened = os.fstat(fd)
        try:
            current = os.stat(path)
        except FileNotFoundError:
            current = None
        if current is not None and (current.st_ino, current.st_dev) == (opened.st_ino,
                                                                         opened.st_dev):
            return fd
        fcntl.lockf(fd, fcntl.LOCK_UN)
        os.close(fd)


F = TypeVar("F", bound=Callable[..., Any])


def locks_output(func: F) -> F:
    """Run ``func`` holding :func:`output_lock` of its ``out`` argument."""
    signature = inspect.signature(func)

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with output_lock(signature.bind(*args, **kwargs).arguments["out"]):
            return func(*args, **kwargs)
    return wrapper  # type: ignore[return-value]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it to ``path``.

    On any exception the temporary file is removed and ``path`` is left as it was.
    """
    with timed("writing"):
        yield from _atomic_path(Path(path))


def _atomic_path(path: Path) -> Iterator[Path]:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        os.chmod(tmp_name, 0o666 & ~_UMASK)   # mkstemp makes 0o600: others could not read
    except OSError as exc:
        raise _output_error(path, exc) from exc
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise _output_error(path, exc) from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _output_error(path: Path, exc: OSError) -> OutputError:
    reason = {errno.ENOSPC: "the disk is full", errno.EROFS: "the file system is read-only",
              errno.EACCES: "permission denied"}.get(exc.errno or 0, str(exc))
    return OutputError(f"cannot write {path}: {reason}", fix="choose a writable output folder "
                       "with free space (--out)")


def write_json(path: str | os.PathLike, obj: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def write_npz(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.savez(handle, **arrays)


def write_ply(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
              vertex_colors: np.ndarray | None = None) -> None:
    """Binary PLY of a triangle mesh, vertex order kept (metres)."""
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces),
                           vertex_colors=vertex_colors, process=False)
    with atomic_path(path) as tmp:
        tmp.write_bytes(mesh.export(file_type="ply", encoding="binary"))
