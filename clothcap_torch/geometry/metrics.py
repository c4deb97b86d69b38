"""Fit metrics shared by the stages, the evaluators and the report: scan-to-mesh distances
and flipped faces (a layer below ``stages``, so that ``eval`` and ``viz`` need no stage)."""

from __future__ import annotations

import numpy as np
import torch

from .closest import MeshIndex, closest_point_on_triangles


def scan_to_mesh(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor
                 ) -> np.ndarray:
    """Distance (N,) of every scan point to the mesh, metres (exact, via the BVH)."""
    with torch.no_grad():
        index = MeshIndex(vertices.cpu(), faces.cpu())
        ids = torch.as_tensor(index.nearest_faces(points.cpu()), device=points.device)
        closest, _ = closest_point_on_triangles(points, vertices[faces[ids]])
        return (closest - points).norm(dim=1).cpu().numpy()


def flipped_faces(vertices: torch.Tensor, reference: torch.Tensor, faces: torch.Tensor,
                  sliver: float = 0.05) -> int:
    """Faces whose normal turned by more than 90 degrees from the reference mesh's. Slivers
    (reference area below ``sliver`` times the median face area) are not counted: their normals
    are numerically undefined."""
    def cross(v: torch.Tensor) -> torch.Tensor:
        tri = v[faces]
        return torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])

    with torch.no_grad():
        ref = cross(reference)
        area = ref.norm(dim=1)
        counted = area > sliver * area.median()
        return int((((cross(vertices) * ref).sum(1) < 0) & counted).sum())


__all__ = ["flipped_faces", "scan_to_mesh"]
