"""What every aligned frame is judged on before it is written (paper 5.1 has no such check; real
scans need one): the scan-to-mesh distances of the free-form mesh A_k, the scan's distance to
the posed body model M(beta, theta) (which A_k cannot hide), the share of A_k near scan points,
and finite parameters; and the errors a frame that fails them raises."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from pykdtree.kdtree import KDTree

from ...config import AlignConfig
from ...errors import ClothCapError
from ...geometry.metrics import flipped_faces, scan_to_mesh

if TYPE_CHECKING:
    from .robust_pose import PartReport
    from .single_mesh import FitState, SingleMeshAligner


# ----- what a fit that cannot be trusted raises ---------------------------------------------
class AlignmentError(ClothCapError):
    """The alignment could not produce a plausible fit for a frame."""


class LostFrame(AlignmentError):
    """Tracking lost the body (or a part of it) in a frame, and re-initialising did not find it
    again. ``record`` goes into the frame's ``run.json`` entry (with what the searches did on
    it, if they ran)."""

    def __init__(self, frame_id: int, lost: dict[str, Any], metrics: dict[str, float],
                 search: dict[str, Any] | None = None) -> None:
        super().__init__(f"frame {frame_id}: tracking lost ({lost['reason']})",
                         expected="every body part near its scan points",
                         got=", ".join(lost["parts"]) or "a large residual",
                         fix="the frame's files are written for inspection; the next frame is "
                         "tracked from the last good one. If many frames are lost, check the "
                         "scans (missing limbs, other people) or raise align.track_pose_"
                         "iterations")
        self.record = {"lost": lost, "metrics": metrics, **({"search": search} if search else {})}


# ----- measurements ------------------------------------------------------------------------
def surface_centroid(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted centroid (3,) of a mesh surface: comparable to the centroid of scan
    points, which sample the surface by area (a vertex mean would lean to the dense head and
    hands)."""
    tri = vertices[faces]
    area = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=1)
    return (area[:, None] * tri.mean(1)).sum(0) / area.sum()


#: a vertex of A_k with a scan point within this distance (m) counts as covered
COVERAGE_RADIUS = 0.03


def fit_summary(aligner: SingleMeshAligner, state: FitState, scan_points: torch.Tensor
                ) -> dict[str, Any]:
    """Scan-to-alignment statistics (mm) and the energies of the last round.

    Besides the free-form mesh A_k's distances: ``scan_to_body_mean_mm``, the scan's mean
    distance to the posed body model M(beta, theta), which A_k cannot hide, and ``coverage``,
    the share of A_k's vertices with a scan point within :data:`COVERAGE_RADIUS` (a frame of a
    few points fits them exactly and covers nothing); ``flipped_faces`` against C(A_bar,
    theta). The two checks use the optimiser's subset of the points (``align.max_points``):
    a mean and a share, they need no more (at 150k points they cost 0.3 s a frame on all)."""
    topology = aligner.topology
    with torch.no_grad():
        body = aligner.model(state.betas, state.pose, state.transl).vertices[0]
    dist = scan_to_mesh(scan_points, state.free[0].detach(), topology.surface_faces) * 1e3
    some = aligner.subset(scan_points)
    to_body = scan_to_mesh(some, body, topology.surface_faces) * 1e3
    free = state.free[0].detach().cpu().numpy().astype(np.float32)
    if np.isfinite(free).all():
        near, _ = KDTree(some.detach().cpu().numpy().astype(np.float32)).query(
            free, k=1, distance_upper_bound=COVERAGE_RADIUS)
        coverage = float(np.isfinite(near).mean())
    else:
        coverage = float("nan")
    return {"scan_to_mesh_mean_mm": float(dist.mean()),
            "scan_to_mesh_median_mm": float(np.median(dist)),
            "scan_to_mesh_p95_mm": float(np.quantile(dist, 0.95)),
            "scan_to_body_mean_mm": float(to_body.mean()),
            "coverage": coverage,
            "flipped_faces": flipped_faces(state.free[0], aligner.cloth(state).detach()[0],
                                           topology.faces),
            "energies": state.history[-1].energies if state.history else {},
            "seconds": float(sum(r.seconds for r in state.history))}


def implausible_fit(stats: dict[str, Any], state: FitState, config: AlignConfig) -> list[str]:
    """Why a fit cannot be trusted (empty if it can): non-finite parameters or vertices, a mean
    scan-to-mesh distance of A_k above ``align.max_mean_residual``, of the body model above
    ``align.max_body_residual``, or a coverage below ``align.min_coverage``. Written as
    ``not value <= limit`` so that a NaN fails every check."""
    reasons = []
    tensors = {"betas": state.betas, "pose": state.pose, "transl": state.transl,
               "vertices": state.free}
    bad = [name for name, t in tensors.items() if not bool(torch.isfinite(t).all())]
    if bad:
        reasons.append(f"non-finite {', '.join(bad)}")
    mean, body = stats["scan_to_mesh_mean_mm"], stats["scan_to_body_mean_mm"]
    if not mean <= 1e3 * config.max_mean_residual:
        reasons.append(f"mean scan-to-mesh distance {mean:.1f} mm above "
                       f"{1e3 * config.max_mean_residual:.0f} mm")
    if not body <= 1e3 * config.max_body_residual:
        reasons.append(f"mean scan-to-body-model distance {body:.1f} mm above "
                       f"{1e3 * config.max_body_residual:.0f} mm")
    if not stats["coverage"] >= config.min_coverage:
        reasons.append(f"scan points near {100 * stats['coverage']:.0f}% of the mesh, below "
                       f"{100 * config.min_coverage:.0f}%")
    return reasons


@dataclass(frozen=True)
class JumpTrust:
    """How far tracking trusts its pose rounds after searches that kept the pose: ``streak``
    searches run for a p95 jump alone in a row moved no joint more than
    ``align.search_same_pose``, and the jump test is left out for the next ``skip`` frames
    (the regions' tests and the lost check are not)."""

    streak: int = 0
    skip: int = 0

    def reference(self, reference_mm: float) -> float:
        """The jump test's reference for the next frame: ``reference_mm``, or ``inf`` (no
        jump test) while frames are left out."""
        return float("inf") if self.skip else reference_mm

    def after(self, search: dict[str, Any] | None, lost: bool, config: AlignConfig
              ) -> "JumpTrust":
        """The trust after a tracked frame whose searches did ``search``
        (:meth:`.robust_pose.SearchRecord.as_dict`, its ``run.json`` entry; None: none ran)
        and that was judged ``lost`` or not. A search for the jump alone that kept the pose
        doubles the frames left out (1, 2, 4, ... at most ``align.search_trust_frames``): the
        residual that set the test off is the cloth's slow change from the template's shape,
        not a turn. A search that moved a joint farther, or a lost frame, ends the trust; any
        other frame spends one of the frames left out."""
        if lost or (search is not None
                    and not search["joint_move_mm"] <= 1e3 * config.search_same_pose):
            return JumpTrust()
        if search is not None and not search["regions"]:
            streak = self.streak + 1
            return JumpTrust(streak, min(2 ** (streak - 1), config.search_trust_frames))
        return JumpTrust(self.streak, max(self.skip - 1, 0))


def resumed_trust(entries: list[dict[str, Any]], config: AlignConfig) -> JumpTrust:
    """The :class:`JumpTrust` after the frames whose ``run.json`` entries are ``entries``, in
    order, as tracking left it: a done frame by its ``search``; a frame failed as lost ends
    it; one failed otherwise (an implausible fit, an unreadable scan) leaves it."""
    trust = JumpTrust()
    for entry in entries:
        if entry["status"] == "done" or "lost" in entry:
            trust = trust.after(entry.get("search"), entry["status"] != "done", config)
    return trust


def lost_reason(config: AlignConfig, state: FitState, stats: dict[str, Any],
                reference_p95_mm: float) -> dict[str, Any] | None:
    """Why a tracked frame counts as lost (``{"reason", "parts", ...}``), or None: a body
    part judged lost by :meth:`SingleMeshAligner.judge` after re-initialisation, a p95
    scan-to-mesh distance of A_k more than ``align.lost_p95_margin`` above
    ``reference_p95_mm`` (the stage-1 frame's, mm), or a joint that moved farther than
    ``align.lost_max_joint_step`` per frame since the frame tracking started from."""
    c = config
    parts = list(state.report.lost) if state.report is not None else []
    p95 = stats["scan_to_mesh_p95_mm"]
    reasons = []
    if parts:
        reasons.append(f"regions {', '.join(parts)} away from their scan points")
    # (no reference only where a run was killed between writing the template and
    # recording its frame: that frame is fitted again, and the check waits for it)
    limit = reference_p95_mm + 1e3 * c.lost_p95_margin
    if math.isfinite(reference_p95_mm) and not p95 <= limit:
        reasons.append(f"p95 scan-to-mesh {p95:.1f} mm above {limit:.1f} mm (the first "
                       f"frame's {reference_p95_mm:.1f} + {1e3 * c.lost_p95_margin:.1f})")
    step = c.lost_max_joint_step * state.frames_since
    if not state.joint_step <= step:   # a limb whose points vanished goes anywhere
        reasons.append(f"a joint moved {1e3 * state.joint_step:.0f} mm in "
                       f"{state.frames_since} frame(s), above {1e3 * step:.0f} mm")
    if not reasons:
        return None
    report = state.report.as_dict() if state.report is not None else {}
    return {"reason": "; ".join(reasons), "parts": parts,
            "far_share": {p: report["far_share"][p] for p in parts} if parts else {},
            "vertex_gap_mm": {p: report["vertex_gap_mm"][p] for p in parts}
            if parts else {}}


def first_frame_lost(aligner: SingleMeshAligner, state: FitState, points: torch.Tensor
                     ) -> tuple[PartReport, dict[str, Any] | None]:
    """The stage-1 frame judged on its aligned mesh A itself, per region, with the
    ``align.lost_*`` thresholds (:meth:`SingleMeshAligner.judge`), and why it counts as lost
    (``{"reason", "parts", ...}``), or None.

    Tracking judges the posed cloth template C(A_bar, theta_k); stage 1's A_bar is made from
    this very frame, and its body model M(beta, theta) is too far inside loose cloth to be
    judged (long pants leave 9-13% of their points 2 cm from it). A is fitted to every point
    it can reach, so what remains 2 cm from it is a part of the person it does not explain: an
    arm placed along a skirt while the scan's arm is overhead, a skirt beyond the two legs.
    Such a frame has no earlier fit to fall back on; it is written and recorded ``done`` with
    this record as its ``lost`` entry, which the quality report flags (``align.lost``)."""
    report = aligner.judge(points, state.free[0].detach())
    if not report.lost:
        return report, None
    far = report.as_dict()
    return report, {"reason": f"stage 1: regions {', '.join(report.lost)} of the aligned mesh "
                    f"away from their scan points (more than "
                    f"{100 * aligner.config.lost_far_share:g}% of them "
                    f"{1e3 * aligner.config.lost_far:g} mm or more from it, or its vertices a "
                    f"median {1e3 * aligner.config.lost_vertex_gap:g} mm from the scan)",
                    "parts": list(report.lost),
                    "far_share": {p: far["far_share"][p] for p in report.lost},
                    "vertex_gap_mm": {p: far["vertex_gap_mm"][p] for p in report.lost}}


__all__ = ["COVERAGE_RADIUS", "AlignmentError", "LostFrame", "first_frame_lost", "fit_summary",
           "JumpTrust", "implausible_fit", "lost_reason", "resumed_trust", "surface_centroid"]
