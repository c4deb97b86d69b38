"""Garment boundaries: split the labelled mesh into pieces, find their boundary loops and name
them (paper 5.2, last paragraph; the rings are the boundaries of the multi-cloth stage, 5.3).

A garment's piece is the set of faces whose three vertices carry its label. Its boundary is
the set of directed face edges whose twin is not in the piece, chained into closed loops. A loop
is named after the garment ring (``rings`` in the garment configuration) whose body parts hold
the largest share of the vertices near the loop and whose expected place in the rest pose lies
nearest; one loop per ring, assigned jointly (Hungarian), so two loops cannot take the same
name. A garment with as many loops as rings has all of them named (they are its openings).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linear_sum_assignment

from ..body.parts import PART_INDEX

if TYPE_CHECKING:
    from ..config.garments import GarmentConfig


def vertex_adjacency(edges: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """``(E, 2)`` undirected edges -> symmetric ``(V, V)`` 0/1 adjacency."""
    ones = np.ones(len(edges))
    a = sp.coo_matrix((ones, (edges[:, 0], edges[:, 1])), shape=(num_vertices, num_vertices))
    return ((a + a.T) > 0).astype(np.float64).tocsr()


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """The closed boundary loops of a consistently oriented triangle set.

    Args:
        faces: ``(F, 3)`` vertex ids of the piece.
    Returns:
        loops as ``(n,)`` int64 vertex ids in walking order (first vertex not repeated),
        longest first. A vertex where two loops touch is walked once per loop.
    """
    if len(faces) == 0:
        return []
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = directed[:, 0].astype(np.int64) * (1 << 32) + directed[:, 1]
    twin = directed[:, 1].astype(np.int64) * (1 << 32) + directed[:, 0]
    boundary = directed[~np.isin(key, twin)]
    successors: dict[int, list[int]] = {}
    for a, b in boundary.tolist():
        successors.setdefault(a, []).append(b)
    loops = []
    while successors:
        start = next(iter(successors))
        loop = [start]
        current = start
        while True:
            nxt = successors[current].pop()
            if not successors[current]:
                del successors[current]
            if nxt == start:
                break
            loop.append(nxt)
            current = nxt
            if current not in successors:  # open chain (non-manifold piece): stop here
                break
        loops.append(np.array(loop, dtype=np.int64))
    return sorted(loops, key=len, reverse=True)


@dataclass
class GarmentRings:
    """The named boundary loops of one garment in one frame."""

    named: dict[str, np.ndarray] = field(default_factory=dict)   # ring -> ordered vertex ids
    unnamed: list[np.ndarray] = field(default_factory=list)      # loops no ring fits
    scores: dict[str, float] = field(default_factory=dict)       # ring -> share of its parts


def ring_band(loop: np.ndarray, adjacency: sp.csr_matrix, hops: int) -> np.ndarray:
    """Vertex ids within ``hops`` mesh edges of the loop."""
    mask = np.zeros(adjacency.shape[0], dtype=bool)
    mask[loop] = True
    for _ in range(hops):
        mask = mask | (adjacency @ mask.astype(np.float64) > 0)
    return np.flatnonzero(mask)


def ring_anchor(parts: tuple[str, ...], part_labels: np.ndarray, adjacency: sp.csr_matrix,
                rest: np.ndarray) -> np.ndarray:
    """``(3,)`` where a ring that crosses ``parts`` is expected in the rest pose: the centroid of
    the vertices of those parts that border another of them (a sleeve's elbow, a neck's two
    ends), or of the parts' vertices where they do not touch; NaN where the mesh has none."""
    ids = [PART_INDEX[p] for p in parts]
    inside = np.isin(part_labels, ids)
    junction = np.zeros(len(part_labels), dtype=bool)
    for i in ids:
        own = (part_labels == i).astype(np.float64)
        other = (inside & (part_labels != i)).astype(np.float64)
        junction |= (own > 0) & (adjacency @ other > 0)
    chosen = junction if junction.any() else inside
    if not chosen.any():
        return np.full(3, np.nan)
    return np.asarray(rest, np.float64)[chosen].mean(0)


def name_rings(loops: list[np.ndarray], rings: tuple[tuple[str, tuple[str, ...]], ...],
               part_labels: np.ndarray, adjacency: sp.csr_matrix, band_hops: int,
               min_vertices: int, min_share: float, rest: np.ndarray | None = None
               ) -> GarmentRings:
    """Give the garment's rings to its boundary loops.

    Args:
        loops: the garment piece's boundary loops.
        rings: (ring name, body parts it crosses) from the garment configuration.
        part_labels: ``(V,)`` part index per vertex.
        band_hops: the neighbourhood of a loop whose parts vote.
        min_vertices: shorter loops (holes, islands) are never named.
        min_share: a loop takes a name only if at least this share of its band lies in the
            ring's parts.
        rest: ``(V, 3)`` the body model's rest vertices (metres), or None: where given, a loop
            is also scored by how far (m) its rest-pose centroid lies from the ring's anchor
            (:func:`ring_anchor`), and a garment with exactly as many loops as rings has every
            loop named: they are its openings, even where a cut moved one off the parts the
            configuration lists (a crop top's hem on the torso, not the hips).

    Loops and rings are matched one to one for the largest total score (share, less the
    distance where ``rest`` is given); of loops with equal shares the longer wins.
    """
    out = GarmentRings()
    candidates = [loop for loop in loops if len(loop) >= min_vertices]
    out.unnamed = [loop for loop in loops if len(loop) < min_vertices]
    if not candidates:
        return out
    share = np.zeros((len(candidates), len(rings)))
    for i, loop in enumerate(candidates):
        parts = part_labels[ring_band(loop, adjacency, band_hops)]
        for j, (_, ring_parts) in enumerate(rings):
            share[i, j] = np.isin(parts, [PART_INDEX[p] for p in ring_parts]).mean()
    score = share.copy()
    openings = False
    if rest is not None:
        anchors = np.stack([ring_anchor(parts, part_labels, adjacency, rest)
                            for _, parts in rings])
        centres = np.stack([np.asarray(rest, np.float64)[loop].mean(0) for loop in candidates])
        distance = np.linalg.norm(centres[:, None] - anchors[None], axis=-1)
        score -= np.nan_to_num(distance)      # a ring whose parts the mesh lacks: no anchor
        openings = len(candidates) == len(rings)
    # equal shares (a hole in the torso and the neckline both lie in a t-shirt neck's parts)
    # go to the longer loop
    lengths = np.array([len(loop) for loop in candidates], dtype=np.float64)
    rows, cols = linear_sum_assignment(-(score + 1e-3 * (lengths / lengths.max())[:, None]))
    taken = set()
    for i, j in zip(rows, cols):
        if share[i, j] >= min_share or openings:
            out.named[rings[j][0]] = candidates[i]
            out.scores[rings[j][0]] = float(share[i, j])
            taken.add(i)
    out.unnamed += [loop for i, loop in enumerate(candidates) if i not in taken]
    return out


def vertex_rings(garments: "GarmentConfig", rings: list[GarmentRings], num_vertices: int
                 ) -> np.ndarray:
    """``(V,)`` the ring id (``garments.ring_table``) of each vertex on a named ring of
    ``rings`` (one per garment, in order), else -1."""
    out = np.full(num_vertices, -1, dtype=np.int64)
    for garment, found in zip(garments.garments, rings):
        for name, loop in found.named.items():
            out[loop] = garments.ring_table.index((garment.name, name))
    return out
