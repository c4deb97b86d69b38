"""Cutting a garment out of the rest body: the part of the (subdivided) body surface where
every one of the garment's boundary functions is negative, cut at the zero crossings inside
the triangles (so the boundaries do not follow body edges), each cut vertex knowing which
function made it (that names the garment's rings)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass
class CutMesh:
    embedding: sp.csr_matrix      # (Vg, S): garment vertices from subdivided body vertices
    faces: np.ndarray             # (Fg, 3)
    active: np.ndarray            # (Vg,) index of the function that cut the vertex, -1 inside


def cut_surface(faces: np.ndarray, functions: np.ndarray) -> CutMesh:
    """The part of a mesh where ``max_c functions[c] < 0``, cut inside the triangles.

    Args:
        faces: (F, 3); functions: (C, S) per-vertex function values.
    """
    C, S = functions.shape
    value = functions.max(0)
    inside = value < 0
    rows, cols, vals = [], [], []
    vertex_of: dict[tuple[int, int], int] = {}
    active: list[int] = []

    def body_vertex(i: int) -> int:
        key = (i, i)
        if key not in vertex_of:
            vertex_of[key] = len(active)
            rows.append(len(active))
            cols.append(i)
            vals.append(1.0)
            active.append(-1)
        return vertex_of[key]

    def cut_vertex(i: int, j: int) -> int:
        key = (min(i, j), max(i, j))
        if key not in vertex_of:
            a, b = key
            t = value[a] / (value[a] - value[b])
            new = len(active)
            vertex_of[key] = new
            rows.extend([new, new])
            cols.extend([a, b])
            vals.extend([1.0 - t, t])
            mix = (1.0 - t) * functions[:, a] + t * functions[:, b]
            active.append(int(np.argmax(mix)))
        return vertex_of[key]

    out_faces: list[tuple[int, int, int]] = []
    count = inside[faces].sum(1)
    for face, n_in in zip(faces, count):
        if n_in == 0:
            continue
        if n_in == 3:
            out_faces.append(tuple(body_vertex(int(i)) for i in face))
            continue
        # rotate so that the lone vertex (inside for n_in == 1, outside for 2) comes first
        flags = inside[face]
        lone = int(np.flatnonzero(flags if n_in == 1 else ~flags)[0])
        a, b, c = (int(face[(lone + k) % 3]) for k in range(3))
        if n_in == 1:
            out_faces.append((body_vertex(a), cut_vertex(a, b), cut_vertex(a, c)))
        else:  # b, c inside, a outside
            ab, ac = cut_vertex(a, b), cut_vertex(a, c)
            vb, vc = body_vertex(b), body_vertex(c)
            out_faces.append((ab, vb, vc))
            out_faces.append((ab, vc, ac))
    n = len(active)
    embedding = sp.csr_matrix((vals, (rows, cols)), shape=(n, S))
    return CutMesh(embedding, np.array(out_faces, dtype=np.int64).reshape(-1, 3),
                   np.array(active, dtype=np.int64))


def largest_component(cut: CutMesh, pieces: int = 1) -> CutMesh:
    """Keep the ``pieces`` connected components with the most faces (drops stray islands)."""
    n = cut.embedding.shape[0]
    f = cut.faces
    adj = sp.coo_matrix((np.ones(3 * len(f)), (f.reshape(-1), np.roll(f, 1, 1).reshape(-1))),
                        shape=(n, n))
    _, comp = sp.csgraph.connected_components(adj, directed=False)
    face_comp = comp[f[:, 0]]
    keep_comp = np.argsort(np.bincount(face_comp))[::-1][:pieces]
    faces = f[np.isin(face_comp, keep_comp)]
    used = np.unique(faces)
    remap = -np.ones(n, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return CutMesh(cut.embedding[used], remap[faces], cut.active[used])


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Ordered vertex loops of the boundary (edges used by one face), following face
    orientation."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(directed, 1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = directed[counts[inverse.reshape(-1)] == 1]
    nxt = {int(a): int(b) for a, b in boundary}
    loops, seen = [], set()
    for start in list(nxt):
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen and v in nxt:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        loops.append(np.array(loop, dtype=np.int64))
    return loops
