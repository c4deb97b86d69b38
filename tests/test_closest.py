"""Closest points: the exact point-triangle projection, the BVH nearest-face query and the
fixed barycentric points of the data terms."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from clothcap_torch.geometry.linear_maps import LinearMap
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


def test_barycentric_points_equal_the_gather_with_its_gradient():
    """LinearMap.barycentric (the sparse W and W^T) against ``sum_k b_k v[f_k]`` by gather, in
    float64, with faces that repeat a vertex (the repeated column is summed), no points at
    all, and the gradient both ways."""
    g = torch.Generator().manual_seed(3)
    verts = torch.randn(15, 3, generator=g, dtype=torch.float64)
    faces = torch.randint(0, 15, (25, 3), generator=g)
    faces[0] = torch.tensor([4, 4, 9])
    face_ids = torch.cat([torch.tensor([0, 0]), torch.randint(0, 25, (38,), generator=g)])
    bary = torch.rand(40, 3, generator=g, dtype=torch.float64)
    bary = bary / bary.sum(1, keepdim=True)
    surface = LinearMap.barycentric(faces, face_ids, bary, len(verts))
    gathered = lambda v: (bary[..., None] * v[faces[face_ids]]).sum(1)  # noqa: E731
    assert torch.allclose(surface(verts), gathered(verts), atol=1e-14)
    probe = torch.randn(40, 3, generator=g, dtype=torch.float64)
    ours = verts.clone().requires_grad_(True)
    (surface(ours) * probe).sum().backward()
    slow = verts.clone().requires_grad_(True)
    (gathered(slow) * probe).sum().backward()
    assert torch.allclose(ours.grad, slow.grad, atol=1e-14)
    assert torch.autograd.gradcheck(surface, (verts.clone().requires_grad_(True),))
    empty = LinearMap.barycentric(faces, face_ids[:0], bary[:0], len(verts))
    assert empty(verts).shape == (0, 3) and len(empty) == 0
    with pytest.raises(ValueError, match="15 per-vertex values"):
        surface(verts[:10])


def test_edge_differences_and_the_uniform_laplacian_against_their_definitions():
    """The two maps built once a stage: ``x_i - x_j`` per edge and ``x_i - mean_{j ~ i} x_j``,
    against a loop over the edges, in float64 and by gradcheck; an isolated vertex has no
    neighbours and keeps its value."""
    mesh = trimesh.creation.icosphere(subdivisions=1)
    edges = torch.as_tensor(np.array(mesh.edges_unique))
    v = len(mesh.vertices) + 1                      # one isolated vertex
    degree = torch.bincount(edges.reshape(-1), minlength=v).to(torch.float64)
    x = torch.randn(v, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    differences = LinearMap.edge_differences(edges, v, torch.float64)
    assert torch.allclose(differences(x), x[edges[:, 0]] - x[edges[:, 1]], atol=1e-14)
    neighbours = [[] for _ in range(v)]
    for i, j in edges.tolist():
        neighbours[i].append(j)
        neighbours[j].append(i)
    slow = torch.stack([x[i] - (x[nb].mean(0) if nb else 0.0) for i, nb in enumerate(neighbours)])
    laplacian = LinearMap.uniform_laplacian(edges, degree)
    assert torch.allclose(laplacian(x), slow, atol=1e-14)
    assert torch.equal(laplacian(x)[-1], x[-1])
    for op in (differences, laplacian):
        assert torch.autograd.gradcheck(op, (x.clone().requires_grad_(True),))


def _l_prism():
    """A closed L-shaped prism (its reflex edge along z at x = y = 1), outward faces."""
    ring = np.array([(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)], float)
    vertices = np.concatenate([np.c_[ring, np.zeros(6)], np.c_[ring, np.ones(6)]])
    caps = [(0, k + 1, k) for k in range(1, 5)] + [(6, 6 + k, 6 + k + 1) for k in range(1, 5)]
    sides = [f for k in range(6) for f in ((k, (k + 1) % 6, 6 + k),
                                             ((k + 1) % 6, 6 + (k + 1) % 6, 6 + k))]
    mesh = trimesh.Trimesh(vertices, np.array(caps + sides), process=False)
    assert mesh.is_watertight and mesh.volume == pytest.approx(3.0)
    return mesh


def test_inside_is_exact_at_creases_and_the_winding_number_is_the_solid_angle():
    """Depth inside a non-convex closed mesh against the true inside of an L-shaped prism, for
    points crowding its reflex edge and corners, where the nearest face's normal alone can
    call an outside point inside; and the fast winding number against the exact sum of solid
    angles."""
    from clothcap_torch.geometry.closest import SurfaceIndex, _solid_angles

    mesh = _l_prism()
    rng = np.random.default_rng(0)
    points = np.concatenate([np.array([1.0, 1.0, 0.5]) + rng.normal(scale=0.2, size=(2000, 3)),
                             rng.uniform(-0.3, 2.3, size=(2000, 3))])
    x, y, z = points.T
    truth = (z > 0) & (z < 1) & (x > 0) & (y > 0) & (((x < 2) & (y < 1)) | ((x < 1) & (y < 2)))
    index = SurfaceIndex(mesh.vertices, mesh.faces)
    depth, normal = index.depth(points)
    assert np.array_equal(depth > 0, truth)
    assert np.allclose(np.linalg.norm(normal, axis=1), 1.0)
    exact = np.array([_solid_angles(np.repeat(p[None], len(mesh.faces), 0),
                                    mesh.vertices[mesh.faces]).sum() for p in points[:300]])
    fast = index.winding.numbers(points[:300])
    assert np.abs(fast - exact / (4 * np.pi)).max() < 0.05
    assert np.array_equal(fast > 0.5, truth[:300])


def test_a_surface_folded_over_itself_has_no_false_inside():
    """A sphere whose cap is pushed down through its bottom: the surface folds over itself (as
    a posed body's does at an ankle or knee), leaving pockets of winding number -1. The nearest
    face's normal calls many points there inside; the depth confirmed by the winding number
    agrees with the exact solid angles everywhere."""
    from clothcap_torch.geometry.closest import SurfaceIndex, _solid_angles

    sphere = trimesh.creation.icosphere(3, 1.0)
    vertices, faces = np.array(sphere.vertices), np.asarray(sphere.faces)
    vertices[vertices[:, 2] > 0.7, 2] -= 2.2
    points = np.random.default_rng(0).uniform([-0.8, -0.8, -1.8], [0.8, 0.8, 0.2], (1500, 3))
    exact = np.array([_solid_angles(np.repeat(p[None], len(faces), 0), vertices[faces]).sum()
                      for p in points]) / (4 * np.pi)
    index = SurfaceIndex(vertices, faces)
    _, _, dist, closest = index.closest(points)
    nearest_normal = ((points - closest) * index.normals[index.closest(points)[0]]).sum(1) < 0
    assert (exact < -0.5).sum() > 100 and (nearest_normal & (exact < 0.5)).sum() > 100
    depth, _ = index.depth(points)
    assert np.array_equal(depth > 0, exact > 0.5)
    assert np.allclose(depth[depth > 0], dist[depth > 0])
