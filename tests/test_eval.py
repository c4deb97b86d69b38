"""Known answers for the evaluators every ground-truth test relies on (issue 19): a shifted
body gives its shift, a known tangential slide gives its drift, a ring moved by 5 mm gives
5 mm, a hand-labelled cloud gives its accuracy."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

from clothcap_torch.eval.alignment import evaluate_alignment
from clothcap_torch.eval.garments import tangential_drift_mm
from clothcap_torch.eval.segmentation import curve_distance_mm, label_scores, true_hems
from clothcap_torch.io.scans import Scan, write_scan_ply
from clothcap_torch.io.sequence import import_folder
from clothcap_torch.io.writer import write_json, write_npz


def _plane(n=11, size=1.0):
    """A flat square mesh in z = 0: vertices (n*n, 3), faces."""
    xs = np.linspace(0, size, n)
    grid = np.stack(np.meshgrid(xs, xs, indexing="ij"), -1).reshape(-1, 2)
    vertices = np.concatenate([grid, np.zeros((len(grid), 1))], 1)
    idx = np.arange(n * n).reshape(n, n)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    return vertices, faces


def test_tangential_drift_is_the_slide_along_the_surface_not_the_lift_off_it():
    vertices, faces = _plane()
    rng = np.random.default_rng(0)
    face = rng.integers(0, len(faces), 200)
    bary = rng.dirichlet(np.ones(3), 200)
    material = np.einsum("nk,nkj->nj", bary, vertices[faces[face]])
    slide, lift = np.array([0.003, 0.004, 0.0]), np.array([0.0, 0.0, 0.02])   # 5 mm, 20 mm
    assert tangential_drift_mm(material + slide + lift, face, bary, vertices, faces) == \
        pytest.approx(5.0, abs=1e-9)
    assert tangential_drift_mm(material + lift, face, bary, vertices, faces) == \
        pytest.approx(0.0, abs=1e-9)
    # the same material points on a moved surface: no drift when the cloth moves with them
    moved = vertices + [0.1, -0.2, 0.3]
    assert tangential_drift_mm(material + [0.1, -0.2, 0.3], face, bary, moved, faces) == \
        pytest.approx(0.0, abs=1e-9)


def _circle(radius, z=0.0, n=90, phase=0.0):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False) + phase
    return np.stack([radius * np.cos(t), radius * np.sin(t), np.full(n, z)], 1)


def test_a_ring_moved_by_5_mm_is_5_mm_from_its_hem():
    hem = _circle(0.15)
    assert curve_distance_mm(hem + [0, 0, 0.005], hem) == pytest.approx(5.0, abs=0.01)
    assert curve_distance_mm(_circle(0.155, phase=0.3, n=720), _circle(0.15, n=720)) == \
        pytest.approx(5.0, abs=0.01)
    assert curve_distance_mm(hem, hem) == pytest.approx(0.0, abs=1e-6)


def test_a_hidden_hem_is_measured_against_the_outer_garments_hem():
    names = ["skin", "pants", "shirt"]
    waist = _circle(0.15, z=1.0)          # the pants' waist, under the shirt
    hem = _circle(0.17, z=0.9)            # the shirt's hem, the boundary the scan shows
    rings = {("pants", "waist"): np.arange(90), ("shirt", "waist"): np.arange(90, 180)}
    vertices = {"pants": np.concatenate([waist, hem]), "shirt": np.concatenate([waist, hem])}
    near_hem = hem + [0, 0, 0.001]
    below = _circle(0.15, z=0.88)         # the pants showing below the shirt's hem
    # scan points at the shirt's hem labelled shirt; at the pants' waist also shirt (hidden)
    points = np.concatenate([near_hem, waist + [0.005, 0, 0], below])
    labels = np.concatenate([np.full(90, 2), np.full(90, 2), np.full(90, 1)])
    curves, hidden = true_hems(names, rings, vertices, points, labels)
    assert hidden[("pants", "waist")] and not hidden[("shirt", "waist")]
    assert np.array_equal(curves[("pants", "waist")], hem)
    assert np.array_equal(curves[("shirt", "waist")], hem)
    # pants that show nowhere near the shirt's hem (a shirt's cuff under a jacket's sleeve,
    # the hand next): no boundary of theirs is there to find, and none is expected
    far = points.copy()
    far[180:] = _circle(0.15, z=0.5)
    curves, hidden = true_hems(names, rings, vertices, far, labels)
    assert hidden[("pants", "waist")] and ("pants", "waist") not in curves
    # the pants' waist seen as pants: it is its own curve again
    labels[90:180] = 1
    curves, hidden = true_hems(names, rings, vertices, points, labels)
    assert not hidden[("pants", "waist")] and np.array_equal(curves[("pants", "waist")], waist)


def _tube(radius, bottom, top, n=90, rows=31):
    """An open cylinder's surface (an outer sheet), its normals outward: vertices, faces."""
    rings = [_circle(radius, z, n) for z in np.linspace(bottom, top, rows)]
    idx = np.arange(rows * n).reshape(rows, n)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                            np.stack([a, d, c], -1).reshape(-1, 3)])
    return np.concatenate(rings), faces


def test_a_hem_just_under_an_outer_garment_is_hidden_though_its_cloth_shows_next_to_it():
    """A shorts' waist 5 mm above a t-shirt's hem and under it: the scan shows the shorts
    within 1 cm of that waist (below the hem), yet the boundary it shows is the hem's."""
    names = ["skin", "shorts", "shirt"]
    shirt, shirt_faces = _tube(0.17, 0.90, 1.20)
    for waist_z, covered in ((0.905, True), (0.85, False)):
        waist = _circle(0.15, z=waist_z)
        vertices = {"shorts": waist, "shirt": shirt}
        rings = {("shorts", "waist"): np.arange(90), ("shirt", "waist"): np.arange(90)}
        shown = np.concatenate([_circle(0.15, z) for z in np.arange(waist_z - 0.06,
                                                                   min(waist_z, 0.899), 0.002)])
        points = np.concatenate([shirt, shown])
        labels = np.concatenate([np.full(len(shirt), 2), np.full(len(shown), 1)])
        _, by_scan = true_hems(names, rings, vertices, points, labels)
        assert not by_scan[("shorts", "waist")]      # its own cloth within 1 cm: "seen"
        curves, hidden = true_hems(names, rings, vertices, points, labels,
                                   {"shirt": shirt_faces})
        assert hidden[("shorts", "waist")] == covered
        assert not hidden[("shirt", "waist")]
        expected = shirt[:90] if covered else waist
        assert np.array_equal(curves[("shorts", "waist")], expected)


def test_a_hand_labelled_cloud_gives_its_accuracy_and_iou():
    truth = np.array([0, 0, 0, 1, 1, 1, 2, 2, -1, -1])      # the last two are outliers
    labels = np.array([0, 0, 1, 1, 1, -1, 2, 2, 0, 0])
    scores = label_scores(labels, truth, ["skin", "shirt", "pants"])
    assert scores["accuracy"] == pytest.approx(6 / 8)
    assert scores["iou_skin"] == pytest.approx(2 / 3)       # {0, 1} of {0, 1, 2}
    assert scores["iou_shirt"] == pytest.approx(2 / 4)      # {3, 4} of {2, 3, 4, 5}
    assert scores["iou_pants"] == pytest.approx(1.0)
    assert scores["mean_iou"] == pytest.approx((2 / 3 + 0.5 + 1.0) / 3)


def test_a_shifted_body_gives_its_shift(tmp_path, open_model):
    """A one-frame "sequence" of points on the rest-pose body, its ground truth, and a fit
    whose body is the truth moved 5 mm and whose free-form mesh is the true surface: MPJPE
    and body v2v 5 mm, scan-to-alignment 0 mm."""
    model = open_model
    P = model.num_joints * 3
    zeros = torch.zeros(1, model.num_betas), torch.zeros(1, P), torch.zeros(1, 3)
    with torch.no_grad():
        rest = model(*zeros).vertices[0].numpy().astype(np.float64)
    from clothcap_torch.geometry.topology import surface_face_mask

    data = model.data    # (scans see the outer surface: not the mouth and eye sockets)
    surface = data.faces[surface_face_mask(data.faces, data.interior_mask)]
    mesh = trimesh.Trimesh(rest, surface, process=False)
    points, _ = trimesh.sample.sample_surface(mesh, 20000, seed=0)
    seq = tmp_path / "seq"
    (seq / "scans").mkdir(parents=True)
    write_scan_ply(seq / "scans" / "frame_000000.ply", Scan(points=points.astype(np.float32)))
    import_folder(seq, units="m")
    truth = tmp_path / "truth"
    write_npz(truth / "subject.npz", betas=np.zeros(model.num_betas, np.float32))
    write_npz(truth / "frames" / "frame_000000.npz", pose=np.zeros(P, np.float32),
              transl=np.zeros(3, np.float32), body_vertices=rest.astype(np.float32),
              outlier=np.zeros(len(points), bool))
    out = tmp_path / "out"
    write_npz(out / "alignment" / "frames" / "frame_000000.npz",
              betas=np.zeros(model.num_betas, np.float32), pose=np.zeros(P, np.float32),
              transl=np.array([0.003, 0.004, 0.0], np.float32),
              vertices=rest.astype(np.float32))
    write_json(out / "alignment" / "run.json",
               {"input": {"manifest": str(seq / "sequence.json")},
                "frames": [{"frame_id": 0, "status": "done"}]})
    result = evaluate_alignment(out, truth, model)
    frame = result["frames"][0]
    assert frame["mpjpe_mm"] == pytest.approx(5.0, abs=1e-3)
    assert frame["body_v2v_mean_mm"] == pytest.approx(5.0, abs=1e-3)
    assert frame["scan_to_alignment_mean_mm"] == pytest.approx(0.0, abs=1e-3)
    assert frame["scan_to_alignment_p95_mm"] == pytest.approx(0.0, abs=1e-3)
    assert result["summary"]["mpjpe_mm"]["max"] == pytest.approx(5.0, abs=1e-3)
    assert json.loads((out / "alignment" / "run.json").read_text())["frames"][0]["status"] \
        == "done"


def _one_part_run(tmp_path, model, frames):
    """A sequence of scan points on the centre of a flat 1 m "garment" and, for each of
    ``frames`` (the tracked garment's vertices per frame), a multi-cloth output of one part
    ``tshirt`` whose template is that plane in the rest pose (skinned to the root, so the posed
    template is the plane itself at the zero pose); the truth's garment stays where it is."""
    vertices, faces = _plane(21)
    rng = np.random.default_rng(1)
    points = np.concatenate([rng.uniform(0.1, 0.9, (4000, 2)), np.zeros((4000, 1))], 1)
    labels = np.ones(len(points), np.int64)
    seq = tmp_path / "seq"
    (seq / "scans").mkdir(parents=True)
    for k in range(len(frames)):
        write_scan_ply(seq / "scans" / f"frame_{k:06d}.ply", Scan(points=points.astype(
            np.float32)))
    import_folder(seq, units="m")
    hem = np.flatnonzero(np.isclose(vertices[:, 1], 0.5))     # a row across the middle
    P = model.num_joints * 3
    with torch.no_grad():
        body = model(torch.zeros(1, model.num_betas), torch.zeros(1, P),
                     torch.zeros(1, 3)).vertices[0].numpy().astype(np.float64)
    body = body + [5.0, 0.0, 0.0]     # far from the garment: nothing inside it
    truth = tmp_path / "truth"
    write_npz(truth / "subject.npz", garment_tshirt_faces=faces.astype(np.int32),
              garment_tshirt_sheet=np.zeros(len(faces), np.int8),
              garment_tshirt_ring_hem=hem.astype(np.int32))
    out = tmp_path / "out"
    weights = np.zeros((len(vertices), model.num_joints), np.float32)
    weights[:, 0] = 1.0
    write_npz(out / "garments" / "template.npz", part_names=np.array(["tshirt"]),
              part_labels=np.array([1]), tshirt__faces=faces.astype(np.int32),
              tshirt__rest=vertices.astype(np.float32), tshirt__weights=weights,
              tshirt__source=np.full(len(vertices), -1, np.int32),
              tshirt__ring__hem=hem.astype(np.int32),
              betas=np.zeros(model.num_betas, np.float32))
    single = np.concatenate([rng.uniform(0.2, 0.8, (model.num_vertices, 2)),
                             np.zeros((model.num_vertices, 1))], 1)
    write_npz(out / "segmentation" / "frames" / "frame_000000.npz",
              vertex_labels=np.ones(model.num_vertices, np.int16))
    for k, tracked in enumerate(frames):
        write_npz(truth / "frames" / f"frame_{k:06d}.npz", labels=labels,
                  garment_tshirt=vertices.astype(np.float32), body_vertices=body)
        write_npz(out / "garments" / "frames" / f"frame_{k:06d}.npz",
                  tshirt__vertices=tracked.astype(np.float32), pose=np.zeros(P, np.float32),
                  transl=np.zeros(3, np.float32))
        write_npz(out / "alignment" / "frames" / f"frame_{k:06d}.npz",
                  vertices=(single + [0.0, 0.002 * k, 0.0]).astype(np.float32))
    write_json(out / "garments" / "run.json",
               {"input": {"manifest": str(seq / "sequence.json")},
                "label_set": {"names": ["skin", "tshirt"]},
                "frames": [{"frame_id": k, "status": "done", "metrics": {}}
                           for k in range(len(frames))]})
    return out, truth, vertices, faces


def test_a_garment_slid_5_mm_and_lifted_2_mm_gives_those_numbers(tmp_path, open_model):
    """Frame 0 tracked exactly; frame 1 slid 5 mm along the garment (and the single mesh 2 mm)
    and lifted 2 mm off it; frame 2 mirrored, every triangle flipped: the evaluator reports
    drift 5 mm (single mesh 2 mm), scan-to-mesh 2 mm, the hem sqrt(5^2 + 2^2) mm off, no
    penetration, and the flips counted from the meshes (the run records none)."""
    from clothcap_torch.eval.garments import evaluate_garments

    vertices, faces = _plane(21)
    moved = vertices + [0.0, 0.005, 0.002]
    mirrored = vertices * [-1.0, 1.0, 1.0] + [1.0, 0.0, 0.0]
    out, truth, _, _ = _one_part_run(tmp_path, open_model, [vertices, moved, mirrored])
    result = evaluate_garments(out, truth, open_model)
    first, slid, flipped = result["frames"]
    assert first["drift_mm_tshirt"] == pytest.approx(0.0, abs=1e-3)
    assert first["scan_to_mesh_mm_tshirt"] == pytest.approx(0.0, abs=1e-3)
    assert first["flipped_faces_tshirt"] == 0
    assert slid["drift_mm_tshirt"] == pytest.approx(5.0, abs=1e-3)
    assert slid["single_mesh_drift_mm_tshirt"] == pytest.approx(2.0, abs=1e-3)
    assert slid["scan_to_mesh_mm_tshirt"] == pytest.approx(2.0, abs=1e-3)
    assert slid["ring_error_mm_tshirt__hem"] == pytest.approx(np.hypot(5.0, 2.0), abs=0.01)
    assert slid["ring_hidden_tshirt__hem"] is False
    assert slid["penetration_ok_tshirt"] == 1.0
    assert slid["flipped_faces_tshirt"] == 0
    assert flipped["flipped_faces_tshirt"] == len(faces)
    assert result["summary"]["drift_mm_tshirt"]["max"] >= 5.0 - 1e-3


def test_an_undressed_shape_5_mm_off_gives_5_mm(tmp_path, open_model):
    """The truth is the model's rest body; the MCS and the single-mesh body are that body, the
    undressed shape is it moved by 5 mm: the MCS and single-mesh errors are 0, the undressed
    vertex-to-vertex error 5 mm on covered and skin vertices, its surface error at most 5."""
    from clothcap_torch.eval.undress import evaluate_undress

    model = open_model
    P = model.num_joints * 3
    with torch.no_grad():
        rest = model(torch.zeros(1, model.num_betas), torch.zeros(1, P),
                     torch.zeros(1, 3)).vertices[0].numpy().astype(np.float64)
    covered = np.arange(0, model.num_vertices, 2)
    truth = tmp_path / "truth"
    write_npz(truth / "subject.npz", rest_vertices=rest.astype(np.float32),
              garment_tshirt_embedding=np.stack([covered, covered]).astype(np.int64))
    write_json(truth / "gt.json", {"label_names": ["skin", "tshirt"]})
    write_npz(truth / "frames" / "frame_000000.npz", body_vertices=rest.astype(np.float32),
              clean_points=rest[1::2].astype(np.float32),
              labels=np.zeros(len(rest[1::2]), np.int64),
              outlier=np.zeros(len(rest[1::2]), bool))
    out = tmp_path / "out"
    zeros = {"pose": np.zeros(P, np.float32), "transl": np.zeros(3, np.float32)}
    write_npz(out / "undress" / "mcs.npz", vertices=rest.astype(np.float32),
              betas=np.zeros(model.num_betas, np.float32), source=np.array("scan"))
    write_npz(out / "undress" / "frames" / "frame_000000.npz",
              undressed=(rest + [0.003, 0.004, 0.0]).astype(np.float32), **zeros)
    write_npz(out / "alignment" / "frames" / "frame_000000.npz",
              betas=np.zeros(model.num_betas, np.float32), **zeros)
    write_json(out / "undress" / "run.json", {"frames": [{"frame_id": 0, "status": "done"}]})
    summary = evaluate_undress(out, truth, model)["summary"]
    for region in ("covered", "skin"):
        assert summary[f"mcs_rest_{region}_v2v_mm"] == pytest.approx(0.0, abs=1e-3)
        assert summary[f"single_mesh_rest_{region}_v2v_mm"] == pytest.approx(0.0, abs=1e-3)
        assert summary[f"single_mesh_model_{region}_v2v_mm"]["max"] == pytest.approx(
            0.0, abs=1e-3)
        assert summary[f"undressed_{region}_v2v_mm"]["max"] == pytest.approx(5.0, abs=1e-3)
        assert 0.5 < summary[f"undressed_{region}_mm"]["max"] <= 5.0 + 1e-3
    assert summary["visible_skin_vertices"]["max"] > 0
