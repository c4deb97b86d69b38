"""The optimiser every stage runs: ``torch.optim.LBFGS`` with a strong-Wolfe line search, a
non-finite step undone, and one :class:`RoundRecord` per round of a fit, the format of every
stage's ``*_energies.json``.

A fit is a sequence of rounds; each round refreshes its correspondences (the nearest surface
point of each scan point, under no_grad), then runs LBFGS on the energy with those
correspondences fixed: :func:`run_round` times both and records the result."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any, Callable

import torch

from .timing import timed


@dataclass
class RoundRecord:
    """One round of a fit: its energies after LBFGS and where its time went (seconds:
    the BVH correspondence query, the energy + gradient evaluations, and in all)."""

    phase: str
    sigma: float
    iterations: int
    energies: dict[str, float]
    seconds: float
    correspondence_seconds: float = 0.0
    evaluation_seconds: float = 0.0
    evaluations: int = 0


def make_lbfgs(params: list[torch.Tensor], iterations: int, history: int = 20
               ) -> torch.optim.LBFGS:
    """``torch.optim.LBFGS`` with strong-Wolfe line search and ``history`` curvature pairs.
    One optimiser is kept over all the rounds of a phase: its curvature history survives the
    correspondence updates (which change the energy only a little), and that is what lets it
    scale pose and shape steps."""
    return torch.optim.LBFGS(params, lr=1.0, max_iter=iterations, history_size=history,
                             line_search_fn="strong_wolfe", tolerance_grad=1e-12,
                             tolerance_change=1e-14)


def run_lbfgs(optimizer: torch.optim.LBFGS, energy: Callable[[], dict[str, torch.Tensor]]
           ) -> tuple[dict[str, float], float, int]:
    """``optimizer.max_iter`` LBFGS iterations on ``energy``'s total: the final terms, the
    seconds spent evaluating energy and gradient, and the number of evaluations.

    A step that leaves the parameters non-finite, or a line search that fails on a NaN energy
    (one that overshot into a region where a term is undefined; seen in multi-cloth stage 1
    on a 6k-point scan, which then tracked NaN vertices as done), is undone:
    the parameters go back to where the call started and the optimiser's history is cleared,
    so the next round starts afresh from finite values instead of carrying NaN on."""
    params = [p for group in optimizer.param_groups for p in group["params"]]
    saved = [p.detach().clone() for p in params]
    spent = [0.0, 0]

    def closure():
        start = time.perf_counter()
        optimizer.zero_grad()
        terms = energy()
        total = sum(terms.values())
        total.backward()
        spent[0] += time.perf_counter() - start
        spent[1] += 1
        return total

    try:
        optimizer.step(closure)
        diverged = not all(bool(torch.isfinite(p).all()) for p in params)
    except IndexError:   # torch's strong-Wolfe search fails so when the energy turns NaN
        diverged = True
    if diverged:
        with torch.no_grad():
            for p, before in zip(params, saved):
                p.copy_(before)
        optimizer.state.clear()
    with torch.no_grad():
        terms = energy()
    return {k: float(v) for k, v in terms.items()}, spent[0], spent[1]


def run_round(optimizer: torch.optim.LBFGS, phase: str, sigma: float,
              refresh: Callable[[], Callable[[], dict[str, torch.Tensor]]],
              scale: float = 1.0) -> RoundRecord:
    """One round of a fit: ``refresh()`` (under no_grad) finds the round's correspondences
    and returns the energy with them fixed; :func:`run_lbfgs` minimises it over the
    optimiser's parameters (which require grad only meanwhile). The record holds the terms
    times ``scale`` (a stage that optimises a normalised energy records the paper's scale)
    and the seconds spent on the refresh, the evaluations and in all."""
    params = optimizer.param_groups[0]["params"]
    start = time.perf_counter()
    with torch.no_grad(), timed("correspondences"):
        energy = refresh()
    query = time.perf_counter() - start
    for p in params:
        p.requires_grad_(True)
    with timed("optimisation"):
        terms, evaluating, evaluations = run_lbfgs(optimizer, energy)
    for p in params:
        p.requires_grad_(False)
    return RoundRecord(phase, sigma, optimizer.defaults["max_iter"],
                       {k: v * scale for k, v in terms.items()}, time.perf_counter() - start,
                       query, evaluating, evaluations)


def records(history: list[RoundRecord]) -> list[dict[str, Any]]:
    """A fit's rounds as the JSON of its ``*_energies.json``."""
    return [asdict(r) for r in history]


__all__ = ["RoundRecord", "make_lbfgs", "records", "run_lbfgs", "run_round"]
