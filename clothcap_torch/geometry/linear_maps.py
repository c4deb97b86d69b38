"""Fixed linear maps of per-vertex values, as sparse matrices: what the energies apply to the
vertices at every evaluation and never change between correspondence updates.

- :meth:`LinearMap.barycentric`: the corresponding surface points of a data term. Between
  correspondence updates each scan point ``s_n`` corresponds to
  ``A(f_n, b_n) = sum_k b_nk v_{f_n,k}`` on the mesh A (paper Eq. 4), a row of three
  barycentric weights per point; built once per update.
- :meth:`LinearMap.edge_differences`: ``x_i - x_j`` of every edge (the coupling terms, paper
  Eq. 5 and 18) and :meth:`LinearMap.uniform_laplacian`: ``x_i - mean_{j ~ i} x_j`` over a
  mesh's edges (the operator of paper Eq. 19, of the single mesh's displacement smoothness
  and of the undressing's offsets); built once a stage.

A map holds its (N, V) CSR matrix ``W`` and the transpose, so that the gradient is
``W^T g``. On a CPU a gather ``x[ids]`` or ``index_add_`` and their scatter-add backward cost
several times the two sparse products (``scripts/benchmark.py --only data_term``;
docs/decisions.md has the figures).

Where a term needs the rows themselves (a face's corners, a ring's neighbours), it takes them
with :func:`gather_rows`, not ``x[ids]``.
"""

from __future__ import annotations

import contextlib
import warnings

import torch


class _Apply(torch.autograd.Function):
    """``W @ values`` with the gradient ``W^T @ grad`` from the stored transpose (torch's own
    backward of a sparse product transposes ``W`` at every call)."""

    @staticmethod
    def forward(ctx, values: torch.Tensor, matrix: torch.Tensor,
                transposed: torch.Tensor) -> torch.Tensor:
        ctx.transposed = transposed
        return matrix @ values

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return ctx.transposed @ grad.contiguous(), None, None


@contextlib.contextmanager
def _quiet_csr():
    """torch calls its CSR support beta, in a warning once a process."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Sparse CSR tensor support is in beta")
        yield


def _csr(crow: torch.Tensor, col: torch.Tensor, values: torch.Tensor,
         shape: tuple[int, int]) -> torch.Tensor:
    with _quiet_csr():
        return torch.sparse_csr_tensor(crow, col, values, shape, check_invariants=False)


class LinearMap:
    """``y = W x``: per-vertex values ``x`` (V, 3) to ``y`` (N, 3) by a fixed sparse (N, V)
    CSR matrix ``matrix``; differentiable in ``x`` (not in ``W``). Dtype and device follow
    the matrix; build one with :meth:`barycentric`, :meth:`edge_differences` or
    :meth:`uniform_laplacian`."""

    def __init__(self, matrix: torch.Tensor) -> None:
        self.matrix = matrix
        by_column = matrix.to_sparse_csc()
        self.transposed = _csr(by_column.ccol_indices(), by_column.row_indices(),
                               by_column.values(), (matrix.shape[1], matrix.shape[0]))

    @classmethod
    def barycentric(cls, faces: torch.Tensor, face_ids: torch.Tensor, bary: torch.Tensor,
                    num_vertices: int) -> "LinearMap":
        """The points ``sum_k bary[n, k] x[faces[face_ids[n], k]]`` (N, 3) of ``face_ids``
        (N,) into ``faces`` (F, 3) with barycentrics ``bary`` (N, 3), for a mesh of
        ``num_vertices`` vertices."""
        n = len(face_ids)
        corners, order = faces[face_ids].sort(dim=1)      # CSR wants sorted columns per row
        values = bary.detach().gather(1, order).reshape(-1)
        rows = torch.arange(0, 3 * n + 1, 3, device=bary.device)
        return cls(_csr(rows, corners.reshape(-1), values, (n, num_vertices)))

    @classmethod
    def from_dense(cls, matrix: torch.Tensor) -> "LinearMap":
        """The map of a dense (N, V) ``matrix``, its zeros left out (skinning weights: a vertex
        follows a few of the joints)."""
        with _quiet_csr():
            return cls(matrix.detach().to_sparse_csr())

    @classmethod
    def _from_entries(cls, rows: torch.Tensor, cols: torch.Tensor, values: torch.Tensor,
                      shape: tuple[int, int]) -> "LinearMap":
        coo = torch.sparse_coo_tensor(torch.stack([rows, cols]), values, shape,
                                      check_invariants=False).coalesce()   # sums duplicates
        with _quiet_csr():
            return cls(coo.to_sparse_csr())

    @classmethod
    def edge_differences(cls, edges: torch.Tensor, num_vertices: int,
                         dtype: torch.dtype = torch.float32) -> "LinearMap":
        """``x_i - x_j`` (E, 3) of every edge ``(i, j)`` of ``edges`` (E, 2), for a mesh of
        ``num_vertices`` vertices; on the device of ``edges``."""
        n = len(edges)
        rows = torch.arange(n, device=edges.device).repeat(2)
        ones = torch.ones(n, dtype=dtype, device=edges.device)
        return cls._from_entries(rows, torch.cat([edges[:, 0], edges[:, 1]]),
                                 torch.cat([ones, -ones]), (n, num_vertices))

    @classmethod
    def uniform_laplacian(cls, edges: torch.Tensor, degree: torch.Tensor) -> "LinearMap":
        """The uniform graph Laplacian ``x_i - (1 / d_i) sum_{j ~ i} x_j`` (V, 3) over the
        undirected ``edges`` (E, 2), ``degree`` (V,) the neighbour count ``d_i`` of each
        vertex (clamped to at least 1); dtype and device those of ``degree``."""
        v = len(degree)
        i = torch.cat([edges[:, 0], edges[:, 1]])
        j = torch.cat([edges[:, 1], edges[:, 0]])
        diagonal = torch.arange(v, device=degree.device)
        values = torch.cat([torch.ones_like(degree), -1.0 / degree.clamp(min=1)[i]])
        return cls._from_entries(torch.cat([diagonal, i]), torch.cat([diagonal, j]), values,
                                 (v, v))

    def __len__(self) -> int:
        return self.matrix.shape[0]

    def __call__(self, values: torch.Tensor) -> torch.Tensor:
        if values.ndim != 2 or values.shape[0] != self.matrix.shape[1]:
            raise ValueError(f"a linear map of {self.matrix.shape[1]} per-vertex values "
                             f"(V, 3), got values of shape {tuple(values.shape)}")
        return _Apply.apply(values, self.matrix, self.transposed)


def gather_rows(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``values[index]``: rows of ``values`` (V, D) at ``index`` (any shape of ints), shape
    ``(*index.shape, D)``, by ``index_select``. Its backward adds the gradient rows with
    ``index_add_``, deterministic on a CPU; the backward of ``values[index]`` accumulates with
    ``index_put_``, whose sum of repeated rows (a vertex in several faces) depends on the
    threads' timing with more than one thread, so two runs of one fit ended apart (measured on
    the segmentation's inner body, 2 threads: a share of points labelled right 0.9893 and
    0.9913 on one input; docs/decisions.md). It is also about half the time."""
    flat = values.index_select(0, index.reshape(-1))
    return flat.reshape(*index.shape, values.shape[-1])


__all__ = ["LinearMap", "gather_rows"]
