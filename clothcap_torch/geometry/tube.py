"""Tubes around the vertical axis: the template of a garment whose topology is not the body's
(a skirt, paper 6.1), from the radial envelope of points around the legs."""

from __future__ import annotations

import numpy as np


def radial_envelope(points: np.ndarray, centre: np.ndarray, heights: np.ndarray,
                    columns: int, band: float) -> np.ndarray:
    """``(R, C)`` the largest horizontal distance from ``centre`` (x, z) of ``points`` (N, 3)
    within ``band`` m of each height ``heights`` (R,) and in each of ``columns`` azimuth
    sectors; sectors without points take their neighbours' values (nan if a row is empty)."""
    rel = points[:, [0, 2]] - centre
    radius = np.linalg.norm(rel, axis=1)
    sector = ((np.arctan2(rel[:, 1], rel[:, 0]) + np.pi) / (2 * np.pi) * columns).astype(int)
    sector = np.clip(sector, 0, columns - 1)
    out = np.full((len(heights), columns), np.nan)
    for r, y in enumerate(heights):
        near = np.abs(points[:, 1] - y) < band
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
    """A tube through rings of radii ``radii`` (R, C) at ``heights`` (R,) (top first) around
    ``centre`` (x, z): vertices (R C, 3), outward-facing triangles, and the top and bottom
    rings as ordered vertex ids."""
    R, C = radii.shape
    phi = np.arange(C) / C * 2 * np.pi - np.pi + np.pi / C
    x = centre[0] + radii * np.cos(phi)[None]
    z = centre[1] + radii * np.sin(phi)[None]
    y = np.repeat(heights[:, None], C, 1)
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
