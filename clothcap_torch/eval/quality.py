"""Quality flags without ground truth: what a user with real scans is told about each frame.

Every stage records per-frame figures that need no truth (``OUT/<stage>/run.json``); a poor
result shows in them even when the frame finished. :func:`quality_flags` reads the stage
manifests and returns, per frame, the flags it raises (thresholds: the ``quality`` section of
``configs/default.yaml``):

* ``align.failed``: the frame failed in alignment (a lost limb, an implausible fit, a scan that
  could not be read), with its reason;
* ``align.far_points``: more than ``quality.max_far_share`` of the scan points lie 2 cm
  (``align.lost_far``) or more from the tracked surface C(A_bar, theta) of a tracked frame:
  part of the person is not explained (stage 1's frame records the share from the body
  model, ``body_far_share``, which loose cloth raises: it is not flagged);
* ``align.lost``: the stage-1 frame, which has no earlier fit to fall back on and is written
  done, has regions its aligned mesh does not explain (its ``lost`` entry,
  :func:`..stages.align.checks.first_frame_lost`): a limb placed wrong, a skirt beyond the legs;
* ``align.tail``: the p95 scan-to-mesh distance of the aligned mesh is above
  ``quality.max_p95_mm``;
* ``align.coverage``: fewer than ``quality.min_coverage`` of the mesh's vertices have a scan
  point near them;
* ``segment.warning``: a warning of the segmentation (a ring not found, a garment that holds
  almost no points, the prior contradicted, low confidence), as the stage wrote it;
* ``segment.beyond_mesh``: more than ``quality.max_grown_share`` of a garment's scan points lie
  beyond the aligned mesh (labelled through the scan, ``segment.grow_spacings``): A_k does not
  reach that garment, so its rings, cut on A_k, are not where the scan's edges are (a skirt's
  hem beyond the single mesh's legs);
* ``segment.label_jump``: a class's share of the scan points changed by more than
  ``quality.max_label_jump`` since the previous segmented frame (labels do not jump between
  frames 1/30 s apart);
* ``track_garments.tail``: a garment's tracked mesh has a p95 scan-to-mesh distance above
  ``quality.max_p95_mm`` on its points;
* ``undress.outside``: more than ``quality.max_outside_share`` of the undressed body lies
  outside the garments.
"""

from __future__ import annotations

from typing import Any

from ..config import QualityConfig

#: A flag: ``{"stage", "flag", "detail"}``; per frame, a list of them.
Flag = dict[str, str]


def _flag(stage: str, flag: str, detail: str) -> Flag:
    return {"stage": stage, "flag": flag, "detail": detail}


def _done(doc: dict[str, Any]) -> list[dict[str, Any]]:
    return [f for f in doc.get("frames", []) if f.get("status") == "done"]


def _align_flags(doc: dict[str, Any], q: QualityConfig) -> dict[int, list[Flag]]:
    flags: dict[int, list[Flag]] = {}
    for frame in doc.get("frames", []):
        found = flags.setdefault(frame["frame_id"], [])
        if frame.get("status") == "failed":
            found.append(_flag("align", "failed", str(frame.get("error", "failed"))))
            continue
        m = frame.get("metrics", {})
        if "lost" in frame:
            found.append(_flag("align", "lost", frame["lost"]["reason"]))
        if not m.get("far_share", 0.0) <= q.max_far_share:
            found.append(_flag("align", "far_points", f"{100 * m['far_share']:.1f}% of the "
                               "scan points are 2 cm or more from the tracked surface (at "
                               f"most {100 * q.max_far_share:g}%)"))
        if not m.get("scan_to_mesh_p95_mm", 0.0) <= q.max_p95_mm:
            found.append(_flag("align", "tail", f"p95 scan-to-mesh "
                               f"{m['scan_to_mesh_p95_mm']:.1f} mm (at most {q.max_p95_mm:g} mm)"))
        if not m.get("coverage", 1.0) >= q.min_coverage:
            found.append(_flag("align", "coverage", f"{100 * m['coverage']:.1f}% of the mesh "
                               f"has scan points near it (at least {100 * q.min_coverage:g}%)"))
    return flags


def _segment_flags(doc: dict[str, Any], q: QualityConfig) -> dict[int, list[Flag]]:
    flags: dict[int, list[Flag]] = {}
    previous: dict[str, float] | None = None
    for frame in _done(doc):
        found = flags.setdefault(frame["frame_id"], [])
        found += [_flag("segment", "warning", w) for w in frame.get("warnings", [])]
        for key, share in sorted(frame.get("metrics", {}).items()):
            if key.startswith("grown_share_") and not share <= q.max_grown_share:
                found.append(_flag("segment", "beyond_mesh", f"{100 * share:.1f}% of the "
                                   f"{key[len('grown_share_'):]}'s scan points lie beyond the "
                                   "aligned mesh: its rings there are doubtful (at most "
                                   f"{100 * q.max_grown_share:g}%)"))
        shares = {k[len("fraction_"):]: v for k, v in frame.get("metrics", {}).items()
                  if k.startswith("fraction_")}
        if previous is not None and shares:
            jumps = {name: abs(share - previous.get(name, 0.0))
                     for name, share in shares.items()}
            name = max(jumps, key=jumps.get)
            if not jumps[name] <= q.max_label_jump:
                found.append(_flag("segment", "label_jump", f"{name} holds "
                                   f"{100 * shares[name]:.1f}% of the scan points, "
                                   f"{100 * previous.get(name, 0.0):.1f}% in the previous "
                                   f"frame (a change of at most {100 * q.max_label_jump:g} "
                                   "points)"))
        previous = shares
    return flags


def _garment_flags(doc: dict[str, Any], q: QualityConfig) -> dict[int, list[Flag]]:
    flags: dict[int, list[Flag]] = {}
    for frame in _done(doc):
        found = flags.setdefault(frame["frame_id"], [])
        for key, value in sorted(frame.get("metrics", {}).items()):
            garment, _, figure = key.partition("__")
            if figure == "scan_to_mesh_p95_mm" and garment != "skin" and \
                    not value <= q.max_p95_mm:
                found.append(_flag("track_garments", "tail", f"{garment}: p95 scan-to-mesh "
                                   f"{value:.1f} mm on its points (at most {q.max_p95_mm:g} mm)"))
    return flags


def _undress_flags(doc: dict[str, Any], q: QualityConfig) -> dict[int, list[Flag]]:
    flags: dict[int, list[Flag]] = {}
    for frame in _done(doc):
        share = frame.get("metrics", {}).get("outside_cloth_share", 0.0)
        found = flags.setdefault(frame["frame_id"], [])
        if not share <= q.max_outside_share:
            found.append(_flag("undress", "outside", f"{100 * share:.1f}% of the undressed "
                               "body lies outside the garments (at most "
                               f"{100 * q.max_outside_share:g}%)"))
    return flags


_STAGE_FLAGS = {"align": _align_flags, "segment": _segment_flags,
                "track_garments": _garment_flags, "undress": _undress_flags}


def quality_flags(docs: dict[str, dict[str, Any]], q: QualityConfig) -> dict[int, list[Flag]]:
    """The flags of every frame (frame id -> list, empty when nothing is wrong) from the stage
    manifests ``docs`` (stage -> the parsed ``OUT/<stage>/run.json``) present."""
    flags: dict[int, list[Flag]] = {}
    for stage, doc in docs.items():
        if stage in _STAGE_FLAGS:
            for frame_id, found in _STAGE_FLAGS[stage](doc, q).items():
                flags.setdefault(frame_id, []).extend(found)
    return dict(sorted(flags.items()))


def flag_summary(flags: dict[int, list[Flag]]) -> list[str]:
    """One line per flagged frame: ``frame 12: align.tail (p95 ...); segment.warning (...)``."""
    return [f"frame {frame_id}: " + "; ".join(f"{f['stage']}.{f['flag']} ({f['detail']})"
                                             for f in found)
            for frame_id, found in flags.items() if found]


__all__ = ["Flag", "flag_summary", "quality_flags"]
