"""Fixed barycentric points on a mesh, the corresponding surface points of every data term.

Between correspondence updates each scan point ``s_n`` corresponds to the point
``A(f_n, b_n) = sum_k b_nk v_{f_n,k}`` of the mesh A (paper Eq. 4): a linear map of the
vertices, one row of three barycentric weights per point. :class:`SurfacePoints` holds it as a
sparse (N, V) CSR matrix ``W`` (and its transpose, for the gradient ``W^T g``), built once per
correspondence update and applied at every energy evaluation. On CPU the gather
``vertices[faces[face_ids]]`` and its scatter-add backward cost about 4x the two sparse
products (``scripts/benchmark.py``'s rows and docs/decisions.md give the measured figures).
"""

from __future__ import annotations

import warnings

import torch


class _Interpolate(torch.autograd.Function):
    """``W @ vertices`` with the gradient ``W^T @ grad`` from the stored transpose (torch's
    own backward of a sparse product transposes ``W`` at every call)."""

    @staticmethod
    def forward(ctx, vertices: torch.Tensor, matrix: torch.Tensor,
                transposed: torch.Tensor) -> torch.Tensor:
        ctx.transposed = transposed
        return matrix @ vertices

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return ctx.transposed @ grad.contiguous(), None, None


class SurfacePoints:
    """The barycentric points ``(N, 3)`` of ``face_ids`` (N,) into ``faces`` (F, 3) with
    weights ``bary`` (N, 3), as a function of a mesh's vertices ``(V, 3)``
    (``num_vertices`` = V); differentiable in the vertices (not in ``bary``, which stays
    fixed). Dtype and device follow ``bary``."""

    def __init__(self, faces: torch.Tensor, face_ids: torch.Tensor, bary: torch.Tensor,
                 num_vertices: int) -> None:
        n = len(face_ids)
        corners, order = faces[face_ids].sort(dim=1)      # CSR wants sorted columns per row
        values = bary.detach().gather(1, order).reshape(-1)
        rows = torch.arange(0, 3 * n + 1, 3, device=bary.device)
        with warnings.catch_warnings():   # torch calls its CSR support beta, once a process
            warnings.filterwarnings("ignore", "Sparse CSR tensor support is in beta")
            self.matrix = torch.sparse_csr_tensor(rows, corners.reshape(-1), values,
                                                  (n, num_vertices), check_invariants=False)
            by_column = self.matrix.to_sparse_csc()
            self.transposed = torch.sparse_csr_tensor(
                by_column.ccol_indices(), by_column.row_indices(), by_column.values(),
                (num_vertices, n), check_invariants=False)
        self.num_vertices = num_vertices

    def __len__(self) -> int:
        return self.matrix.shape[0]

    def __call__(self, vertices: torch.Tensor) -> torch.Tensor:
        if vertices.shape != (self.num_vertices, 3):
            raise ValueError(f"surface points of a mesh of {self.num_vertices} vertices "
                             f"(V, 3), got vertices of shape {tuple(vertices.shape)}")
        return _Interpolate.apply(vertices, self.matrix, self.transposed)


__all__ = ["SurfacePoints"]
