"""Undressing and retargeting (paper 5.4, Eq. 22-25): the energies against analytic values and
gradcheck, interpenetration resolution on spheres, the inputs' errors, and the stage end to end
on the tiny tracked sequence against the generator's true body."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import trimesh

from clothcap_torch.cli import main
from clothcap_torch.energies.shape import (knee_hinge, offset_laplacian, offset_magnitude,
                                           outside_cloth, signed_cloth_distance, tight_to_cloth)
from clothcap_torch.eval.undress import evaluate_undress
from clothcap_torch.geometry.closest import penetration_depth
from clothcap_torch.geometry.linear_maps import LinearMap
from clothcap_torch.stages.captured import RetargetError
from clothcap_torch.stages.dress import (dressing_metrics, load_targets, read_pose_file,
                                         resolve_interpenetration)


# ----- energies ---------------------------------------------------------------------------------
def test_outside_and_tight_terms_are_one_sided_with_analytic_values_and_gradients():
    normals = torch.tensor([[0.0, 0.0, 1.0]] * 3, dtype=torch.float64)
    closest = torch.zeros(3, 3, dtype=torch.float64)
    body = torch.tensor([[0, 0, 0.002], [0, 0, -0.004], [0, 0, -0.05]], dtype=torch.float64,
                        requires_grad=True)
    assert torch.allclose(signed_cloth_distance(body, closest, normals),
                          torch.tensor([0.002, -0.004, -0.05], dtype=torch.float64))
    # only the vertex 2 mm outside costs: mean (2 mm)^2 over three vertices
    assert outside_cloth(body, closest, normals).item() == pytest.approx(4.0 / 3)
    sigma = 0.01
    rho = lambda d: d ** 2 / (d ** 2 + sigma ** 2)  # noqa: E731
    assert tight_to_cloth(body, closest, normals, sigma).item() == pytest.approx(
        (rho(0.004) + rho(0.05)) / 3)
    inside = body.detach().clone()
    inside[0, 2] = -0.001
    inside.requires_grad_(True)
    outside_cloth(inside, closest, normals).backward()
    assert torch.count_nonzero(inside.grad) == 0    # wholly inside: no push
    for fn in (lambda b: outside_cloth(b, closest, normals),
               lambda b: tight_to_cloth(b, closest, normals, sigma)):
        assert torch.autograd.gradcheck(fn, (body,))


def test_the_knee_hinge_costs_a_knee_turned_off_its_flexion_axis_only(open_model):
    """The open model's knees flex about their x axis: so turned, the ankle moves in the body's
    sagittal plane, and the hinge costs nothing; bent sideways (z) or twisted (y) it costs
    the squared angles. Gradcheck in float64."""
    names = open_model.joint_names
    knees = torch.tensor([names.index("left_knee"), names.index("right_knee")])
    ankle = names.index("left_ankle")
    pose = torch.zeros(2, 3 * len(names), dtype=torch.float64)
    pose[0, 3 * knees[0]] = 0.8                          # flexion
    pose[1, 3 * knees[0] + 1], pose[1, 3 * knees[1] + 2] = 0.1, -0.2
    assert torch.allclose(knee_hinge(pose, knees), torch.tensor([0.0, 0.05],
                                                                dtype=torch.float64))
    with torch.no_grad():
        joints = [open_model(pose=p[None].float()).joints[0, ankle] for p in
                  (torch.zeros_like(pose[0]), pose[0])]
    moved = joints[1] - joints[0]
    assert moved.norm() > 0.1 and abs(float(moved[0])) < 0.05 * float(moved.norm())
    free = torch.randn(1, 3 * len(names), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p: knee_hinge(p, knees), (free,))


def test_a_body_model_without_knees_is_refused_by_the_knee_hinge_and_taken_without_it(
        open_model):
    """A body model whose joints carry other names has no knees to hinge: the undressing
    says so and how to go on (the weight 0), instead of hinging some other joint."""
    import dataclasses

    from clothcap_torch.body import BodyModel
    from clothcap_torch.config import load_config
    from clothcap_torch.stages.undress import Undresser

    names = tuple(f"joint_{i}" for i in range(open_model.num_joints))
    renamed = BodyModel(dataclasses.replace(open_model.data, joint_names=names))
    covered = np.zeros(open_model.num_vertices, bool)
    with pytest.raises(RetargetError, match="w_knee_hinge=0"):
        Undresser(renamed, load_config().retarget, covered)
    config = dataclasses.replace(load_config().retarget, w_knee_hinge=0.0)
    assert len(Undresser(renamed, config, covered).knees) == 0


def test_offset_terms_vanish_for_constant_offsets_and_pass_gradcheck():
    mesh = trimesh.creation.icosphere(subdivisions=1)
    edges = torch.as_tensor(np.array(mesh.edges_unique))
    degree = torch.as_tensor(np.bincount(mesh.edges_unique.reshape(-1)), dtype=torch.float64)
    laplacian = LinearMap.uniform_laplacian(edges, degree)
    constant = torch.full((len(mesh.vertices), 3), 0.003, dtype=torch.float64)
    assert offset_laplacian(constant, laplacian).item() == pytest.approx(0.0, abs=1e-12)
    assert offset_magnitude(constant).item() == pytest.approx(27.0)   # (3 mm)^2 * 3 axes
    bumpy = torch.randn(len(mesh.vertices), 3, dtype=torch.float64, requires_grad=True)
    assert offset_laplacian(bumpy, laplacian).item() > 0
    assert torch.autograd.gradcheck(lambda d: offset_laplacian(d * 1e-3, laplacian),
                                    (bumpy,))
    assert torch.autograd.gradcheck(lambda d: offset_magnitude(d * 1e-3), (bumpy,))


# ----- interpenetration ---------------------------------------------------------------------
def test_resolution_moves_garments_out_of_the_body_and_the_outer_one_outside_the_inner():
    body = trimesh.creation.icosphere(subdivisions=3, radius=0.10)
    inner = trimesh.creation.icosphere(subdivisions=3, radius=0.105)
    outer = trimesh.creation.icosphere(subdivisions=3, radius=0.112)
    rng = np.random.default_rng(0)
    inner_v = inner.vertices * (1 + rng.uniform(-0.1, 0.03, (len(inner.vertices), 1)))
    outer_v = outer.vertices * (1 + rng.uniform(-0.12, 0.0, (len(outer.vertices), 1)))
    bv, bf = np.asarray(body.vertices), np.asarray(body.faces)
    assert (penetration_depth(inner_v, bv, bf)[0] > 0).mean() > 0.3
    fixed = resolve_interpenetration(bv, bf, [(inner_v, inner.faces), (outer_v, outer.faces)],
                                     margin=0.002, rounds=3)
    metrics = dressing_metrics(bv, bf, [("inner", fixed[0], np.asarray(inner.faces)),
                                        ("outer", fixed[1], np.asarray(outer.faces))])
    assert metrics["inner__inside_body_share"] == 0.0
    assert metrics["outer__inside_body_share"] == 0.0
    assert metrics["inner__outside_outer_share"] == 0.0
    assert metrics["inner__outside_outer_max_mm"] <= 3.0
    # only what was wrong moves, and only as far as it was wrong
    moved = np.linalg.norm(fixed[0] - inner_v, axis=1)
    assert 0.3 < (moved > 0).mean() < 0.9
    assert moved.max() < 0.015


# ----- inputs -----------------------------------------------------------------------------------
def test_pose_files_in_the_smplx_layout_and_their_errors(open_model, tmp_path):
    K = open_model.num_joints
    poses = np.random.default_rng(1).normal(scale=0.1, size=(5, 3 * K))
    path = tmp_path / "poses.npz"
    np.savez(path, global_orient=poses[:, :3], body_pose=poses[:, 3:], transl=np.zeros((5, 3)))
    read, transl = read_pose_file(path, open_model)
    assert np.allclose(read, poses) and transl.shape == (5, 3)
    np.savez(tmp_path / "amass.npz", poses=poses)
    assert read_pose_file(tmp_path / "amass.npz", open_model)[1] is None
    np.savez(tmp_path / "short.npz", global_orient=poses[:, :3], body_pose=poses[:, 3:30])
    with pytest.raises(RetargetError, match="does not fit body model"):
        read_pose_file(tmp_path / "short.npz", open_model)
    with pytest.raises(RetargetError, match="does not exist"):
        read_pose_file(tmp_path / "missing.npz", open_model)


def test_targets_and_their_errors(open_model, tmp_path):
    ref = open_model.v_template
    mcs, betas = ref[None].clone(), torch.zeros(1, open_model.num_betas)
    assert len(load_targets("random:3", open_model, mcs, betas)) == 3
    with pytest.raises(RetargetError, match="random:N"):
        load_targets("random:x", open_model, mcs, betas)
    np.savez(tmp_path / "b.npz", betas=np.ones(open_model.num_betas + 1))
    with pytest.raises(RetargetError, match="more betas"):
        load_targets(str(tmp_path / "b.npz"), open_model, mcs, betas)
    true = np.zeros(open_model.num_betas)
    true[:3] = (1.0, -0.5, 0.3)
    with torch.no_grad():
        shaped = open_model.shape(torch.as_tensor(true, dtype=ref.dtype)[None])[0][0].numpy()
    trimesh.Trimesh(shaped, open_model.data.faces, process=False).export(tmp_path / "t.ply")
    target = load_targets(str(tmp_path / "t.ply"), open_model, mcs, betas)[0]
    assert np.allclose(target.betas[0].numpy(), true, atol=1e-3)   # the shape recovered
    trimesh.creation.box().export(tmp_path / "box.ply")
    with pytest.raises(RetargetError, match="not in the topology"):
        load_targets(str(tmp_path / "box.ply"), open_model, mcs, betas)


# ----- the stage end to end ---------------------------------------------------------------------
def test_a_frame_posed_with_other_betas_keeps_its_body_in_place(open_model):
    """The tracking's translation goes with the tracking's betas: undressing with the MCS's
    betas moves it so the body's centroid stays where the tracking's body was, whatever the
    pose; the unchanged translation would put it J_0(a) - J_0(b) off (the root joint)."""
    from clothcap_torch.config import load_config
    from clothcap_torch.stages.undress import FrameCloth, Undresser

    gen = torch.Generator().manual_seed(0)
    a, b = (torch.randn(1, open_model.num_betas, generator=gen) * 1.5 for _ in range(2))
    pose = 0.3 * torch.randn(1, 3 * open_model.num_joints, generator=gen)
    transl = torch.tensor([[0.1, 0.9, -0.2]])
    frame = FrameCloth(0, pose, transl, [], np.zeros((0, 3)), a)
    undresser = Undresser(open_model, load_config().retarget,
                          np.zeros(open_model.num_vertices, bool))
    moved = undresser.transl_for(frame, b)
    centre = lambda betas, t: open_model(betas, pose, t).vertices[0].mean(0)  # noqa: E731
    assert torch.allclose(centre(b, moved), centre(a, transl), atol=1e-5)
    assert (centre(b, transl) - centre(a, transl)).norm() > 0.005   # 5 mm and more apart
    assert torch.allclose(undresser.transl_for(frame, a), transl)
    beta = b.clone().requires_grad_(True)       # differentiable in the betas (the MCS fit)
    grad, = torch.autograd.grad(undresser.transl_for(frame, beta).sum(), beta)
    assert torch.isfinite(grad).all() and grad.abs().max() > 0


def test_the_mcs_fit_poses_all_its_frames_in_one_batch_as_one_by_one(open_model):
    """:meth:`Undresser.pose_frames` (the MCS fit's one batched posing of its frames) gives
    what posing each frame with its own :meth:`transl_for` gives, and the same gradients."""
    from clothcap_torch.config import load_config
    from clothcap_torch.stages.undress import FrameCloth, Undresser

    gen = torch.Generator().manual_seed(1)
    own = torch.randn(1, open_model.num_betas, generator=gen)
    frames = [FrameCloth(i, 0.3 * torch.randn(1, 3 * open_model.num_joints, generator=gen),
                         torch.randn(1, 3, generator=gen), [], np.zeros((0, 3)), own)
              for i in range(3)]
    undresser = Undresser(open_model, load_config().retarget,
                          np.zeros(open_model.num_vertices, bool))
    owns = [undresser.posed_centroid(f) for f in frames]
    beta = torch.randn(1, open_model.num_betas, generator=gen).requires_grad_(True)
    rest = open_model.shape(beta)[0] + 0.002 * torch.randn(1, open_model.num_vertices, 3,
                                                           generator=gen)
    one_by_one = torch.stack([open_model.pose_vertices(
        rest, beta, f.pose, undresser.transl_for(f, beta, f.transl, o))[0]
        for f, o in zip(frames, owns)])
    batched = undresser.pose_frames(rest, beta, torch.cat([f.pose for f in frames]),
                                    torch.cat([f.transl for f in frames]), torch.stack(owns))
    assert batched.shape == one_by_one.shape
    assert torch.allclose(batched, one_by_one, atol=1e-6)
    weights = torch.randn(one_by_one.shape, generator=gen)
    expected, = torch.autograd.grad((one_by_one * weights).sum(), beta, retain_graph=True)
    got, = torch.autograd.grad((batched * weights).sum(), beta)
    assert torch.allclose(got, expected, rtol=1e-4, atol=1e-5)


def test_the_generator_writes_a_minimally_clothed_scan(tracked):
    seq = tracked[0]
    manifest = json.loads((seq / "sequence.json").read_text())
    assert manifest["minimal_scan"]["path"] == "minimal/scan.ply"
    with np.load(seq / "ground_truth" / "minimal.npz") as gt:
        assert set(np.unique(gt["labels"])) <= {-1, 0}        # skin and outliers only
        assert gt["body_vertices"].shape[1] == 3


def test_undressed_shapes_against_the_true_body(undressed):
    seq, out, model = undressed
    metrics = evaluate_undress(out, seq, model)
    s = metrics["summary"]
    assert metrics["frames_evaluated"] == 4
    assert metrics["mcs_source"].endswith("minimal/scan.ply")
    assert s["undressed_covered_mm"]["max"] <= 10.0
    assert s["undressed_skin_mm"]["max"] <= 3.0
    # the single-mesh model fit to the clothed scan is biased outwards under the cloth
    assert s["single_mesh_model_covered_mm"]["mean"] > 2 * s["undressed_covered_mm"]["mean"]
    run = json.loads((out / "undress" / "run.json").read_text())
    assert all(f["metrics"]["outside_cloth_share"] <= 0.02 for f in run["frames"])


def test_the_undressing_takes_the_segmentations_mcs_and_flags_another_subjects_scan(
        undressed, tmp_path):
    """The MCS of the minimal scan is fitted once, by the segmentation, and the undressing
    takes it. A minimally clothed scan of another subject (the subject's own, 12% taller about
    its lowest point) fits an MCS of its own, and its skeleton flags the first frame."""
    import shutil

    seq, out, model = undressed
    with np.load(out / "undress" / "mcs.npz") as mcs, \
            np.load(out / "segmentation" / "minimal_shape.npz") as fitted:
        assert json.loads(str(mcs["stats"]))["fitted_by"] == "segment"
        np.testing.assert_array_equal(mcs["vertices"], fitted["vertices"])
        np.testing.assert_array_equal(mcs["betas"], fitted["betas"])
    run = json.loads((out / "undress" / "run.json").read_text())
    assert not any("warnings" in f for f in run["frames"])
    scan = trimesh.load(seq / "minimal" / "scan.ply", process=False)
    low = scan.vertices[scan.vertices[:, 1].argmin()]
    scan.vertices = low + 1.12 * (scan.vertices - low)
    other = tmp_path / "other_subject.ply"
    scan.export(other)
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("retarget"))
    assert main(["undress", str(copy), "--mcs-scan", str(other), "--force",
                 "--set", "retarget.undress_iterations=5"]) == 0
    with np.load(copy / "undress" / "mcs.npz") as mcs:
        stats = json.loads(str(mcs["stats"]))
    assert stats["fitted_by"] == "undress"
    run = json.loads((copy / "undress" / "run.json").read_text())
    warned = [f["frame_id"] for f in run["frames"] if any(
        "another skeleton" in w and "--mcs-scan" in w for w in f.get("warnings", []))]
    assert warned == [0], run["frames"][0].get("warnings")


def test_the_mcs_estimated_from_the_sequence(undressed, tmp_path):
    import shutil

    seq, out, model = undressed
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("undress", "retarget"))
    assert main(["undress", str(copy), "--mcs-from-sequence", "--set", "retarget.mcs_frames=2",
                 "--set", "retarget.mcs_sigmas=[0.015,0.005]"]) == 0
    s = evaluate_undress(copy, seq, model)["summary"]
    assert s["undressed_covered_mm"]["max"] <= 10.0
    assert s["undressed_skin_mm"]["max"] <= 3.0
    assert s["mcs_rest_covered_mm"] < s["single_mesh_rest_covered_mm"]
    assert main(["undress", str(copy), "--mcs-scan", str(tmp_path / "none.ply")]) == 2


def test_retargeting_the_subject_onto_itself_gives_back_its_alignment(undressed):
    seq, out, model = undressed
    assert main(["retarget", str(out), "--target", "self"]) == 0
    for k in range(4):
        mine = np.load(out / "retarget" / "self" / "self" / f"frame_{k:06d}.npz")
        theirs = np.load(out / "garments" / "frames" / f"frame_{k:06d}.npz")
        for g in ("tshirt", "longpants"):
            err = np.linalg.norm(mine[f"{g}__vertices"] - theirs[f"{g}__vertices"], axis=1)
            assert err.max() <= 1e-3, (k, g, err.max())            # <= 1 mm everywhere
    ply = trimesh.load(out / "retarget" / "self" / "self" / "frame_000000_tshirt.ply",
                       process=False)
    assert np.asarray(ply.visual.vertex_colors)[:, :3].std() > 0   # the captured colours
    stamp = (out / "retarget" / "self" / "self" / "frame_000000.npz").stat().st_mtime_ns
    assert main(["retarget", str(out), "--target", "self"]) == 0   # a rerun keeps frames
    assert (out / "retarget" / "self" / "self" / "frame_000000.npz").stat().st_mtime_ns == stamp
    assert main(["retarget", str(out), "--target", "random:2", "--name", "self"]) == 2


def _dressed_bounds(root, subject_doc):
    doc = json.loads((root / "retarget.json").read_text())
    subject = {k: np.mean([f[k] for f in subject_doc.values()]) for k in
               next(iter(subject_doc.values())) if k.endswith("__body_distance_mm")}
    for target, frames in doc["frames"].items():
        for frame in frames.values():
            for g in ("tshirt", "longpants"):
                assert frame[f"{g}__inside_body_share"] <= 0.01, (target, frame)
                ratio = frame[f"{g}__body_distance_mm"] / subject[f"{g}__body_distance_mm"]
                assert 0.8 <= ratio <= 1.2, (target, g, ratio)
            assert frame["longpants__outside_outer_max_mm"] <= 3.0, (target, frame)
    return doc


def test_dressing_a_population_and_reposing(undressed, tmp_path):
    seq, out, model = undressed
    if not (out / "retarget" / "self" / "retarget.json").is_file():
        assert main(["retarget", str(out), "--target", "self"]) == 0
    subject = json.loads((out / "retarget" / "self" / "retarget.json").read_text())
    assert main(["dress-population", str(out), "--n", "6", "--seed", "3"]) == 0
    root = out / "retarget" / "population_6"
    _dressed_bounds(root, subject["frames"]["self"])
    assert (root / "contact_sheet.png").stat().st_size > 1000
    # a new pose sequence: the capture's poses with the arms lowered and a knee bent
    with np.load(seq / "ground_truth" / "subject.npz") as data:
        poses = data["poses"].astype(np.float64).copy()
    names = list(model.joint_names)
    for k in range(len(poses)):
        poses[k, 3 * names.index("left_knee")] += 0.4 * (k + 1) / len(poses)
    np.savez(tmp_path / "poses.npz", global_orient=poses[:, :3], body_pose=poses[:, 3:])
    assert main(["retarget", str(out), "--target", "random:3", "--poses",
                 str(tmp_path / "poses.npz"), "--name", "reposed"]) == 0
    _dressed_bounds(out / "retarget" / "reposed", subject["frames"]["self"])
    assert main(["reshape", str(out), "--beta", "0=+2", "--frames", "0"]) == 0
    assert main(["reshape", str(out), "--beta", "999=+2"]) == 2
    assert math.isfinite(json.loads((out / "retarget" / "reshape_b0+2" / "retarget.json")
                                    .read_text())["frames"]["reshape_b0+2"]["0"][
                                        "tshirt__body_distance_mm"])


# ----- displacement maps --------------------------------------------------------------------
def test_uv_maps_hold_vertex_values_exactly_and_interpolate_linearly(tmp_path):
    from clothcap_torch.geometry.uv import bake, sample_bilinear, uv_layout, vertex_values
    from clothcap_torch.io.exr import ExrError, read_vector_map, write_vector_map

    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    layout = uv_layout(mesh.vertices, mesh.faces, 256)
    assert np.array_equal(layout.vertex[layout.faces], mesh.faces)
    values = np.random.default_rng(0).normal(scale=0.01, size=(len(mesh.vertices), 3))
    image = bake(layout, values)
    write_vector_map(tmp_path / "d.exr", image, {"garment": "ball"})
    back, attributes = read_vector_map(tmp_path / "d.exr")
    assert attributes["garment"] == "ball" and back.dtype == np.float32
    assert np.abs(vertex_values(layout, back, len(mesh.vertices)) - values).max() < 1e-8
    # inside a triangle the map is the linear interpolation of its corners
    f = 10
    a, b, c = layout.uv[layout.faces[f]]
    centroid = (a + b + c) / 3
    expected = values[mesh.faces[f]].mean(0)
    got = sample_bilinear(back, centroid[None])[0]
    assert np.abs(got - expected).max() < 0.3 * np.abs(values).max()
    with pytest.raises(ExrError, match="does not exist"):
        read_vector_map(tmp_path / "none.exr")
    (tmp_path / "bad.exr").write_bytes(b"not an exr")
    with pytest.raises(ExrError, match="cannot be read"):
        read_vector_map(tmp_path / "bad.exr")


def test_exr_displacement_maps_round_trip_to_the_garments(undressed):
    from clothcap_torch.stages.captured import read_cloth_displacements

    seq, out, model = undressed
    from clothcap_torch.stages.align.correspondences import Topology

    garments = np.load(out / "undress" / "garments.npz")
    faces = Topology.of(model, 1.0).surface_faces.numpy()
    assert trimesh.load(out / "undress" / "uv" / "tshirt.obj", process=False).visual.uv.shape[1] \
        == 2
    for k in range(4):
        frame = np.load(out / "undress" / "frames" / f"frame_{k:06d}.npz")
        rest = frame["undressed"].astype(np.float64)
        for g in ("tshirt", "longpants"):
            d = read_cloth_displacements(out, g, k)
            attached = np.einsum("nk,nkj->nj", garments[f"{g}__bary"],
                                 rest[faces[garments[f"{g}__face"]]])
            applied = attached + d                                 # Eq. 23 undone
            err = np.linalg.norm(applied - frame[f"{g}__rest"], axis=1)
            assert err.max() <= 1e-4, (k, g, err.max())            # <= 0.1 mm


def test_coincident_vertices_get_texels_of_their_own():
    """A cut template can hold two vertices at one place; xatlas gives them one UV, and the
    layout must still keep their (different) values apart."""
    from clothcap_torch.geometry.uv import bake, uv_layout, vertex_values

    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    vertices = np.concatenate([mesh.vertices, mesh.vertices[:1]])     # vertex V = vertex 0
    faces = np.array(mesh.faces)
    touching = np.flatnonzero((faces == 0).any(axis=1))
    half = faces[touching[: len(touching) // 2]]
    half[half == 0] = len(mesh.vertices)                              # half the fan uses the copy
    faces[touching[: len(touching) // 2]] = half
    layout = uv_layout(vertices, faces, 128)
    row, col = layout.texels()
    texel = row * 128 + col
    pairs = {(t, v) for t, v in zip(texel, layout.vertex)}
    assert len({t for t, _ in pairs}) == len(pairs)                   # one vertex per texel
    values = np.random.default_rng(1).normal(size=(len(vertices), 3))
    back = vertex_values(layout, bake(layout, values), len(vertices))
    assert np.abs(back - values).max() < 1e-6


def test_a_frames_cloth_is_built_once_and_its_closest_points_are_the_garments_own(open_model):
    """:meth:`FrameCloth.cloth` joins the garments into one mesh with one BVH, built on first
    use and kept for the frame's rounds; :meth:`Undresser.cloth_target` finds on it the same
    closest points as a brute-force search over each garment's triangles."""
    import trimesh

    from clothcap_torch.config import load_config
    from clothcap_torch.geometry.closest import closest_point_on_triangles
    from clothcap_torch.stages.undress import FrameCloth, Undresser

    body = open_model.v_template.detach()
    covered = np.zeros(open_model.num_vertices, bool)
    covered[::50] = True
    garments = []
    for centre in ((0.0, 0.3, 0.0), (0.0, -0.4, 0.0)):   # two shells around the body
        shell = trimesh.creation.icosphere(3, 0.45)
        garments.append((shell.vertices + np.array(centre), shell.faces))
    frame = FrameCloth(0, torch.zeros(1, 3 * open_model.num_joints), torch.zeros(1, 3),
                       garments, np.zeros((0, 3)), torch.zeros(1, open_model.num_betas))
    cloth = frame.cloth(body)
    assert frame.cloth(body) is cloth and len(cloth.vertices) == 2 * len(garments[0][0])
    target = Undresser(open_model, load_config().retarget, covered).cloth_target(body, cloth)
    mine = body[target.vertices].double()
    tri = torch.cat([torch.as_tensor(v)[torch.as_tensor(f)] for v, f in garments])  # (F, 3, 3)
    n, f = len(mine), len(tri)
    closest, _ = closest_point_on_triangles(mine.repeat_interleave(f, 0), tri.repeat(n, 1, 1))
    brute = (closest - mine.repeat_interleave(f, 0)).norm(dim=1).view(n, f).min(1).values
    found = (target.closest.double() - mine).norm(dim=1)
    assert n > 100 and torch.allclose(found, brute, atol=1e-5)
    assert frame.cloth(body) is cloth   # the same mesh and BVH for every later round
    assert FrameCloth(0, frame.pose, frame.transl, [], frame.skin, frame.betas).cloth(
        body) is None
