"""What one frame's scan says of its labels (stages/segment/segmenter.py): the offsets from the
inner body that were measured, and the evidence the MRF and the point labels are made from."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ...segmentation.appearance import row_max, row_sum


@dataclass
class Offsets:
    """The scan points whose offset from the inner body was measured: ``rows (M,)`` into the
    scan, ``values (M,)`` signed offsets (m, positive outside); ``more`` measures further rows
    alike (the same body and levelling); ``threshold`` (m) the offset between skin and cloth
    for this inner body (None: ``segment.offset_threshold``)."""

    rows: np.ndarray
    values: np.ndarray
    more: Callable[[np.ndarray], np.ndarray] | None = None
    threshold: float | None = None


@dataclass
class Evidence:
    """What a frame's scan says: the ``(N, C)`` colour posterior and, with geometry, the
    ``(N, C)`` offset costs of each point (0 where not measured), their ``(V, C)`` vertex
    unary and the ``(E,)`` Potts weights."""

    posterior: np.ndarray
    point_cost: np.ndarray | None = None
    vertex_cost: np.ndarray | None = None
    pair_weights: np.ndarray | None = None
    measure: Callable[[np.ndarray], np.ndarray] | None = None   # rows (M,) -> (M, C) costs
    measured: np.ndarray | None = None                          # (N,) bool

    def measure_rows(self, rows: np.ndarray) -> None:
        """Give the points ``rows`` their offset costs where not measured yet: a point whose
        label its own evidence chooses (at a boundary) must have all of it."""
        if self.measure is None:
            return
        todo = rows[~self.measured[rows]]
        if len(todo):
            self.point_cost[todo] = self.measure(todo)
            self.measured[todo] = True

    def scores(self) -> np.ndarray:
        """``(N, C)`` what each point's own evidence says of its class: the colour posterior
        times exp(-offset cost), renormalised."""
        if self.point_cost is None:
            return self.posterior
        return softmax_neg(self.point_cost - np.log(np.maximum(self.posterior, 1e-300)))


def softmax_neg(cost: np.ndarray) -> np.ndarray:
    """``(N, C)`` costs -> the softmax of their negatives, per row."""
    z = row_max(-cost) + cost       # -(cost - its row's least)
    p = np.exp(-z)
    return p / row_sum(p)
