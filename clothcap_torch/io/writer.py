"""Atomic output files: a file appears complete under its final name, or not at all.

Each writer writes to a temporary file in the destination folder and renames it into place
(``os.replace`` is atomic on POSIX file systems), so a killed job never leaves a half-written file
that a rerun would mistake for a finished one, and an earlier complete file is never clobbered by
a failed write.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import trimesh

from ..errors import ClothCapError


class OutputError(ClothCapError, OSError):
    """An output could not be written (read-only folder, disk full, ...)."""


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it to ``path``.

    On any exception the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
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
