"""The energy terms of undressing (paper section 5.4): the body shape inside the cloth.

The minimally clothed shape (MCS) and the per-frame undressed shapes ``N_k`` must stay inside
the multi-cloth alignment, lie tight to the visible skin and stay close to the MCS (in the
spirit of Zhang et al. 2017, which the paper cites). Pure functions of tensors in metres; each
returns a *mean* of squared lengths in mm^2 (or of Geman-McClure costs), so that the weights of
``RetargetConfig`` do not depend on the mesh resolution or the scan's point count. The skin data
term is :func:`.terms.data_term` (paper Eq. 4) on the skin's scan points.
"""

from __future__ import annotations

from typing import Callable

import torch

from . import MM2
from .terms import geman_mcclure


def signed_cloth_distance(body: torch.Tensor, closest: torch.Tensor, normals: torch.Tensor
                          ) -> torch.Tensor:
    """``s_i = (v_i - c_i) . n_i`` (N,) in metres: how far each body vertex ``v_i`` (N, 3)
    lies outside the cloth, with ``c_i`` (N, 3) its closest point on the cloth and ``n_i``
    (N, 3) the cloth's outward unit normal there (both fixed between correspondence updates).
    Positive: the body pokes through the cloth."""
    return ((body - closest) * normals).sum(-1)


def outside_cloth(body: torch.Tensor, closest: torch.Tensor, normals: torch.Tensor
                  ) -> torch.Tensor:
    """E_out: ``mean_i max(0, s_i)^2`` (mm^2) over covered body vertices (N, 3), ``s_i`` from
    :func:`signed_cloth_distance`: the undressed body must stay inside the cloth. Zero, with
    zero gradient, for a body wholly inside."""
    s = signed_cloth_distance(body, closest, normals)
    return (torch.relu(s) ** 2).mean() * MM2


def tight_to_cloth(body: torch.Tensor, closest: torch.Tensor, normals: torch.Tensor,
                   sigma: float) -> torch.Tensor:
    """E_tight: ``mean_i rho(max(0, -s_i)^2)`` with the Geman-McClure ``rho`` of bandwidth
    ``sigma`` (m): a pull of covered body vertices (N, 3) out towards the cloth that fades
    where the cloth stands far off the body (loose cloth says little about the shape beneath).
    Dimensionless, in [0, 1)."""
    s = signed_cloth_distance(body, closest, normals)
    return geman_mcclure(torch.relu(-s) ** 2, sigma).mean()


def offset_magnitude(offsets: torch.Tensor) -> torch.Tensor:
    """``mean_i |d_i|^2`` (mm^2) of rest-pose offsets (V, 3): the coupling of ``N_bar_k`` to
    the MCS (``d = N_bar_k - N_bar_mcs``), or the size of the MCS's detail off the shape
    space."""
    return (offsets ** 2).sum(-1).mean() * MM2


def offset_laplacian(offsets: torch.Tensor,
                     laplacian: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """``mean_i |Delta d_i|^2`` (mm^2): the uniform graph Laplacian ``laplacian`` (paper Eq.
    19's operator, :meth:`clothcap_torch.geometry.linear_maps.LinearMap.uniform_laplacian`)
    of rest-pose offsets (V, 3) over the body's edges: offsets must be smooth, so that the skin
    data cannot pull single vertices."""
    return (laplacian(offsets) ** 2).sum(-1).mean() * MM2


def knee_hinge(pose: torch.Tensor, knees: torch.Tensor) -> torch.Tensor:
    """``sum_j (r_jy^2 + r_jz^2)`` (B,) in rad^2 over the knee joints ``knees`` (J,) of the
    axis-angle pose (B, 3K), ``r_j`` joint j's axis-angle vector: zero for a knee that turns
    about its x axis only, the flexion axis of the SMPL family's joint frames. A knee hardly
    bends sideways or twists; under a skirt nothing else says so (docs/decisions.md)."""
    joints = pose.view(pose.shape[0], -1, 3)[:, knees]
    return (joints[..., 1:] ** 2).sum((-1, -2))


__all__ = ["knee_hinge", "offset_laplacian", "offset_magnitude", "outside_cloth",
           "signed_cloth_distance", "tight_to_cloth"]
