"""Energy terms of single-mesh alignment against slow references, and their gradients."""

from __future__ import annotations

import pytest
import torch

from clothcap_torch.energies.terms import (chain_unevenness, data_term, displacement_laplacian,
                                           edge_coupling, geman_mcclure, point_to_surface)
from clothcap_torch.geometry.linear_maps import LinearMap, gather_rows


def _mesh(seed=0):
    g = torch.Generator().manual_seed(seed)
    verts = torch.randn(12, 3, generator=g, dtype=torch.float64)
    faces = torch.randint(0, 12, (20, 3), generator=g)
    points = torch.randn(30, 3, generator=g, dtype=torch.float64)
    face_ids = torch.randint(0, 20, (30,), generator=g)
    bary = torch.rand(30, 3, generator=g, dtype=torch.float64)
    return verts, faces, points, face_ids, bary / bary.sum(1, keepdim=True)


def test_geman_mcclure_values():
    x = torch.tensor([0.0, 0.01, 0.1], dtype=torch.float64)
    assert torch.allclose(geman_mcclure(x ** 2, 0.01), torch.tensor([0.0, 0.5, 100 / 101],
                                                                  dtype=torch.float64))


def test_data_term_matches_a_loop():
    verts, faces, points, face_ids, bary = _mesh()
    ref = 0.0
    for p, f, b in zip(points, face_ids, bary):
        q = sum(b[k] * verts[faces[f, k]] for k in range(3))
        d2 = float(((p - q) ** 2).sum())
        ref += d2 / (d2 + 0.3 ** 2)
    surface = LinearMap.barycentric(faces, face_ids, bary, len(verts))
    ours = data_term(points, verts, surface, 0.3)
    assert abs(float(ours) - ref / len(points)) < 1e-12
    w = torch.zeros(30, dtype=torch.float64)
    w[:10] = 1
    sub = data_term(points[:10], verts, LinearMap.barycentric(faces, face_ids[:10], bary[:10], 12),
                    0.3)
    assert torch.allclose(data_term(points, verts, surface, 0.3, w), sub)


def test_edge_coupling_matches_a_loop():
    g = torch.Generator().manual_seed(1)
    free, model = torch.randn(2, 10, 3, generator=g, dtype=torch.float64)
    edges = torch.tensor([[0, 1], [1, 2], [2, 3], [5, 9], [4, 8]])
    w = torch.tensor([1.0, 2.0, 1.0, 10.0, 0.5], dtype=torch.float64)
    ref = sum(float(w[e]) * float((((free[i] - free[j]) - (model[i] - model[j])) ** 2).sum())
              for e, (i, j) in enumerate(edges.tolist())) / float(w.sum()) / 0.25
    differences = LinearMap.edge_differences(edges, 10, torch.float64)
    assert abs(float(edge_coupling(free, model, differences, w, 0.25)) - ref) < 1e-12
    lengths = torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5], dtype=torch.float64)
    ref = sum(float(w[e]) * float((((free[i] - free[j]) - (model[i] - model[j])) ** 2).sum())
              / float(lengths[e]) for e, (i, j) in enumerate(edges.tolist())) / float(w.sum())
    assert abs(float(edge_coupling(free, model, differences, w, lengths)) - ref) < 1e-12
    assert float(edge_coupling(model + 0.3, model, differences, w)) < 1e-20  # translation free


def test_gradients_in_float64():
    verts, faces, points, face_ids, bary = _mesh(2)
    verts.requires_grad_(True)
    surface = LinearMap.barycentric(faces, face_ids, bary, len(verts))
    assert torch.autograd.gradcheck(lambda v: data_term(points, v, surface, 0.5), (verts,))
    assert torch.autograd.gradcheck(lambda v: point_to_surface(points, v, surface), (verts,))
    edges = torch.tensor([[0, 1], [1, 2], [3, 7]])
    model = torch.randn(12, 3, dtype=torch.float64)
    differences = LinearMap.edge_differences(edges, 12, torch.float64)
    assert torch.autograd.gradcheck(
        lambda v: edge_coupling(v, model, differences, torch.ones(3, dtype=torch.float64), 0.1),
        (verts,))


def test_displacement_laplacian_matches_a_loop_and_ignores_rigid_offsets():
    g = torch.Generator().manual_seed(3)
    free, model = torch.randn(2, 6, 3, generator=g, dtype=torch.float64)
    edges = torch.tensor([[0, 1], [1, 2], [2, 0], [2, 3], [3, 4], [4, 5], [5, 3]])
    degree = torch.bincount(edges.reshape(-1), minlength=6).double()
    neighbours = {i: [] for i in range(6)}
    for i, j in edges.tolist():
        neighbours[i].append(j)
        neighbours[j].append(i)
    d = free - model
    ref = sum(float(((d[i] - sum(d[j] for j in nb) / len(nb)) ** 2).sum())
              for i, nb in neighbours.items()) / 6 / 0.5
    laplacian = LinearMap.uniform_laplacian(edges, degree)
    assert abs(float(displacement_laplacian(free, model, laplacian, 0.5)) - ref) < 1e-12
    assert float(displacement_laplacian(model + 0.2, model, laplacian)) < 1e-24
    free.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda v: displacement_laplacian(v, model, laplacian, 0.5), (free,))


def test_chain_unevenness_is_zero_for_an_even_twist_and_passes_gradcheck():
    chain = torch.tensor([3, 6, 9])
    pose = torch.zeros(2, 72, dtype=torch.float64)
    pose[:, [3 * 3 + 1, 6 * 3 + 1, 9 * 3 + 1]] = 0.2     # the same twist on every joint
    assert torch.allclose(chain_unevenness(pose, chain), torch.zeros(2, dtype=torch.float64))
    pose[1, 6 * 3 + 1] += 0.1       # the middle joint against its neighbours
    assert chain_unevenness(pose, chain)[1].item() == pytest.approx(2 * 0.1 ** 2)
    pose = torch.randn(2, 72, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p: chain_unevenness(p, chain), (pose,))


def test_gather_rows_is_indexing_with_a_gradient_that_does_not_depend_on_the_threads():
    """``gather_rows`` against ``x[index]``: the same rows, the same gradient (the rows of a
    vertex in several faces summed), and that gradient bit for bit the same on every run with
    2 threads and with 1 (``x[index]``'s backward is not: its sum of repeated rows follows the
    threads' timing); gradcheck in float64."""
    gen = torch.Generator().manual_seed(0)
    values = torch.randn(20000, 3, generator=gen, requires_grad=True)
    index = torch.randint(0, 20000, (100000, 3), generator=gen)
    weights = torch.randn(100000, 3, 3, generator=gen)
    assert torch.equal(gather_rows(values, index), values[index])
    threads = torch.get_num_threads()
    grads = []
    try:
        for n in (2, 2, 2, 1):
            torch.set_num_threads(n)
            values.grad = None
            (gather_rows(values, index) * weights).sum().backward()
            grads.append(values.grad.clone())
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(grads[0], g) for g in grads[1:])
    values.grad = None
    (values[index] * weights).sum().backward()
    torch.testing.assert_close(grads[0], values.grad, rtol=1e-5, atol=1e-4)
    small = torch.randn(6, 3, dtype=torch.float64, requires_grad=True)
    faces = torch.tensor([[0, 1, 2], [2, 1, 3], [3, 4, 5], [0, 5, 4]])
    assert torch.autograd.gradcheck(lambda v: gather_rows(v, faces), (small,))
