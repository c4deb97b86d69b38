"""Closest points: the exact point-triangle projection and the BVH nearest-face query."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from clothcap_torch.geometry.closest import MeshIndex, closest_point_on_triangles, closest_points


def test_point_triangle_projection_matches_trimesh():
    rng = np.random.default_rng(0)
    tri = rng.normal(size=(2000, 3, 3))
    pts = rng.normal(size=(2000, 3)) * 2
    ref = trimesh.triangles.closest_point(tri, pts)
    ours, bary = closest_point_on_triangles(torch.as_tensor(pts), torch.as_tensor(tri))
    assert np.abs(ours.numpy() - ref).max() < 1e-9
    assert np.allclose(bary.sum(1).numpy(), 1.0) and (bary.numpy() >= -1e-12).all()


def test_nearest_faces_match_brute_force():
    mesh = trimesh.creation.icosphere(3)
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(500, 3)) * 1.5
    index = MeshIndex(mesh.vertices, mesh.faces)
    V = torch.as_tensor(mesh.vertices)
    F = torch.as_tensor(mesh.faces)
    _, closest, _ = closest_points(index, V, F, torch.as_tensor(pts))
    tri = mesh.vertices[mesh.faces]
    brute = np.stack([np.linalg.norm(trimesh.triangles.closest_point(
        tri, np.repeat(p[None], len(tri), 0)) - p, axis=1).min() for p in pts])
    ours = np.linalg.norm(closest.numpy() - pts, axis=1)
    assert np.abs(ours - brute).max() < 1e-5
