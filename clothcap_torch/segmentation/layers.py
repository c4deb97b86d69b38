"""The layering of the garments read into the labels: what lies under a cloth garment cannot
be seen through a closed region of it (not in the paper).

The MRF (Eq. 11) knows nothing of layers: its labels are the cheapest by colour, prior and
Potts. Where a garment worn over another carries a patch of a colour like the inner one's (a
grey print on a coat's back over a shirt of a greyish shade), the patch comes out as the inner
garment, an island inside the outer one. That cannot be: the inner cloth lies beneath, and is
seen only through the outer one's openings: where it borders another class (the neck's skin
above a shirt's front), or recessed inside a hole of the outer garment (a coat's opening,
closed around the neck and over the hips, encloses the shirt's front; the shirt lies beneath
the coat's edge, :func:`recessed`). :func:`enclosed_pieces` gives every other island, flush
with the garment around it, to that garment, where it is likely (a shoe's piece beyond a
trouser leg's hem is enclosed by the trousers on a closed body mesh, but lies past their end,
not inside them).

Skin can show inside one garment (a keyhole neckline, a cut-out, a torn knee), so a piece of
skin is given to the garment around it only where that garment is worn over another one that is
likely there (the skin would have to show through two layers: a patch on a coat's back over a
shirt). A piece enclosed by hair is never given to it: skin and cloth show between strands.

Flush or beneath is told by the points' offsets from the inner body (the geometric evidence,
``segment.w_geometry``); without an inner body nothing is relabelled.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

if TYPE_CHECKING:
    from ..config.garments import GarmentConfig

#: garment types that are not a closed sheet of cloth: what lies beneath shows through them
SEE_THROUGH_TYPES = ("hair",)


def layers_under(garments: "GarmentConfig") -> tuple[tuple[int, ...], ...]:
    """Per label (skin first), the labels of the cloth garments worn under it: those before it
    in the configuration (innermost first). Hair (:data:`SEE_THROUGH_TYPES`) is no layer:
    nothing is under it, and it is under nothing; skin's entry is empty."""
    entries = garments.garments
    sheets = [i + 1 for i, e in enumerate(entries) if e.type not in SEE_THROUGH_TYPES]
    return ((),) + tuple(tuple(i for i in sheets if i < j + 1) if j + 1 in sheets else ()
                         for j in range(len(entries)))


def recessed(measured: Any, vertex: np.ndarray, attached: np.ndarray, piece: np.ndarray,
             around: np.ndarray, step: float) -> bool:
    """Whether a piece lies beneath the cloth around it, so is seen through a hole in it.

    Args:
        measured: the frame's offsets from the inner body (``rows (M,)`` into the scan,
            ``values (M,)`` signed, m; stages/segment/evidence.py).
        vertex, attached: ``(N,)`` each scan point's nearest vertex, and whether it is near.
        piece, around: vertex ids of the piece and of its neighbours.
        step: the least offset step (m) between them that counts (``segment.boundary_step``).
    Returns:
        True where the piece's median offset is below its neighbours' by more than ``step``,
        or where either has no measured point (it cannot be told: the piece is kept).
    """
    keep = attached[measured.rows]
    values, on = measured.values[keep], vertex[measured.rows][keep]
    inner, outer = values[np.isin(on, piece)], values[np.isin(on, around)]
    if not len(inner) or not len(outer):
        return True
    return bool(np.median(inner) < np.median(outer) - step)


def enclosed_pieces(labels: np.ndarray, edges: np.ndarray, under: tuple[tuple[int, ...], ...],
                    likely: np.ndarray, seen_through: Callable[[np.ndarray, np.ndarray], bool]
                    ) -> np.ndarray:
    """Labels with every piece that cannot be seen where it lies given to the garment around it.

    Args:
        labels: ``(V,)`` int64 vertex labels.
        edges: ``(E, 2)`` int64 undirected mesh edges.
        under: per label, the labels worn under it (:func:`layers_under`).
        likely: ``(V, C)`` bool, the garment prior's "likely" level of each class per vertex.
        seen_through: whether a piece (its vertex ids) is seen through a hole of the garment
            around it (its neighbours' vertex ids): :func:`recessed` on the frame's offsets.
    Returns:
        ``(V,)`` int64 labels: a connected piece of label c whose neighbouring vertices all carry
        one label j, likely on at least half of the piece's vertices (inside j, not past an end
        of it), j covering c (c in ``under[j]``; for skin, j covers a garment likely on at
        least half of them), and not seen through j, takes label j; every other vertex keeps
        its own.
    """
    out = labels.copy()
    a, b = edges[:, 0], edges[:, 1]
    n = len(labels)
    for c in range(likely.shape[1]):
        mine = labels == c
        if not any(c in over or (c == 0 and over) for over in under) or not mine.any():
            continue
        inside = mine[a] & mine[b]
        graph = sp.coo_matrix((np.ones(int(inside.sum())), (a[inside], b[inside])), shape=(n, n))
        _, piece = connected_components(graph, directed=False)
        cross = mine[a] != mine[b]
        own = np.where(mine[a[cross]], a[cross], b[cross])
        other = np.where(mine[a[cross]], b[cross], a[cross])
        pairs = np.unique(np.stack([piece[own], labels[other]], axis=1), axis=0)
        pieces, counts = np.unique(pairs[:, 0], return_counts=True)
        for p, j in pairs[np.isin(pairs[:, 0], pieces[counts == 1])].tolist():
            vertices = mine & (piece == p)
            if likely[vertices, j].mean() < 0.5:   # not inside j: past its end (a foot)
                continue
            if not (c in under[j] or (c == 0 and any(
                    likely[vertices, i].mean() >= 0.5 for i in under[j]))):
                continue
            if not seen_through(np.flatnonzero(vertices), np.unique(other[piece[own] == p])):
                out[vertices] = j
    return out
