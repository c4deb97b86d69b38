"""Where a frame's seconds go: optimisation, correspondence queries, reading, writing, the rest.

Every stage's frame loop (:func:`clothcap_torch.stages.runner.drive_frames`) starts a
:class:`FrameClock` per frame; the code that does each kind of work says so with
:func:`timed` (the optimiser's LBFGS steps and the MRF's graph cuts, the BVH and
nearest-vertex queries and a round's correspondence update, the reads of earlier stages'
outputs and the wait for the scan, every atomic write). Time is counted once, in the
innermost category open: a BVH query inside a round's correspondence update is a
correspondence query, a write inside nothing else is writing. What no category claims is
``other`` (per-frame set-up, metrics, hem tests), so the parts add up to the frame's seconds.
Outside a frame clock :func:`timed` costs two clock reads and records nothing."""

from __future__ import annotations

import contextlib
import time
from typing import Iterator

#: The categories :func:`timed` accepts; a frame's split adds ``other``.
CATEGORIES: tuple[str, ...] = ("optimisation", "correspondences", "reading", "writing")


class FrameClock:
    """Exclusive seconds per category of one frame (innermost category wins)."""

    def __init__(self) -> None:
        self.totals = dict.fromkeys(CATEGORIES, 0.0)
        self._open: list[list[float]] = []   # per open block: [start, seconds of inner blocks]

    def add(self, category: str, seconds: float) -> None:
        """Count ``seconds`` spent elsewhere (a worker's wait) as ``category``."""
        self.totals[category] += seconds

    def split(self, seconds: float) -> dict[str, float]:
        """The frame's ``seconds`` by category, ``other`` what none claimed (>= 0)."""
        parts = {k: round(v, 4) for k, v in self.totals.items()}
        parts["other"] = round(max(0.0, seconds - sum(self.totals.values())), 4)
        return parts


_current: FrameClock | None = None


@contextlib.contextmanager
def frame_clock() -> Iterator[FrameClock]:
    """Count the :func:`timed` blocks of the enclosed frame into a fresh clock."""
    global _current
    outer, _current = _current, FrameClock()
    try:
        yield _current
    finally:
        _current = outer


@contextlib.contextmanager
def timed(category: str) -> Iterator[None]:
    """Count the enclosed block as ``category`` (one of :data:`CATEGORIES`), less the blocks
    of other categories nested in it."""
    if category not in CATEGORIES:
        raise ValueError(f"timing category {category!r}; expected one of {CATEGORIES}")
    clock = _current
    if clock is None:
        yield
        return
    block = [time.perf_counter(), 0.0]
    clock._open.append(block)
    try:
        yield
    finally:
        clock._open.pop()
        spent = time.perf_counter() - block[0]
        clock.totals[category] += spent - block[1]
        if clock._open:
            clock._open[-1][1] += spent


__all__ = ["CATEGORIES", "FrameClock", "frame_clock", "timed"]
