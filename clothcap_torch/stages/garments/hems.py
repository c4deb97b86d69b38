"""The scan's hem points of a garment (for the boundary term E_bound, paper Eq. 17).

A hem point of garment g is a point of g on an edge of g's point cloud (its neighbours'
centroid lies off to one side) with skin or an inner garment just past that edge: where an
outer garment begins instead, g is hidden, not ended. The point past the edge must be sure of
its label by colour (a patch of g's cloth given to the garment beneath has an edge too, and it
is no hem), and so must the hem point itself. And the edge must face out of the garment through
its nearest ring, within ``multi_cloth.hem_opening_cosine``: inside a loose sleeve the cameras
see the inner sheet, whose edge faces back into the sleeve."""

from __future__ import annotations

import numpy as np
from pykdtree.kdtree import KDTree
from ...config import MultiClothConfig


def cloth_labels(labels: np.ndarray, probabilities: np.ndarray | None,
                 config: MultiClothConfig) -> np.ndarray:
    """The labels the stage fits to (N,), from the segmentation's point labels (N,) and colour
    posteriors (N, C): a point whose colour gives its own label less than
    ``min_colour_agreement`` (arm skin under a loose sleeve, labelled as the sleeve by its
    nearest vertex, would pull the sleeve in and look like a hem) takes the label its colour
    gives at least ``relabel_confidence``, or none (-1). The same holds for points the
    segmentation left unlabelled, too far from the single mesh: the cloth of a skirt, which the
    single mesh cannot span."""
    if probabilities is None:
        return labels
    own = probabilities[np.arange(len(labels)), np.maximum(labels, 0)]
    agree = (labels >= 0) & (own >= config.min_colour_agreement)
    best = probabilities.argmax(1)
    sure = probabilities[np.arange(len(labels)), best] >= config.relabel_confidence
    return np.where(agree, labels, np.where(sure, best, -1))


def within_reach(points: np.ndarray, segmented: np.ndarray, relabelled: np.ndarray,
                 part_vertices: dict[int, np.ndarray], radius: float) -> np.ndarray:
    """``relabelled`` (N,) (:func:`cloth_labels` of the ``segmented`` labels (N,)) with every
    point that its colour moved to another class unlabelled (-1) where no vertex of that
    class's part (``part_vertices``: label -> (V_c, 3), this frame's start) lies within
    ``radius`` (m): no part there can fit it. A shirt's sleeve seen inside an open jacket's
    cuff, where only the shirt's front is tracked (the body carries its hidden part), would
    otherwise count 24 cm off against the shirt's fit."""
    out = relabelled.copy()
    moved = (relabelled >= 0) & (relabelled != segmented)
    for label, vertices in part_vertices.items():
        mine = np.flatnonzero(moved & (relabelled == label))
        if len(mine) == 0:
            continue
        if len(vertices) == 0:
            out[mine] = -1
            continue
        tree = KDTree(np.ascontiguousarray(vertices, dtype=np.float32))
        d, _ = tree.query(np.ascontiguousarray(points[mine], dtype=np.float32),
                          distance_upper_bound=radius)
        out[mine[~np.isfinite(d)]] = -1
    return out


def colour_sure(labels: np.ndarray, probabilities: np.ndarray | None,
                config: MultiClothConfig) -> np.ndarray | None:
    """(N,) bool: labelled points whose colour posterior of their label (N,) is at least
    ``hem_confidence``; None without posteriors."""
    if probabilities is None:
        return None
    own = probabilities[np.arange(len(labels)), np.maximum(labels, 0)]
    return (labels >= 0) & (own >= config.hem_confidence)


# ----- hem points of the scan --------------------------------------------------------------
def ring_openings(vertices: np.ndarray, rings: dict[str, np.ndarray]
                  ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per ring of a garment mesh (vertices (V, 3), rings name -> ordered vertex ids): its
    vertices (n, 3) and the unit direction out of the garment through it (from the centroid of
    the garment's vertices around the ring's centre to that centre)."""
    openings = []
    for ids in rings.values():
        ring = vertices[ids]
        centre = ring.mean(0)
        radius = np.linalg.norm(ring - centre, axis=1).mean()
        around = vertices[np.linalg.norm(vertices - centre, axis=1) < 1.5 * radius]
        out = centre - around.mean(0)
        openings.append((ring, out / max(np.linalg.norm(out), 1e-12)))
    return openings


def scan_boundary_points(points: np.ndarray, labels: np.ndarray, label: int,
                         config: MultiClothConfig, rings: np.ndarray | None = None,
                         band: float = 0.08, sure: np.ndarray | None = None,
                         openings: list[tuple[np.ndarray, np.ndarray]] | None = None
                         ) -> np.ndarray:
    """Indices of the scan points on a hem of class ``label`` (see the module docstring).

    Args:
        points: (N, 3) the scan, metres; labels: (N,) its segmentation (-1 unlabelled).
        rings: (M, 3) where the garment's rings are expected (the previous frame's), or None:
            then only points within ``band`` m of them are tested (the test's neighbourhoods
            reach ``boundary_radius`` further), which is what makes tracking frames cheap.
        sure: (N,) bool, the points whose colour is sure of their label (see
            :func:`colour_sure`), or None (all): only those are hem points, and only those
            count as skin or inner cloth past an edge.
        openings: the garment's rings near this frame with the direction out of the garment
            through each (:func:`ring_openings`), or None: an edge must face out of the
            garment through its nearest ring (cosine above ``hem_opening_cosine``). Inside a
            loose sleeve the cameras see the inner sheet, whose edge, where the arm hides it,
            faces back into the sleeve.
    """
    own = np.flatnonzero(labels == label)
    lower = np.flatnonzero((labels >= 0) & (labels < label) & (True if sure is None else sure))
    candidate = None
    if rings is not None and len(own) and len(lower):
        near = KDTree(np.ascontiguousarray(rings, dtype=np.float32))   # inf beyond the bound
        d_own, _ = near.query(np.ascontiguousarray(points[own], dtype=np.float32),
                              distance_upper_bound=band + config.boundary_radius)
        d_low, _ = near.query(np.ascontiguousarray(points[lower], dtype=np.float32),
                              distance_upper_bound=band + config.boundary_reach)
        keep = d_own < band + config.boundary_radius
        own, candidate = own[keep], d_own[keep] < band
        lower = lower[d_low < band + config.boundary_reach]
    k = config.boundary_neighbours
    if len(own) <= k or len(lower) == 0:
        return np.zeros(0, dtype=np.int64)
    p = np.ascontiguousarray(points[own], dtype=np.float32)
    tested = own if candidate is None else own[candidate]   # their neighbours: all of own
    q = p if candidate is None else p[candidate]
    beneath = np.ascontiguousarray(points[lower], dtype=np.float32)
    beneath_tree = KDTree(beneath)
    # only a point sure of its label (skin the segmentation gave to a sleeve has an edge too:
    # docs/decisions.md), with skin or an inner garment within reach (asked again below), can
    # be a hem point: the others' neighbourhoods are not looked at
    reach, _ = beneath_tree.query(np.ascontiguousarray(q), distance_upper_bound=config
                                  .boundary_reach)
    able = np.isfinite(reach) & (True if sure is None else sure[tested])
    tested, q = tested[able], np.ascontiguousarray(q[able])
    if not len(q):
        return np.zeros(0, dtype=np.int64)
    dist, idx = KDTree(p).query(q, k=k, distance_upper_bound=config.boundary_radius)
    valid = np.isfinite(dist)
    count = valid.sum(1)
    # pykdtree numbers a neighbour beyond the bound len(p): that row is zeros here
    padded = np.concatenate([p, np.zeros((1, 3), dtype=p.dtype)])
    centroid = padded[idx].sum(1) / np.maximum(count, 1)[:, None]
    offset = centroid - q
    size = np.linalg.norm(offset, axis=1)
    dist[~valid] = 0.0
    spread = dist.sum(1) / np.maximum(count - 1, 1)  # self at distance 0
    edge = (size > config.boundary_offset * spread) & (count >= k // 2)
    if not edge.any():
        return np.zeros(0, dtype=np.int64)
    candidates, outward = tested[edge], -offset[edge] / size[edge, None]
    if openings:
        near = np.stack([KDTree(np.ascontiguousarray(ring, dtype=np.float32)).query(
            np.ascontiguousarray(points[candidates], dtype=np.float32))[0]
            for ring, _ in openings])
        direction = np.stack([out for _, out in openings])[near.argmin(0)]
        facing = (outward * direction).sum(1) > config.hem_opening_cosine
        candidates, outward = candidates[facing], outward[facing]
        if not len(candidates):
            return np.zeros(0, dtype=np.int64)
    d_low, i_low = beneath_tree.query(np.ascontiguousarray(points[candidates],
                                                           dtype=np.float32),
                                      k=4, distance_upper_bound=config.boundary_reach)
    ok = np.isfinite(d_low)
    past = ((beneath[np.where(ok, i_low, 0)] - points[candidates][:, None])
            * outward[:, None]).sum(-1) > 0
    return candidates[(ok & past).any(1)]
