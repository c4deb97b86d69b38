"""The garment MRF (paper 5.2, Eq. 11 and 14): unary costs plus a Potts term on a graph.

    E(l) = sum_i U_i(l_i) + w_pair * sum_{(i, j) in edges} w_ij [l_i != l_j]        (Eq. 11, 14)

minimised by alpha-expansion (Boykov, Veksler and Zabih 2001) where every expansion move is one
s-t min cut solved with PyMaxflow. Potts is a metric, so every move is submodular, the result
is a local minimum with respect to expansion moves, and its energy is within a factor 2 of the
global minimum. :func:`solve_exhaustive` is the reference on tiny graphs (tests).

Arrays are numpy: ``unary (V, L)`` float64, ``edges (E, 2)`` int64 node pairs (each undirected
edge once), ``edge_weights (E,)`` non-negative.
"""

from __future__ import annotations

import itertools

import maxflow
import numpy as np

from ..errors import ClothCapError


def energy(labels: np.ndarray, unary: np.ndarray, edges: np.ndarray,
           edge_weights: np.ndarray) -> float:
    """E(l) of Eq. 11: ``sum_i unary[i, l_i] + sum_e edge_weights[e] [l_a != l_b]``."""
    data = unary[np.arange(len(labels)), labels].sum()
    pair = edge_weights[labels[edges[:, 0]] != labels[edges[:, 1]]].sum()
    return float(data + pair)


def _check(unary: np.ndarray, edges: np.ndarray, edge_weights: np.ndarray) -> None:
    if unary.ndim != 2 or unary.shape[1] < 1 or not np.isfinite(unary).all():
        raise ClothCapError("MRF unary costs", expected="a finite (V, L) array",
                            got=f"shape {unary.shape}, finite={np.isfinite(unary).all()}")
    if edges.ndim != 2 or edges.shape[1] != 2 or len(edge_weights) != len(edges):
        raise ClothCapError("MRF edges", expected="(E, 2) node pairs and (E,) weights",
                            got=f"{edges.shape} and {edge_weights.shape}")
    if (edge_weights < 0).any():
        raise ClothCapError("MRF edge weights", expected="non-negative Potts weights",
                            got=f"minimum {edge_weights.min()}")


def expansion_move(labels: np.ndarray, alpha: int, unary: np.ndarray, edges: np.ndarray,
                   edge_weights: np.ndarray) -> np.ndarray:
    """The optimal alpha-expansion of ``labels``: every node keeps its label or takes alpha.

    Binary variable x_i = 1 means "take alpha". The pairwise cost of an edge as a function of
    (x_i, x_j) is A=V(l_i,l_j), B=V(l_i,alpha), C=V(alpha,l_j), D=0, written as
    A + (C-A) x_i + (D-C) x_j + (B+C-A-D)(1-x_i) x_j; the last coefficient is >= 0 for Potts,
    so it is a directed edge i -> j (paid when i is on the source side, x_i = 0, and j on the
    sink side, x_j = 1). A node on the sink side takes alpha.
    """
    n = len(labels)
    graph = maxflow.Graph[float](n, len(edges))
    nodes = graph.add_nodes(n)
    cost_keep = unary[np.arange(n), labels].astype(np.float64)   # cost of x_i = 0
    cost_alpha = unary[:, alpha].astype(np.float64).copy()        # cost of x_i = 1
    i, j = edges[:, 0], edges[:, 1]
    li, lj = labels[i], labels[j]
    a = edge_weights * (li != lj)
    b = edge_weights * (li != alpha)
    c = edge_weights * (lj != alpha)
    np.add.at(cost_alpha, i, c - a)          # (C - A) x_i
    np.add.at(cost_alpha, j, -c)             # (D - C) x_j with D = 0
    pair = b + c - a                          # >= 0 (triangle inequality of Potts)
    # terminal edges: source capacity is paid when the node ends on the sink side (x = 1)
    shift = np.minimum(cost_keep, cost_alpha)
    graph.add_grid_tedges(nodes, cost_alpha - shift, cost_keep - shift)
    keep = pair > 0
    graph.add_edges(i[keep], j[keep], pair[keep], np.zeros(int(keep.sum())))
    graph.maxflow()
    take = graph.get_grid_segments(nodes)
    out = labels.copy()
    out[take] = alpha
    return out


def alpha_expansion(unary: np.ndarray, edges: np.ndarray, edge_weights: np.ndarray,
                    init: np.ndarray | None = None, max_cycles: int = 10
                    ) -> tuple[np.ndarray, float, int]:
    """Minimise Eq. 11 by cycles of expansion moves until no move lowers the energy.

    Returns:
        ``(labels (V,) int64, energy, cycles run)``.
    """
    unary = np.asarray(unary, dtype=np.float64)
    edges = np.asarray(edges, dtype=np.int64)
    edge_weights = np.asarray(edge_weights, dtype=np.float64)
    _check(unary, edges, edge_weights)
    labels = (np.argmin(unary, axis=1) if init is None else np.asarray(init)).astype(np.int64)
    best = energy(labels, unary, edges, edge_weights)
    cycles = 0
    for cycles in range(1, max_cycles + 1):
        improved = False
        for alpha in range(unary.shape[1]):
            proposal = expansion_move(labels, alpha, unary, edges, edge_weights)
            value = energy(proposal, unary, edges, edge_weights)
            if value < best - 1e-9 * max(1.0, abs(best)):
                labels, best, improved = proposal, value, True
        if not improved:
            break
    return labels, best, cycles


def solve_exhaustive(unary: np.ndarray, edges: np.ndarray, edge_weights: np.ndarray
                     ) -> tuple[np.ndarray, float]:
    """The global minimum of Eq. 11 by enumerating every labelling (L^V <= 2e5: tests only)."""
    unary = np.asarray(unary, dtype=np.float64)
    n, num_labels = unary.shape
    if num_labels ** n > 200_000:
        raise ClothCapError("exhaustive MRF solver", expected="L^V <= 200000",
                            got=f"{num_labels}^{n}", fix="use alpha_expansion")
    best, best_labels = np.inf, None
    for combo in itertools.product(range(num_labels), repeat=n):
        labels = np.array(combo)
        value = energy(labels, unary, edges, edge_weights)
        if value < best:
            best, best_labels = value, labels
    return best_labels, float(best)
