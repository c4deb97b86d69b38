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


def why_no_samples(names: tuple[str, ...] | list[str], weight: np.ndarray, short: list[int],
                   min_samples: int) -> str:
    """Why classes ``short`` got no first-frame colour samples from the prior's votes
    (``weight (N, C)``: the points' vote weights; ``names`` the class names, skin first),
    naming the classes they compete with, so that the message points at the pair one of
    which the subject may not wear, not only at the one that lost; ``min_samples`` the fewest
    lone voters a class needs."""
    top = weight.max(axis=1)
    alone = ((weight == top[:, None]).sum(axis=1) == 1) & (top > 0)
    reasons = []
    for c in short:
        likely = weight[:, c] >= 1.0
        voters = int((alone & (weight.argmax(axis=1) == c)).sum())
        share = {names[d]: float((weight[likely, d] >= 1.0).mean())
                 for d in range(weight.shape[1]) if d != c and likely.any()}
        rivals = sorted((k for k, v in share.items() if v > 0.2), key=lambda k: -share[k])
        also = ", ".join(f"{k} on {100 * share[k]:.0f}%" for k in rivals)
        if voters < min_samples:
            reasons.append(f"{names[c]} is the only likely class nowhere (also likely where "
                           f"it is: {also or 'none'}): one of {[names[c]] + rivals[:1]} "
                           "may not be worn (or, worn under it and showing between, it "
                           "needs shared_parts: true)")
        else:
            reasons.append(f"the colours where {names[c]} alone is likely cluster with "
                           f"those of other classes ({also or 'none'} of its likely parts)")
    return "; ".join(reasons)
