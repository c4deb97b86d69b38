"""Quality flags without ground truth (clothcap_torch/eval/quality.py): each flag raised on the
figures of a poor frame and not on those of a good one, read from stage manifests as the
stages write them."""

from __future__ import annotations

import pytest

from clothcap_torch.config import QualityConfig, load_config
from clothcap_torch.eval.quality import flag_summary, quality_flags

Q = QualityConfig()
#: the figures of good frames, as the four shipped configurations' runs record them
GOOD_ALIGN = {"coverage": 0.995, "far_share": 0.004, "scan_to_mesh_p95_mm": 5.7}
GOOD_SEGMENT = {"fraction_skin": 0.27, "fraction_longpants": 0.42, "fraction_tshirt": 0.31,
                "grown_share_longpants": 0.0, "grown_share_tshirt": 0.0}
GOOD_GARMENTS = {"tshirt__scan_to_mesh_p95_mm": 4.0, "longpants__scan_to_mesh_p95_mm": 4.2,
                 "skin__scan_to_mesh_p95_mm": 9.1}


def _doc(*frames: dict) -> dict:
    return {"frames": [{"frame_id": k, "status": "done", **f} for k, f in enumerate(frames)]}


def _flags(docs: dict) -> dict[int, list[str]]:
    return {k: [f"{f['stage']}.{f['flag']}" for f in found]
            for k, found in quality_flags(docs, Q).items()}


def test_good_frames_carry_no_flag():
    docs = {"align": _doc({"metrics": GOOD_ALIGN}, {"metrics": GOOD_ALIGN}),
            "segment": _doc({"metrics": GOOD_SEGMENT}, {"metrics": GOOD_SEGMENT}),
            "track_garments": _doc({"metrics": GOOD_GARMENTS}, {"metrics": GOOD_GARMENTS}),
            "undress": _doc({"metrics": {"outside_cloth_share": 0.0}},
                            {"metrics": {"outside_cloth_share": 0.01}})}
    assert _flags(docs) == {0: [], 1: []}
    assert flag_summary(quality_flags(docs, Q)) == []


@pytest.mark.parametrize("metrics, flag", [
    ({**GOOD_ALIGN, "scan_to_mesh_p95_mm": 80.6}, "align.tail"),   # issue 20's tshirt_skirt
    ({**GOOD_ALIGN, "far_share": 0.12}, "align.far_points"),        # a limb's points unexplained
    ({**GOOD_ALIGN, "coverage": 0.6}, "align.coverage"),
    ({**GOOD_ALIGN, "coverage": float("nan")}, "align.coverage"),   # NaN is flagged, not passed
])
def test_a_poor_alignment_is_flagged(metrics, flag):
    flags = _flags({"align": _doc({"metrics": GOOD_ALIGN}, {"metrics": metrics})})
    assert flags == {0: [], 1: [flag]}


def test_a_lost_frame_is_flagged_with_its_reason():
    lost = {"frame_id": 1, "status": "failed", "stage": "align",
            "error": "frame 1 lost: arm_l (41% of its points 2 cm or more away)"}
    found = quality_flags({"align": {"frames": [{"frame_id": 0, "status": "done",
                                                 "metrics": GOOD_ALIGN}, lost]}}, Q)
    assert [f["flag"] for f in found[1]] == ["failed"] and "arm_l" in found[1][0]["detail"]
    assert flag_summary(found) == [f"frame 1: align.failed ({lost['error']})"]


def test_a_done_first_frame_with_regions_its_mesh_does_not_explain_is_flagged():
    lost = {"reason": "stage 1: regions arm_l of the aligned mesh away from their scan points",
            "parts": ["arm_l"], "far_share": {"arm_l": 0.41}}
    flags = _flags({"align": _doc({"metrics": GOOD_ALIGN, "lost": lost},
                                  {"metrics": GOOD_ALIGN})})
    assert flags == {0: ["align.lost"], 1: []}


def test_segmentation_warnings_and_a_label_jump_are_flagged():
    jumped = {**GOOD_SEGMENT, "fraction_tshirt": 0.19, "fraction_skin": 0.39}   # 12 points
    rings = {"metrics": GOOD_SEGMENT, "warnings": ["skirt: rings ['hem'] not found"]}
    flags = quality_flags({"segment": _doc({"metrics": GOOD_SEGMENT}, rings,
                                           {"metrics": jumped}, {"metrics": jumped})}, Q)
    assert [f["flag"] for f in flags[1]] == ["warning"] and "hem" in flags[1][0]["detail"]
    assert [f["flag"] for f in flags[2]] == ["label_jump"]
    assert "skin holds 39.0%" in flags[2][0]["detail"] and flags[3] == []   # steady again


def test_a_garment_beyond_the_aligned_mesh_is_flagged():
    # tshirt_skirt, 4 frames of 30k points: 11-15% of the skirt's points lie beyond A_k (its
    # hem ring on A_k 105-127 mm from the true hem)
    skirt = {**GOOD_SEGMENT, "grown_share_skirt": 0.11}
    flags = quality_flags({"segment": _doc({"metrics": GOOD_SEGMENT}, {"metrics": skirt})}, Q)
    assert flags[0] == [] and [f["flag"] for f in flags[1]] == ["beyond_mesh"]
    assert "11.0% of the skirt's scan points" in flags[1][0]["detail"]


def test_a_garment_off_its_points_and_a_body_outside_the_cloth_are_flagged():
    off = {**GOOD_GARMENTS, "skirt__scan_to_mesh_p95_mm": 145.0}
    flags = _flags({"track_garments": _doc({"metrics": GOOD_GARMENTS}, {"metrics": off}),
                    "undress": _doc({"metrics": {"outside_cloth_share": 0.2}},
                                    {"metrics": {"outside_cloth_share": 0.0}})})
    assert flags == {0: ["undress.outside"], 1: ["track_garments.tail"]}


def test_the_thresholds_are_configuration_with_ranges():
    from clothcap_torch.errors import ConfigError

    assert load_config().quality == QualityConfig()     # the YAML and the dataclass agree
    assert load_config(overrides=["quality.max_p95_mm=100"]).quality.max_p95_mm == 100
    with pytest.raises(ConfigError, match="quality"):
        load_config(overrides=["quality.max_label_jump=2"])
