"""The energy terms of multi-cloth alignment (paper section 5.3, Eq. 15-21).

Pure functions of tensors, metres, each returning one value: a *sum* over its elements, as in
the paper (the stage converts the paper's millimetre weights; see ``MultiClothConfig``): the
per-garment data term (Eq. 16), the boundary (Eq. 17, squared lengths like the coupling), the
coupling (Eq. 18, 21), the garment Laplacian (Eq. 19) and the ring smoothness (Eq. 20).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import torch

from ..geometry.linear_maps import gather_rows
from .terms import geman_mcclure, point_to_surface


def robust_point_to_surface_sum(points: torch.Tensor, vertices: torch.Tensor,
                                surface: Callable[[torch.Tensor], torch.Tensor], sigma: float,
                                weights: torch.Tensor | None = None) -> torch.Tensor:
    """E'_g of one garment (Eq. 16): ``sum_s w_s rho(|s - L^g(f_s, b_s)|^2)`` over the scan
    points ``s`` (N, 3) segmented as that garment, with their corresponding points
    ``surface(vertices)`` (N, 3): faces ``f_s`` of the part, barycentrics ``b_s``
    (:func:`.terms.point_to_surface`); Geman-McClure ``rho`` with bandwidth ``sigma`` (m).
    Dimensionless; differentiable in ``vertices``."""
    rho = geman_mcclure(point_to_surface(points, vertices, surface), sigma)
    return rho.sum() if weights is None else (weights * rho).sum()


def ring_points(vertices: torch.Tensor, seg_start: torch.Tensor, seg_end: torch.Tensor,
                t: torch.Tensor) -> torch.Tensor:
    """Points ``(1 - t) v_a + t v_b`` (N, 3) on ring segments ``(seg_start, seg_end)`` (N,) of
    ``vertices`` (V, 3), at fixed parameters ``t`` (N,) in [0, 1]."""
    return ((1 - t)[:, None] * gather_rows(vertices, seg_start)
            + t[:, None] * gather_rows(vertices, seg_end))


def closest_on_segments(points: torch.Tensor, a: torch.Tensor, b: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Closest point parameter of each of ``points`` (N, 3) on each of the segments
    ``a, b`` (N, 3): ``t`` (N,) in [0, 1] and the squared distance (N,)."""
    ab = b - a
    t = (((points - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp(min=1e-18)).clamp(0.0, 1.0)
    closest = a + t[:, None] * ab
    return t, ((points - closest) ** 2).sum(-1)


def boundary_term(points: torch.Tensor, vertices: torch.Tensor, seg_start: torch.Tensor,
                  seg_end: torch.Tensor, t: torch.Tensor,
                  weights: torch.Tensor | None = None) -> torch.Tensor:
    """E_bound (Eq. 17): ``sum_b w_b |b - B^g_r(b)|^2`` (m^2), the squared distance of every
    scan hem point ``b`` (N, 3) of garment g, ring r to its corresponding point on the mesh's
    ring ``B^g_r``: the point at fixed parameter ``t`` (N,) on the ring segment
    ``(seg_start, seg_end)`` (N,) of ``vertices`` (V, 3), found under no_grad by
    :func:`closest_on_segments`. The stage keeps only hem points within a radius of their
    ring (a truncated quadratic). Differentiable in ``vertices``."""
    diff = points - ring_points(vertices, seg_start, seg_end, t)
    sq = (diff ** 2).sum(-1)
    return sq.sum() if weights is None else (weights * sq).sum()


def edge_difference(free: torch.Tensor, target: torch.Tensor,
                    differences: Callable[[torch.Tensor], torch.Tensor],
                    weights: torch.Tensor | None = None) -> torch.Tensor:
    """E''_c (Eq. 18, and Eq. 21 in tracking): ``sum_(i,j) w_ij |(L_i - L_j) - (T_i - T_j)|^2``
    (m^2) between the parts ``free`` (V, 3) and their coupling target ``target`` (V, 3) (the
    posed body M(beta, theta) at the parts' vertices when building the template, the posed
    template C(L_bar, theta_k) when tracking), over the parts' edges: ``differences`` maps
    (V, 3) to the edges' ``x_i - x_j`` (E, 3)
    (:meth:`clothcap_torch.geometry.linear_maps.LinearMap.edge_differences`); weights (E,)
    (None: 1)."""
    sq = (differences(free - target) ** 2).sum(-1)
    return sq.sum() if weights is None else (weights * sq).sum()


def garment_laplacian(free: torch.Tensor, target: torch.Tensor,
                      laplacian: Callable[[torch.Tensor], torch.Tensor],
                      weights: torch.Tensor | None = None) -> torch.Tensor:
    """E_lap (Eq. 19): ``sum_i w_i |Delta(L - T)_i|^2`` (m^2), the uniform graph Laplacian
    ``laplacian`` (V, 3) -> (V, 3) over the parts' edges
    (:meth:`clothcap_torch.geometry.linear_maps.LinearMap.uniform_laplacian`) of the parts'
    displacement from their coupling target ``target`` (V, 3), per-vertex weights (V,) (None:
    1). On the displacement rather than on the positions, so that it smooths the cloth
    without shrinking it (the Laplacian of a curved surface's positions is not zero)."""
    sq = (laplacian(free - target) ** 2).sum(-1)
    return sq.sum() if weights is None else (weights * sq).sum()


def ring_smoothness(vertices: torch.Tensor, prev: torch.Tensor, centre: torch.Tensor,
                    nxt: torch.Tensor) -> torch.Tensor:
    """E_smth (Eq. 20): ``sum_i |v_{i-1} - 2 v_i + v_{i+1}|^2`` (m^2), second differences
    along ordered, closed rings of ``vertices`` (V, 3). ``centre`` (R,) lists every ring's
    vertices in order, ``prev`` and ``nxt`` (R,) their neighbours on the ring (for one ring
    ``ids``: ``roll(ids, 1)``, ``ids``, ``roll(ids, -1)``; see :func:`ring_triples`)."""
    second = (gather_rows(vertices, prev) - 2 * gather_rows(vertices, centre)
              + gather_rows(vertices, nxt))
    return (second ** 2).sum()


@dataclass(frozen=True)
class FlipReference:
    """The target's side of :func:`flip_barrier`, fixed while the target is (a round of
    stage 2): the faces counted (F', 3) and their target normals over their squared length,
    ``m_f / |m_f|^2`` (F', 3)."""

    faces: torch.Tensor
    scaled_normals: torch.Tensor


def _face_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    tri = gather_rows(vertices, faces)
    return torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def flip_reference(target: torch.Tensor, faces: torch.Tensor, sliver: float = 0.05
                   ) -> FlipReference:
    """:class:`FlipReference` of ``target`` (V, 3), faces (F, 3): the faces whose target area
    is at least ``sliver`` times the median (normals undefined below)."""
    m = _face_normals(target, faces)
    sq = (m * m).sum(-1)
    with torch.no_grad():
        counted = sq.sqrt() > sliver * sq.sqrt().median()
    return FlipReference(faces[counted], m[counted] / sq[counted, None])


def flip_barrier(free: torch.Tensor, target: torch.Tensor | None, faces: torch.Tensor,
                 margin: float = 0.2, sliver: float = 0.05,
                 reference: FlipReference | None = None) -> torch.Tensor:
    """E_flip (not in the paper; it keeps triangles from turning over where the data and
    boundary terms pull harder than coupling and Laplacian hold):
    ``sum_f relu(margin - c_f)^2`` with ``c_f = (n_f . m_f) / |m_f|^2``, ``n_f`` and ``m_f``
    the (area-weighted) normals of face f of ``free`` (V, 3) and of its coupling target
    ``target`` (V, 3), faces (F, 3). ``c_f`` is 1 for a face as the target has it, the area
    ratio times the cosine of the turn otherwise, so the barrier starts where a face turned by
    more than about 78 degrees or shrank below ``margin`` of its area; dimensionless. Faces
    whose target area is below ``sliver`` times the median (normals undefined) are left out.
    ``reference``: the target's side made once (:func:`flip_reference`) for the many
    evaluations of a round; then ``target`` is not read."""
    ref = flip_reference(target, faces, sliver) if reference is None else reference
    c = (_face_normals(free, ref.faces) * ref.scaled_normals).sum(-1)
    return torch.relu(margin - c).pow(2).sum()


def ring_triples(rings: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(prev, centre, nxt)`` index tensors of :func:`ring_smoothness` for closed rings given
    as ordered vertex ids."""
    return (torch.cat([torch.roll(r, 1) for r in rings]), torch.cat(list(rings)),
            torch.cat([torch.roll(r, -1) for r in rings]))


class ClothTopology(Protocol):
    """What the multi-cloth energy needs of all parts packed in one (P, 3) array: per-part
    ``faces`` (Fp, 3) in packed ids, the ``differences`` of every part's edges (P, 3) ->
    (E, 3) with their coupling ``edge_weights`` (E,), the parts' uniform ``laplacian`` (P, 3)
    -> (P, 3) with its ``vertex_weights`` (P,), and the ``ring_prev``, ``ring_centre``,
    ``ring_next`` triples along every loop."""

    faces: list[torch.Tensor]
    differences: Callable[[torch.Tensor], torch.Tensor]
    edge_weights: torch.Tensor
    laplacian: Callable[[torch.Tensor], torch.Tensor]
    vertex_weights: torch.Tensor
    ring_prev: torch.Tensor
    ring_centre: torch.Tensor
    ring_next: torch.Tensor


@dataclass(frozen=True)
class ClothWeights:
    """The weights of Eq. 15 / 21 on the scale the terms are summed in: ``data`` w_g (times
    the scan's point-count scale), ``boundary`` w_b (per mm^2, times the hem points' scale),
    ``coupling`` w_c, ``laplacian`` w_s and ``ring_smoothness`` w_a (per mm^2: the paper's
    weights times :data:`clothcap_torch.energies.MM2`), ``flip`` the flip barrier's (not in
    the paper; 0 leaves it out)."""

    data: float
    boundary: float
    coupling: float
    laplacian: float
    ring_smoothness: float
    flip: float = 0.0


def multi_cloth_energy(vertices: torch.Tensor, target: torch.Tensor | None,
                       points: Sequence[torch.Tensor], correspondences: Sequence,
                       matches: Sequence, mesh: ClothTopology, weights: ClothWeights,
                       sigma: float, flip_references: Sequence[FlipReference] | None = None
                       ) -> dict[str, torch.Tensor]:
    """Eq. 15 (stage 1, ``target`` = M(beta, theta)) or Eq. 21 (stage 2, ``target`` =
    C(L_bar, theta_k)) of the packed parts ``vertices`` (P, 3), term by term: the data term
    E'_g of every part's ``points`` with its ``correspondences`` (``surface``, the points'
    barycentric points on the part, and ``valid``; None for a part without points), E_bound
    of the hem ``matches`` ((points, segment starts, ends, t, weights) or None), E''_c,
    E_lap, E_smth and the flip barrier (with each part's ``flip_references`` of the target,
    when made once for a round).
    Without a target (L = C(L_bar, theta) itself, the pose rounds) only the data term:
    coupling and Laplacian vanish there."""
    data = vertices.new_zeros(())
    for pts, corr in zip(points, correspondences):
        if corr is not None:
            data = data + robust_point_to_surface_sum(pts, vertices, corr.surface, sigma,
                                                      corr.valid)
    if target is None:
        return {"data": weights.data * data}
    bound = vertices.new_zeros(())
    for match in matches:
        if match is not None:
            pts, a, b, tt, hem_weights = match
            bound = bound + boundary_term(pts, vertices, a, b, tt, hem_weights)
    lap = garment_laplacian(vertices, target, mesh.laplacian, mesh.vertex_weights)
    references = flip_references or [None] * len(mesh.faces)
    flip = {} if not weights.flip else {"flip": weights.flip * sum(
        flip_barrier(vertices, target, faces, reference=ref)
        for faces, ref in zip(mesh.faces, references))}
    return {**flip, "data": weights.data * data, "boundary": weights.boundary * bound,
            "coupling": weights.coupling * edge_difference(vertices, target, mesh.differences,
                                                           mesh.edge_weights),
            "laplacian": weights.laplacian * lap,
            "ring_smoothness": weights.ring_smoothness * ring_smoothness(
                vertices, mesh.ring_prev, mesh.ring_centre, mesh.ring_next)}
