"""Robust pose for single-mesh alignment (not in the paper, which starts from an A-pose and
tracks slow motion): two-way matching of a posed surface to a scan, a discrete search over
limb poses, and the per-part figures that tell a lost limb.

* :class:`ScanMatch` scores posed surfaces against one scan by a robust two-way chamfer:
  scan points to their nearest surface vertex and surface vertices to their nearest scan point,
  each through Geman-McClure. It sees both a limb that left its points behind (its vertices in
  empty space) and points nobody explains.
* :func:`search_limbs` places each limb (shoulder + elbow, hip + knee) by trying a grid of joint
  rotations with the rest of the body fixed, the best kept, limb after limb. It needs no
  learned model and works from any starting pose, so it serves both the any-pose start of
  stage 1 and the re-initialisation of a lost frame.
* :func:`part_report` measures, per body region (each limb, the trunk, the head), the share of scan points farther than a
  distance from the fitted surface and how far the part's own vertices are from the scan: the
  figures a lost limb shows and a mean over all points hides.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from pykdtree.kdtree import KDTree
from scipy.spatial.transform import Rotation

from ...body.parts import PART_INDEX

#: The chains placed by the search: (joint searched on a grid, joint bent after it, parts).
LIMBS: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "arm_l": ("left_shoulder", "left_elbow", ("upper_arm_l", "forearm_l", "hand_l")),
    "arm_r": ("right_shoulder", "right_elbow", ("upper_arm_r", "forearm_r", "hand_r")),
    "leg_l": ("left_hip", "left_knee", ("thigh_l", "calf_l", "foot_l")),
    "leg_r": ("right_hip", "right_knee", ("thigh_r", "calf_r", "foot_r")),
}
#: The joints of each limb that every candidate takes from the rest pose (``reset``): the
#: collar above a shoulder and the wrist or ankle below, which a lost fit leaves anywhere.
LIMB_RESET: dict[str, tuple[str, ...]] = {
    "arm_l": ("left_collar", "left_wrist"), "arm_r": ("right_collar", "right_wrist"),
    "leg_l": ("left_ankle",), "leg_r": ("right_ankle",),
}


def _grid(*axes: tuple[float, ...]) -> np.ndarray:
    return np.array(list(itertools.product(*axes)), dtype=np.float64)


#: Absolute local rotations (axis-angle x, y, z, rad) tried for each searched joint, and the
#: bends tried for the joint after it (about y for elbows, x for knees). The arm grid spans
#: arms down to overhead, forwards and backwards; the leg grid a stride, a squat and a spread.
SHOULDER_GRID = _grid((-1.6, -0.8, 0.0, 0.8), (-1.2, -0.6, 0.0, 0.6, 1.2),
                      (-0.8, -0.3, 0.2, 0.7, 1.2, 1.7, 2.2))
ELBOW_BENDS = (0.0, -0.5, -1.0, -1.6)   # the left elbow's flexion (mirrored for the right)
HIP_GRID = _grid((-1.8, -1.2, -0.6, -0.2, 0.2, 0.6), (0.0,), (-0.5, -0.2, 0.0, 0.2, 0.5))
KNEE_BENDS = (0.0, 0.4, 0.9, 1.5, 2.1)
#: The pattern search's moves about the best grid point: +-0.25 rad along each of rotation
#: x, y, z and the bend, shrunk by half whenever none improves.
REFINE_STEPS = np.concatenate([0.25 * np.eye(4), -0.25 * np.eye(4)])


@dataclass(frozen=True)
class FixedPart:
    """The part of a posed surface a search leaves in place, as :meth:`ScanMatch.part_cost`
    needs it: each scan point's distance to its nearest vertex (N,) and each vertex's to
    its nearest scan point (F,), metres."""

    scan_to_fixed: np.ndarray
    fixed_to_scan: np.ndarray


class ScanMatch:
    """A scan (N, 3) subsampled to ``samples`` points, with a kd-tree, to score posed surfaces.

    Args:
        points: scan points, metres.
        vertex_subset: (M,) indices of the surface vertices that take part (visible ones).
        sigma: Geman-McClure bandwidth of both directions, metres.
    """

    def __init__(self, points: torch.Tensor, vertex_subset: np.ndarray, sigma: float = 0.05,
                 samples: int = 4000, seed: int = 0) -> None:
        pts = points.detach().cpu().numpy().astype(np.float32)
        if len(pts) > samples:
            pts = pts[np.random.default_rng(seed).choice(len(pts), samples, replace=False)]
        self.points = np.ascontiguousarray(pts)
        self.tree = KDTree(self.points)
        self.subset = vertex_subset
        self.sigma = sigma

    def _rho(self, dist: np.ndarray, sigma: float | None = None) -> np.ndarray:
        d2 = dist.astype(np.float64) ** 2
        return d2 / (d2 + (self.sigma if sigma is None else sigma) ** 2)

    def cost(self, vertices: torch.Tensor) -> np.ndarray:
        """(B,) two-way robust chamfer of posed surfaces ``vertices`` (B, V, 3): the mean
        Geman-McClure cost of scan points to the nearest surface vertex plus that of the
        surface's vertices to the nearest scan point, each in [0, 1)."""
        verts = vertices.detach().cpu().numpy()[:, self.subset].astype(np.float32)
        out = np.empty(len(verts))
        for b, v in enumerate(verts):
            v = np.ascontiguousarray(v)
            out[b] = self._rho(KDTree(v).query(self.points)[0]).mean() + \
                self._rho(self.tree.query(v)[0]).mean()
        return out

    def rigid_cost(self, vertices: np.ndarray, centre: np.ndarray, rotations: np.ndarray,
                   shifts: np.ndarray) -> np.ndarray:
        """(n,) :meth:`cost` of the posed surface ``vertices`` (V, 3) moved rigidly about
        ``centre`` (3,) by each rotation (n, 3, 3) and shift (n, 3): ``x -> R (x - c) + c + t``.
        A rigid move keeps distances, so one kd-tree over the surface serves every move: the
        scan points moved back, ``R^T (p - c - t) + c``, are queried in it."""
        surface = np.asarray(vertices, dtype=np.float64)[self.subset]
        tree = KDTree(np.ascontiguousarray(surface, dtype=np.float32))
        local = surface - centre
        points = self.points.astype(np.float64)
        out = np.empty(len(rotations))
        for i, (rot, shift) in enumerate(zip(rotations, shifts)):
            moved = np.ascontiguousarray(local @ rot.T + centre + shift, dtype=np.float32)
            back = np.ascontiguousarray((points - centre - shift) @ rot + centre,
                                        dtype=np.float32)
            out[i] = self._rho(tree.query(back)[0]).mean() + \
                self._rho(self.tree.query(moved)[0]).mean()
        return out

    def fixed_part(self, vertices: np.ndarray) -> "FixedPart":
        """The distances of the vertices (F, 3) that stay during a search (of the subset)
        and of the scan points to them, for :meth:`part_cost`."""
        vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        return FixedPart(KDTree(vertices).query(self.points)[0], self.tree.query(vertices)[0])

    def part_cost(self, fixed: "FixedPart", moving: torch.Tensor, sigma: float | None = None
                  ) -> np.ndarray:
        """(B,) :meth:`cost` of surfaces whose vertices ``fixed`` (:meth:`fixed_part`) stay
        while the others, ``moving`` (B, M, 3), change: the same value at the cost of queries
        over the moving vertices alone (a limb is about an eighth of the body). ``sigma``
        overrides the bandwidth."""
        to_fixed = fixed.scan_to_fixed
        fixed_sum = self._rho(fixed.fixed_to_scan, sigma).sum()
        total = len(fixed.fixed_to_scan) + moving.shape[1]
        moving = moving.detach().cpu().numpy().astype(np.float32)
        centre = 0.5 * (moving.min(1) + moving.max(1))                      # (B, 3)
        radius = np.linalg.norm(moving - centre[:, None], axis=-1).max(1)   # (B,)
        out = np.empty(len(moving))
        for b, v in enumerate(moving):
            v = np.ascontiguousarray(v)
            # a scan point whose distance to the moving vertices' bounding sphere is at least
            # its distance to the fixed ones keeps that distance: only the others are queried
            # (the same value; the margin covers float32 rounding)
            near = np.linalg.norm(self.points - centre[b], axis=1) - radius[b] < to_fixed + 1e-5
            nearest = to_fixed.copy()
            if near.any():
                nearest[near] = np.minimum(to_fixed[near],
                                           KDTree(v).query(self.points[near])[0])
            out[b] = self._rho(nearest, sigma).mean() + (
                fixed_sum + self._rho(self.tree.query(v)[0], sigma).sum()) / total
        return out


def _pattern_search(scored: Callable[[np.ndarray], np.ndarray], start: np.ndarray,
                    start_cost: float, steps: np.ndarray) -> tuple[np.ndarray, float]:
    """Refine ``start`` (d,) of cost ``start_cost`` by the moves ``steps`` (m, d): the best
    improving move is taken, the steps halved while none improves (down to an eighth), at
    most 12 rounds. ``scored`` maps values (n, d) to costs (n,)."""
    current, current_cost, step = start, start_cost, 1.0
    for _ in range(12):
        moves = current + step * steps
        costs = scored(moves)
        n = int(np.argmin(costs))
        if costs[n] < current_cost - 1e-6:
            current, current_cost = moves[n], float(costs[n])
        elif step > 0.2:
            step /= 2
        else:
            break
    return current, current_cost


def _limb_candidates(joint: str, arm: bool, rest: torch.Tensor | None) -> np.ndarray:
    """The candidates (n, 4) of one limb: every rotation of its grid (shoulder or hip,
    mirrored for the right side) with every bend of the next joint; and, with ``rest`` (3,)
    the rest pose's rotation of the joint (arms as in the A-pose), that rotation too: the
    grid's nearest point to it sits a cell off, and a bent limb scores better there than a
    straight one (a hanging arm searched from a bent one stayed bent, the wrist 4 cm off)."""
    sign = 1.0 if joint.startswith("left") else -1.0
    grid = SHOULDER_GRID.copy() if arm else HIP_GRID.copy()
    grid[:, [1, 2]] *= sign
    bends = np.asarray(ELBOW_BENDS) * sign if arm else np.asarray(KNEE_BENDS)
    if rest is not None:
        grid = np.concatenate([grid, rest.detach().cpu().numpy()[None].astype(np.float64)])
    return np.concatenate([np.repeat(grid, len(bends), 0),
                           np.tile(bends, len(grid))[:, None]], 1)


def search_limbs(surface: Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor],
                 pose: torch.Tensor,
                 match: ScanMatch, joint_names: tuple[str, ...], vertex_part: np.ndarray,
                 limbs: tuple[str, ...] = tuple(LIMBS), passes: int = 2, batch: int = 64,
                 reset: torch.Tensor | None = None, top: int = 2
                 ) -> tuple[torch.Tensor, dict[str, float]]:
    """Place ``limbs`` one after another by grid search with the rest of the pose fixed.

    For each limb every pair of a rotation of its grid (shoulder or hip) and a bend of the next
    joint (elbow or knee) is scored by :meth:`ScanMatch.part_cost` at twice the bandwidth; the
    ``top`` best are refined by a pattern search of halving steps at the bandwidth, and the
    best of those is kept if it beats the current pose. ``passes`` sweeps over the limbs let a
    limb placed while another was still wrong be placed again.

    Args:
        surface: ``(pose (B, 3K), vertex ids (n,) or None) -> (B, n or V, 3)`` the posed
            surface (body model or cloth template), or only the given vertices of it.
        pose: (1, 3K) the starting pose.
        vertex_part: (V,) the body part of every vertex.
        reset: (1, 3K) the pose whose :data:`LIMB_RESET` joints every candidate takes
            (the prior's mean); None keeps them as they are.
    Returns:
        the pose (1, 3K) and the cost before and after, ``{"before", "after"}``.
    """
    index = {n: i for i, n in enumerate(joint_names)}
    best = pose.detach().clone()
    with torch.no_grad():
        best_cost = float(match.cost(surface(best, None))[0])
    before = best_cost
    subset_part = vertex_part[match.subset]
    for _ in range(passes):
        for limb in limbs:
            joint, bend, parts = LIMBS[limb]
            if joint not in index or bend not in index:
                continue
            mine = np.isin(subset_part, [PART_INDEX[p] for p in parts])
            moving = torch.as_tensor(match.subset[mine], device=best.device)
            arm = joint.endswith("shoulder")
            values = _limb_candidates(joint, arm, None if reset is None else
                                      reset[0, 3 * index[joint]:3 * index[joint] + 3])
            with torch.no_grad():
                fixed = match.fixed_part(surface(best, None)[0].cpu().numpy()[
                    match.subset[~mine]])
            j, k, axis = index[joint], index[bend], 1 if arm else 0
            resets = [index[n] for n in LIMB_RESET[limb] if n in index] \
                if reset is not None else []

            def scored(values: np.ndarray, sigma: float) -> tuple[np.ndarray, torch.Tensor]:
                """The costs (n,) of ``values`` (n, 4) at ``sigma`` and their poses."""
                chunk = torch.as_tensor(values, dtype=best.dtype, device=best.device)
                poses = best.repeat(len(chunk), 1)
                poses[:, 3 * j:3 * j + 3] = chunk[:, :3]
                poses[:, 3 * k:3 * k + 3] = 0.0
                poses[:, 3 * k + axis] = chunk[:, 3]
                for r in resets:
                    poses[:, 3 * r:3 * r + 3] = reset[0, 3 * r:3 * r + 3]
                costs = []
                for start in range(0, len(values), batch):
                    with torch.no_grad():
                        costs.append(match.part_cost(fixed, surface(
                            poses[start:start + batch], moving), sigma))
                return np.concatenate(costs), poses

            # coarse, at twice the bandwidth (a smoother landscape: a grid point a cell from
            # the truth still scores well), then the best few refined at the bandwidth with
            # halving steps while they improve
            coarse, _ = scored(values, 2 * match.sigma)
            for seed_value in values[np.argsort(coarse)[:top]]:
                current, current_cost = _pattern_search(
                    lambda v: scored(v, match.sigma)[0], seed_value,
                    float(scored(seed_value[None], match.sigma)[0][0]), REFINE_STEPS)
                if current_cost < best_cost - 1e-9:
                    _, poses = scored(current[None], match.sigma)
                    best_cost, best = current_cost, poses[:1].clone()
    return best, {"before": before, "after": best_cost}


#: The root search's coarse grid: turns about the vertical (yaw, rad), tilts about the two
#: horizontal axes (rad) and vertical shifts (m) of the whole posed body about its pelvis joint.
ROOT_YAWS = (-0.4, -0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3, 0.4)
ROOT_TILTS = (-0.2, 0.0, 0.2)
ROOT_SHIFTS = (-0.08, 0.0, 0.08)
#: Its pattern search's first moves (yaw, tilt x, tilt z, shift y), halved while none improves.
ROOT_STEPS = np.concatenate([np.diag([0.05, 0.05, 0.05, 0.02]),
                             -np.diag([0.05, 0.05, 0.05, 0.02])])


def _rigid(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (n, 3, 3) and shifts (n, 3) of root-search values (n, 4) = (yaw, tilt x,
    tilt z, shift y): the tilt about +Z, then about +X, then the yaw about +Y (world axes), and
    a vertical shift."""
    rot = Rotation.from_euler("zxy", values[:, [2, 1, 0]]).as_matrix()
    shift = np.zeros((len(values), 3))
    shift[:, 1] = values[:, 3]
    return rot, shift


def search_root(vertices: torch.Tensor, pivot: torch.Tensor, match: ScanMatch
                ) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """The rigid turn and shift of a whole posed body that matches the scan best: what a limb
    search cannot mend when tracking left the trunk turned, tilted or at the wrong height (a
    fast turn or squat; the spine then bends to hold the data).

    Every combination of :data:`ROOT_YAWS`, :data:`ROOT_TILTS` (about both horizontal axes)
    and :data:`ROOT_SHIFTS` moves ``vertices`` (1, V, 3) about ``pivot`` (3,), the posed
    pelvis joint, and is scored by :meth:`ScanMatch.rigid_cost`; the best is refined by a pattern
    search of halving steps (:data:`ROOT_STEPS`). Because the root joint turns the body about
    the pelvis, the result is a new root rotation ``rotation @ R_root`` and translation
    ``transl + shift``.

    Returns:
        ``rotation`` (3, 3), ``shift`` (3,) and the costs ``{"before", "after"}``.
    """
    verts = vertices.detach()[0].cpu().numpy().astype(np.float64)
    centre = pivot.detach().cpu().numpy().astype(np.float64)

    def scored(values: np.ndarray) -> np.ndarray:
        return match.rigid_cost(verts, centre, *_rigid(values))

    grid = _grid(ROOT_YAWS, ROOT_TILTS, ROOT_TILTS, ROOT_SHIFTS)
    before = float(scored(np.zeros((1, 4)))[0])
    coarse = scored(grid)
    best, best_cost = _pattern_search(scored, grid[int(np.argmin(coarse))],
                                      float(coarse.min()), ROOT_STEPS)
    if best_cost >= before:
        return np.eye(3), np.zeros(3), {"before": before, "after": before}
    rot, shift = _rigid(best[None])
    return rot[0], shift[0], {"before": before, "after": best_cost}


@dataclass
class PartReport:
    """Per body part figures of one fit (mm and shares), and the parts judged lost."""

    far_share: dict[str, float]      # share of the region's scan points beyond ``far``
    vertex_gap_mm: dict[str, float]  # median distance of the region's vertices to the scan
    far_share_all: float             # share of all scan points beyond ``far``
    lost: list[str]                  # regions judged lost
    p95_mm: float = float("nan")     # 95th percentile of all points' distances

    def as_dict(self) -> dict[str, object]:
        return {"far_share": {k: round(v, 4) for k, v in self.far_share.items()},
                "vertex_gap_mm": {k: round(v, 2) for k, v in self.vertex_gap_mm.items()},
                "far_share_all": round(self.far_share_all, 4), "lost": self.lost,
                "p95_mm": round(self.p95_mm, 2)}


@dataclass
class SearchRecord:
    """What the searches of one tracked frame did (:meth:`SingleMeshAligner.track_frame`): the
    regions they were run for (none: the p95 jumped, no region far), the p95 distance of the
    scan to C(A_bar, theta) before and after them, and the largest joint move they made."""

    regions: list[str]
    p95_before_mm: float
    p95_after_mm: float
    joint_move_mm: float

    def as_dict(self) -> dict[str, object]:
        return {"regions": self.regions, "p95_before_mm": round(self.p95_before_mm, 2),
                "p95_after_mm": round(self.p95_after_mm, 2),
                "joint_move_mm": round(self.joint_move_mm, 2)}


#: The regions a fit is judged by: each limb whole (a hand or foot alone holds too few points
#: to judge, and its fingers or toes are merged into it), the trunk and the head.
REGIONS: dict[str, tuple[str, ...]] = {
    **{limb: parts for limb, (_, _, parts) in LIMBS.items()},
    "trunk": ("torso", "hips", "neck"), "head": ("head",),
}


#: Regions a garment can hide by hanging round them (a long skirt or dress round the legs):
#: where the scan surrounds their far vertices, those are inside the cloth, not lost.
HANGING_REGIONS = ("leg_l", "leg_r")


def surrounded(vertices: np.ndarray, points: np.ndarray, radius: float = 0.5,
               band: float = 0.02, max_gap: float = np.pi / 2) -> np.ndarray:
    """(n,) bool: whether the scan points (N, 3) within ``band`` m of each vertex's height
    (vertices (n, 3)) and ``radius`` m of it across lie all round it, with no gap in azimuth
    wider than ``max_gap``: the vertex is inside a tube of cloth (legs in a long skirt), not in
    the empty space beside the body, where a lost limb's vertices are."""
    order = np.argsort(points[:, 1])
    ys = points[order, 1]
    out = np.zeros(len(vertices), bool)
    for i, v in enumerate(vertices):
        lo, hi = np.searchsorted(ys, [v[1] - band, v[1] + band])
        rel = points[order[lo:hi]][:, [0, 2]] - v[[0, 2]]
        rel = rel[(rel ** 2).sum(1) < radius ** 2]
        if len(rel) < 8:
            continue
        phi = np.sort(np.arctan2(rel[:, 1], rel[:, 0]))
        gaps = np.diff(np.concatenate([phi, phi[:1] + 2 * np.pi]))
        out[i] = gaps.max() < max_gap
    return out


def part_report(point_dist: np.ndarray, point_part: np.ndarray, vertices: np.ndarray,
                vertex_part: np.ndarray, visible: np.ndarray, scan_tree: KDTree,
                far: float, max_far_share: float, max_vertex_gap: float,
                min_points: int = 50, points: np.ndarray | None = None,
                sample: int = 200) -> PartReport:
    """Judge a fit per body region (:data:`REGIONS`).

    Args:
        point_dist: (N,) distance of each scan point to the fitted surface, metres.
        point_part: (N,) part index of each point's nearest surface face.
        vertices: (V, 3) the fitted surface; vertex_part: (V,) part of each vertex;
        visible: (V,) vertices a scanner can see (not the mouth or eye sockets).
        scan_tree: kd-tree over the scan points.
        far: distance beyond which a point is unexplained, metres.
        max_far_share: a part with a larger share of unexplained points (and at least
            ``min_points`` points) is lost.
        max_vertex_gap: a part whose vertices are farther from the scan (median) is lost.
        points: (N, 3) the scan points, or None: where given, a region of
            :data:`HANGING_REGIONS` whose vertices farther than ``far`` from the scan are
            :func:`surrounded` by it (80% of up to ``sample`` of them) is hidden, not lost.
    """
    gap, _ = scan_tree.query(np.ascontiguousarray(vertices[visible], dtype=np.float32))
    gap_part = vertex_part[visible]
    far_share, vertex_gap, lost = {}, {}, []
    for name, parts in REGIONS.items():
        ids = [PART_INDEX[p] for p in parts]
        mine = np.isin(point_part, ids)
        share = float((point_dist[mine] > far).mean()) if mine.sum() >= min_points else 0.0
        own = gap[np.isin(gap_part, ids)]
        median = float(np.median(own)) if len(own) else 0.0
        far_share[name], vertex_gap[name] = share, 1e3 * median
        if (share > max_far_share or median > max_vertex_gap) and not (
                points is not None and name in HANGING_REGIONS
                and _hidden(vertices[visible][np.isin(gap_part, ids)], own, far, points,
                            sample)):
            lost.append(name)
    return PartReport(far_share, vertex_gap, float((point_dist > far).mean()), lost,
                      1e3 * float(np.quantile(point_dist, 0.95)))


def _hidden(vertices: np.ndarray, gap: np.ndarray, far: float, points: np.ndarray,
            sample: int) -> bool:
    """Whether the region's vertices (n, 3) farther than ``far`` from the scan (``gap`` (n,))
    are inside cloth the scan ``points`` surround (80% of an even sample of ``sample``)."""
    off = vertices[gap > far]
    if len(off) == 0:
        return False
    pick = np.linspace(0, len(off) - 1, min(sample, len(off))).round().astype(int)
    return bool(surrounded(off[pick], points).mean() >= 0.8)


def limbs_of(regions: list[str]) -> tuple[str, ...]:
    """The searchable limbs among ``regions`` (all of them for the trunk or head: a turned
    trunk moves every limb)."""
    if set(regions) - set(LIMBS):
        return tuple(LIMBS)
    return tuple(r for r in regions if r in LIMBS)


__all__ = ["HANGING_REGIONS", "LIMBS", "LIMB_RESET", "REGIONS", "PartReport", "ScanMatch",
           "SearchRecord", "limbs_of", "part_report", "search_limbs", "search_root", "surrounded"]
