"""Closest points on a triangle mesh: a compiled BVH (fcpw) finds the face, torch finds the point.

The BVH query runs under no_grad and returns, per query point, the index of the nearest face.
:func:`closest_point_on_triangles` then computes the exact closest point and its barycentric
coordinates on that face (Ericson, *Real-Time Collision Detection*, 5.1.5), vectorised in torch,
so a data term can keep the barycentrics fixed and stay differentiable in the mesh vertices.
"""

from __future__ import annotations

import numpy as np
import torch

from ..errors import ClothCapError


class MeshIndex:
    """A BVH over one triangle mesh for nearest-face queries.

    Args:
        vertices: (V, 3) positions (any float array or tensor; metres).
        faces: (F, 3) triangle indices.
    """

    def __init__(self, vertices, faces) -> None:
        import fcpw

        v = np.asfortranarray(np.asarray(torch.as_tensor(vertices).detach().cpu(),
                                         dtype=np.float32))
        f = np.asfortranarray(np.asarray(torch.as_tensor(faces).cpu(), dtype=np.int32))
        if len(f) == 0 or v.ndim != 2 or v.shape[1] != 3:
            raise ClothCapError("mesh for closest-point queries", expected="(V, 3) vertices "
                                "and at least one face", got=f"{v.shape} vertices, {f.shape} "
                                "faces")
        self._fcpw = fcpw
        self.scene = fcpw.scene_3D()
        self.scene.set_object_count(1)
        self.scene.set_object_vertices(v, 0)
        self.scene.set_object_triangles(f, 0)
        self.scene.build(fcpw.aggregate_type.bvh_surface_area, True)

    def nearest_faces(self, points, max_distance: float = float("inf")) -> np.ndarray:
        """(N,) int64 index of the nearest face of each point (-1 beyond ``max_distance``)."""
        q = np.asfortranarray(np.asarray(torch.as_tensor(points).detach().cpu(),
                                         dtype=np.float32))
        hits = self._fcpw.interaction_3D_list()
        radii = np.full(len(q), max_distance ** 2 if np.isfinite(max_distance) else np.inf,
                        dtype=np.float32)
        self.scene.find_closest_points(q, radii, hits)
        return np.fromiter((h.primitive_index for h in hits), dtype=np.int64, count=len(q))


def closest_point_on_triangles(points: torch.Tensor, triangles: torch.Tensor
                               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact closest point on each triangle.

    Args:
        points: (N, 3); triangles: (N, 3, 3) vertices a, b, c of the triangle of each point.
    Returns:
        closest points (N, 3) and their barycentric coordinates (N, 3) (weights of a, b, c).
    """
    a, b, c = triangles.unbind(1)
    ab, ac, ap = b - a, c - a, points - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = points - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = points - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    eps = torch.finfo(points.dtype).tiny
    one, zero = torch.ones_like(d1), torch.zeros_like(d1)

    def safe(x: torch.Tensor) -> torch.Tensor:
        return torch.where(x.abs() > eps, x, torch.full_like(x, eps))

    # inside the face
    denom = safe(va + vb + vc)
    v_in, w_in = vb / denom, vc / denom
    bary = torch.stack([1 - v_in - w_in, v_in, w_in], -1)
    # edges and vertices, in the reverse order of precedence so the first region wins
    regions = [
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),        # edge bc
         lambda: torch.stack([zero, 1 - (d4 - d3) / safe((d4 - d3) + (d5 - d6)),
                              (d4 - d3) / safe((d4 - d3) + (d5 - d6))], -1)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0),                  # edge ac
         lambda: torch.stack([1 - d2 / safe(d2 - d6), zero, d2 / safe(d2 - d6)], -1)),
        ((d6 >= 0) & (d5 <= d6), lambda: torch.stack([zero, zero, one], -1)),  # vertex c
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0),                  # edge ab
         lambda: torch.stack([1 - d1 / safe(d1 - d3), d1 / safe(d1 - d3), zero], -1)),
        ((d3 >= 0) & (d4 <= d3), lambda: torch.stack([zero, one, zero], -1)),  # vertex b
        ((d1 <= 0) & (d2 <= 0), lambda: torch.stack([one, zero, zero], -1)),  # vertex a
    ]
    for mask, value in regions:
        bary = torch.where(mask[:, None], value(), bary)
    closest = (bary[..., None] * triangles).sum(1)
    return closest, bary


def closest_points(index: MeshIndex, vertices: torch.Tensor, faces: torch.Tensor,
                   points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Nearest face ids (N,), closest points (N, 3) and barycentrics (N, 3) of ``points`` on
    the mesh (``index`` built over the same vertices and faces)."""
    face_ids = torch.as_tensor(index.nearest_faces(points), device=points.device)
    tri = vertices[faces[face_ids]]
    closest, bary = closest_point_on_triangles(points, tri)
    return face_ids, closest, bary


class SurfaceIndex:
    """One triangle mesh (numpy, float64) with its BVH and face normals, built once for many
    closest-point and inside queries (building the BVH costs more than a query)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.index = MeshIndex(self.vertices, self.faces)
        self.normals = face_normals(self.vertices, self.faces)

    def closest(self, points: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Nearest face (N,), barycentrics (N, 3), distance (N,) and closest point (N, 3) of
        points (N, 3)."""
        pts = torch.as_tensor(np.asarray(points, dtype=np.float64))
        ids = torch.as_tensor(self.index.nearest_faces(pts))
        tri = torch.as_tensor(self.vertices)[torch.as_tensor(self.faces)[ids]]
        closest, bary = closest_point_on_triangles(pts, tri)
        return (ids.numpy(), bary.numpy(), (closest - pts).norm(dim=1).numpy(),
                closest.numpy())

    def depth(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Depth (N,) of points inside this closed, outward-oriented mesh (m; 0 outside) and
        the outward normal (N, 3) of the nearest face."""
        face, _, dist, closest = self.closest(points)
        normal = self.normals[face]
        inside = ((np.asarray(points, np.float64) - closest) * normal).sum(1) < 0
        return np.where(inside, dist, 0.0), normal


def closest_on_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest face (N,), barycentrics (N, 3) and distance (N,) of points (N, 3) on a mesh
    (numpy in, numpy out, float64)."""
    return SurfaceIndex(vertices, faces).closest(points)[:3]


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit face normals (F, 3) (right-handed vertex order)."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-15)


def penetration_depth(points: np.ndarray, body: np.ndarray, faces: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Depth (N,) of points inside a closed, outward-oriented mesh (m; 0 outside) and the
    outward normal (N, 3) of the nearest face."""
    return SurfaceIndex(body, faces).depth(points)
