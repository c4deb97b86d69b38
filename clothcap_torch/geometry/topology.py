"""Mesh topology helpers, built once per template (numpy)."""

from __future__ import annotations

import numpy as np


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """``(F, 3)`` triangles -> ``(E, 2)`` int64 undirected edges, each once, ``a < b``, sorted."""
    faces = np.asarray(faces, dtype=np.int64)
    pairs = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(pairs, axis=1), axis=0)


def surface_face_mask(faces: np.ndarray, interior_mask: np.ndarray | None) -> np.ndarray:
    """``(F,)`` bool: faces a scanner can see, i.e. not entirely made of interior vertices
    (mouth, eye sockets; ``interior_mask (V,)``, None for a model without any)."""
    if interior_mask is None:
        return np.ones(len(faces), dtype=bool)
    return ~np.asarray(interior_mask)[faces].all(axis=1)
