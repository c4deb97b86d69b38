"""Labels carried through the scan to the points the alignment does not reach.

The segmentation labels the mesh A_k and hands each scan point the label of its nearest vertex.
Cloth that stands far off A_k (a skirt between the legs, which the single mesh's two legs do
not span) has no vertex near it, and its points would stay unlabelled. They are connected to
the labelled cloth through the scan itself: the points of one surface lie a sampling step apart.
:func:`grow_labels` carries labels along that connection, breadth first; an isolated outlier,
farther than the radius from every labelled point, stays unlabelled.
"""

from __future__ import annotations

import numpy as np
from pykdtree.kdtree import KDTree


def point_spacing(points: np.ndarray, sample: int = 5000, seed: int = 0) -> float:
    """The scan's sampling step: the median distance (m) from a point to its nearest other
    point, over at most ``sample`` points of ``points`` (N, 3)."""
    query = np.ascontiguousarray(points, dtype=np.float32)
    pick = np.random.default_rng(seed).choice(len(query), min(sample, len(query)), replace=False)
    dist, _ = KDTree(query).query(query[pick], k=2)
    return float(np.median(dist[:, 1]))


def grow_labels(points: np.ndarray, labels: np.ndarray, radius: float) -> np.ndarray:
    """Each unlabelled point (label -1) within ``radius`` (m) of a labelled one takes the label
    of the nearest; repeated from the newly labelled points until none is added.

    Args:
        points: (N, 3) scan points, metres; labels: (N,) int, -1 unlabelled.
    Returns:
        (N,) the labels, grown; a copy.
    """
    out = labels.copy()
    source = np.flatnonzero(out >= 0)
    todo = np.flatnonzero(out < 0)
    query = np.ascontiguousarray(points, dtype=np.float32)
    while len(todo) and len(source):
        # the points labelled in the round before are the only new sources: every remaining
        # point was farther than the radius from the older ones
        tree = KDTree(query[source])
        dist, nearest = tree.query(query[todo], k=1, distance_upper_bound=radius)
        hit = np.isfinite(dist)
        if not hit.any():
            break
        out[todo[hit]] = out[source[nearest[hit].astype(np.int64)]]
        source, todo = todo[hit], todo[~hit]
    return out


__all__ = ["grow_labels", "point_spacing"]
