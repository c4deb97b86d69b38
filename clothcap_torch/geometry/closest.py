"""Closest points on a triangle mesh: a compiled BVH (fcpw) finds the face, torch finds the point.

The BVH query runs under no_grad and returns, per query point, the index of the nearest face.
:func:`closest_point_on_triangles` then computes the exact closest point and its barycentric
coordinates on that face (Ericson, *Real-Time Collision Detection*, 5.1.5), vectorised in torch,
so a data term can keep the barycentrics fixed and stay differentiable in the mesh vertices.
"""

from __future__ import annotations

import math
import operator

import numpy as np
import torch

from ..errors import ClothCapError
from ..timing import timed


_PRIMITIVE = operator.attrgetter("primitive_index")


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
        with timed("correspondences"):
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
        with timed("correspondences"):
            self.scene.find_closest_points(q, radii, hits)
            # fcpw hands back a list of objects; attrgetter reads them in C, twice as fast
            # as a generator expression
            return np.fromiter(map(_PRIMITIVE, hits), dtype=np.int64, count=len(q))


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
        self._pseudo: tuple[np.ndarray, np.ndarray] | None = None   # built on first use
        self._winding: WindingIndex | None = None

    def closest(self, points: np.ndarray, reach: float = float("inf")
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Nearest face (N,), barycentrics (N, 3), distance (N,) and closest point (N, 3) of
        points (N, 3). A finite ``reach`` (m) bounds the search (faster): a point farther
        from every face gets face -1, distance inf and NaN barycentrics and closest point."""
        pts = torch.as_tensor(np.asarray(points, dtype=np.float64))
        ids = torch.as_tensor(self.index.nearest_faces(pts, reach))
        found = ids >= 0
        tri = torch.as_tensor(self.vertices)[torch.as_tensor(self.faces)[ids.clamp(min=0)]]
        closest, bary = closest_point_on_triangles(pts, tri)
        dist = (closest - pts).norm(dim=1)
        if not bool(found.all()):
            closest[~found], bary[~found], dist[~found] = float("nan"), float("nan"), \
                float("inf")
        return ids.numpy(), bary.numpy(), dist.numpy(), closest.numpy()

    def normal(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The outward normal (N, 3) at the closest point of each of points (N, 3): the face's
        inside a face, the angle-weighted pseudo-normal at an edge or a vertex (Baerentzen and
        Aanaes 2005); and the distance (N,) and closest point (N, 3)."""
        face, bary, dist, closest = self.closest(points)
        if self._pseudo is None:
            self._pseudo = pseudo_normals(self.vertices, self.faces, self.normals)
        vertex_normals, edge_normals = self._pseudo
        count = (bary > 1e-9).sum(1)            # the closest point's barycentric support
        normal = self.normals[face]
        edge = count == 2                       # on the edge opposite the zero coordinate
        normal[edge] = edge_normals[face[edge], np.argmin(bary[edge], axis=1)]
        corner = count == 1
        normal[corner] = vertex_normals[self.faces[face[corner], np.argmax(bary[corner], axis=1)]]
        return normal, dist, closest

    def depth(self, points: np.ndarray, confirm: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Depth (N,) of points inside this closed, outward-oriented mesh (m; 0 outside) and
        the outward normal (N, 3) at the closest point (:meth:`normal`). With ``confirm`` a
        point the normal calls inside is confirmed by its winding number: a posed body folds
        over itself at creases (the front of an ankle, behind a knee), where no normal tells
        inside from out; without, the normal alone decides (fast, for pushing garments out,
        where a vertex pushed out of a fold moves a little and no harm is done)."""
        points = np.asarray(points, np.float64)
        normal, dist, closest = self.normal(points)
        inside = ((points - closest) * normal).sum(1) < 0
        if confirm and inside.any():
            inside[inside] = self.winding.numbers(points[inside]) > 0.5
        return np.where(inside, dist, 0.0), normal

    @property
    def winding(self) -> "WindingIndex":
        if self._winding is None:
            self._winding = WindingIndex(self.vertices, self.faces)
        return self._winding


def closest_on_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest face (N,), barycentrics (N, 3) and distance (N,) of points (N, 3) on a mesh
    (numpy in, numpy out, float64)."""
    return SurfaceIndex(vertices, faces).closest(points)[:3]


def _solid_angles(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Signed solid angle (M,) of each triangle ``tri`` (M, 3, 3) seen from its point
    ``points`` (M, 3) (van Oosterom and Strackee 1983)."""
    rel = tri - points[:, None, :]
    a, b, c = rel[:, 0], rel[:, 1], rel[:, 2]
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    det = (a * np.cross(b, c)).sum(-1)
    den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
    return 2.0 * np.arctan2(det, den)


class WindingIndex:
    """Generalized winding numbers with respect to one triangle mesh (Jacobson et al. 2013): 1
    inside a closed outward-oriented mesh, 0 outside, -1 in a pocket where a posed body's
    surface folded over itself (nearly so for a mesh with small holes, the mouth and eyes, far
    from the points). The faces are grouped in cells of ``cell`` metres; a cell farther than
    twice its radius from a point counts by its dipole (area vector over the squared distance:
    Barill et al. 2018, order one), a nearer one triangle by triangle."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, cell: float = 0.05) -> None:
        self.tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
        centre = self.tri.mean(1)
        area = 0.5 * np.cross(self.tri[:, 1] - self.tri[:, 0], self.tri[:, 2] - self.tri[:, 0])
        _, cell_of = np.unique(np.floor(centre / cell).astype(np.int64), axis=0,
                               return_inverse=True)
        cell_of = cell_of.reshape(-1)
        self.count = np.bincount(cell_of)
        weight = np.linalg.norm(area, axis=1) + 1e-30
        self.middle = np.stack([np.bincount(cell_of, weight * centre[:, k]) for k in range(3)],
                               1) / np.bincount(cell_of, weight)[:, None]
        self.dipole = np.stack([np.bincount(cell_of, area[:, k]) for k in range(3)], 1)
        reach = np.linalg.norm(self.tri - self.middle[cell_of][:, None], axis=2).max(1)
        self.radius = np.zeros(len(self.count))
        np.maximum.at(self.radius, cell_of, reach)
        self.order = np.argsort(cell_of, kind="stable")
        self.first = np.concatenate([[0], np.cumsum(self.count)])

    def numbers(self, points: np.ndarray, chunk: int = 500_000) -> np.ndarray:
        """Winding numbers (N,) of points (N, 3)."""
        points = np.asarray(points, np.float64)
        offset = self.middle[None] - points[:, None]                          # (N, C, 3)
        dist = np.linalg.norm(offset, axis=2)
        near = dist < 2.0 * self.radius[None]
        far = np.where(near, 0.0, (offset * self.dipole[None]).sum(2)
                       / np.maximum(dist, 1e-12) ** 3)
        total = far.sum(1)
        point, near_cell = np.nonzero(near)              # every (point, near cell) pair, then
        sizes = self.count[near_cell]                    # every (point, face of that cell)
        starts = np.repeat(self.first[near_cell] - np.cumsum(sizes) + sizes, sizes)
        face = self.order[np.arange(sizes.sum()) + starts]
        point = np.repeat(point, sizes)
        for lo in range(0, len(face), chunk):
            part = slice(lo, lo + chunk)
            total += np.bincount(point[part], _solid_angles(points[point[part]],
                                                            self.tri[face[part]]),
                                 minlength=len(points))
        return total / (4.0 * math.pi)


def pseudo_normals(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Angle-weighted vertex normals (V, 3) and, per face and corner k, the normal of the edge
    opposite k (F, 3, 3): the mean of the normals of the faces sharing it (unit; Baerentzen
    and Aanaes 2005, the normals whose sign test is exact on a closed mesh)."""
    tri = vertices[faces]
    vertex = np.zeros_like(vertices)
    for k in range(3):
        a = tri[:, (k + 1) % 3] - tri[:, k]
        b = tri[:, (k + 2) % 3] - tri[:, k]
        cos = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1),
                                          1e-15)
        np.add.at(vertex, faces[:, k], np.arccos(np.clip(cos, -1.0, 1.0))[:, None] * normals)
    opposite = np.stack([np.sort(faces[:, [(k + 1) % 3, (k + 2) % 3]], axis=1)
                         for k in range(3)], axis=1)          # (F, 3, 2)
    _, inverse = np.unique(opposite.reshape(-1, 2), axis=0, return_inverse=True)
    summed = np.zeros((inverse.max() + 1, 3))
    np.add.at(summed, inverse.reshape(-1), np.repeat(normals, 3, axis=0))
    edge = summed[inverse.reshape(-1)].reshape(len(faces), 3, 3)

    def unit(x: np.ndarray) -> np.ndarray:
        return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-15)
    return unit(vertex), unit(edge)


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals (V, 3) of a triangle mesh, in torch (a vertex in no
    face gets 0)."""
    tri = vertices[faces]
    fn = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = torch.zeros_like(vertices)
    for k in range(3):
        normals.index_add_(0, faces[:, k], fn)
    return normals / normals.norm(dim=1, keepdim=True).clamp(min=1e-15)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit face normals (F, 3) (right-handed vertex order)."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-15)


def penetration_depth(points: np.ndarray, body: np.ndarray, faces: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Depth (N,) of points inside a closed, outward-oriented mesh (m; 0 outside) and the
    outward normal (N, 3) at the closest point (:meth:`SurfaceIndex.depth`)."""
    return SurfaceIndex(body, faces).depth(points)
