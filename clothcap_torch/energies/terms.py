"""The energy terms of single-mesh alignment (paper section 5.1, Eq. 3-10), the reverse data term
of robust tracking (:func:`model_to_scan`, not in the paper), and the pose term of the
multi-cloth tracking's pose rounds (:func:`chain_unevenness`, not in the paper).

Each term is a pure function of tensors; weights are applied by the stage. Units: metres.
"""

from __future__ import annotations

from typing import Callable

import torch


def geman_mcclure(sq_dist: torch.Tensor, sigma: float) -> torch.Tensor:
    """Geman-McClure robustifier rho(x) = x^2 / (x^2 + sigma^2) (paper Eq. 4), in [0, 1).

    Args:
        sq_dist: squared distances x^2 (any shape), m^2.
        sigma: bandwidth in metres: residuals much larger than sigma cost ~1.
    """
    return sq_dist / (sq_dist + sigma * sigma)


def point_to_surface(points: torch.Tensor, vertices: torch.Tensor,
                     surface: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """Squared distances ``|s - A(f, b)|^2`` from scan points to their corresponding surface
    points (barycentric points on A, fixed between correspondence updates).

    Args:
        points: (N, 3) scan points; vertices: (V, 3) mesh A;
        surface: the corresponding points as a function of the vertices, (V, 3) -> (N, 3)
            (:class:`clothcap_torch.geometry.linear_maps.LinearMap.barycentric`: face ``f`` and
            barycentrics ``b`` of each point).
    Returns:
        (N,) squared distances, differentiable in ``vertices``.
    """
    return ((points - surface(vertices)) ** 2).sum(-1)


def data_term(points: torch.Tensor, vertices: torch.Tensor,
              surface: Callable[[torch.Tensor], torch.Tensor], sigma: float,
              weights: torch.Tensor | None = None) -> torch.Tensor:
    """E_g (Eq. 4): mean robust point-to-surface cost over the scan points (``surface`` as in
    :func:`point_to_surface`).

    The mean (not the paper's sum) keeps weights independent of the scan's point count.
    ``weights`` (N,) can switch points off (outliers with no correspondence).
    """
    rho = geman_mcclure(point_to_surface(points, vertices, surface), sigma)
    if weights is None:
        return rho.mean()
    return (weights * rho).sum() / weights.sum().clamp(min=1.0)


def model_to_scan(vertices: torch.Tensor, targets: torch.Tensor, sigma: float,
                  weights: torch.Tensor | None = None) -> torch.Tensor:
    """The reverse data term (not in the paper's Eq. 4; the other half of a two-way match):
    mean robust cost ``rho(|v_i - s_{n(i)}|^2)`` of mesh vertices to their nearest scan points
    (found under no_grad, fixed between correspondence updates).

    Scan-to-mesh distances alone cannot pull a limb back that moved away: its points lie beyond
    the robust bandwidth of the limb they belong to. The limb's own vertices, left in empty
    space, are far from every scan point, and this term pulls them onto the nearest ones.

    Args:
        vertices: (M, 3) mesh vertices (a subset); targets: (M, 3) their nearest scan points;
        sigma: Geman-McClure bandwidth, metres; weights: (M,) optional (0 switches a vertex off).
    Returns:
        a scalar in [0, 1).
    """
    rho = geman_mcclure(((vertices - targets) ** 2).sum(-1), sigma)
    if weights is None:
        return rho.mean()
    return (weights * rho).sum() / weights.sum().clamp(min=1.0)


def edge_coupling(free: torch.Tensor, model: torch.Tensor,
                  differences: Callable[[torch.Tensor], torch.Tensor],
                  edge_weights: torch.Tensor,
                  edge_scale: float | torch.Tensor = 1.0) -> torch.Tensor:
    """E_c (Eq. 5): edge differences between the free-form mesh A and the model M,
    ``sum_e w_e |(A_i - A_j) - (M_i - M_j)|^2 / l_e^2 / sum_e w_e``.

    With ``edge_scale`` the squared rest length of each edge ``l_e^2`` (E,) (or one value for
    all, m^2), the term is a dimensionless squared strain: its weight does not depend on the
    mesh resolution, and the small triangles of the face and hands are held as firmly as the
    large ones of the torso.

    Args:
        free, model: (V, 3); differences: ``x_i - x_j`` of every edge, (V, 3) -> (E, 3)
            (:meth:`clothcap_torch.geometry.linear_maps.LinearMap.edge_differences`);
        edge_weights: (E,).
    """
    strain = (differences(free - model) ** 2).sum(-1) / edge_scale
    return (edge_weights * strain).sum() / edge_weights.sum()


def displacement_laplacian(free: torch.Tensor, model: torch.Tensor,
                           laplacian: Callable[[torch.Tensor], torch.Tensor],
                           edge_scale: float | torch.Tensor = 1.0) -> torch.Tensor:
    """Smoothness of the cloth displacement D = A - M: ``mean_i |L(D)_i|^2 / l^2`` with the
    uniform graph Laplacian ``L(D)_i = D_i - mean_{j ~ i} D_j`` (as the paper's Eq. 19 uses for
    garments). It lets A leave the body smoothly while high-frequency folds that would invert
    triangles at the collar and hems cost energy.

    Args:
        free, model: (V, 3); laplacian: the uniform graph Laplacian L, (V, 3) -> (V, 3)
            (:meth:`clothcap_torch.geometry.linear_maps.LinearMap.uniform_laplacian`);
        edge_scale: squared length l^2 making the term dimensionless (m^2; scalar or mean).
    """
    lap = laplacian(free - model)
    return (lap ** 2).sum(-1).mean() / (edge_scale.mean() if torch.is_tensor(edge_scale)
                                        else edge_scale)


def chain_unevenness(pose: torch.Tensor, chain: torch.Tensor) -> torch.Tensor:
    """How unevenly a chain of joints shares its rotation (not in the paper; the multi-cloth
    pose rounds, stage 2 of 5.3): ``sum_i |r_{i+1} - r_i|^2`` over consecutive joints of
    ``chain``, ``r`` their axis-angle rotations relative to their parents.

    A twist or bend spread evenly along the chain costs nothing; the model's three spine joints
    turning against each other (a mode the body's surface hardly shows) costs the square of
    the difference.

    Args:
        pose: ``(B, 3 K)`` axis-angle pose, radians.
        chain: ``(n,)`` joint indices, parent first.
    Returns:
        ``(B,)``, rad^2.
    """
    rotations = pose.reshape(pose.shape[0], -1, 3)[:, chain]
    return ((rotations[:, 1:] - rotations[:, :-1]) ** 2).sum((1, 2))
