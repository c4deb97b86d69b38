"""The checks of a segmented frame (stages/segment/segmenter.py): its quality metrics and
warnings, and the first frame's refusal of a configuration that does not fit the scan."""

from __future__ import annotations

import numpy as np

from ...body.parts import PART_NAMES
from ...config import GarmentConfig, SegmentConfig
from ...segmentation.appearance import SegmentationError
from ...segmentation.rings import GarmentRings


def frame_quality(garments: GarmentConfig, config: SegmentConfig, unlikely: np.ndarray,
                  part_labels: np.ndarray, labels: np.ndarray, plabels: np.ndarray,
                  posterior: np.ndarray, rings: list[GarmentRings], attached: np.ndarray,
                  warnings: list[str]) -> dict[str, float]:
    """A frame's quality metrics from its vertex ``labels (V,)``, point labels ``plabels
    (N,)`` with their ``posterior (N, C)``, ``rings`` and ``attached (N,)`` points, warnings
    appended to ``warnings``; ``unlikely (V, C)`` marks the prior's unlikely labels."""
    against = unlikely[np.arange(len(labels)), labels]
    violation = float(against.mean())
    if not violation <= config.max_prior_violation:
        parts = np.bincount(part_labels[against], minlength=len(PART_NAMES))
        worst = [PART_NAMES[i] for i in np.argsort(-parts)[:3] if parts[i]]
        warnings.append(f"the labels contradict the garment prior on {100 * violation:.1f}%"
                        f" of the vertices (mostly {worst}): check the configuration")
    labelled = plabels >= 0
    confidence = float(posterior[labelled, plabels[labelled]].mean()) if labelled.any() \
        else 0.0
    fractions = np.bincount(plabels[labelled], minlength=len(garments.label_names)) / max(
        labelled.sum(), 1)
    found = sum(len(r.named) for r in rings)
    expected = found
    for g, (garment, r) in enumerate(zip(garments.garments, rings)):
        coverable = garments.coverable_rings(g)   # not missed where not found
        missing = [name for name in garment.ring_names
                   if name not in r.named and name not in coverable]
        expected += len(missing)
        if missing:
            warnings.append(f"{garment.name}: rings {missing} not found")
    for c, share in enumerate(fractions):
        if not share >= config.min_class_fraction:
            warnings.append(f"class {garments.label_names[c]} holds only "
                            f"{100 * share:.2f}% of the scan points")
    if not confidence >= config.min_confidence:   # NaN flagged
        warnings.append(f"low confidence: mean posterior of the chosen labels (colour, "
                        f"and offset where geometry is on) {confidence:.3f} < "
                        f"{config.min_confidence}")
    grown = ~attached & (plabels >= 0)   # labelled through the scan, beyond A_k
    metrics = {"confidence": confidence, "prior_violation": violation,
               "rings_found": float(found),
               "rings_expected": float(expected),
               "unnamed_loops": float(sum(len(r.unnamed) for r in rings)),
               "unattached_points": float((~attached).sum()),
               "grown_points": float(grown.sum()),
               "low_confidence": float(bool(warnings))}
    for c, name in enumerate(garments.label_names):
        metrics[f"fraction_{name}"] = float(fractions[c])
        mine = plabels == c
        if c > 0 and mine.any():   # a garment A_k does not reach: its rings there are not
            # where the scan's edges are (a skirt's hem beyond the single mesh's legs)
            metrics[f"grown_share_{name}"] = float(grown[mine].mean())
    return metrics


def check_first_frame(garments: GarmentConfig, config: SegmentConfig,
                      metrics: dict[str, float], warnings: list[str]) -> None:
    """A configuration whose garment takes (almost) no part of the A-pose scan is wrong, or
    the garment is there but neither its colour nor its offset tells it from skin."""
    names = garments.label_names
    empty = [names[c] for c in range(1, len(names))
             if metrics[f"fraction_{names[c]}"] < config.min_class_fraction]
    if empty:
        why = [w for w in warnings if w.startswith(tuple(f"{n}: " for n in empty))]
        raise SegmentationError(
            f"garment configuration {garments.name}: {empty} cover (almost) none of "
            "the first frame", expected=f"every garment of {list(names[1:])} on at least "
            f"{100 * config.min_class_fraction:.1f}% of the scan points",
            got=", ".join([f"{n} {100 * metrics[f'fraction_{n}']:.2f}%"
                           for n in names] + why),
            fix="choose the configuration of the garments the subject wears" + (
                "; leave out one worn but told from skin by nothing (hair of the skin's "
                "colour): it is then labelled skin, or as the garment it falls over"
                if any("labels in doubt" in w for w in why) else ""))
