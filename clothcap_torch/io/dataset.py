"""A sequence as a torch Dataset, and a DataLoader that prefetches frames in worker processes.

Frames come one at a time, in manifest order (deterministic), while the current frame is being
optimised the workers read and convert the next ones.
"""

from __future__ import annotations

import functools
import os
import signal
import sys
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset

from ..errors import ClothCapError
from .sequence import Sequence, load_sequence


class ScanSequence(Dataset):
    """Frame ``i`` of a sequence as a dict of tensors (metres, +Y up).

    Keys: ``index``, ``frame_id``, ``time`` (s), ``points`` (N, 3) float32, and when present
    ``colors`` (N, 3) uint8, ``normals`` (N, 3) float32, ``faces`` (F, 3) int64, ``labels``
    (N,) int32; ``path`` (str). With ``keep_going``, a frame that cannot be read (a typed
    :class:`~clothcap_torch.errors.ClothCapError`: truncated file, NaN points, ...) comes as
    ``index``, ``frame_id``, ``time`` and ``error`` (the message) instead of raising, so that a
    run over many frames can record it as failed and go on.
    """

    def __init__(self, sequence: Sequence | str | os.PathLike, check: bool = True,
                 keep_going: bool = False) -> None:
        self.sequence = sequence if isinstance(sequence, Sequence) else load_sequence(sequence)
        self.check = check
        self.keep_going = keep_going

    def __len__(self) -> int:
        return len(self.sequence.frames)

    def __getitem__(self, index: int) -> dict[str, Any]:
        entry = self.sequence.frames[index]
        try:
            scan = self.sequence.read_frame(index, check=self.check)
        except ClothCapError as exc:
            if not self.keep_going:
                raise
            return {"index": index, "frame_id": entry.frame_id, "time": entry.time,
                    "error": str(exc)}
        item: dict[str, Any] = {"index": index, "frame_id": entry.frame_id, "time": entry.time,
                                "path": scan.path, "points": torch.from_numpy(scan.points)}
        for key in ("colors", "normals", "faces", "labels"):
            value = getattr(scan, key)
            if value is not None:
                item[key] = torch.from_numpy(value)
        return item


def _identity(item: dict[str, Any]) -> dict[str, Any]:
    return item


def _die_with_parent(parent: int, worker_id: int) -> None:
    """A worker's init: on Linux the kernel kills it the moment the process that started it
    dies, SIGKILL included (``PR_SET_PDEATHSIG``), instead of the seconds torch's watchdog
    takes to notice; a parent already gone ends it at once. The CLI's SIGINT/SIGTERM handlers
    (inherited through fork) go back to Python's own: torch's worker loop expects a
    KeyboardInterrupt, and only the parent reports a stop."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:
        os._exit(0)


def frame_loader(dataset: ScanSequence, workers: int = 2, prefetch: int = 2,
                 start: int = 0) -> DataLoader:
    """Frames from ``start`` on, in order, prefetched by ``workers`` processes (0: in the
    calling process), each holding up to ``prefetch`` frames ready."""
    indices = list(range(start, len(dataset)))
    kwargs: dict[str, Any] = {}
    if workers > 0:
        kwargs.update(prefetch_factor=prefetch, persistent_workers=False,
                      worker_init_fn=functools.partial(_die_with_parent, os.getpid()))
    return DataLoader(dataset, batch_size=None, shuffle=False, sampler=indices,
                      num_workers=workers, collate_fn=_identity, **kwargs)
