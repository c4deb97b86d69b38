"""Geometric evidence of the garment MRF (issue 17): signed offsets against a sphere, the inner
body's energy by gradcheck, its fit recovering a body under synthetic cloth, the colour
confusion of identical and distinct GMMs, and the stage on a skin-coloured top."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from pykdtree.kdtree import KDTree

from clothcap_torch.body.parts import PART_INDEX
from clothcap_torch.config import SynthConfig, load_config, load_garment_config
from clothcap_torch.geometry.topology import surface_face_mask
from clothcap_torch.io.sequence import load_sequence
from clothcap_torch.segmentation.appearance import ClassGMMs, SegmentationError
from clothcap_torch.segmentation.geometry import (BodyParameters, MinimalShape, body_vertices,
                                                  colour_confusion, fit_inner_body,
                                                  inner_body_energy, label_evidence, offset_costs,
                                                  offsets_from, signed_offsets,
                                                  signed_residuals)
from clothcap_torch.stages.segment.evidence import Evidence, Offsets
from clothcap_torch.stages.segment.segmenter import Segmenter


def test_signed_offsets_of_points_around_a_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.1)
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(500, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    depth = rng.uniform(-0.02, 0.03, 500)
    offsets = signed_offsets(directions * (0.1 + depth)[:, None], sphere.vertices, sphere.faces)
    # the polyhedron lies inside the sphere by at most its sagitta (~0.02 mm here)
    np.testing.assert_allclose(offsets, depth, atol=1e-4)
    # a bounded search: points within reach get the same offsets, farther ones read as reach
    from clothcap_torch.geometry.closest import SurfaceIndex
    far = directions * (0.1 + rng.uniform(0.02, 0.2, 500))[:, None]
    points = np.concatenate([directions * (0.1 + depth)[:, None], far])
    exact = signed_offsets(points, sphere.vertices, sphere.faces)
    bounded = offsets_from(SurfaceIndex(sphere.vertices, sphere.faces), points, reach=0.05)
    assert (exact > 0.05).sum() > 100
    np.testing.assert_allclose(bounded, np.where(exact > 0.05, 0.05, exact), atol=1e-9)
    # the height above the nearest face's plane: the offset of the closest point's normal
    index = SurfaceIndex(sphere.vertices, sphere.faces)
    face, _, _, closest = index.closest(points)
    np.testing.assert_allclose(exact, ((points - closest) * index.normals[face]).sum(1),
                               atol=1e-12)


def test_inner_body_energy_and_signed_residuals_gradcheck():
    rng = np.random.default_rng(1)
    vertices = torch.tensor(rng.normal(size=(6, 3)), dtype=torch.float64, requires_grad=True)
    faces = torch.tensor([[0, 1, 2], [3, 4, 5], [0, 2, 4]])
    points = torch.tensor(rng.normal(size=(9, 3)), dtype=torch.float64)
    ids = torch.tensor(rng.integers(0, 3, 9))
    bary = torch.tensor(rng.dirichlet(np.ones(3), 9), dtype=torch.float64)

    def energy(v):
        return inner_body_energy(signed_residuals(points, v, faces, ids, bary), 0.3, 4.0)

    assert torch.autograd.gradcheck(energy, (vertices,))
    # the robustifier's values: outside rho(r), inside w rho(r), zero on the surface
    r = torch.tensor([0.0, 0.5, -0.5], dtype=torch.float64)
    rho = 0.25 / (0.25 + 0.09)
    assert inner_body_energy(r, 0.3, 4.0).item() == pytest.approx((rho + 4 * rho) / 3)
    # an anchored point (a hand's sure skin) pulls from outside as hard as the anchor's weight
    anchored = torch.tensor([False, True, True])
    assert inner_body_energy(r, 0.3, 4.0, anchored, 7.0).item() == pytest.approx(
        (7 * rho + 4 * rho) / 3)
    assert torch.autograd.gradcheck(lambda v: inner_body_energy(
        signed_residuals(points, v, faces, ids, bary), 0.3, 4.0, torch.arange(9) % 2 == 0,
        7.0), (vertices,))


def test_offset_costs_prefer_skin_on_the_body_and_cloth_off_it():
    cost = offset_costs(np.array([0.0, 0.02, 0.007]), 0.007, 0.0015,
                        np.array([1.0, 1.0, 0.0]), 6.9, 2.0)
    assert cost.shape == (3, 3)
    assert cost[0, 0] < 0.01 and cost[0, 1] == 2.0      # on the body: skin (cloth capped)
    assert cost[1, 1] < 0.01 and cost[1, 0] == 6.9      # 2 cm out: cloth (skin capped)
    np.testing.assert_allclose(cost[2, :2], np.log(2))  # at the threshold: undecided
    assert np.all(cost[:, 2] == 0)                       # weight 0: no say


def _gmms(centres):
    rng = np.random.default_rng(2)
    samples = [c + 0.02 * rng.normal(size=(600, 3)) for c in centres]
    return ClassGMMs.fit(samples, 2, seed=0)


def test_colour_confusion_is_a_half_for_the_same_colour_and_zero_for_colours_apart():
    beige, navy = np.array([0.1, 0.05, 0.8]), np.array([-0.1, -0.3, 0.3])
    confusion = colour_confusion(_gmms([beige, beige + 0.002, navy]))
    assert confusion[1] == pytest.approx(0.5, abs=0.03)
    assert confusion[2] < 1e-3
    assert confusion[0] == confusion[1]


def test_label_evidence_is_the_better_of_colour_and_offset():
    confusion = np.array([0.0, 0.5, 0.0625, 0.5, 0.5])
    standoff = np.array([0.0, 0.0, 0.0, 0.007, 0.03])      # m; tau = 7 mm
    evidence = label_evidence(confusion, standoff, confusion_full=0.25, offset_threshold=0.007)
    np.testing.assert_allclose(evidence, [0.0, 0.0, 0.75, 0.5, 1.0])
    off = label_evidence(confusion, None, confusion_full=0.25, offset_threshold=0.007)
    np.testing.assert_allclose(off, [0.0, 0.0, 0.75, 0.0, 0.0])   # geometry off: colour's


def _sampled_body(model):
    """A body of drawn betas in the zero pose (BodyParameters), the model's surface faces, the
    body's mesh, 12,000 points sampled evenly on it with their faces, and the generator that
    drew the betas."""
    data = model.data
    faces = data.faces.astype(np.int64)
    surface = faces[surface_face_mask(faces, data.interior_mask)]
    rng = np.random.default_rng(3)
    betas = np.zeros(model.num_betas)
    betas[:4] = rng.normal(0, 0.5, 4)
    body = BodyParameters(betas, np.zeros(model.num_joints * 3), np.zeros(3))
    mesh = trimesh.Trimesh(body_vertices(model, body), surface, process=False)
    points, face = trimesh.sample.sample_surface_even(mesh, 12000, seed=3)
    return body, surface, mesh, points, face, rng


def test_the_inner_body_lies_on_the_skin_and_under_the_cloth(open_model):
    """Scan points on a known body, those of the torso and upper arms 12 mm out (a top); the
    fit starts from another shape and a shifted body, and must come back onto the skin
    without being pulled out to the cloth."""
    data = open_model.data
    body, surface, mesh, points, face, rng = _sampled_body(open_model)
    betas, pose = body.betas, body.pose
    top = np.isin(data.part_labels[surface[face, 0]],
                  [PART_INDEX[p] for p in ("torso", "upper_arm_l", "upper_arm_r")])
    points = points + mesh.face_normals[face] * np.where(top, 0.012, 0.0)[:, None]
    start_betas = betas.copy()
    start_betas[:4] += rng.normal(0, 0.2, 4)
    start = BodyParameters(start_betas, pose, np.array([0.004, -0.003, 0.002]))
    before = signed_offsets(points, body_vertices(open_model, start), surface)
    fit = fit_inner_body(open_model, points, start, surface, sigma=0.005, inside_weight=10.0,
                         pose_weight=1.0, shape_weight=1e-3, rounds=6, iterations=20,
                         max_points=8000)
    after = signed_offsets(points, body_vertices(open_model, fit), surface)
    skin = ~top
    assert np.median(np.abs(before[skin])) > 0.002
    assert np.median(np.abs(after[skin])) < 0.001
    assert np.median(after[top]) > 0.010


def _thin_left_arm(model, hand_out: float = 0.0):
    """The model's own surface, sampled (:func:`_sampled_body`), with the torso's points 12 mm
    out (a top), the left upper arm's and forearm's 10 mm in (thinner than the shape space
    makes them) and the left hand's ``hand_out`` (m) out: the start, the surface faces, the
    true vertices (V, 3) and the points (N, 3)."""
    start, surface, mesh, points, face, _ = _sampled_body(model)
    part = model.data.part_labels[surface[face, 0]]
    shift = np.select([part == PART_INDEX["torso"],
                       np.isin(part, [PART_INDEX["upper_arm_l"], PART_INDEX["forearm_l"]]),
                       part == PART_INDEX["hand_l"]], [0.012, -0.010, hand_out])
    moved = points + mesh.face_normals[face] * shift[:, None]
    return start, surface, np.asarray(mesh.vertices), moved


def _hand_moved(model, hand_out: float, segmenter: Segmenter, anchor_weight: float,
                sized: np.ndarray | None = None) -> float:
    """How far (m, mean over its vertices) the inner fit of :func:`_thin_left_arm` moves the
    left hand from where it was."""
    start, surface, truth, points = _thin_left_arm(model, hand_out)
    fit = fit_inner_body(model, points, start, surface, sigma=0.005, inside_weight=10.0,
                         pose_weight=1.0, shape_weight=1e-3, rounds=6, iterations=20,
                         max_points=8000, anchors=segmenter.limb_ends,
                         anchor_weight=anchor_weight, sized=sized)
    hand = model.data.part_labels == PART_INDEX["hand_l"]
    return float(np.linalg.norm(body_vertices(model, fit)[hand] - truth[hand], axis=1).mean())


def test_the_hands_hold_an_arm_thinner_than_the_shape_space_on_the_scan(open_model):
    """The left arm's skin 10 mm inside the body the model can make (the generator's
    cap-sleeve seed 3, docs/decisions.md), the torso 12 mm out (a top). Its points inside push
    10 times as hard as outside points pull, so without the hands' and feet's sure skin
    holding it the fit turns the arm off the scan (its hand about 11 cm away); with it the hand
    stays."""
    data = open_model.data
    segmenter = Segmenter(open_model, load_garment_config("tshirt_shorts"),
                          load_config().segment)
    ends = segmenter.limb_ends
    assert ends[data.part_labels == PART_INDEX["hand_l"]].all()
    assert not ends[data.part_labels == PART_INDEX["upper_arm_l"]].any()
    assert not ends[data.part_labels == PART_INDEX["head"]].any()
    # weight 1: the outside pull of every other point (no anchor)
    assert _hand_moved(open_model, 0.0, segmenter, 1.0) > 0.05
    assert _hand_moved(open_model, 0.0, segmenter, 10.0) < 0.01


def test_a_hand_bigger_than_the_shape_space_still_holds_its_arm(open_model):
    """The thin left arm of the test above, and its hand's skin 10 mm outside the hand the
    model can make (the generator's cap-sleeve seed 6's right hand, docs/decisions.md). The
    hand's points then lie where the Geman-McClure pull of 5 mm is nearly flat, and the fit
    turned the arm off the scan (the hand about 15 cm away, measured); with a size of its own
    per hand and foot the hand lies on its points and stays (3.6 mm, measured). A hand that
    fits is left where it was."""
    segmenter = Segmenter(open_model, load_garment_config("tshirt_shorts"),
                          load_config().segment)
    groups = segmenter.limb_end_groups
    hand = open_model.data.part_labels == PART_INDEX["hand_l"]
    assert set(np.unique(groups[segmenter.limb_ends])) == {0, 1, 2, 3}
    assert (groups[~segmenter.limb_ends] == -1).all() and len(np.unique(groups[hand])) == 1
    assert _hand_moved(open_model, 0.010, segmenter, 10.0) > 0.05
    assert _hand_moved(open_model, 0.010, segmenter, 10.0, groups) < 0.008
    # a hand that fits: 2.1 mm measured (1.9 without the sizes)
    assert _hand_moved(open_model, 0.0, segmenter, 10.0, groups) < 0.004


def test_a_minimally_clothed_shape_holds_an_arm_the_shape_space_cannot_make(open_model):
    """The thin left arm of the tests above (its skin 10 mm inside the body the model makes),
    the torso 12 mm out (a top), and the subject's minimally clothed shape known: the same
    body with that arm 10 mm thinner (an MCS fitted to a minimally clothed scan carries it).
    Fitted from a shifted start with the shape held, the inner body lies on the arm's skin;
    the model's own fit leaves the arm's points millimetres inside (or turns the arm off
    them; measured 0.1 mm against 25 mm, median). The top's points stay 12 mm out."""
    start, surface, truth, points = _thin_left_arm(open_model)
    parts = open_model.data.part_labels
    arm = np.isin(parts, [PART_INDEX["upper_arm_l"], PART_INDEX["forearm_l"]])
    normals = trimesh.Trimesh(truth, surface, process=False).vertex_normals
    rest = truth - 0.010 * normals * arm[:, None]           # the zero pose: rest = posed
    minimal = MinimalShape(rest, start.betas)
    moved = BodyParameters(start.betas, start.pose + 0.005, np.array([0.004, -0.003, 0.002]))
    _, nearest = KDTree(truth).query(points)                  # each point's vertex
    on_arm, on_torso = arm[nearest], parts[nearest] == PART_INDEX["torso"]
    segmenter = Segmenter(open_model, load_garment_config("tshirt_shorts"),
                          load_config().segment)
    settings = dict(sigma=0.005, inside_weight=10.0, pose_weight=1.0, shape_weight=1e-3,
                    rounds=6, iterations=20, max_points=8000, anchors=segmenter.limb_ends,
                    anchor_weight=10.0)
    fit = fit_inner_body(open_model, points, minimal.start(open_model, moved), surface,
                         rest=minimal.rest, **settings)
    np.testing.assert_allclose(fit.betas, minimal.betas, atol=1e-6)   # the shape is held
    held = signed_offsets(points, body_vertices(open_model, fit, minimal.rest), surface)
    model_fit = fit_inner_body(open_model, points, moved, surface, **settings)
    own = signed_offsets(points, body_vertices(open_model, model_fit), surface)
    assert np.median(np.abs(held[on_arm])) < 0.0015
    assert np.median(np.abs(own[on_arm])) > 0.004
    assert np.median(held[on_torso]) > 0.010


def test_geometry_tells_a_skin_coloured_top_from_skin(tmp_path, open_model):
    """A beige top with cap sleeves on light skin (seed 2, not one the weights were chosen on),
    fitted by stage 1 (A-pose) and segmented with colour and prior only, then with the
    geometric evidence (offset unary and offset-sensitive Potts, the skin level, each limb
    end sized on its own in the inner fit): measured 0.931 -> 0.988 of the points labelled
    right (seeds 3, 5, 6: 0.916 -> 0.974, 0.900 -> 0.943, 0.943 -> 0.995; without the limb
    ends' sizes 0.989, 0.971, 0.943, 0.959; without the skin level either 0.987, 0.959, 0.941,
    0.959)."""
    import dataclasses

    from clothcap_torch.stages.align.single_mesh import SingleMeshAligner
    from clothcap_torch.synth import synthesize

    seq_dir = tmp_path / "seq"
    synthesize(seq_dir, SynthConfig(garments="tshirt_shorts", frames=1, points=15000, seed=2,
                                    skin_like_garment="tshirt", skin_tone=0,
                                    cuts=("cap_sleeves",)))
    scan = load_sequence(seq_dir).read_frame(0)
    with np.load(seq_dir / "ground_truth" / "frames" / "frame_000000.npz") as gt:
        labels = gt["labels"]
    config = load_config()
    aligner = SingleMeshAligner(open_model, dataclasses.replace(config.align, any_pose=False))
    fit = aligner.fit_first_frame(torch.as_tensor(scan.points))
    vertices = aligner.cloth(fit).detach()[0].double().numpy()
    body = BodyParameters(*(t.detach()[0].double().numpy() for t in
                            (fit.betas, fit.pose, fit.transl)))
    garments = load_garment_config("tshirt_shorts")
    keep = labels >= 0
    accuracy, found = {}, {}
    for name, weight in (("colour", 0.0), ("geometry", config.segment.w_geometry)):
        segmenter = Segmenter(open_model, garments,
                              dataclasses.replace(config.segment, w_geometry=weight))
        result, state = segmenter.segment(vertices, scan.points, scan.colors, None, 0, body)
        accuracy[name] = float((result.point_labels[keep] == labels[keep]).mean())
        found[name] = result
    # colour alone cannot tell the top from skin: its labels are flagged as the prior's guess
    colour = found["colour"]
    assert colour.metrics["label_evidence_tshirt"] < config.segment.min_label_evidence
    assert "standoff_mm_tshirt" not in colour.metrics
    assert any(w.startswith("tshirt: labels in doubt") for w in colour.warnings)
    assert colour.metrics["label_evidence_shorts"] > 0.9
    assert not any("shorts: labels in doubt" in w for w in colour.warnings)
    # the offset does: not flagged
    assert result.metrics["label_evidence_tshirt"] >= config.segment.min_label_evidence
    assert not any("labels in doubt" in w for w in result.warnings)
    assert accuracy["geometry"] > accuracy["colour"] + 0.03, accuracy
    assert accuracy["geometry"] > 0.96, accuracy
    assert result.metrics["colour_confusion_tshirt"] > 0.3
    assert result.metrics["colour_confusion_shorts"] < 0.05
    assert state.inner is not None and state.inner.level is not None   # the skin level
    assert result.metrics["skin_level_p95_mm"] > 0
    with pytest.raises(SegmentationError, match="no body fit"):
        segmenter.segment(vertices, scan.points, scan.colors, None, 0, None)


def test_potts_weights_drop_across_an_offset_step_and_the_time_prior(open_model):
    """Scan points on the mesh's vertices, the upper half standing 10 mm off: edges far
    from the step cost w_pairwise (1 + w_boundary) where colour is confused, edges across it
    less; with colours apart the plain weight stays."""
    config = load_config().segment
    segmenter = Segmenter(open_model, load_garment_config("tshirt_shorts"), config)
    vertices = body_vertices(open_model, BodyParameters(np.zeros(open_model.num_betas),
                                                        np.zeros(open_model.num_joints * 3),
                                                        np.zeros(3)))
    near = segmenter.attach(vertices, vertices)
    high = vertices[:, 1] > np.median(vertices[:, 1])
    offsets = Offsets(np.arange(len(vertices)), np.where(high, 0.010, 0.0))
    confused = np.array([0.4, 0.0, 0.4])
    weights = segmenter.boundary_weights(offsets, near, len(vertices), confused)
    a, b = segmenter.edges.T
    across = high[a] != high[b]
    hops = segmenter.adjacency @ segmenter.adjacency @ high.astype(float)
    far = (hops[a] == 0) & (hops[b] == 0) & ~high[a]
    full = config.w_pairwise * (1 + config.w_boundary)
    np.testing.assert_allclose(weights[far], full)
    # each vertex's offset is averaged with its neighbours', so the step is spread over two
    # rings and the edges across it lose only part of the extra weight
    assert weights[across].mean() < 0.8 * full
    assert weights.min() >= config.w_pairwise
    apart = segmenter.boundary_weights(offsets, near, len(vertices), np.zeros(3))
    np.testing.assert_allclose(apart, config.w_pairwise)
    previous = np.array([0, 2, 1])
    cost = segmenter.time_cost(previous)
    np.testing.assert_allclose(cost, config.w_time * np.array([[0, 1, 1], [1, 1, 0],
                                                                [1, 0, 1]]))
    assert segmenter.time_cost(None) is None


def test_geometry_settings_are_checked():
    from clothcap_torch.errors import ConfigError

    for bad in ("w_boundary=-1.0", "confusion_full=0.0", "confusion_full=0.6",
                "offset_width=0.0", "inner_rounds=0", "w_time=-0.5", "skin_level_reach=0",
                "skin_level_smoothing=-0.01"):
        with pytest.raises(ConfigError):
            load_config(overrides=[f"segment.{bad}"])


def test_a_later_frames_offsets_are_levelled_by_the_sure_skin_and_the_state_keeps_it():
    from clothcap_torch.segmentation.geometry import InnerBody

    rng = np.random.default_rng(4)
    inner = InnerBody(np.zeros(4), np.zeros(6), np.zeros(3))
    assert "inner_skin_level" not in inner.to_arrays()   # unset: no NaN in the state file
    assert np.isnan(InnerBody.from_arrays(inner.to_arrays()).skin_level)
    first = rng.normal(0.004, 0.002, 300)
    sure = np.zeros(300, dtype=bool)
    sure[:100] = True
    np.testing.assert_array_equal(first - inner.level_shift(first, sure), first)   # the level
    assert inner.skin_level == pytest.approx(np.median(first[:100]))
    drifted = first + 0.003            # the posed inner body 3 mm too deep everywhere
    np.testing.assert_allclose(drifted - inner.level_shift(drifted, sure), first)
    np.testing.assert_array_equal(
        drifted - inner.level_shift(drifted, np.zeros(300, bool)), drifted)
    again = InnerBody.from_arrays(inner.to_arrays())
    assert again.skin_level == inner.skin_level
    np.testing.assert_allclose(drifted - again.level_shift(drifted, sure), first)
    assert again.level is None
    shaped = InnerBody(np.zeros(4), np.zeros(6), np.zeros(3), level=np.linspace(-0.004, 0.006, 9))
    np.testing.assert_array_equal(InnerBody.from_arrays(shaped.to_arrays()).level, shaped.level)


def test_points_at_a_boundary_are_measured_beyond_the_random_subset(open_model):
    """The unary measures a random subset of the offsets; a point whose label its own
    evidence chooses (at a boundary) is measured on demand, from the same body and with the
    same levelling (the sure skin's drift and the skin level), and only once."""
    import dataclasses

    from clothcap_torch.segmentation.geometry import InnerBody

    config = dataclasses.replace(load_config().segment, geometry_points=500)
    segmenter = Segmenter(open_model, load_garment_config("tshirt_shorts"), config)
    body = BodyParameters(np.zeros(open_model.num_betas), np.zeros(open_model.num_joints * 3),
                          np.zeros(3))
    vertices = body_vertices(open_model, body)
    rng = np.random.default_rng(5)
    points = vertices[rng.choice(len(vertices), 3000)] + rng.normal(0, 0.004, (3000, 3))
    near = segmenter.attach(vertices, points)
    full = signed_offsets(points, vertices, segmenter.surface_faces)
    carried = InnerBody(body.betas, np.zeros_like(body.pose), np.zeros(3))
    first = segmenter.measure_offsets(points, body, 0, carried, near)
    assert len(first.rows) == 500
    np.testing.assert_allclose(first.values, full[first.rows])       # the first sets the level
    carried.skin_level -= 0.002                                        # a later frame: 2 mm drift
    later = segmenter.measure_offsets(points, body, 0, carried, near)   # the same subset
    np.testing.assert_allclose(later.values, full[later.rows] - 0.002)
    others = np.setdiff1d(np.arange(3000), later.rows)[:40]
    np.testing.assert_allclose(later.more(others), full[others] - 0.002)
    # a skin level (0 on the sure skin, which keeps the drift): subtracted from every offset
    level = np.where(segmenter.sure_skin, 0.0, rng.normal(0, 0.003, len(vertices)))
    shaped = dataclasses.replace(carried, level=level)
    levelled = segmenter.measure_offsets(points, body, 0, shaped, near)
    np.testing.assert_allclose(levelled.values, later.values - level[near.vertex[later.rows]])
    np.testing.assert_allclose(levelled.more(others), full[others] - 0.002
                               - level[near.vertex[others]])

    calls = []
    done = np.zeros(3000, dtype=bool)
    done[later.rows] = True
    seen = Evidence(np.full((3000, 3), 1 / 3), np.zeros((3000, 3)),
                    measure=lambda rows: calls.append(rows) or np.ones((len(rows), 3)),
                    measured=done)
    asked = np.concatenate([later.rows[:10], others[:5]])
    seen.measure_rows(asked)
    np.testing.assert_array_equal(calls[0], others[:5])
    assert seen.point_cost[others[:5]].min() == 1 and seen.point_cost[later.rows[:10]].max() == 0
    seen.measure_rows(asked)
    assert len(calls) == 1


def test_the_skin_cost_of_standing_off_is_trusted_as_far_as_the_nearest_sure_skin_lies_on(
        open_model):
    """Sure skin (head, hands, feet) standing 15 mm off the inner body, as a bulge the body
    model cannot follow would: the offsets of the skin around it (the neck) no longer call
    it cloth, while around sure skin that lies on the body (the hands: the forearms) they
    keep their full say."""
    config = load_config().segment
    segmenter = Segmenter(open_model, load_garment_config("tshirt_shorts"), config)
    vertices = body_vertices(open_model, BodyParameters(np.zeros(open_model.num_betas),
                                                        np.zeros(open_model.num_joints * 3),
                                                        np.zeros(3)))
    part = segmenter.part_labels
    head = part == PART_INDEX["head"]
    offsets = Offsets(np.arange(len(vertices)), np.where(head, 0.015, 0.001))
    every = np.arange(len(vertices))
    reliability = segmenter.skin_reliability(offsets, every, np.ones(len(vertices), bool))
    neck, forearm = part == PART_INDEX["neck"], part == PART_INDEX["forearm_l"]
    assert (segmenter.judged_by[neck] == PART_INDEX["head"]).mean() > 0.9
    assert (segmenter.judged_by[forearm] == PART_INDEX["hand_l"]).mean() > 0.5
    assert reliability[head].max() < 0.01 and np.median(reliability[neck]) < 0.01
    by_hand = forearm & (segmenter.judged_by == PART_INDEX["hand_l"])   # p(skin | 1 mm)
    expected = 1 / (1 + np.exp((0.001 - config.offset_threshold) / config.offset_width))
    np.testing.assert_allclose(reliability[by_hand], expected)
    # nothing measured on the sure skin: full trust
    none = segmenter.skin_reliability(offsets, every, np.zeros(len(vertices), bool))
    np.testing.assert_array_equal(none, 1.0)


def test_the_skin_level_follows_the_skin_off_the_shape_space_and_not_the_cloth(open_model):
    """Skin 6 mm outside the inner body on the left upper arm and 5 mm inside it on the right
    (smooth bumps 6 cm wide: a body off the model's shape space), a top 12 mm out on the torso
    labelled cloth, and 5% of the skin-labelled points 25 mm out (cloth labelled skin): the
    level comes back on the skin, is not pulled out by the cloth or the outliers, and fades to
    0 away from seen skin."""
    from clothcap_torch.segmentation.geometry import skin_level

    data = open_model.data
    rest = np.asarray(data.v_template, np.float64)
    faces = data.faces.astype(np.int64)
    surface = faces[surface_face_mask(faces, data.interior_mask)]
    segmenter = Segmenter(open_model, load_garment_config("tshirt_shorts"),
                          load_config().segment)

    def bump(part: str, height: float) -> np.ndarray:
        centre = rest[data.part_labels == PART_INDEX[part]].mean(0)
        return height * np.exp(-((rest - centre) ** 2).sum(1) / (2 * 0.06 ** 2))

    truth = bump("upper_arm_l", 0.006) + bump("upper_arm_r", -0.005)
    torso = data.part_labels == PART_INDEX["torso"]
    rng = np.random.default_rng(5)
    vertex = np.repeat(np.arange(len(rest)), 3)
    skin = ~torso[vertex]
    offsets = truth[vertex] + rng.normal(0, 0.0005, len(vertex)) + np.where(skin, 0.0, 0.012)
    offsets[skin & (rng.random(len(vertex)) < 0.05)] = 0.025
    level = skin_level(offsets, vertex, skin, rest, surface, segmenter.adjacency, sigma=0.005,
                       smoothing=0.025, reach=0.1)
    arms = np.isin(data.part_labels, [PART_INDEX["upper_arm_l"], PART_INDEX["upper_arm_r"]])
    assert np.abs(truth[arms]).max() > 0.0045
    assert np.median(np.abs(level - truth)[arms]) < 0.001
    assert np.abs(level - truth)[~torso].max() < 0.003
    assert np.abs(level[torso]).max() < 0.003            # the top does not pull it out
    np.testing.assert_array_equal(skin_level(offsets, vertex, np.zeros_like(skin), rest,
                                             surface, segmenter.adjacency, 0.005, 0.025, 0.1),
                                  np.zeros(len(rest)))   # no skin seen: no level

