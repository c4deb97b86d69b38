"""UV layouts of garment meshes and per-vertex values baked into them (displacement maps).

A layout comes from xatlas (the UV unwrapper Blender and trimesh use): charts cut along seams,
so a mesh vertex on a seam has one atlas vertex per chart. Every atlas vertex's UV is snapped to
the centre of its texel: a map baked by linear interpolation over the UV triangles then holds
each vertex's value exactly at its texel centre, where bilinear filtering (as DCC tools sample)
returns it unchanged, so a write-read round trip is exact up to float32. No two mesh vertices
share a texel: one whose texel is taken moves to the nearest free one.

Image convention: row 0 is the top of the image, ``v = 1``; ``u`` runs along the columns.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ..errors import ClothCapError

@dataclass
class UVLayout:
    """``uv`` (A, 2) atlas vertex coordinates in [0, 1] (texel centres), ``vertex`` (A,) the
    mesh vertex of each atlas vertex, ``faces`` (F, 3) into the atlas vertices (the mesh's
    faces, same order) and the square map's ``resolution``."""

    uv: np.ndarray
    vertex: np.ndarray
    faces: np.ndarray
    resolution: int

    def texels(self) -> tuple[np.ndarray, np.ndarray]:
        """Row and column (A,) of every atlas vertex's texel."""
        col = np.floor(self.uv[:, 0] * self.resolution).astype(np.int64)
        row = self.resolution - 1 - np.floor(self.uv[:, 1] * self.resolution).astype(np.int64)
        return row, col

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"uv": self.uv.astype(np.float64), "vertex": self.vertex.astype(np.int64),
                "faces": self.faces.astype(np.int64), "resolution": np.int64(self.resolution)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "UVLayout":
        return cls(arrays["uv"], arrays["vertex"], arrays["faces"], int(arrays["resolution"]))


def snap(uv: np.ndarray, resolution: int) -> np.ndarray:
    """UVs (A, 2) moved to the centres of their texels."""
    index = np.clip(np.floor(uv * resolution), 0, resolution - 1)
    return (index + 0.5) / resolution


def uv_layout(vertices: np.ndarray, faces: np.ndarray, resolution: int = 1024) -> UVLayout:
    """An xatlas layout of a triangle mesh at ``resolution`` texels a side, every atlas vertex
    at a texel centre and no two mesh vertices in one texel: a vertex whose texel is taken
    (coincident vertices, as a cut template can have, get the same UV from xatlas) moves to the
    nearest free texel, which shifts its UV by a texel or two."""
    import xatlas

    vmapping, indices, uv = xatlas.parametrize(np.ascontiguousarray(vertices, np.float32),
                                               np.ascontiguousarray(faces, np.uint32))
    vmapping, indices = vmapping.astype(np.int64), indices.astype(np.int64)
    # xatlas keeps the face order; check it, the layout's faces must be the mesh's
    if not np.array_equal(vmapping[indices], np.asarray(faces, np.int64)):
        raise ClothCapError("xatlas reordered or dropped the mesh's faces",
                            expected=f"{len(faces)} faces in order", got=f"{len(indices)}",
                            fix="remove degenerate faces from the mesh")
    R = resolution
    cell = np.clip(np.floor(np.asarray(uv, np.float64) * R), 0, R - 1).astype(np.int64)
    owner: dict[tuple[int, int], int] = {}
    for a in range(len(cell)):
        key = (int(cell[a, 0]), int(cell[a, 1]))
        if owner.setdefault(key, int(vmapping[a])) == vmapping[a]:
            continue
        cell[a] = _free_texel(key, int(vmapping[a]), owner, R)
    return UVLayout((cell + 0.5) / R, vmapping, indices, R)


def _free_texel(key: tuple[int, int], vertex: int, owner: dict[tuple[int, int], int],
                resolution: int, reach: int = 16) -> tuple[int, int]:
    """The nearest texel to ``key`` that is free (or already ``vertex``'s), claimed for it."""
    for radius in range(1, reach + 1):
        for du in range(-radius, radius + 1):
            for dv in range(-radius, radius + 1):
                if max(abs(du), abs(dv)) != radius:
                    continue
                cand = (key[0] + du, key[1] + dv)
                if not (0 <= cand[0] < resolution and 0 <= cand[1] < resolution):
                    continue
                if owner.setdefault(cand, vertex) == vertex:
                    return cand
    raise ClothCapError(f"no free texel within {reach} of a crowded UV spot",
                        expected="a layout with room for every vertex",
                        fix="raise retarget.uv_resolution")


@dataclass
class Raster:
    """Which texels a layout covers and how: texel ``texel`` (T,) (row-major) holds
    ``sum_k weight[:, k] * value[corner[:, k]]`` of per-atlas-vertex values. Built once per
    layout (:func:`rasterize`), it bakes any per-vertex values in one gather."""

    resolution: int
    texel: np.ndarray
    corner: np.ndarray
    weight: np.ndarray

    @functools.cached_property
    def matrix(self):
        """The same as a sparse (T, A) matrix of atlas-vertex weights (scipy CSR, three per
        row; every atlas vertex has its own texel, so A columns): baking is one sparse
        product, 3-4x faster than gathering the corners, to the same bits."""
        import scipy.sparse

        rows = len(self.texel)
        return scipy.sparse.csr_matrix(
            (self.weight.reshape(-1), self.corner.reshape(-1), np.arange(0, 3 * rows + 1, 3)),
            shape=(rows, int(self.corner.max(initial=-1)) + 1))


def rasterize(layout: UVLayout, padding: int = 2) -> Raster:
    """The texels inside the layout's UV triangles (barycentric weights at texel centres),
    each vertex's own texel set to it alone (exact there), grown ``padding`` texels past the
    charts by copying the nearest covered texel (so filtering at a chart's edge does not mix in
    the background, which is 0)."""
    R = layout.resolution
    px = layout.uv * R - 0.5                                        # texel-centre units
    tri = px[layout.faces]                                          # (F, 3, 2)
    lo = np.clip(np.ceil(tri.min(1)), 0, R - 1).astype(np.int64)
    hi = np.clip(np.floor(tri.max(1)), 0, R - 1).astype(np.int64)
    w, h = np.maximum(hi - lo + 1, 0).T
    count = w * h
    keep = count > 0
    face = np.repeat(np.flatnonzero(keep), count[keep])
    start = np.repeat(np.cumsum(count[keep]) - count[keep], count[keep])
    local = np.arange(len(face)) - start
    cx = lo[face, 0] + local % w[face]
    cy = lo[face, 1] + local // w[face]
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    v0, v1 = b - a, c - a
    v2 = np.stack([cx, cy], 1) - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    ok = np.abs(den) > 1e-12
    den = np.where(ok, den, 1.0)
    l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    l0 = 1 - l1 - l2
    inside = ok & (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9)
    corner = np.full((R * R, 3), -1, np.int64)
    weight = np.zeros((R * R, 3))
    texel = (R - 1 - cy[inside]) * R + cx[inside]
    corner[texel] = layout.faces[face[inside]]
    weight[texel] = np.stack([l0, l1, l2], 1)[inside]
    row, col = layout.texels()
    own = row * R + col                                             # exact at the vertices
    corner[own] = np.arange(len(layout.uv))[:, None]
    weight[own] = (1.0, 0.0, 0.0)
    filled = (corner[:, 0] >= 0).reshape(R, R)
    source = np.where(filled.reshape(-1), np.arange(R * R), -1).reshape(R, R)
    for _ in range(padding):
        grown = source.copy()
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            src = np.roll(np.roll(source, dr, 0), dc, 1)
            take = (src >= 0) & (grown < 0)
            grown[take] = src[take]
        source = grown
    source = source.reshape(-1)
    covered = np.flatnonzero(source >= 0)
    return Raster(R, covered, corner[source[covered]], weight[source[covered]])


def bake(layout: UVLayout, values: np.ndarray, raster: Raster | None = None) -> np.ndarray:
    """(R, R, C) float32 map of per-mesh-vertex ``values`` (V, C): linear over each UV
    triangle, exact at the vertices' texels, padded past the charts (see :func:`rasterize`;
    pass its ``raster`` to bake many maps of one layout)."""
    raster = raster if raster is not None else rasterize(layout)
    R = layout.resolution
    vals = np.asarray(values, np.float64)[layout.vertex]           # per atlas vertex
    image = np.zeros((R * R, vals.shape[1]))
    image[raster.texel] = raster.matrix @ vals
    return image.reshape(R, R, -1).astype(np.float32)


def texel_positions(raster: Raster, layout: UVLayout, vertices: np.ndarray) -> np.ndarray:
    """(T, 3) the surface point of every covered texel of ``raster`` on the mesh ``vertices``
    (V, 3) (barycentric over its UV triangle; the padding's copied from its chart's edge)."""
    corners = np.asarray(vertices, np.float64)[layout.vertex[raster.corner]]   # (T, 3, 3)
    return np.einsum("tk,tkc->tc", raster.weight, corners)


def bake_scan_colours(layout: UVLayout, raster: Raster,
                      frames: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
                      radius: float, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """A garment's colour texture baked from its scan points.

    Each frame is ``(vertices (V, 3), points (N, 3), colours (N, 3) uint8)``: the garment's
    tracked mesh and the scan points labelled as it. A texel's surface point
    (:func:`texel_positions`) takes the mean colour of its ``k`` nearest points in each frame
    where the nearest lies within ``radius`` (m), weighted by ``1 / (d + radius / 4)`` (a frame
    that sees the part from near counts most), summed over the frames. Texels no frame saw (a
    part hidden throughout, the padding) take the colour of the nearest seen texel of the image
    (hole filling by a distance transform), so filtering never mixes in a background.

    Returns:
        ``image`` (R, R, 3) uint8 (sRGB, row 0 the top, ``v = 1``) and ``seen`` (R, R) bool,
        the texels some frame saw.
    """
    from pykdtree.kdtree import KDTree
    from scipy.ndimage import distance_transform_edt

    R = layout.resolution
    total = np.zeros((len(raster.texel), 3))
    weight = np.zeros(len(raster.texel))
    for vertices, points, colours in frames:
        if len(points) == 0:
            continue
        where = texel_positions(raster, layout, vertices).astype(np.float32)
        kk = min(k, len(points))
        dist, idx = KDTree(np.ascontiguousarray(points, np.float32)).query(
            where, k=kk, distance_upper_bound=radius)     # beyond: inf (and index N)
        dist, idx = dist.reshape(len(where), kk), idx.reshape(len(where), kk)
        sel = np.flatnonzero(np.isfinite(dist[:, 0]))
        valid = np.isfinite(dist[sel])
        picked = colours[np.where(valid, idx[sel], 0)].astype(np.float64) * valid[..., None]
        w = 1.0 / (dist[sel, 0].astype(np.float64) + radius / 4)
        total[sel] += w[:, None] * picked.sum(1) / valid.sum(1, keepdims=True)
        weight[sel] += w
    image = np.zeros((R * R, 3))
    seen = np.zeros(R * R, bool)
    ok = weight > 0
    image[raster.texel[ok]] = total[ok] / weight[ok, None]
    seen[raster.texel[ok]] = True
    seen = seen.reshape(R, R)
    image = image.reshape(R, R, 3)
    if seen.any() and not seen.all():
        _, (rows, cols) = distance_transform_edt(~seen, return_indices=True)
        image = image[rows, cols]
    return np.clip(np.round(image), 0, 255).astype(np.uint8), seen


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples (A, C) of an (R, R, C) map at UVs (A, 2), as a DCC tool filters."""
    R = image.shape[0]
    x = uv[:, 0] * R - 0.5
    y = (1 - uv[:, 1]) * R - 0.5
    x0 = np.clip(np.floor(x).astype(np.int64), 0, R - 2)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, R - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    img = image.astype(np.float64)
    return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1]
            + (1 - fx) * fy * img[y0 + 1, x0] + fx * fy * img[y0 + 1, x0 + 1])


def vertex_values(layout: UVLayout, image: np.ndarray, num_vertices: int) -> np.ndarray:
    """Per mesh vertex values (V, C) read back from a map (each vertex's first atlas vertex,
    bilinear at its texel centre)."""
    first = np.full(num_vertices, -1, np.int64)
    first[layout.vertex[::-1]] = np.arange(len(layout.vertex))[::-1]
    if (first < 0).any():
        raise ClothCapError("the UV layout misses mesh vertices",
                            got=f"{int((first < 0).sum())} of {num_vertices}",
                            fix="rebuild the layout from this mesh")
    return sample_bilinear(image, layout.uv[first])


def obj_with_uvs(vertices: np.ndarray, layout: UVLayout) -> str:
    """Wavefront OBJ text of the mesh with its UV layout (``vt``), for DCC tools."""
    lines = ["# clothcap_torch garment template with its displacement-map UV layout (metres)"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    lines += [f"vt {u:.8f} {v:.8f}" for u, v in layout.uv]
    corners = layout.faces + 1
    mesh = layout.vertex[layout.faces] + 1
    lines += [f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(mesh, corners)]
    return "\n".join(lines) + "\n"


__all__ = ["Raster", "UVLayout", "bake", "bake_scan_colours", "obj_with_uvs", "rasterize",
           "sample_bilinear", "snap", "texel_positions", "uv_layout", "vertex_values"]
