"""The garment prior of the MRF (paper 5.2, Eq. 13, Fig. 4).

The body model says where each garment can be: per semantic body part, the garment
configuration gives every class a level (likely, agnostic, unlikely). Through the model's
per-vertex part labels this becomes a per-vertex cost, added to the appearance unary.
"""

from __future__ import annotations

import numpy as np

from ..body.parts import PART_NAMES
from ..config import PRIOR_LEVELS, GarmentConfig


def prior_levels(garments: GarmentConfig, part_labels: np.ndarray) -> np.ndarray:
    """``(V,)`` part indices -> ``(V, C)`` int8 level per vertex and class (0 likely,
    1 agnostic, 2 unlikely), classes in label order (skin first)."""
    table = np.array([[PRIOR_LEVELS.index(prior.level(part)) for part in PART_NAMES]
                      for prior in garments.priors], dtype=np.int8)     # (C, parts)
    return table[:, part_labels].T.copy()


def prior_cost(levels: np.ndarray, costs: tuple[float, float, float]) -> np.ndarray:
    """Eq. 13: ``(V, C)`` levels -> ``(V, C)`` float64 cost, ``costs`` for (likely, agnostic,
    unlikely)."""
    return np.asarray(costs, dtype=np.float64)[levels]


def prior_vote_weight(levels: np.ndarray) -> np.ndarray:
    """``(V, C)`` levels -> weights for k-means voting: 1 likely, 0.1 agnostic, 0 unlikely."""
    return np.array([1.0, 0.1, 0.0])[levels]
