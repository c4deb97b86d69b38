"""Robust pose (stages/align/robust_pose.py): the two-way chamfer against a slow reference, the limb
search recovering known limb poses from body-model scans, the per-region judgement, and lost
frames in a sequence found again when their points return."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh
from pykdtree.kdtree import KDTree

from clothcap_torch.body.parts import PART_INDEX
from clothcap_torch.config import SynthConfig, load_config
from clothcap_torch.stages.align.robust_pose import LIMBS, ScanMatch, limbs_of, search_limbs
from clothcap_torch.stages.align.single_mesh import FitState, SingleMeshAligner


def _posed(model, pose, transl=None, betas=None):
    betas = torch.zeros(1, model.num_betas) if betas is None else betas
    transl = torch.zeros(1, 3) if transl is None else transl
    with torch.no_grad():
        return model(betas, pose, transl)


def _surface_points(model, vertices, n=8000, seed=0):
    """Points on the visible surface of ``vertices`` (V, 3), uniform by area."""
    from clothcap_torch.synth.scanner import Surface, sample_surfaces

    data = model.data
    faces = data.faces[~data.interior_mask[data.faces].all(1)]
    verts = vertices.double().numpy()
    surf = Surface(verts, faces, 0, 0, 0, np.zeros(len(faces), bool), np.zeros(len(verts)),
                   1.0, verts)
    return torch.as_tensor(sample_surfaces([surf], n, np.random.default_rng(seed)).points,
                           dtype=torch.float32)


def _pose_with(model, **joints):
    pose = torch.as_tensor(model.pose_prior().mean, dtype=torch.float32)[None].clone()
    for name, value in joints.items():
        i = model.joint_names.index(name)
        pose[0, 3 * i:3 * i + 3] = torch.tensor(value)
    return pose


def _chamfer_reference(points, vertices, sigma):
    """The two-way Geman-McClure chamfer by brute force (all pairwise distances)."""
    d = torch.cdist(points.double(), vertices.double())
    rho = lambda x: x ** 2 / (x ** 2 + sigma ** 2)  # noqa: E731
    return float(rho(d.min(1).values).mean() + rho(d.min(0).values).mean())


def test_chamfer_and_its_limb_form_match_a_brute_force_reference(open_model):
    model = open_model
    aligner = SingleMeshAligner(model, load_config().align)
    points = _surface_points(model, _posed(model, _pose_with(model)).vertices[0], 3000) + 0.01
    match = ScanMatch(points, aligner.match_vertices, sigma=0.05)
    pose = _pose_with(model, left_shoulder=(0.0, 0.0, 1.0))
    verts = _posed(model, pose).vertices
    subset = verts[0, aligner.match_vertices]
    reference = _chamfer_reference(torch.as_tensor(match.points), subset, 0.05)
    assert match.cost(verts)[0] == pytest.approx(reference, rel=1e-5)
    arm = np.isin(model.data.part_labels[aligner.match_vertices],
                  [PART_INDEX[p] for p in LIMBS["arm_l"][2]])
    limb_form = match.part_cost(match.fixed_part(subset[~arm].numpy()), subset[arm][None])
    assert limb_form[0] == pytest.approx(reference, rel=1e-5)
    # a batch of arm poses (raised, down against the side, forwards): the scan points the
    # limb form leaves unqueried (beyond the arm's bounding sphere) change none of them
    arms = [(0.0, 0.0, 1.3), (0.0, 0.0, -0.3), (-1.2, 0.0, 0.2)]
    moved = torch.cat([_posed(model, _pose_with(model, left_shoulder=a)).vertices
                       for a in arms])[:, aligner.match_vertices]
    batch = match.part_cost(match.fixed_part(subset[~arm].numpy()), moved[:, arm])
    for b in range(len(arms)):
        mixed = subset.clone()
        mixed[arm] = moved[b, arm]
        assert batch[b] == pytest.approx(_chamfer_reference(
            torch.as_tensor(match.points), mixed, 0.05), rel=1e-5), arms[b]


def test_the_rigid_chamfer_equals_the_chamfer_of_the_moved_surface(open_model):
    """The root search's form of the chamfer (one kd-tree over the surface, the scan moved
    back) must give the value of :meth:`ScanMatch.cost` on the surface moved explicitly."""
    from scipy.spatial.transform import Rotation

    model = open_model
    aligner = SingleMeshAligner(model, load_config().align)
    body = _posed(model, _pose_with(model, left_shoulder=(0.0, 0.0, 0.8))).vertices[0]
    match = ScanMatch(_surface_points(model, body), aligner.match_vertices, sigma=0.05)
    verts = body.double().numpy()
    centre = np.array([0.05, 0.9, -0.02])
    rotations = Rotation.from_rotvec([[0.0, 0.0, 0.0], [0.1, 0.4, -0.2], [0.0, -1.0, 0.3]]
                                     ).as_matrix()
    shifts = np.array([[0.0, 0.0, 0.0], [0.02, -0.05, 0.01], [0.0, 0.08, 0.0]])
    fast = match.rigid_cost(verts, centre, rotations, shifts)
    for r, t, value in zip(rotations, shifts, fast):
        moved = (verts - centre) @ r.T + centre + t
        assert value == pytest.approx(match.cost(torch.as_tensor(moved)[None])[0], rel=1e-5)
    assert fast[0] < fast[1] < fast[2]   # the scan's own place scores best


@pytest.mark.parametrize("arm", [(0.0, 0.0, 1.3), (-0.9, 0.5, 0.5)])
def test_limb_search_finds_a_known_arm_pose(open_model, arm):
    """A body-model scan with the left arm raised (or forwards and bent); the search starts
    from the A-pose and must bring the wrist within a few centimetres."""
    model = open_model
    aligner = SingleMeshAligner(model, load_config().align)
    truth = _pose_with(model, left_shoulder=arm, left_elbow=(0.0, -0.6, 0.0))
    target = _posed(model, truth)
    match = ScanMatch(_surface_points(model, target.vertices[0]), aligner.match_vertices,
                      sigma=0.05)
    betas, transl = torch.zeros(1, model.num_betas), torch.zeros(1, 3)
    surface = aligner.posed_surface(model.shape(betas)[0], betas, transl)
    start = _pose_with(model)
    pose, costs = search_limbs(surface, start, match, model.joint_names,
                               model.data.part_labels, limbs=("arm_l",),
                               reset=aligner.pose_mean)
    assert costs["after"] < costs["before"]
    wrist = model.joint_names.index("left_wrist")
    error = (_posed(model, pose).joints[0, wrist] - target.joints[0, wrist]).norm()
    assert float(error) < 0.04, float(error)


def test_limb_search_brings_a_bent_arm_back_down_to_a_hanging_one(open_model):
    """The arm hangs as in the A-pose (swung a little, as in a walk); the fit left it bent and
    turned. The grid's points near a hanging arm score worse than bent ones, so the search
    must also try the rest pose's arm: the wrist within 2 cm (it stayed 4 cm off without)."""
    model = open_model
    aligner = SingleMeshAligner(model, load_config().align)
    truth = _pose_with(model, left_shoulder=(0.03, -0.08, 0.04))
    target = _posed(model, truth)
    match = ScanMatch(_surface_points(model, target.vertices[0], 20_000),
                      aligner.match_vertices, sigma=0.05)
    betas, transl = torch.zeros(1, model.num_betas), torch.zeros(1, 3)
    surface = aligner.posed_surface(model.shape(betas)[0], betas, transl)
    start = _pose_with(model, left_shoulder=(0.0, 0.16, 0.14), left_elbow=(0.0, -0.53, 0.0))
    pose, _ = search_limbs(surface, start, match, model.joint_names, model.data.part_labels,
                           limbs=("arm_l",), reset=aligner.pose_mean, passes=1)
    wrist = model.joint_names.index("left_wrist")
    error = (_posed(model, pose).joints[0, wrist] - target.joints[0, wrist]).norm()
    assert float(error) < 0.02, float(error)


def test_root_search_turns_a_body_left_behind_back_onto_its_scan(open_model):
    """A body-model scan of a walker turned 0.3 rad further, tilted 0.1 rad and 5 cm lower
    than the fit (a fast turn into a squat); the root search alone must bring every joint
    within 2 cm, the rest of the pose untouched, and record its round."""
    model = open_model
    aligner = SingleMeshAligner(model, load_config().align)
    pose = _pose_with(model, left_hip=(-0.4, 0.0, 0.0), right_hip=(0.3, 0.0, 0.0),
                      left_knee=(0.3, 0.0, 0.0))
    pose[0, :3] = torch.tensor([0.0, 1.0, 0.0])
    transl = torch.tensor([[0.3, 0.0, -0.2]])
    truth_pose = pose.clone()
    truth_pose[0, :3] = torch.tensor([0.1, 1.3, 0.0])
    # the root joint turns the body about the pelvis: the true pelvis is 5 cm lower
    truth_transl = transl + torch.tensor([[0.0, -0.05, 0.0]])
    truth = _posed(model, truth_pose, truth_transl)
    match = ScanMatch(_surface_points(model, truth.vertices[0]), aligner.match_vertices,
                      sigma=0.05)
    state = FitState.from_betas(torch.zeros(1, model.num_betas), pose.clone(), transl.clone())
    start = _posed(model, pose, transl)
    error_before = float((start.joints - truth.joints).norm(dim=-1).max())
    costs = aligner.place_root(state, match, lambda p: _posed(model, p, transl).vertices)
    fit = _posed(model, state.pose, state.transl)
    error = float((fit.joints - truth.joints).norm(dim=-1).max())
    assert error_before > 0.1 and error < 0.02, (error_before, error)
    assert costs["after"] < costs["before"]
    assert torch.equal(state.pose[0, 3:], pose[0, 3:])
    assert state.history[-1].phase == "root_search"


def test_any_pose_stage_one_recovers_a_body_far_from_the_a_pose(open_model):
    """A body-model scan in a T-pose with a bent elbow and knee, turned and away from the
    origin: the any-pose stage 1 must find it within the issue's 30 mm MPJPE."""
    model = open_model
    gen = torch.Generator().manual_seed(3)
    betas = 0.6 * torch.randn(1, model.num_betas, generator=gen)
    pose = _pose_with(model, left_shoulder=(0.0, 0.0, 1.2), right_shoulder=(0.0, 0.0, -1.2),
                      left_elbow=(0.0, -0.8, 0.0), right_hip=(-0.5, 0.0, 0.0),
                      right_knee=(0.6, 0.0, 0.0))
    pose[0, :3] = torch.tensor([0.0, 2.2, 0.0])
    transl = torch.tensor([[0.4, 0.9, -0.3]])
    truth = _posed(model, pose, transl, betas)
    points = _surface_points(model, truth.vertices[0], 10_000)
    aligner = SingleMeshAligner(model, load_config().align)
    state = aligner.fit_model(points)
    fit = _posed(model, state.pose, state.transl, state.betas)
    mpjpe = float((fit.joints - truth.joints).norm(dim=-1).mean()) * 1e3
    assert mpjpe < 30.0, mpjpe


def test_the_any_pose_refit_brings_a_tilted_squat_back_and_never_makes_a_fit_worse(open_model):
    """A squat fitted with its pelvis tilted 0.25 rad back, the legs bent to hold the scan
    and an arm 0.6 rad off (a first frame's annealing that ended early): the refit must bring
    it within 15 mm MPJPE through its root and limb searches; refitting the true pose must not
    make its chamfer worse."""
    model = open_model
    aligner = SingleMeshAligner(model, load_config().align)
    betas = torch.zeros(1, model.num_betas)
    pose = _pose_with(model, left_hip=(-1.3, 0.0, 0.0), right_hip=(-1.3, 0.0, 0.0),
                      left_knee=(1.6, 0.0, 0.0), right_knee=(1.6, 0.0, 0.0),
                      left_shoulder=(-0.8, 0.0, 0.9))
    pose[0, :3] = torch.tensor([0.0, 0.7, 0.0])
    transl = torch.tensor([[0.1, 0.6, 0.2]])
    truth = _posed(model, pose, transl, betas)
    points = _surface_points(model, truth.vertices[0], 10_000)
    match = ScanMatch(points, aligner.match_vertices, load_config().align.search_sigma)
    reverse = aligner.reverse_match(points)
    start = pose.clone()
    start[0, :3] = torch.tensor([-0.25, 0.7, 0.0])
    for joint, value in (("left_hip", (-1.0, 0.0, 0.0)), ("right_hip", (-1.0, 0.0, 0.0)),
                         ("left_shoulder", (-0.8, 0.0, 0.3))):
        i = model.joint_names.index(joint)
        start[0, 3 * i:3 * i + 3] = torch.tensor(value)
    state = FitState.from_betas(betas, start, transl.clone(), aligner.config.beta_scale)

    def mpjpe(s):
        fit = _posed(model, s.pose, s.transl, s.betas)
        return float((fit.joints - truth.joints).norm(dim=-1).mean()) * 1e3

    before = mpjpe(state)
    refit = aligner.refit(points, state, match, reverse)
    assert before > 40 and mpjpe(refit) < 15, (before, mpjpe(refit))
    phases = [r.phase for r in refit.history]
    assert "refit_root_search" in phases and "refit_limb_search" in phases
    assert refit.history[-1].phase == "refit" and refit.history[-1].energies["kept"] == 1.0
    assert refit.report is not None
    exact = FitState.from_betas(betas, pose.clone(), transl.clone(), aligner.config.beta_scale)
    kept = aligner.refit(points, exact, match, reverse)
    assert kept.history[-1].phase == "refit"   # recorded, kept or not
    cost = lambda s: float(match.cost(_posed(model, s.pose, s.transl, s.betas).vertices)[0])  # noqa: E731
    assert cost(kept) <= cost(exact) + 1e-9


def test_a_searched_frame_runs_its_pose_rounds_again_until_they_converge(open_model):
    """A frame tracked from a pose left behind (turned 0.15 rad, an arm 0.5 rad down), its
    search forced (a reference p95 of 0): with ``align.search_pose_passes`` 3 the pose rounds
    after the search run again while they still lower the data term, at most three passes,
    and end closer to the scan than one pass; the search moved joints farther than
    ``align.search_same_pose``."""
    model = open_model
    gen = torch.Generator().manual_seed(5)
    betas = 0.5 * torch.randn(1, model.num_betas, generator=gen)
    pose = _pose_with(model, left_shoulder=(0.0, 0.0, 1.1), right_shoulder=(-0.6, 0.0, -0.8))
    pose[0, :3] = torch.tensor([0.0, 0.4, 0.0])
    transl = torch.tensor([[0.0, 0.9, 0.0]])
    points = _surface_points(model, _posed(model, pose, transl, betas).vertices[0], 10_000)
    behind = pose.clone()
    behind[0, :3] = torch.tensor([0.0, 0.25, 0.0])
    i = model.joint_names.index("left_shoulder")
    behind[0, 3 * i:3 * i + 3] = torch.tensor([0.0, 0.0, 0.6])
    results = {}
    for passes in (1, 3):
        config = load_config(overrides=[f"align.search_pose_passes={passes}"]).align
        aligner = SingleMeshAligner(model, config)
        aligner.betas, aligner.template = betas, model.shape(betas)[0]
        previous = FitState.from_betas(betas, behind.clone(), transl.clone())
        state = aligner.track_frame(points, previous, jump_reference_mm=0.0)
        # a turn found, not the pose kept: no trust (checks.JumpTrust)
        assert state.search.joint_move_mm > 1e3 * config.search_same_pose, state.search
        phases = [r.phase for r in state.history]
        after_search = phases[phases.index("limb_search") + 1:]
        rounds = after_search.count("track_pose") // len(config.track_sigmas)
        with torch.no_grad():
            results[passes] = (rounds, aligner.judge(points, aligner.cloth(state)[0]).p95_mm)
    assert results[1][0] == 1 and 1 <= results[3][0] <= 3, results
    assert results[3][1] < results[1][1] - 0.5, results   # (measured: 3.1 -> 1.4 mm)


def test_the_wide_pose_round_runs_only_when_the_start_does_not_fit(open_model):
    """``align.wide_round_skip``: a frame whose start explains the scan as well as the last
    fit explained its own (here: the very pose) leaves the 10 cm pose round out, as slow
    motion does; a start with an arm 0.5 rad off keeps it, and so does every frame with the
    setting at 0."""
    model = open_model
    gen = torch.Generator().manual_seed(6)
    betas = 0.5 * torch.randn(1, model.num_betas, generator=gen)
    pose = _pose_with(model, left_shoulder=(0.0, 0.0, 1.1))
    transl = torch.tensor([[0.0, 0.9, 0.0]])
    points = _surface_points(model, _posed(model, pose, transl, betas).vertices[0], 10_000)
    i = model.joint_names.index("left_shoulder")
    arm_off = pose.clone()
    arm_off[0, 3 * i + 2] -= 0.5
    first_sigma = {}
    for case, start, skip in (("same", pose, 1.1), ("arm off", arm_off, 1.1),
                              ("never", pose, 0.0)):
        config = load_config(overrides=[f"align.wide_round_skip={skip}"]).align
        aligner = SingleMeshAligner(model, config)
        aligner.betas, aligner.template = betas, model.shape(betas)[0]
        previous = FitState.from_betas(betas, start.clone(), transl.clone())
        match = ScanMatch(points, aligner.match_vertices, config.search_sigma)
        with torch.no_grad():      # the last fit explained its own scan as the truth does
            previous.chamfer = float(match.cost(aligner.cloth_poses(pose, transl))[0])
        state = aligner.track_frame(points, previous)
        first_sigma[case] = [r.sigma for r in state.history if r.phase == "track_pose"][0]
    assert first_sigma == {"same": 0.03, "arm off": 0.1, "never": 0.1}, first_sigma
    assert math.isfinite(state.chamfer) and state.chamfer < previous.chamfer * 1.1


def test_region_report_sees_a_lost_arm(open_model):
    model = open_model
    aligner = SingleMeshAligner(model, load_config().align)
    scan = _surface_points(model, _posed(model, _pose_with(
        model, left_shoulder=(0.0, 0.0, 1.3))).vertices[0])
    fitted = _posed(model, _pose_with(model)).vertices[0]     # the arm left down
    report = aligner.judge(scan, fitted)
    assert report.lost == ["arm_l"], report.as_dict()
    good = aligner.judge(scan, _posed(model, _pose_with(
        model, left_shoulder=(0.0, 0.0, 1.3))).vertices[0])
    assert good.lost == [] and good.far_share_all < 0.01
    assert limbs_of(["arm_l"]) == ("arm_l",) and limbs_of(["trunk"]) == tuple(LIMBS)


def test_surrounded_tells_the_inside_of_a_tube_from_beside_a_wall():
    from clothcap_torch.stages.align.robust_pose import surrounded

    rng = np.random.default_rng(0)
    phi, y = rng.uniform(-np.pi, np.pi, 4000), rng.uniform(0.0, 1.0, 4000)
    tube = np.stack([0.2 * np.cos(phi), y, 0.2 * np.sin(phi)], 1)
    inside = np.array([[0.05, 0.5, 0.0], [-0.1, 0.3, 0.05]])
    assert surrounded(inside, tube).all()
    wall = tube[tube[:, 0] > 0]                               # half the tube: a wall
    assert not surrounded(np.array([[-0.05, 0.5, 0.0]]), wall).any()
    assert not surrounded(np.array([[0.0, 1.5, 0.0]]), tube).any()     # no points at its height


def test_legs_inside_a_long_skirt_are_hidden_and_a_leg_lifted_out_of_it_is_lost(open_model):
    """The scan of a body whose legs a long skirt hides (a tube of points from the hips to
    mid-calf round both legs): the straight legs inside it are far from every point, yet the
    skirt surrounds them, so they are not lost; a leg the fit lifts out through the skirt is."""
    model = open_model
    aligner = SingleMeshAligner(model, load_config().align)
    body = _posed(model, _pose_with(model)).vertices[0]
    scan = _surface_points(model, body, n=12000).numpy()
    _, nearest = KDTree(body.numpy()).query(scan)
    parts = model.data.part_labels[nearest]
    legs = np.isin(model.data.part_labels, [PART_INDEX[p] for p in ("thigh_l", "thigh_r")])
    leg_v = body.numpy()[legs]
    top = leg_v[:, 1].max()
    hem = top - 0.6
    centre = np.median(leg_v[:, [0, 2]], axis=0)
    radius = np.linalg.norm(leg_v[:, [0, 2]] - centre, axis=1).max() + 0.08
    hidden = np.isin(parts, [PART_INDEX[p] for p in ("thigh_l", "thigh_r", "calf_l", "calf_r")])
    keep = scan[~(hidden & (scan[:, 1] > hem))]
    rng = np.random.default_rng(1)
    phi, y = rng.uniform(-np.pi, np.pi, 5000), rng.uniform(hem, top, 5000)
    skirt = np.stack([centre[0] + radius * np.cos(phi), y, centre[1] + radius * np.sin(phi)], 1)
    points = torch.as_tensor(np.concatenate([keep, skirt]), dtype=torch.float32)
    straight = aligner.judge(points, body)
    assert not set(straight.lost) & {"leg_l", "leg_r"}, straight.as_dict()
    assert straight.far_share["leg_l"] > aligner.config.lost_far_share   # far, yet inside
    lifted = _posed(model, _pose_with(model, left_hip=(-1.4, 0.0, 0.0))).vertices[0]
    assert "leg_l" in aligner.judge(points, lifted).lost


def test_a_stage_one_mesh_that_leaves_an_arm_unexplained_is_recorded_lost(open_model):
    """The stage-1 frame is judged on its aligned mesh A: an arm A hangs down while the scan's
    is raised is recorded lost with its share of far points; A on the raised arm is not."""
    from clothcap_torch.stages.align.checks import first_frame_lost

    model = open_model
    aligner = SingleMeshAligner(model, load_config().align)
    raised = _pose_with(model, left_shoulder=(0.0, 0.0, 1.3))
    scan = _surface_points(model, _posed(model, raised).vertices[0])
    zero = torch.zeros(1, model.num_betas), torch.zeros(1, 3)

    def fit(pose):
        return FitState.from_betas(zero[0], pose, zero[1], free=_posed(model, pose).vertices)

    report, lost = first_frame_lost(aligner, fit(_pose_with(model)), scan)
    assert lost is not None and lost["parts"] == ["arm_l"], report.as_dict()
    assert lost["far_share"]["arm_l"] > aligner.config.lost_far_share
    assert "arm_l" in lost["reason"] and "stage 1" in lost["reason"]
    report, lost = first_frame_lost(aligner, fit(raised), scan)
    assert lost is None and report.far_share_all < 0.01


def test_only_limbs_are_searched_below_the_lost_threshold(open_model):
    """15% of a region's points 3 cm off the body (between search_far_share 0.1 and
    lost_far_share 0.2): an arm is searched again, the head (hair, a hood) is not."""
    model = open_model
    aligner = SingleMeshAligner(model, load_config().align)
    body = _posed(model, _pose_with(model)).vertices[0]
    scan = _surface_points(model, body, 20_000)
    _, nearest = KDTree(body.double().numpy()).query(scan.double().numpy())
    part = model.data.part_labels[nearest]
    normals = torch.as_tensor(trimesh.Trimesh(body.numpy(), model.data.faces, process=False)
                              .vertex_normals[nearest], dtype=torch.float32)
    for region, parts in (("head", ("head",)), ("arm_l", ("upper_arm_l", "forearm_l"))):
        mine = np.flatnonzero(np.isin(part, [PART_INDEX[p] for p in parts]))
        moved = scan.clone()
        off = mine[::7]                                     # ~15% of the region's points
        moved[off] += 0.03 * normals[off]
        report, doubtful = aligner.doubtful_regions(moved, body)
        assert 0.1 < report.far_share[region] < 0.2, report.as_dict()
        assert doubtful == ([] if region == "head" else ["arm_l"]), (region, doubtful)


def test_searches_that_kept_the_pose_leave_the_jump_test_out_for_1_2_4_frames():
    """checks.JumpTrust by hand: searches run for the jump alone that moved no joint more
    than align.search_same_pose (2 mm), one after another, leave the jump test out for 1,
    then 2, then 4 ... frames (at most align.search_trust_frames); a frame without a search
    spends one; a search that moved a joint farther, or a lost frame, ends the trust; a
    search for a far limb that kept the pose neither grows nor ends it."""
    from clothcap_torch.stages.align.checks import JumpTrust

    c = load_config().align
    kept = {"regions": [], "p95_before_mm": 7.6, "p95_after_mm": 7.5, "joint_move_mm": 1.8}
    trust = JumpTrust()
    skips = []
    for search in (kept, None, kept, None, None, kept, None):
        trust = trust.after(search, False, c)
        skips.append(trust.skip)
    assert skips == [1, 0, 2, 1, 0, 4, 3], skips
    assert trust.after({**kept, "joint_move_mm": 5.5}, False, c) == JumpTrust()   # a turn
    assert trust.after(None, True, c) == JumpTrust()                               # lost
    assert trust.after({**kept, "regions": ["arm_l"]}, False, c) == JumpTrust(3, 2)
    assert trust.after({**kept, "joint_move_mm": 2.5}, False, c) == JumpTrust()
    long = JumpTrust(9, 0).after(kept, False, c)
    assert long.skip == c.search_trust_frames == 8
    assert JumpTrust().after(kept, False, replace(c, search_trust_frames=0)).skip == 0


def test_a_resumed_run_rebuilds_the_trust_tracking_left():
    """checks.resumed_trust over run.json entries gives what JumpTrust.after gave frame by
    frame: done frames by their search, a lost frame ends the trust, a frame failed for
    another reason (no "lost" entry: align_frame raised before judging it) leaves it."""
    from clothcap_torch.stages.align.checks import JumpTrust, resumed_trust

    c = load_config().align
    kept = {"regions": [], "p95_before_mm": 7.6, "p95_after_mm": 7.5, "joint_move_mm": 1.0}
    done = lambda search=None: {"status": "done", **({"search": search} if search else {})}  # noqa: E731
    entries = [done(), done(kept), done(), done(kept), {"status": "failed", "error": "x"},
               done()]
    live = JumpTrust()
    for search in (None, kept, None, kept, None):   # the failed frame: never judged
        live = live.after(search, False, c)
    assert resumed_trust(entries, c) == live == JumpTrust(2, 1)
    lost = {"status": "failed", "lost": {"reason": "arm", "parts": ["arm_l"]}}
    assert resumed_trust(entries + [lost], c) == JumpTrust()


def test_a_jump_from_cloth_not_pose_is_searched_and_the_pose_kept(open_model):
    """A scan whose trunk points stand 6 mm off the body (cloth that drifted from the
    template's shape), tracked from its true pose against a 1 mm reference: the p95 jump
    runs the searches, which find the pose where it was (no joint moved 2 mm), so the jump
    test is left out for the next frame (checks.JumpTrust), and that frame is not searched."""
    from clothcap_torch.stages.align.checks import JumpTrust

    model = open_model
    config = load_config().align
    aligner = SingleMeshAligner(model, config)
    betas = torch.zeros(1, model.num_betas)
    aligner.betas, aligner.template = betas, model.shape(betas)[0]
    pose = _pose_with(model, left_shoulder=(0.0, 0.0, -0.6), right_shoulder=(0.0, 0.0, 0.6))
    body = _posed(model, pose).vertices[0]
    scan = _surface_points(model, body, 10_000)
    _, nearest = KDTree(body.double().numpy()).query(scan.double().numpy())
    trunk = np.isin(model.data.part_labels[nearest], [PART_INDEX["torso"], PART_INDEX["hips"]])
    normals = torch.as_tensor(trimesh.Trimesh(body.numpy(), model.data.faces, process=False)
                              .vertex_normals[nearest], dtype=torch.float32)
    scan[trunk] += 0.006 * normals[trunk]
    previous = FitState.from_betas(betas, pose.clone(), torch.zeros(1, 3))
    state = aligner.track_frame(scan, previous, jump_reference_mm=1.0)
    search = state.search.as_dict()
    assert search["regions"] == [] and search["p95_before_mm"] > 4.0, search
    assert search["joint_move_mm"] < 1e3 * config.search_same_pose, search
    trust = JumpTrust().after(search, False, config)
    assert trust.skip == 1
    again = aligner.track_frame(scan, state,
                                jump_reference_mm=float("inf") if trust.skip else 1.0)
    assert again.search is None, again.search


def test_a_frame_whose_whole_body_was_left_behind_is_fitted_again_from_no_pose(open_model):
    """Tracking from a previous frame 40 cm away and turned 1.5 rad (a squat or turn faster
    than the tracker): the trunk is lost after the pose rounds and the limb search, and the
    frame is re-initialised as stage 1 would fit it, within the issue's 30 mm MPJPE."""
    from clothcap_torch.stages.align.single_mesh import FitState

    model = open_model
    gen = torch.Generator().manual_seed(4)
    betas = 0.5 * torch.randn(1, model.num_betas, generator=gen)
    pose = _pose_with(model, left_shoulder=(0.0, 0.0, 0.9), right_hip=(-0.6, 0.0, 0.0),
                      right_knee=(0.8, 0.0, 0.0))
    pose[0, :3] = torch.tensor([0.0, 0.6, 0.0])
    transl = torch.tensor([[0.2, 0.9, 0.1]])
    truth = _posed(model, pose, transl, betas)
    points = _surface_points(model, truth.vertices[0], 10_000)
    aligner = SingleMeshAligner(model, load_config().align)
    aligner.betas, aligner.template = betas, model.shape(betas)[0]
    away = pose.clone()
    away[0, :3] = torch.tensor([0.0, 2.1, 0.0])
    previous = FitState.from_betas(betas, away, transl + torch.tensor([[0.4, 0.0, 0.0]]))
    state = aligner.track_frame(points, previous)
    assert [r.energies["kept"] for r in state.history if r.phase == "reinit"] == [1.0]
    fit = _posed(model, state.pose, state.transl, betas)
    mpjpe = float((fit.joints - truth.joints).norm(dim=-1).mean()) * 1e3
    assert mpjpe < 30.0 and "trunk" not in state.report.lost, (mpjpe, state.report.as_dict())


def test_a_frame_without_its_arm_is_flagged_and_the_arm_found_again(tmp_path, open_model):
    """A 5-frame arm-raise sequence whose frame 2 has the left arm's points removed: frame 2
    is written but recorded failed with a lost reason; frame 3 (points back) is done and fits
    as well as the frames before."""
    from clothcap_torch.io.scans import write_scan_ply
    from clothcap_torch.io.sequence import load_sequence
    from clothcap_torch.io.layout import stage_manifest
    from clothcap_torch.stages.align.driver import align_sequence
    from clothcap_torch.synth import synthesize

    model = open_model
    seq_dir = tmp_path / "seq"
    synthesize(seq_dir, SynthConfig(garments="tshirt_shorts", frames=5, points=30_000, seed=5,
                                    motion="arm_raise"))
    scan = load_sequence(seq_dir).read_frame(2)
    with np.load(seq_dir / "ground_truth" / "frames" / "frame_000002.npz") as gt:
        _, nearest = KDTree(gt["body_vertices"].astype(np.float64)).query(
            gt["clean_points"].astype(np.float64))
    arm = np.isin(model.data.part_labels[nearest],
                  [PART_INDEX[p] for p in LIMBS["arm_l"][2]])
    scan.points = (scan.points[~arm] * 1000).astype(np.float32)   # the files are in mm
    scan.colors = scan.colors[~arm]
    write_scan_ply(seq_dir / "scans" / "frame_000002.ply", scan)
    out = tmp_path / "out"
    result = align_sequence(seq_dir, out, model, load_config(), workers=0)
    assert result["failed"] == [2] and result["done"] == [0, 1, 3, 4], result
    run = json.loads(stage_manifest(out, "align").read_text())
    frames = {f["frame_id"]: f for f in run["frames"]}
    assert frames[2]["lost"]["reason"] and "lost" in frames[2]["error"]
    assert frames[2]["search"]["regions"], frames[2]   # the arm was searched, in vain
    assert (out / "alignment" / "frames" / "frame_000002.npz").is_file()  # for inspection
    p95 = [frames[i]["metrics"]["scan_to_mesh_p95_mm"] for i in (0, 1, 3, 4)]
    assert max(p95[2:]) < max(p95[:2]) + 1.5, p95


def test_the_whole_pipeline_runs_from_a_t_pose_first_frame(tmp_path):
    """No A-pose anywhere: a 2-frame jumping jack whose first frame (and minimally clothed
    scan) is a T-pose runs through every stage (align with the limb search, segment,
    multi-cloth, undress), and each stage meets its ground truth."""
    from clothcap_torch.cli import main

    seq, out = tmp_path / "seq", tmp_path / "out"
    assert main(["synth", str(seq), "--garments", "tshirt_longpants", "--frames", "2",
                 "--points", "8000", "--seed", "12", "--motion", "jumping_jack",
                 "--first-pose", "t_pose", "--start", "0.6"]) == 0
    short = ["--set", "retarget.mcs_iterations=15", "--set", "retarget.undress_iterations=15",
             "--set", "retarget.uv_resolution=256"]   # undress's cost is not what is tested
    assert main(["run", str(seq), "--garments", "tshirt_longpants", "--out", str(out),
                 *short]) == 0
    run = json.loads((out / "run.json").read_text())
    assert [f["status"] for f in run["frames"]] == ["done", "done"]
    energies = json.loads((out / "alignment" / "frames" / "frame_000000_energies.json")
                          .read_text())
    assert any(r["phase"] == "limb_search" for r in energies)   # it was not an A-pose
    assert main(["evaluate", str(out), "--truth", str(seq), *short]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    align = metrics["alignment"]["summary"]
    assert align["mpjpe_mm"]["max"] < 30 and align["scan_to_alignment_mean_mm"]["max"] < 3
    assert metrics["segmentation"]["summary"]["accuracy"]["mean"] > 0.97
    undress = metrics["undress"]["summary"]
    assert undress["undressed_covered_mm"]["max"] < \
        undress["single_mesh_model_covered_mm"]["mean"]


@pytest.mark.parametrize("setting", ["align.search_pose_passes=0", "align.lost_far=nan",
                                     "align.search_candidates=0", "align.search_same_pose=0"])
def test_a_robust_pose_setting_out_of_range_is_a_config_error(setting):
    from clothcap_torch.errors import ConfigError

    with pytest.raises(ConfigError, match=r"config key 'align\.") as error:
        load_config(overrides=[setting])
    assert setting.split(".")[1].split("=")[0] in str(error.value)
