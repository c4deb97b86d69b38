"""Tubes around the vertical axis: the template of a garment whose topology is not the body's
(a skirt, paper 6.1), from the radial envelope of points around the legs."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


def azimuth_sectors(points: np.ndarray, centre: np.ndarray, columns: int) -> np.ndarray:
    """``(N,)`` the azimuth sector (of ``columns``, from -pi) of each point of ``points``
    (N, 3) around the vertical axis through ``centre`` (x, z): the columns of
    :func:`tube_mesh`."""
    rel = points[:, [0, 2]] - centre
    sector = ((np.arctan2(rel[:, 1], rel[:, 0]) + np.pi) / (2 * np.pi) * columns).astype(int)
    return np.clip(sector, 0, columns - 1)


def column_azimuths(columns: int) -> np.ndarray:
    """``(C,)`` the azimuth (radians, from -pi) at the middle of each of ``columns`` sectors of
    :func:`azimuth_sectors`: where :func:`tube_mesh` puts its columns."""
    return np.arange(columns) / columns * 2 * np.pi - np.pi + np.pi / columns


def sheet_points(points: np.ndarray, reach: float = 4.0, least: float = 0.05) -> np.ndarray:
    """``(N,)`` bool: the points of ``points`` (N, 3) in connected pieces of at least ``least``
    of them (the largest piece always), two points joined when closer than ``reach`` times the
    median distance from a point to its nearest neighbour (the scan's sampling, whatever its
    density). A garment's points are one sheet, or a few large pieces where the scan missed a
    strip; a few points of the legs the segmentation gave to a skirt are small pieces of their
    own, and a hem taken from the lowest points would hang down to them (docs/decisions.md)."""
    if len(points) < 3:
        return np.ones(len(points), dtype=bool)
    tree = cKDTree(points)
    nearest = tree.query(points, k=2)[0][:, 1]
    pairs = tree.query_pairs(reach * float(np.median(nearest)), output_type="ndarray")
    graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                          shape=(len(points), len(points)))
    _, piece = connected_components(graph, directed=False)
    size = np.bincount(piece)
    return size[piece] >= min(least * len(points), size.max())


def radial_envelope(points: np.ndarray, centre: np.ndarray, heights: np.ndarray,
                    columns: int, band: float) -> np.ndarray:
    """``(R, C)`` the largest horizontal distance from ``centre`` (x, z) of ``points`` (N, 3)
    within ``band`` m of each height ``heights`` (R,), or of each sector's own (R, C), and in
    each of ``columns`` azimuth sectors (:func:`azimuth_sectors`); sectors without points take
    their neighbours' values (nan if a row is empty)."""
    rel = points[:, [0, 2]] - centre
    radius = np.linalg.norm(rel, axis=1)
    sector = azimuth_sectors(points, centre, columns)
    out = np.full((len(heights), columns), np.nan)
    for r, y in enumerate(heights):
        near = np.abs(points[:, 1] - (y[sector] if np.ndim(y) else y)) < band
        if not near.any():
            continue
        row = np.full(columns, -np.inf)
        np.maximum.at(row, sector[near], radius[near])
        have = np.isfinite(row)
        idx = np.arange(columns)
        known = idx[have]
        # fill empty sectors from the nearest known ones around the circle
        ext = np.concatenate([known - columns, known, known + columns])
        val = np.tile(row[have], 3)
        out[r] = np.interp(idx, ext, val)
    return out


def tube_mesh(centre: np.ndarray, heights: np.ndarray, radii: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A tube through rings of radii ``radii`` (R, C) at ``heights`` (R,) (top first), or at
    each column's own heights (R, C), around ``centre`` (x, z): vertices (R C, 3),
    outward-facing triangles, and the top and bottom rings as ordered vertex ids."""
    R, C = radii.shape
    phi = column_azimuths(C)
    x = centre[0] + radii * np.cos(phi)[None]
    z = centre[1] + radii * np.sin(phi)[None]
    y = np.broadcast_to(heights if np.ndim(heights) == 2 else heights[:, None], (R, C))
    vertices = np.stack([x, y, z], -1).reshape(-1, 3)
    ids = np.arange(R * C).reshape(R, C)
    a, b = ids[:-1], np.roll(ids[:-1], -1, 1)
    c, d = ids[1:], np.roll(ids[1:], -1, 1)
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([b, d, c], -1).reshape(-1, 3)])
    # outward: the normal of the first face must point away from the axis
    tri = vertices[faces[0]]
    normal = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    out = tri.mean(0) - np.array([centre[0], tri[0, 1], centre[1]])
    if normal @ out < 0:
        faces = faces[:, ::-1]
    return vertices, faces.astype(np.int64), ids[0].copy(), ids[-1].copy()


def zip_loops(upper: np.ndarray, lower: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """A strip of triangles joining two closed loops around the vertical axis through
    ``centre`` (x, z): ``upper`` (n, 3) and ``lower`` (m, 3), each ordered along its loop (either
    way round). Every face joins consecutive vertices of the loops, walked round together by
    azimuth, so the strip is a manifold band whatever the loops' shapes. Returns (n + m, 3)
    faces into the stacked vertices ``[upper, lower]``, facing away from the axis: a garment's
    top cut from the body joined to its skirt tube (a dress)."""
    def walk(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The loop's ids counter-clockwise (seen from above, in x-z) from its vertex of least
        azimuth, and their azimuths unwrapped along the loop."""
        rel = points[:, [0, 2]] - centre
        area = (rel[:, 0] * np.roll(rel[:, 1], -1) - np.roll(rel[:, 0], -1) * rel[:, 1]).sum()
        order = np.arange(len(points)) if area > 0 else np.arange(len(points))[::-1]
        phi = np.arctan2(rel[order, 1], rel[order, 0])
        order = np.roll(order, -int(np.argmin(phi)))
        phi = np.arctan2(rel[order, 1], rel[order, 0])
        step = (np.diff(phi) + np.pi) % (2 * np.pi) - np.pi
        return order, phi[0] + np.concatenate([[0.0], np.cumsum(step)])

    (up, up_phi), (lo, lo_phi) = walk(upper), walk(lower)
    n, m = len(up), len(lo)
    lo = lo + n
    faces = []
    i = j = 0
    while i < n or j < m:
        # the next angle of each loop, once round the circle past its last vertex
        next_up = up_phi[(i + 1) % n] + 2 * np.pi * ((i + 1) // n)
        next_lo = lo_phi[(j + 1) % m] + 2 * np.pi * ((j + 1) // m)
        if j >= m or (i < n and next_up <= next_lo):
            faces.append((up[i % n], up[(i + 1) % n], lo[j % m]))
            i += 1
        else:
            faces.append((up[i % n], lo[(j + 1) % m], lo[j % m]))
            j += 1
    faces = np.array(faces, dtype=np.int64)
    vertices = np.concatenate([upper, lower])
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    radial = tri.mean(1) - np.array([centre[0], 0.0, centre[1]])
    radial[:, 1] = 0.0
    if (normal * radial).sum() < 0:
        faces = faces[:, ::-1]
    return faces
