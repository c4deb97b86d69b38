"""What the single-mesh energies need of the body model's mesh (:class:`Topology`, built once) and
of the scan: each scan point's nearest face on the current surface (a BVH query under no_grad,
the distance staying differentiable through the barycentric point on the mesh) and, for the
reverse (model-to-scan) term, each surface vertex's nearest scan point."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from pykdtree.kdtree import KDTree

from ...body import BodyModel
from ...body.parts import PART_INDEX
from ...geometry.closest import MeshIndex, closest_point_on_triangles
from ...geometry.linear_maps import LinearMap
from ...geometry.topology import surface_face_mask, unique_edges


# ----- set-up shared by both stages --------------------------------------------------------
@dataclass
class Topology:
    """What the energies need of the body model's mesh, built once."""

    faces: torch.Tensor           # (F, 3) all faces
    surface_faces: torch.Tensor   # faces a scan can see (no mouth / eye sockets)
    edges: torch.Tensor           # (E, 2) unique edges
    edge_weights: torch.Tensor    # (E,) coupling weight per edge
    edge_scale: torch.Tensor      # (E,) squared rest edge lengths of the template, m^2
    degree: torch.Tensor          # (V,) neighbours of each vertex
    differences: LinearMap        # x_i - x_j of every edge, (V, 3) -> (E, 3)
    laplacian: LinearMap          # the uniform graph Laplacian over the edges, (V, 3) -> (V, 3)

    @classmethod
    def of(cls, model: BodyModel, extremity_weight: float) -> "Topology":
        data = model.data
        faces = torch.as_tensor(data.faces)
        keep = surface_face_mask(data.faces, data.interior_mask)
        edges = unique_edges(data.faces)
        parts = data.part_labels
        extremity = np.isin(parts, [PART_INDEX[p] for p in ("head", "hand_l", "hand_r",
                                                            "foot_l", "foot_r")])
        vw = np.where(extremity, extremity_weight, 1.0)
        ew = 0.5 * (vw[edges[:, 0]] + vw[edges[:, 1]])
        scale = np.linalg.norm(data.v_template[edges[:, 0]]
                               - data.v_template[edges[:, 1]], axis=1) ** 2
        degree = np.bincount(edges.reshape(-1), minlength=data.num_vertices)
        dtype, device = model.v_template.dtype, model.v_template.device
        edges_t = torch.as_tensor(edges).to(device)
        degree_t = torch.as_tensor(degree, dtype=dtype, device=device)
        return cls(faces.to(device), torch.as_tensor(data.faces[keep]).to(device), edges_t,
                   torch.as_tensor(ew, dtype=dtype, device=device),
                   torch.as_tensor(scale, dtype=dtype, device=device), degree_t,
                   LinearMap.edge_differences(edges_t, data.num_vertices, dtype),
                   LinearMap.uniform_laplacian(edges_t, degree_t))


@dataclass
class Correspondences:
    face_ids: torch.Tensor    # (N,) into the faces searched (Topology.surface_faces, a part's)
    bary: torch.Tensor        # (N, 3)
    valid: torch.Tensor       # (N,) float, 0 for points beyond the search radius
    surface: LinearMap        # the N barycentric points as a function of the vertices


def find_correspondences(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor,
                         radius: float) -> Correspondences:
    """Nearest face of every point on the mesh (BVH, no_grad), the barycentric
    coordinates of its closest point there, and those points as a function of the vertices
    (:meth:`LinearMap.barycentric`, what the data terms evaluate)."""
    with torch.no_grad():
        verts = vertices.detach()
        index = MeshIndex(verts.cpu(), faces.cpu())
        ids = torch.as_tensor(index.nearest_faces(points.cpu(), radius), device=points.device)
        valid = ids >= 0
        ids = ids.clamp(min=0)
        _, bary = closest_point_on_triangles(points, verts[faces[ids]])
    return Correspondences(ids, bary, valid.to(points.dtype),
                           LinearMap.barycentric(faces, ids, bary, len(verts)))


class ReverseMatch:
    """The scan side of the reverse data term: a kd-tree over the scan points an optimiser
    uses, and the surface vertices that take part (``subset``)."""

    def __init__(self, points: torch.Tensor, subset: torch.Tensor) -> None:
        self.points = points
        self.tree = KDTree(np.ascontiguousarray(points.detach().cpu().numpy(),
                                                dtype=np.float32))
        self.subset = subset

    def targets(self, vertices: torch.Tensor) -> torch.Tensor:
        """(M, 3) the nearest scan point of each subset vertex of ``vertices`` (V, 3)."""
        v = vertices.detach()[self.subset].cpu().numpy().astype(np.float32)
        _, idx = self.tree.query(np.ascontiguousarray(v))
        return self.points[torch.as_tensor(idx.astype(np.int64), device=self.points.device)]


__all__ = ["Correspondences", "ReverseMatch", "Topology", "find_correspondences"]
