"""The synthetic generator's ground truth is self-consistent and its output is valid input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from clothcap_torch.body import load_body_model
from clothcap_torch.config import SynthConfig, load_config
from clothcap_torch.geometry.closest import MeshIndex
from clothcap_torch.io.sequence import load_sequence, validate_sequence
from clothcap_torch.synth import synthesize

SIGMA = 0.002


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "seq"
    settings = SynthConfig(garments="tshirt_longpants", frames=2, points=20_000, seed=3)
    summary = synthesize(out, settings)
    return out, summary


def _frame(out, k):
    with np.load(out / "ground_truth" / "frames" / f"frame_{k:06d}.npz") as data:
        return {key: data[key] for key in data.files}


def _subject(out):
    with np.load(out / "ground_truth" / "subject.npz") as data:
        return {key: data[key] for key in data.files}


def test_output_is_a_valid_scan_folder(synthetic):
    out, summary = synthetic
    assert summary["written"] == [0, 1]
    assert validate_sequence(out) == []
    seq = load_sequence(out)
    assert seq.units == "mm" and seq.garments == "tshirt_longpants"
    assert seq.label_names == ("skin", "longpants", "tshirt")
    scan = seq.read_frame(0)
    assert scan.num_points == 20_000 and scan.colors is not None


def _surfaces(out, k):
    """GT surfaces of frame k per label: (vertices, faces)."""
    gt, subj = _frame(out, k), _subject(out)
    model = load_body_model("open")
    faces = model.data.faces[~model.data.interior_mask[model.data.faces].all(1)]
    surfaces = {0: (gt["body_vertices"], faces)}
    for label, name in ((1, "longpants"), (2, "tshirt")):
        surfaces[label] = (gt[f"garment_{name}"], subj[f"garment_{name}_faces"])
    return surfaces


def test_every_point_lies_within_noise_of_its_labelled_surface(synthetic):
    out, _ = synthetic
    seq = load_sequence(out)
    for k in range(2):
        gt = _frame(out, k)
        points = seq.read_frame(k).points.astype(np.float64)
        labels = gt["labels"]
        assert (labels[gt["outlier"]] == -1).all() and (labels[~gt["outlier"]] >= 0).all()
        assert 0.0005 < gt["outlier"].mean() < 0.002
        for label, (verts, faces) in _surfaces(out, k).items():
            mask = labels == label
            assert mask.sum() > 1000, f"label {label} nearly invisible"
            index = MeshIndex(verts, faces)
            tri = torch.as_tensor(verts.astype(np.float64))[torch.as_tensor(faces)]
            from clothcap_torch.geometry.closest import closest_point_on_triangles

            for pts, limit in ((gt["clean_points"][mask].astype(np.float64), 1e-5),
                               (points[mask], None)):
                ids = index.nearest_faces(pts)
                closest, _ = closest_point_on_triangles(torch.as_tensor(pts), tri[ids])
                dist = np.linalg.norm(closest.numpy() - pts, axis=1)
                if limit is not None:
                    assert np.quantile(dist, 0.999) < limit
                else:  # depth noise sigma = 2 mm along the view ray
                    assert np.quantile(dist, 0.999) < 4.5 * SIGMA
                    assert 0.3 * SIGMA < np.median(dist) < 1.0 * SIGMA


def test_labelled_points_are_visible_from_a_camera(synthetic):
    """An independent check of the scanner's visibility: a line of sight (exact ray casting
    against every surface) from some camera to each labelled point."""
    import fcpw

    out, _ = synthetic
    gt = _frame(out, 0)
    verts, faces, offset = [], [], 0
    for v, f in _surfaces(out, 0).values():
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    scene = fcpw.scene_3D()
    scene.set_object_count(1)
    scene.set_object_vertices(np.asfortranarray(np.concatenate(verts), dtype=np.float32), 0)
    scene.set_object_triangles(np.asfortranarray(np.concatenate(faces), dtype=np.int32), 0)
    scene.build(fcpw.aggregate_type.bvh_surface_area, True)
    rng = np.random.default_rng(0)
    pick = rng.choice(np.flatnonzero(~gt["outlier"]), size=2000, replace=False)
    pts = gt["clean_points"][pick].astype(np.float64)
    seen = np.zeros(len(pts), bool)
    for cam in gt["cameras"]:
        direction = cam - pts
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        # fcpw 1.2's numpy overload of has_line_of_sight answers 0 for every segment; the
        # list overload is correct
        start, end, result = fcpw.float_3D_list(), fcpw.float_3D_list(), fcpw.uint32_list()
        for p in (pts + 0.004 * direction).astype(np.float32):
            start.append(p)
        for _ in range(len(pts)):
            end.append(cam.astype(np.float32))
        scene.has_line_of_sight(start, end, result)
        seen |= np.array(list(result), dtype=bool)
    print(f"labelled points with a line of sight: {seen.mean():.4f}")
    assert seen.mean() > 0.97, f"only {seen.mean():.3f} of the labelled points are visible"


def test_first_frame_is_the_open_model_a_pose(synthetic):
    out, _ = synthetic
    gt = _frame(out, 0)
    mean = load_body_model("open").pose_prior().mean.reshape(24, 3)
    pose = gt["pose"].reshape(24, 3)
    assert np.abs(pose[1:] - mean[1:]).max() < 1e-6
    yaw = json.loads((out / "ground_truth" / "gt.json").read_text())["facing_yaw_rad"]
    from scipy.spatial.transform import Rotation

    expected = Rotation.from_rotvec([0, yaw, 0]).as_rotvec()
    assert np.abs((Rotation.from_rotvec(pose[0]).inv()
                   * Rotation.from_rotvec(expected)).magnitude()) < 1e-6


def test_body_detail_is_outside_the_shape_space_and_garments_keep_topology(synthetic):
    out, _ = synthetic
    subj = _subject(out)
    model = load_body_model("open", dtype=torch.float64)
    dirs = model.data.shapedirs.reshape(-1, model.num_betas)
    detail = subj["detail"].reshape(-1).astype(np.float64)
    rms = np.sqrt((subj["detail"] ** 2).sum(1).mean())
    assert 0.001 < rms < 0.02
    coef = np.linalg.lstsq(dirs, detail, rcond=None)[0]
    assert np.linalg.norm(dirs @ coef) < 1e-3 * np.linalg.norm(detail)
    f0, f1 = _frame(out, 0), _frame(out, 1)
    for name, rings in (("tshirt", ("neck", "waist", "sleeve_l", "sleeve_r")),
                        ("longpants", ("waist", "ankle_l", "ankle_r"))):
        assert f0[f"garment_{name}"].shape == f1[f"garment_{name}"].shape
        for ring in rings:
            assert len(subj[f"garment_{name}_ring_{ring}"]) >= 8


def test_seeds_differ_and_reruns_resume(synthetic, tmp_path):
    out, _ = synthetic
    other = tmp_path / "other"
    synthesize(other, SynthConfig(frames=1, points=5000, seed=4))
    a, b = _subject(out), _subject(other)
    assert np.abs(a["betas"] - b["betas"]).max() > 0.1
    ga = json.loads((out / "ground_truth" / "gt.json").read_text())["garments"]
    gb = json.loads((other / "ground_truth" / "gt.json").read_text())["garments"]
    assert ga[1]["hem_ease_m"] != gb[1]["hem_ease_m"]
    again = synthesize(other, SynthConfig(frames=1, points=5000, seed=4))
    assert again["written"] == []


@pytest.mark.parametrize("config", ["tshirt_longpants", "tshirt_shorts", "jersey_shortpants",
                                    "longsleeve_longpants_shoes", "outer_longsleeve_longpants",
                                    "hair_longsleeve_longpants_shoes", "hair_dress_shoes"])
def test_every_configuration_dresses_several_subjects(config):
    """Each configuration yields closed, layered garments with their named rings for several
    random subjects (the geometry alone, no scanning): shoes in one piece per foot, long sleeves
    to the wrists, a dress in one closed piece whose skirt hangs from the hips on the root
    joint, and every garment outside the ones beneath it where they overlap."""
    import scipy.sparse as sp

    from clothcap_torch.config import load_garment_config
    from clothcap_torch.synth.garments import GARMENT_RINGS, garment_offsets
    from clothcap_torch.synth.generator import make_subject

    model = load_body_model("open", dtype=torch.float64)
    garments = load_garment_config(config)
    for seed in range(3):
        subject = make_subject(model, garments, SynthConfig(garments=config),
                               np.random.default_rng(seed))
        rest = subject.rest
        for g, entry in zip(subject.garments, garments.garments):
            assert sorted(g.rings) == sorted(GARMENT_RINGS[g.params.type])
            assert g.num_vertices > (500 if g.params.type == "shoes" else 1000)
            n, f = g.num_vertices, g.faces
            pieces = sp.csgraph.connected_components(sp.coo_matrix(
                (np.ones(f.size), (f.reshape(-1), np.roll(f, 1, 1).reshape(-1))), (n, n)))[0]
            assert pieces == entry.pieces
            if g.params.type == "longsleeve":
                for side in ("left", "right"):
                    cuff = g.embedding[g.rings[f"sleeve_{side[0]}"]] @ rest.vertices
                    wrist = rest.joint(f"{side}_wrist")
                    assert np.linalg.norm(cuff.mean(0) - wrist) < 0.06
            if g.params.type == "dress":
                _check_dress(g, rest)
        offsets = garment_offsets(subject.garments, rest, 0.5, 1.0)
        layered = 0
        for i, inner in enumerate(subject.garments):
            for j in range(i + 1, len(subject.garments)):
                overlap = (inner.region() < 0) & (subject.garments[j].region() < 0)
                gap = offsets[j][overlap] - offsets[i][overlap]
                assert gap.size == 0 or gap.min() >= inner.params.thickness + 0.003 - 1e-9
                layered += gap.size > 0
        assert layered   # e.g. a shirt over the waistband


def _check_dress(dress, rest):
    """Outer sheet, inner sheet and rims make one closed, consistently wound surface; the hem
    hangs below the legs' parting, on the root joint alone, and the neckline follows the body."""
    import trimesh

    faces, _ = dress.surface_faces()
    surface = trimesh.Trimesh(np.concatenate([dress.template] * 2), faces, process=False)
    assert surface.is_watertight and surface.is_winding_consistent
    assert surface.euler_number == 2 - 2 * (len(dress.rings) - 1)   # a sphere with 4 holes, twice
    hem = dress.rings["hem"]
    assert dress.template[hem, 1].max() < rest.joint("pelvis")[1] - 0.2
    assert np.allclose(dress.weights[hem, 0], 1.0)
    neck = dress.rings["neck"]
    assert dress.weights[neck, 0].max() < 0.5 and (dress.ease > 0).all()


def test_a_garment_left_out_is_made_but_not_worn(tmp_path):
    """``leave_out``: the same subject and motion, the hair made (its ground truth written) but
    not scanned, so the take is the one with hair less the hair."""
    runs = {}
    for name, leave in (("with", ()), ("without", ("hair",))):
        synthesize(tmp_path / name, SynthConfig(garments="hair_longsleeve_longpants_shoes",
                                                frames=1, points=8000, seed=2, leave_out=leave))
        runs[name] = _frame(tmp_path / name, 0)
    hair = 4
    assert (runs["with"]["labels"] == hair).sum() > 300 and (runs["without"]["labels"] == hair
                                                             ).sum() == 0
    assert np.array_equal(runs["with"]["body_vertices"], runs["without"]["body_vertices"])
    assert np.array_equal(runs["with"]["garment_upper"], runs["without"]["garment_upper"])
    from clothcap_torch.errors import ConfigError
    with pytest.raises(ConfigError, match="leave_out"):
        synthesize(tmp_path / "bad", SynthConfig(garments="tshirt_longpants", frames=1,
                                                 points=3000, leave_out=("hair",)))


def _hand_steps(model, poses, drift):
    from clothcap_torch.synth.motion import hand_speed

    with torch.no_grad():
        out = model(torch.zeros(len(poses), model.num_betas, dtype=torch.float64),
                    torch.as_tensor(poses), torch.as_tensor(drift))
    return hand_speed(out.joints.numpy(), model.joint_names)


@pytest.mark.parametrize("motion", ["capture", "arm_raise", "jumping_jack", "walk_turn",
                                    "squat", "arms_cross"])
def test_every_motion_moves_and_speed_scales_it(motion):
    from clothcap_torch.synth.motion import capture_motion

    model = load_body_model("open", dtype=torch.float64)
    mean = model.pose_prior().mean
    slow = capture_motion(model.joint_names, mean, 60, 60.0, np.random.default_rng(1), motion)
    fast = capture_motion(model.joint_names, mean, 30, 60.0, np.random.default_rng(1), motion,
                          speed=2.0)
    assert np.isfinite(slow[0]).all() and slow[0].shape == (60, 72)
    # frame k at speed 2 is frame 2k at speed 1: the same poses, half as many frames apart
    assert np.abs(fast[0] - slow[0][::2]).max() < 1e-9
    steps = _hand_steps(model, slow[0], slow[1])
    assert steps.max() > 0.005, f"{motion}: the hands hardly move ({steps.max():.4f} m)"
    assert steps.max() < 0.05, f"{motion}: natural speed is ordinary ({steps.max():.3f} m)"


def test_the_demo_sequence_moves():
    """The demo's default take (configs/default.yaml ``demo``) shows the motion: the arms rise
    from the A-pose over its frames (at 60 fps and natural speed, 10 frames did not move)."""
    from clothcap_torch.config import load_garment_config
    from clothcap_torch.synth.generator import Generator

    demo = load_config().demo
    take = Generator(load_garment_config(demo.garments), SynthConfig(
        garments=demo.garments, frames=demo.frames, points=1000, seed=demo.seed, fps=demo.fps,
        speed=demo.speed))
    model = take.model
    with torch.no_grad():
        joints = model(torch.zeros(len(take.poses), model.num_betas, dtype=torch.float64),
                       torch.as_tensor(take.poses), torch.as_tensor(take.transl)).joints.numpy()
    wrists = [model.joint_names.index(n) for n in ("left_wrist", "right_wrist")]
    moved = np.linalg.norm(joints[-1, wrists] - joints[0, wrists], axis=-1)
    assert moved.min() > 0.2, f"the demo's wrists move {moved} m over its frames"
    steps = _hand_steps(model, take.poses, take.transl)
    assert steps.max() < 0.1, f"the demo's hands move {steps.max():.3f} m a frame"


def test_a_take_can_start_mid_motion_in_another_first_pose(tmp_path):
    from clothcap_torch.errors import ConfigError
    from clothcap_torch.synth.generator import check_names

    model = load_body_model("open")
    settings = SynthConfig(garments="tshirt_shorts", frames=1, points=5000, seed=4,
                           motion="arm_raise", start=0.6, first_pose="t_pose", fps=30.0)
    synthesize(tmp_path / "seq", settings)
    pose = _frame(tmp_path / "seq", 0)["pose"].reshape(24, 3)
    mean = model.pose_prior().mean.reshape(24, 3)
    shoulder = model.joint_names.index("left_shoulder")
    assert np.abs(pose[shoulder] - mean[shoulder]).max() > 0.5   # not the A-pose
    assert json.loads((tmp_path / "seq" / "sequence.json").read_text())["fps"] == 30.0
    for bad in ({"motion": "moonwalk"}, {"first_pose": "handstand"}, {"speed": 0.0},
                {"start": -1.0}):
        with pytest.raises(ConfigError):
            settings = SynthConfig(**bad)
            settings.validate()          # ranges
            check_names(settings)        # the generator's names


def _share(out, parts: list[str], label: int) -> float:
    """Of the true points of frame 0 on the body parts ``parts`` (by their nearest body
    vertex), the share labelled ``label``."""
    from pykdtree.kdtree import KDTree

    from clothcap_torch.body.parts import PART_INDEX

    gt = _frame(out, 0)
    _, nearest = KDTree(gt["body_vertices"].astype(np.float64)).query(
        gt["clean_points"].astype(np.float64))
    on = np.isin(load_body_model("open").data.part_labels[nearest],
                 [PART_INDEX[p] for p in parts]) & (gt["labels"] >= 0)
    return float((gt["labels"][on] == label).mean())


# labels of tshirt_shorts: 0 skin, 1 shorts, 2 tshirt
@pytest.mark.parametrize("cut, parts, label, before, after", [
    ("cap_sleeves", ["upper_arm_l", "upper_arm_r"], 2, (0.55, 1.0), (0.0, 0.45)),
    ("three_quarter_sleeves", ["forearm_l", "forearm_r"], 2, (0.0, 0.05), (0.3, 1.0)),
    ("crop_top", ["torso"], 0, (0.0, 0.1), (0.2, 1.0)),
    ("long_shorts", ["calf_l", "calf_r"], 1, (0.0, 0.05), (0.1, 1.0)),
])
def test_a_cut_moves_the_garment_edge_the_configuration_assumes(cut, parts, label, before,
                                                                 after, tmp_path):
    """The hard cases of segmentation: the same subject (seed) in the default cut and in
    ``cut``; the share of the parts' points in the garment (or skin) moves as the cut says."""
    shares = []
    for name, cuts in (("plain", ()), ("cut", (cut,))):
        synthesize(tmp_path / name, SynthConfig(garments="tshirt_shorts", frames=1,
                                                points=6000, seed=4, cuts=cuts))
        shares.append(_share(tmp_path / name, parts, label))
    assert before[0] <= shares[0] <= before[1] and after[0] <= shares[1] <= after[1], shares


def test_skin_like_and_chosen_colours_skin_tones_and_leggings(tmp_path):
    from clothcap_torch.errors import ConfigError
    from clothcap_torch.synth.generator import GARMENT_COLOURS, SKIN_TONES, check_names

    settings = SynthConfig(garments="tshirt_longpants", frames=1, points=3000, seed=5,
                           skin_like_garment="tshirt", skin_tone=5, cuts=("leggings",),
                           garment_colours=("longpants=black",))
    synthesize(tmp_path / "seq", settings)
    info = json.loads((tmp_path / "seq" / "ground_truth" / "gt.json").read_text())
    skin = np.array(info["skin_tone"])
    assert np.all((skin >= 0.95 * SKIN_TONES[5] - 1e-6) & (skin <= 1.05 * SKIN_TONES[5] + 1e-6))
    looks = {g["name"]: g for g in info["garments"]}
    tshirt, pants = looks["tshirt"]["look"], looks["longpants"]["look"]
    assert tshirt["pattern"] == "solid" and np.abs(np.array(tshirt["base"]) - skin).max() <= 0.02
    assert pants["pattern"] == "solid" and pants["base"] == list(GARMENT_COLOURS["black"])
    assert max(looks["longpants"]["hem_ease_m"]["ankle_l"],
               looks["longpants"]["hem_ease_m"]["ankle_r"]) <= 0.003   # long pants: >= 0.015
    for bad in ({"cuts": ("bell_bottoms",)}, {"skin_tone": 6},
                {"garment_colours": ("tshirt=mauve",)}, {"garment_colours": ("black",)},
                {"garment_patterns": ("tshirt=tartan",)}, {"lighting": "studio"}):
        with pytest.raises(ConfigError):
            check_names(SynthConfig(**bad))
    for bad in ({"cuts": ("long_shorts",)}, {"garment_colours": ("skirt=red",)},
                {"garment_patterns": ("skirt=waves",)}):
        with pytest.raises(ConfigError, match="synth"):     # not a garment of the configuration
            synthesize(tmp_path / "bad", SynthConfig(garments="tshirt_longpants", frames=1,
                                                     points=3000, **bad))
