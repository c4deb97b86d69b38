#!/usr/bin/env python
"""Benchmarks of clothcap_torch's hot paths; prints a table and saves JSON.

Each row is the median over repeats of one operation; every ratio is against a baseline measured
in the same run (absolute times on shared machines are noisy).

Rows so far:
  * first, the first torch optimizer of the process: it imports ``torch._dynamo`` (about 2 s,
    once a process), so the rows after it time their stages without that;
  * forward (betas, pose, transl -> vertices) of the open model, B = 1 and B = 16, float32,
    with denormal flushing (the default) and without it (the baseline the flag fixes);
  * forward + backward (gradients w.r.t. all parameters, as in an LBFGS step);
  * unposing (Eq. 8) of a posed free-form mesh;
  * the data term E_g (Eq. 4) forward + backward on the body mesh, 20k and 50k points
    (``--only data_term``): the corresponding points by the sparse barycentric matrix
    (``LinearMap.barycentric``) against the gather and scatter-add it replaced, and its build; and
    axis-angle rotations plus forward kinematics against the per-joint chain it replaced;
  * reading a sequence of 150k-point binary PLY scans through the frame loader, without and
    with worker prefetch, alone and next to ~0.1 s of CPU work per frame (the optimiser's
    place); ratios against the single-process loader in the same run;
  * the synthetic generator, seconds per 150k-point frame;
  * single-mesh alignment: stage 1 (the A-pose frame) and stage 2 (tracking, per frame) on
    synthetic sequences of 50k, 150k and 500k points, with the time split into BVH
    correspondence queries, energy + gradient evaluations and the rest, and the ratio of the
    total to its floor (correspondence updates x one query);
  * robust pose: stage 1 from a non-A-pose first frame, and tracking per frame of an arm-raise
    motion at 1x and 4x speed (150k points), each against its floor, and 1x also with the
    previous release's tracker settings (its slow-motion cost baseline);
  * garment segmentation (paper 5.2) at 150k points, with distinct colours and with a
    skin-coloured t-shirt (the geometric evidence measured every frame): the first frame
    (inner body, k-means voting, GMM fits, refits) and later frames (GMM update, offsets,
    MRF), with the parts of a later frame timed alone and the ratio of a later frame to its
    floor (the nearest-vertex query and the colour posterior of every point, which any
    per-point labelling needs);
  * multi-cloth alignment (paper 5.3) at 150k points: the template frame (stage 1) and tracking
    per later frame, split like the single-mesh rows, ratio against the same floor;
  * undressing (paper 5.4) per frame, and retargeting a 100-frame new pose sequence to a new
    body, seconds per dressed frame (writes included) against posing the body and garments
    alone (Eq. 24-25), with the 100-frame total (the 20 s target);
  * ``clothcap run`` end to end (``--only run``): each stage per later frame and the first,
    from the stage manifests (split into optimisation, correspondence queries, reading,
    writing and the rest), and the run's time outside the frames;
  * a sequence split across array tasks (``--only chunks``, not in the default set: 120
    frames twice): 4 chunks stitched against the whole sequence in one task, the seams'
    disagreement and drift, one topology, the accuracy of both;
  * scaling (``--only scaling``): ``clothcap run`` in a process of its own on 3 frames of 50k,
    150k and 500k points, seconds per later frame against the smallest run's (beside the
    ratio of the point counts) and the run's peak memory (the process's maximum RSS).

Usage: python scripts/benchmark.py [--repeats 20] [--threads 1] [--json benchmark_results.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from clothcap_torch import __version__
from clothcap_torch.body import load_body_model
from clothcap_torch.config import RuntimeConfig
from clothcap_torch.io.layout import stage_manifest
from clothcap_torch.timing import CATEGORIES


def _median_seconds(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def body_model_rows(repeats: int) -> list[dict]:
    model = load_body_model("open")
    rows = []
    for batch in (1, 16):
        gen = torch.Generator().manual_seed(0)
        betas = torch.randn(batch, model.num_betas, generator=gen)
        pose = 0.3 * torch.randn(batch, 72, generator=gen)
        transl = torch.zeros(batch, 3)

        def forward():
            with torch.no_grad():
                model(betas, pose, transl)

        def forward_backward():
            params = [t.clone().requires_grad_() for t in (betas, pose, transl)]
            model(*params).vertices.square().sum().backward()

        def unpose():
            with torch.no_grad():
                posed = model(betas, pose, transl).vertices
                model.unpose(posed, betas, pose, transl)

        # the baseline of the denormal rows: flushing off
        torch.set_flush_denormal(False)
        no_flush = _median_seconds(forward_backward, repeats)
        torch.set_flush_denormal(True)
        fwd = _median_seconds(forward, repeats)
        fb = _median_seconds(forward_backward, repeats)
        unp = _median_seconds(unpose, repeats)
        rows += [
            {"case": f"forward B={batch}", "seconds": fwd, "baseline": "forward+backward",
             "ratio": fwd / fb},
            {"case": f"forward+backward B={batch}", "seconds": fb,
             "baseline": "same, denormals not flushed", "ratio": fb / no_flush},
            {"case": f"forward+backward B={batch}, denormals not flushed", "seconds": no_flush,
             "baseline": "-", "ratio": 1.0},
            {"case": f"pose + unpose (Eq. 8) B={batch}", "seconds": unp, "baseline": "forward",
             "ratio": unp / fwd},
        ]
    return rows


def data_term_rows(repeats: int, point_counts: tuple[int, ...] = (20_000, 50_000)) -> list[dict]:
    """E_g (Eq. 4) forward + backward on the body mesh, the term every stage evaluates: the
    corresponding points by :meth:`LinearMap.barycentric` (sparse W, W^T) against the gather
    ``sum_k b_k v[f_k]`` and its scatter-add backward (the baseline, the code before)."""
    from clothcap_torch.energies.terms import geman_mcclure
    from clothcap_torch.geometry.linear_maps import LinearMap

    model = load_body_model("open")
    verts = model.v_template.detach()
    faces = torch.as_tensor(model.data.faces)
    rows = []
    for n in point_counts:
        gen = torch.Generator().manual_seed(0)
        face_ids = torch.randint(0, len(faces), (n,), generator=gen)
        bary = torch.rand(n, 3, generator=gen)
        bary = bary / bary.sum(1, keepdim=True)
        points = (bary[..., None] * verts[faces[face_ids]]).sum(1) + 0.005 * torch.randn(
            n, 3, generator=gen)
        surface = LinearMap.barycentric(faces, face_ids, bary, len(verts))

        def sparse():
            v = verts.clone().requires_grad_(True)
            geman_mcclure(((points - surface(v)) ** 2).sum(-1), 0.01).mean().backward()

        def gather():
            v = verts.clone().requires_grad_(True)
            tri = v[faces[face_ids]]
            geman_mcclure(((points - (bary[..., None] * tri).sum(1)) ** 2).sum(-1),
                          0.01).mean().backward()

        ours, before = _median_seconds(sparse, repeats), _median_seconds(gather, repeats)
        build = _median_seconds(lambda: LinearMap.barycentric(faces, face_ids, bary, len(verts)),
                                repeats)
        rows += [{"case": f"data term E_g fwd+bwd, {n} pts", "seconds": ours,
                  "baseline": "gather + scatter-add", "ratio": ours / before},
                 {"case": f"data term E_g fwd+bwd by gather, {n} pts", "seconds": before,
                  "baseline": "-", "ratio": 1.0},
                 {"case": f"barycentric map build (once a round), {n} pts", "seconds": build,
                  "baseline": "one E_g evaluation", "ratio": build / ours}]
    return rows


def kinematics_rows(repeats: int) -> list[dict]:
    """Axis-angle to matrices plus forward kinematics of the open model's 24 joints, forward
    and backward (B = 1, as in every energy evaluation), against the per-joint chain
    ``G_k = G_parent R_k``, ``j_k = j_parent + G_parent (J_k - J_parent)`` (the baseline, the
    code before issue 22) in the same run."""
    from clothcap_torch.body import lbs

    model = load_body_model("open")
    joints = model.joints(torch.zeros(1, model.num_betas))
    parents = [int(p) for p in model.parents]
    pose = 0.3 * torch.randn(1, len(parents), 3, generator=torch.Generator().manual_seed(0))

    def per_joint(rot, joints, parents):
        world_rot, world = [rot[:, 0]], [joints[:, 0]]
        for k in range(1, len(parents)):
            up = parents[k]
            offset = (joints[:, k] - joints[:, up])[..., None]
            world.append(world[up] + (world_rot[up] @ offset)[..., 0])
            world_rot.append(world_rot[up] @ rot[:, k])
        rot_all, posed = torch.stack(world_rot, 1), torch.stack(world, 1)
        trans = posed - (rot_all @ joints[..., None])[..., 0]
        return posed, torch.cat([rot_all, trans[..., None]], -1)

    def timed(fk):
        def step():
            p = pose.clone().requires_grad_(True)
            fk(lbs.axis_angle_to_matrix(p), joints, parents)[1].square().sum().backward()
        return _median_seconds(step, repeats)

    ours, before = timed(lbs.forward_kinematics), timed(per_joint)
    return [{"case": "rotations + forward kinematics fwd+bwd, 24 joints", "seconds": ours,
             "baseline": "per-joint chain", "ratio": ours / before},
            {"case": "rotations + per-joint chain fwd+bwd, 24 joints", "seconds": before,
             "baseline": "-", "ratio": 1.0}]


def _cpu_work(seconds: float) -> None:
    """Busy torch arithmetic for about ``seconds`` (the stand-in for a frame's optimisation)."""
    a = torch.randn(256, 256)
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        a = torch.tanh(a @ a.T * 1e-3)


def loader_rows(frames: int, points: int) -> list[dict]:
    import tempfile

    import numpy as np

    from clothcap_torch.io.dataset import ScanSequence, frame_loader
    from clothcap_torch.io.scans import Scan, write_scan_ply
    from clothcap_torch.io.sequence import import_folder

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        rng = np.random.default_rng(0)
        for k in range(frames):
            pts = rng.normal(size=(points, 3)) * [150, 400, 100]
            pts[:, 1] = rng.uniform(0, 1750, points)
            write_scan_ply(folder / f"frame_{k:06d}.ply",
                           Scan(points=pts.astype(np.float32),
                                colors=rng.integers(0, 256, (points, 3)).astype(np.uint8)))
        import_folder(folder, units="mm")
        dataset = ScanSequence(folder)

        def run(workers: int, work: float) -> float:
            start = time.perf_counter()
            for _ in frame_loader(dataset, workers=workers, prefetch=2):
                if work:
                    _cpu_work(work)
            return time.perf_counter() - start

        for work in (0.0, 0.1):
            base = run(0, work)
            label = "read only" if not work else "read + 0.1 s work/frame"
            rows.append({"case": f"loader {label}, workers=0 ({frames} x {points} pts)",
                         "seconds": base / frames, "baseline": "-", "ratio": 1.0,
                         "frames_per_s": frames / base})
            for workers in (1, 2):
                t = run(workers, work)
                rows.append({"case": f"loader {label}, workers={workers}",
                             "seconds": t / frames, "baseline": "workers=0, same work",
                             "ratio": t / base, "frames_per_s": frames / t})
    return rows


def synth_rows(points: int) -> list[dict]:
    import tempfile

    from clothcap_torch.config import SynthConfig
    from clothcap_torch.synth import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        synthesize(Path(tmp) / "seq", SynthConfig(frames=3, points=points))
        t = (time.perf_counter() - start) / 3
    return [{"case": f"synth frame ({points} pts, incl. subject set-up / 3)", "seconds": t,
             "baseline": "-", "ratio": 1.0}]


def align_rows(point_counts: list[int], frames: int = 4) -> list[dict]:
    """Stage 1 and tracking per point count, and the per-frame fit checks (``fit_summary``:
    distances to A_k and to the body model, coverage, flipped faces) against their floor, one
    scan-to-mesh distance of every point."""
    import tempfile

    from clothcap_torch.body import load_body_model
    from clothcap_torch.config import SynthConfig, load_config
    from clothcap_torch.io.sequence import load_sequence
    from clothcap_torch.stages.align.single_mesh import SingleMeshAligner

    model = load_body_model("open")
    rows = []
    for points in point_counts:
        with tempfile.TemporaryDirectory() as tmp:
            from clothcap_torch.synth import synthesize

            synthesize(Path(tmp) / "seq", SynthConfig(frames=frames, points=points, seed=0))
            seq = load_sequence(Path(tmp) / "seq")
            scans = [torch.as_tensor(seq.read_frame(k).points) for k in range(frames)]
        aligner = SingleMeshAligner(model, load_config().align)
        for stage, run in (("stage 1", lambda: [aligner.fit_first_frame(scans[0])]),
                           ("stage 2", None)):
            start = time.perf_counter()
            if run is not None:
                states = run()
                first = states[0]
            else:
                reference = _first_p95(aligner, first, scans[0])
                start = time.perf_counter()
                states = _track(aligner, scans[1:], first, reference)
            total = (time.perf_counter() - start) / len(states)
            rows.append(_fit_row(f"align {stage}, {points} pts (s/frame)", states, total))
        rows.append(_checks_row(aligner, states[-1], scans[-1], points))
        # the baseline of stage 1's model rounds: every bandwidth its full align.model_rounds
        exhaustive = SingleMeshAligner(model, load_config(
            overrides=["align.model_round_tolerance=0"]).align)
        start = time.perf_counter()
        full = exhaustive.fit_first_frame(scans[0])
        row = _fit_row(f"align stage 1, every model round (tolerance 0), {points} pts",
                       [full], time.perf_counter() - start)
        stage1 = next(r for r in rows if r["case"] == f"align stage 1, {points} pts (s/frame)")
        stage1["vs_every_round"] = stage1["seconds"] / row["seconds"]
        rows.append(row)
    return rows


def _checks_row(aligner, state, scan, points: int, repeats: int = 5) -> dict:
    from clothcap_torch.geometry.metrics import scan_to_mesh
    from clothcap_torch.stages.align.checks import fit_summary

    def median(call) -> float:
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            call()
            times.append(time.perf_counter() - start)
        return float(np.median(times))

    checks = median(lambda: fit_summary(aligner, state, scan))
    floor = median(lambda: scan_to_mesh(scan, state.free[0].detach(),
                                        aligner.topology.surface_faces))
    return {"case": f"align frame checks, {points} pts (s/frame)", "seconds": checks,
            "baseline": "floor: one scan-to-mesh of every point", "ratio": checks / floor}


def _fit_row(case: str, states: list, total: float) -> dict:
    """A row of fits ``states`` that took ``total`` seconds each: the time split into BVH
    correspondence queries, energy + gradient evaluations and the rest, and its ratio to the
    floor (the correspondence updates x one query)."""
    history = [r for st in states for r in st.history]
    query = sum(r.correspondence_seconds for r in history) / len(states)
    evaluating = sum(r.evaluation_seconds for r in history) / len(states)
    updates = sum(1 for r in history if r.correspondence_seconds > 0) / len(states)
    return {"case": case, "seconds": total, "baseline": "floor: updates x one query",
            "ratio": total / query, "correspondence_s": query, "evaluation_s": evaluating,
            "other_s": total - query - evaluating, "updates": updates,
            "evaluations": sum(r.evaluations for r in history) / len(states),
            "limb_searches": sum(1 for r in history if r.phase == "limb_search") / len(states),
            "root_searches": sum(1 for r in history if r.phase == "root_search") / len(states)}


def _first_p95(aligner, state, scan) -> float:
    """The stage-1 frame's p95 scan-to-mesh distance (mm): the reference the sequence driver
    gives tracking (its residual-jump check)."""
    from clothcap_torch.stages.align.checks import fit_summary

    return fit_summary(aligner, state, scan)["scan_to_mesh_p95_mm"]


def _track(tracker, scans: list, first, reference: float) -> list:
    """Stage 2 over ``scans`` from the stage-1 fit ``first``, as ``clothcap align`` tracks:
    from the last two frames, the jump test against ``reference`` (``inf``: none) left out
    while the searches so far let it be (checks.JumpTrust). No frame is judged lost here, so
    none ends the trust as a lost frame would in ``clothcap align``."""
    from clothcap_torch.stages.align.checks import JumpTrust

    states, prev, before, trust = [], first, None, JumpTrust()
    for scan in scans:
        state = tracker.track_frame(scan, prev, before=before,
                                    jump_reference_mm=trust.reference(reference))
        trust = trust.after(state.search and state.search.as_dict(), False, tracker.config)
        states.append(state)
        before, prev = prev, state
    return states


def robust_pose_rows(points: int, frames: int = 6) -> list[dict]:
    """Robust pose (stages/align/robust_pose.py): stage 1 from two non-A-pose first frames
    (a T-pose mid jumping jack, which needs the limb search, and arms half raised mid arm
    raise, which the A-pose fit passes), and tracking per frame of the arm-raise motion at 1x
    and 4x speed, each against its floor; tracking at 1x is also timed with the previous
    release's tracker settings (three pose bandwidths from 3 cm, no prediction) as the
    baseline of the robust tracker's cost on slow motion (the two in turn, twice, each its
    faster run)."""
    import tempfile

    from clothcap_torch.config import SynthConfig, load_config
    from clothcap_torch.io.sequence import load_sequence
    from clothcap_torch.stages.align.single_mesh import SingleMeshAligner
    from clothcap_torch.synth import synthesize

    model = load_body_model("open")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:   # a first frame the A-pose fit leaves lost
        synthesize(Path(tmp) / "seq", SynthConfig(
            garments="tshirt_shorts", frames=1, points=points, seed=1, motion="jumping_jack",
            first_pose="t_pose", start=0.6))
        scan = torch.as_tensor(load_sequence(Path(tmp) / "seq").read_frame(0).points)
    start = time.perf_counter()
    first = SingleMeshAligner(model, load_config().align).fit_first_frame(scan)
    rows.append(_fit_row(f"align stage 1, T-pose frame (limb search), {points} pts",
                         [first], time.perf_counter() - start))
    previous = ["align.track_sigmas=[0.03, 0.01, 0.005]", "align.predict_motion=false",
                "align.wide_round_skip=0"]
    for speed in (1.0, 4.0):
        with tempfile.TemporaryDirectory() as tmp:
            synthesize(Path(tmp) / "seq", SynthConfig(
                garments="tshirt_shorts", frames=frames, points=points, seed=1,
                motion="arm_raise", speed=speed, start=0.45 if speed == 1.0 else 0.0))
            seq = load_sequence(Path(tmp) / "seq")
            scans = [torch.as_tensor(seq.read_frame(k).points) for k in range(frames)]
        aligner = SingleMeshAligner(model, load_config().align)
        start = time.perf_counter()
        first = aligner.fit_first_frame(scans[0])
        reference = _first_p95(aligner, first, scans[0])
        if speed == 1.0:
            rows.append(_fit_row(f"align stage 1, arms half raised, {points} pts",
                                 [first], time.perf_counter() - start))
        settings = [("robust", load_config().align)]
        if speed == 1.0:
            settings.append(("previous", load_config(overrides=previous).align))
        # at 1x the two trackers run in turn, twice, and each keeps its faster run: one run
        # each differed by 1.06-1.60x on the same work (the same evaluation counts)
        fastest: dict[str, tuple[float, list]] = {}
        for name, config in settings * (2 if len(settings) > 1 else 1):
            tracker = SingleMeshAligner(model, config)
            tracker.template, tracker.betas = aligner.template, aligner.betas
            start = time.perf_counter()
            states = _track(tracker, scans[1:], first,  # (the previous release: no jump test)
                            reference if name == "robust" else float("inf"))
            total = (time.perf_counter() - start) / len(states)
            if name not in fastest or total < fastest[name][0]:
                fastest[name] = (total, states)
        for name, (total, states) in fastest.items():
            rows.append(_fit_row(f"align tracking {speed:.0f}x arm raise, {name} "
                                 f"({points} pts, s/frame)", states, total))
    slow, old = rows[2], rows[3]
    old.update(baseline="-", ratio=1.0)
    slow["vs_previous"] = slow["seconds"] / old["seconds"]
    return rows


def segment_rows(points: int, frames: int = 6, skin_like: bool = False) -> list[dict]:
    """Segmentation of a tshirt_longpants sequence; ``skin_like``: its t-shirt within about 5
    RGB levels of light skin, so the geometric evidence is measured every frame (with distinct
    colours it is skipped)."""
    import tempfile

    import numpy as np

    from clothcap_torch.config import SynthConfig, load_config, load_garment_config
    from clothcap_torch.io.sequence import load_sequence
    from clothcap_torch.segmentation.appearance import colour_features
    from clothcap_torch.segmentation.geometry import BodyParameters
    from clothcap_torch.stages.segment.segmenter import Segmenter
    from clothcap_torch.stages.align.single_mesh import SingleMeshAligner
    from clothcap_torch.synth import synthesize

    model = load_body_model("open")
    config = load_config()
    with tempfile.TemporaryDirectory() as tmp:
        synthesize(Path(tmp) / "seq", SynthConfig(
            frames=frames, points=points, seed=0,
            **({"skin_like_garment": "tshirt", "skin_tone": 0} if skin_like else {})))
        seq = load_sequence(Path(tmp) / "seq")
        scans = [seq.read_frame(k) for k in range(frames)]
    aligner = SingleMeshAligner(model, config.align)
    state = aligner.fit_first_frame(torch.as_tensor(scans[0].points))

    def body(state) -> BodyParameters:
        return BodyParameters(*(t.detach()[0].double().numpy() for t in
                                (state.betas, state.pose, state.transl)))

    meshes, bodies = [aligner.cloth(state).detach()[0].numpy()], [body(state)]
    for scan in scans[1:]:
        state = aligner.track_frame(torch.as_tensor(scan.points), state)
        meshes.append(aligner.cloth(state).detach()[0].numpy())
        bodies.append(body(state))
    segmenter = Segmenter(model, load_garment_config("tshirt_longpants"), config.segment)
    start = time.perf_counter()
    _, seg_state = segmenter.segment(meshes[0], scans[0].points, scans[0].colors, None, 0,
                                     bodies[0])
    first = time.perf_counter() - start
    later = []
    for k in range(1, frames):
        start = time.perf_counter()
        _, seg_state = segmenter.segment(meshes[k], scans[k].points, scans[k].colors,
                                         seg_state, k, bodies[k])
        later.append(time.perf_counter() - start)
    per_frame = statistics.median(later)
    mesh, scan = meshes[-1], scans[-1]
    features = colour_features(scan.colors)
    near = segmenter.attach(mesh, scan.points)
    posterior = seg_state.gmms.posterior(features)
    labels, _, _ = segmenter.solve(posterior, near, len(mesh), seg_state.vertex_labels)
    parts = {
        "attach_s": _median_seconds(lambda: segmenter.attach(mesh, scan.points), 5),
        "posterior_s": _median_seconds(lambda: seg_state.gmms.posterior(features), 5),
        "mrf_s": _median_seconds(lambda: segmenter.solve(posterior, near, len(mesh),
                                                         seg_state.vertex_labels), 5),
        "point_labels_s": _median_seconds(lambda: segmenter.point_labels(labels, posterior,
                                                                         near), 5),
        "rings_s": _median_seconds(lambda: segmenter.rings(labels), 5),
    }
    if seg_state.inner is not None:   # the offsets' closest-point query, then the rest
        parts["offsets_s"] = _median_seconds(lambda: segmenter.measure_offsets(
            scan.points, bodies[-1], frames - 1, seg_state.inner, near), 5)
        measured = segmenter.measure_offsets(scan.points, bodies[-1], frames - 1,
                                             seg_state.inner, near)
        parts["evidence_s"] = _median_seconds(lambda: segmenter.evidence(
            features, lambda: measured, seg_state.gmms, near, len(mesh)), 5)
    floor = parts["attach_s"] + parts["posterior_s"]
    kind = ", skin-coloured top" if skin_like else ""
    return [{"case": f"segment first frame{kind}, {points} pts (s)", "seconds": first,
             "baseline": "a later frame", "ratio": first / per_frame},
            {"case": f"segment later frame{kind}, {points} pts (s/frame)", "seconds": per_frame,
             "baseline": "floor: nearest vertex + posterior", "ratio": per_frame / floor,
             **parts, "vertices": int(len(mesh)), "frames": frames - 1,
             "max_s": float(np.max(later))}]


def _tracked_sequence(root: Path, points: int, frames: int, model) -> Path:
    """A synthetic tshirt_longpants sequence through align, segment and track-garments."""
    from clothcap_torch.config import SynthConfig, load_config
    from clothcap_torch.stages.garments.driver import track_garments_sequence
    from clothcap_torch.stages.segment.driver import segment_sequence
    from clothcap_torch.stages.align.driver import align_sequence
    from clothcap_torch.synth import synthesize

    config = load_config()
    seq, out = root / "seq", root / "out"
    synthesize(seq, SynthConfig(frames=frames, points=points, seed=0))
    align_sequence(seq, out, model, config, workers=0)
    segment_sequence(out, "tshirt_longpants", model, config, workers=0)
    track_garments_sequence(out, model, config, workers=0)
    return out


def multi_cloth_rows(points: int, frames: int = 6) -> list[dict]:
    """Multi-cloth tracking (paper 5.3) per later frame, from the drivers' own records: total,
    BVH queries, energy + gradient evaluations; the floor is the correspondence updates x one
    query, as for the single-mesh rows."""
    import tempfile

    model = load_body_model("open")
    with tempfile.TemporaryDirectory() as tmp:
        out = _tracked_sequence(Path(tmp), points, frames, model)
        run = json.loads(stage_manifest(out, "track_garments").read_text())
        later = [f for f in run["frames"][1:] if f["status"] == "done"]
        history = [json.loads((out / "garments" / "frames"
                               / f"frame_{f['frame_id']:06d}_energies.json").read_text())
                   for f in later]
    first = run["frames"][0]["seconds"]
    per_frame = statistics.median(f["seconds"] for f in later)
    rounds = [r for h in history for r in h]
    query = sum(r["correspondence_seconds"] for r in rounds) / len(later)
    evaluating = sum(r["evaluation_seconds"] for r in rounds) / len(later)
    updates = len(rounds) / len(later)
    return [{"case": f"multi-cloth template frame, {points} pts (s)", "seconds": first,
             "baseline": "a later frame", "ratio": first / per_frame},
            {"case": f"multi-cloth tracking, {points} pts (s/frame)", "seconds": per_frame,
             "baseline": "floor: updates x one query", "ratio": per_frame / query,
             "correspondence_s": query, "evaluation_s": evaluating,
             "other_s": per_frame - query - evaluating, "updates": updates,
             "evaluations": sum(r["evaluations"] for r in rounds) / len(later)}]


def retarget_rows(points: int, frames: int = 4, new_frames: int = 100) -> list[dict]:
    """Undressing (paper 5.4) per frame, and retargeting a ``new_frames`` pose sequence to a new
    body (the 20 s target for 100 frames): seconds per dressed frame with its writes, against
    posing the body and garments alone (Eq. 24-25 without the interpenetration resolution and
    the files)."""
    import tempfile

    from clothcap_torch.config import load_config
    from clothcap_torch.stages.dress import Dresser, load_targets, retarget
    from clothcap_torch.stages.undress import undress_sequence
    from clothcap_torch.synth.motion import capture_motion

    model = load_body_model("open")
    config = load_config()
    with tempfile.TemporaryDirectory() as tmp:
        out = _tracked_sequence(Path(tmp), points, frames, model)
        undress_sequence(out, model, config, workers=0)
        run = json.loads(stage_manifest(out, "undress").read_text())
        undress = statistics.median(f["seconds"] for f in run["frames"][1:])
        poses, _, _ = capture_motion(model.joint_names, model.pose_prior().mean, new_frames,
                                     60.0, np.random.default_rng(1))
        np.savez(Path(tmp) / "poses.npz", poses=poses)
        result = retarget(out, model, config, target="random:1", poses=str(Path(tmp) /
                                                                         "poses.npz"))
        dresser = Dresser(out, model, config)
        body = load_targets("random:1", model, dresser.mcs, dresser.mcs_betas)[0]
        shift, pose, transl = dresser.captured(dresser.frame_ids[0])
        ref = model.v_template

        def posing_only():
            with torch.no_grad():
                rest = body.rest + shift.d_dyna
                model.pose_vertices(rest, body.betas, pose, transl)
                for g in dresser.garments:
                    model.pose_points(g.attach(rest, dresser.body_faces) + shift.d_cloth[g.name],
                                      torch.as_tensor(g.part.weights, dtype=ref.dtype),
                                      torch.as_tensor(g.part.source), body.betas, pose, transl)

        posing = _median_seconds(posing_only, 20)
    per_frame = result["seconds"] / result["written"]
    return [{"case": f"undress, {points} pts (s/frame)", "seconds": undress,
             "baseline": "a dressed frame", "ratio": undress / per_frame},
            {"case": f"retarget {new_frames} new poses to a new body (s/frame)",
             "seconds": per_frame, "baseline": "posing body + garments only",
             "ratio": per_frame / posing, f"total_{new_frames}_frames_s": result["seconds"]}]


def _stage_frames(out: Path) -> dict[str, list[dict]]:
    """Each stage's done frames of the run in ``out``, from its manifest, in frame order (the
    first frame first: the later frames are the rest)."""
    from clothcap_torch.pipeline import STAGES

    return {stage: sorted((f for f in json.loads(stage_manifest(out, stage).read_text())[
        "frames"] if f["status"] == "done"), key=lambda f: f["frame_id"]) for stage in STAGES}


def run_rows(points: int, frames: int = 6) -> list[dict]:
    """What a user runs: ``clothcap run`` (:func:`clothcap_torch.pipeline.run`, one process,
    the tqdm bars off) on a tshirt_longpants sequence (moderate arm motion), timed per stage
    from the stage manifests' per-frame seconds: the first frame and the mean later frame;
    what the run spent outside the frames (loading, templates, the MCS, manifests, the
    report's inputs) is its own row, so the rows add up to the run's wall time. Ratio: a stage
    row's share of the whole (a later frame's share of a later frame). Each stage row also
    splits its later frame into optimisation, correspondence queries, reading, writing and the
    rest (the manifests' ``timing``, clothcap_torch/timing.py) and gives its seconds over its
    floor, the correspondence queries."""
    import tempfile

    from clothcap_torch.config import SynthConfig, load_config
    from clothcap_torch.pipeline import STAGES, run
    from clothcap_torch.synth import synthesize

    model = load_body_model("open")
    with tempfile.TemporaryDirectory() as tmp:
        seq, out = Path(tmp) / "seq", Path(tmp) / "out"
        synthesize(seq, SynthConfig(frames=frames, points=points, seed=0, motion="arm_raise"))
        start = time.perf_counter()
        run(seq, "tshirt_longpants", out, load_config(), model)
        wall = time.perf_counter() - start
        done = _stage_frames(out)
    first = {stage: frames[0]["seconds"] for stage, frames in done.items()}
    later = {stage: statistics.mean(f["seconds"] for f in frames[1:])
             for stage, frames in done.items()}
    split = {stage: {part: statistics.mean(f["timing"][part] for f in frames[1:])
                     for part in (*CATEGORIES, "other")} for stage, frames in done.items()}
    per_frame = sum(later.values())
    in_frames = sum(f["seconds"] for frames in done.values() for f in frames)
    rows = [{"case": f"run {stage}, later frame ({points} pts, s/frame)",
             "seconds": later[stage], "baseline": "share of a later frame",
             "ratio": later[stage] / per_frame, "first_frame_s": first[stage],
             "split_s": split[stage],
             "floor_ratio": later[stage] / max(split[stage]["correspondences"], 1e-9)}
            for stage in STAGES]
    rows.append({"case": f"run, a later frame, all stages ({points} pts, s/frame)",
                 "seconds": per_frame, "baseline": "first frame",
                 "ratio": per_frame / sum(first.values()),
                 "first_frame_s": sum(first.values())})
    rows.append({"case": f"run, outside the frames ({frames} frames)",
                 "seconds": wall - in_frames, "baseline": "share of the run",
                 "ratio": (wall - in_frames) / wall, "run_s": wall})
    return rows


def scaling_rows(point_counts: list[int], frames: int = 3, threads: int = 1,
                 blas_threads: int = 1) -> list[dict]:
    """``clothcap run`` on ``frames`` frames of each point count, each in a child process (so
    that its peak RSS is its own: ``os.wait4``), on the same tshirt_longpants arm raise as the
    run rows. Seconds per later frame (all four stages, from the stage manifests) against the
    first point count's; the point counts' ratio beside it, since the time should grow no
    faster than the points."""
    import os
    import subprocess
    import sys
    import tempfile

    from clothcap_torch.config import SynthConfig
    from clothcap_torch.synth import synthesize

    rows: list[dict] = []
    for points in point_counts:
        with tempfile.TemporaryDirectory() as tmp:
            seq, out = Path(tmp) / "seq", Path(tmp) / "out"
            synthesize(seq, SynthConfig(frames=frames, points=points, seed=0,
                                        motion="arm_raise"))
            start = time.perf_counter()
            child = subprocess.Popen(
                [sys.executable, "-m", "clothcap_torch.cli", "run", str(seq), "--garments",
                 "tshirt_longpants", "--out", str(out), "--threads", str(threads),
                 "--set", f"runtime.blas_threads={blas_threads}"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            _, status, usage = os.wait4(child.pid, 0)
            wall = time.perf_counter() - start
            if os.waitstatus_to_exitcode(status) != 0:
                raise RuntimeError(f"clothcap run at {points} points failed ({status})")
            later = sum(statistics.mean(f["seconds"] for f in frames[1:])
                        for frames in _stage_frames(out).values())
        base = rows[0] if rows else None
        rows.append({"case": f"run, a later frame, all stages ({points} pts, s/frame)",
                     "seconds": later, "baseline": f"{point_counts[0]} pts",
                     "ratio": later / base["seconds"] if base else 1.0,
                     "points_ratio": points / point_counts[0],
                     "peak_rss_gb": usage.ru_maxrss / 2 ** 20, "run_s": wall})
    return rows


def chunk_rows(points: int, frames: int = 120, chunks: int = 4, overlap: int = 3
               ) -> list[dict]:
    """A sequence split across array tasks (``clothcap plan --chunk``, issue 22): ``frames``
    frames of the tshirt_longpants capture motion in ``chunks`` chunks, each chunk run in
    turn in this process (as its array task would), stitched, and both it and the whole
    sequence run in one task evaluated against the ground truth. Seconds: chunk 0 (which
    also tracks the single mesh through the whole sequence), then the slowest later chunk,
    then the stitch (the wall time with one task per chunk), against the whole run's.
    Beside it: each seam's disagreement between the two chunks' fits of the last frame they
    share, the ground-truth garment drift at the seams' frames, whether
    every frame's garments have one topology, and the garments' and the alignment's figures
    for the stitched and the whole run."""
    import tempfile

    from clothcap_torch.batch import load_plan, make_plan, stitch_plan
    from clothcap_torch.chunks import prepare_chunk
    from clothcap_torch.config import SynthConfig, load_config
    from clothcap_torch.eval.alignment import evaluate_alignment
    from clothcap_torch.eval.garments import evaluate_garments
    from clothcap_torch.pipeline import run
    from clothcap_torch.synth import synthesize

    model, config = load_body_model("open"), load_config()
    size = -(-frames // chunks)
    with tempfile.TemporaryDirectory() as tmp:
        seq, whole = Path(tmp) / "seq", Path(tmp) / "whole"
        synthesize(seq, SynthConfig(frames=frames, points=points, seed=4))
        began = time.perf_counter()
        run(seq, "tshirt_longpants", whole, config, model)
        whole_s = time.perf_counter() - began
        (Path(tmp) / "manifest.txt").write_text(f"{seq} tshirt_longpants\n")
        plan = make_plan(Path(tmp) / "manifest.txt", Path(tmp) / "root", chunk=size,
                         overlap=overlap)
        seconds = []
        for entry in load_plan(plan):
            began = time.perf_counter()
            prepare_chunk(entry.out, entry.chunk)
            run(seq, "tshirt_longpants", entry.out, config, model)
            seconds.append(time.perf_counter() - began)
        began = time.perf_counter()
        stitched = Path(stitch_plan(plan)[0]["stitched"])
        stitch_s = time.perf_counter() - began
        doc = json.loads((stitched / "run.json").read_text())
        figures = {}
        for name, out in (("stitched", stitched), ("whole", whole)):
            garments = evaluate_garments(out, seq, model)
            figures[name] = {**{k: v for k, v in garments["summary"].items()
                                if k.startswith(("scan_to_mesh_mm", "drift_mm"))},
                             **{k: v for k, v in evaluate_alignment(out, seq, model)[
                                 "summary"].items() if k in ("mpjpe_mm", "body_v2v_mean_mm")}}
            per_frame = {f["frame_id"]: f for f in garments["frames"]}
            figures[name]["drift_at_seams_mm"] = [
                max(v for k, v in per_frame[c["first"]].items() if k.startswith("drift_mm"))
                for c in doc["chunks"][1:]]
        shapes = set()
        for path in sorted((stitched / "garments" / "frames").glob("frame_*.npz")):
            with np.load(path) as data:
                shapes.add(tuple((k, data[k].shape) for k in sorted(data) if "__" in k))
    wall = seconds[0] + max(seconds[1:], default=0.0) + stitch_s
    return [{"case": f"chunked run, {chunks} chunks of {size} frames, overlap {overlap} "
                     f"({points} pts, wall with a task per chunk)",
             "seconds": wall, "baseline": f"the {frames} frames in one task",
             "ratio": wall / whole_s, "chunk_s": seconds, "stitch_s": stitch_s,
             "whole_s": whole_s,
             "seams": [c["seam"] for c in doc["chunks"][1:] if "seam" in c],
             "one_topology": len(shapes) == 1, "figures": figures}]


def optimizer_import_rows() -> list[dict]:
    """The first torch optimizer of a process imports ``torch._dynamo`` (torch.optim wraps its
    methods in ``torch._disable_dynamo``, which imports it on first use): about 2 s once a
    process, which the first fit timed would otherwise carry. Measured before every other
    row, so that those time their stages alone."""
    import sys

    imported = "torch._dynamo" in sys.modules
    start = time.perf_counter()
    torch.optim.LBFGS([torch.zeros(1, requires_grad=True)])
    seconds = time.perf_counter() - start
    return [{"case": "first torch optimizer of a process (imports torch._dynamo; once)",
             "seconds": seconds, "baseline": "-", "ratio": 1.0,
             "already_imported": imported}]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--blas-threads", type=int, default=1,
                        help="numpy's and scipy's BLAS threads (runtime.blas_threads)")
    parser.add_argument("--json", type=Path, default=Path("benchmark_results.json"))
    parser.add_argument("--loader-frames", type=int, default=16)
    parser.add_argument("--points", type=int, default=150_000)
    parser.add_argument("--frames", type=int, default=6, help="frames of the run rows")
    parser.add_argument("--chunk-points", type=int, default=20_000,
                        help="points per frame of the chunked run (--only chunks: 120 frames)")
    parser.add_argument("--align-points", type=int, nargs="*", default=[50_000, 150_000,
                                                                        500_000])
    parser.add_argument("--only", choices=["align", "segment", "multi_cloth", "retarget",
                                           "robust_pose", "run", "data_term", "scaling",
                                           "chunks"],
                        default=None,
                        help="run only these rows")
    args = parser.parse_args(argv)
    RuntimeConfig(threads=args.threads, blas_threads=args.blas_threads).apply()
    first = optimizer_import_rows()
    if args.only == "align":
        rows = align_rows(args.align_points)
    elif args.only == "run":
        rows = run_rows(args.points, args.frames)
    elif args.only == "chunks":
        rows = chunk_rows(args.chunk_points)
    elif args.only == "scaling":
        rows = scaling_rows(args.align_points, args.threads, args.blas_threads)
    elif args.only == "segment":
        rows = segment_rows(args.points) + segment_rows(args.points, skin_like=True)
    elif args.only == "multi_cloth":
        rows = multi_cloth_rows(args.points)
    elif args.only == "retarget":
        rows = retarget_rows(args.points)
    elif args.only == "robust_pose":
        rows = robust_pose_rows(args.points)
    elif args.only == "data_term":
        rows = data_term_rows(args.repeats) + kinematics_rows(args.repeats)
    else:
        rows = body_model_rows(args.repeats)
        rows += data_term_rows(args.repeats) + kinematics_rows(args.repeats)
        rows += loader_rows(args.loader_frames, args.points)
        rows += synth_rows(args.points)
        rows += align_rows(args.align_points)
        rows += robust_pose_rows(args.points)
        rows += segment_rows(args.points) + segment_rows(args.points, skin_like=True)
        rows += multi_cloth_rows(args.points)
        rows += retarget_rows(args.points)
        rows += run_rows(args.points, args.frames)
        rows += scaling_rows(args.align_points, args.threads, args.blas_threads)
    rows = first + rows
    width = max(len(r["case"]) for r in rows)
    print(f"{'case':<{width}}  {'median s':>10}  {'ratio':>7}  baseline")
    for r in rows:
        print(f"{r['case']:<{width}}  {r['seconds']:>10.5f}  {r['ratio']:>7.3f}  {r['baseline']}")
    for r in rows:
        if "mrf_s" in r:
            print(f"  {r['case']}: " + ", ".join(f"{k[:-2]} {r[k]:.3f} s" for k in (
                "attach_s", "posterior_s", "mrf_s", "point_labels_s", "rings_s")))
        if "total_100_frames_s" in r:
            print(f"  {r['case']}: 100 frames in {r['total_100_frames_s']:.1f} s")
        if "first_frame_s" in r:
            print(f"  {r['case']}: first frame {r['first_frame_s']:.2f} s")
        if "peak_rss_gb" in r:
            print(f"  {r['case']}: {r['points_ratio']:.1f}x the points, peak memory "
                  f"{r['peak_rss_gb']:.2f} GB, the run {r['run_s']:.0f} s")
        if "split_s" in r:
            print(f"  {r['case']}: " + ", ".join(f"{k} {v:.3f} s" for k, v in r["split_s"].items())
                  + f"; {r['floor_ratio']:.1f}x its floor (the correspondence queries)")
        if "seams" in r:
            print(f"  {r['case']}: chunks {', '.join(f'{t:.0f}' for t in r['chunk_s'])} s, "
                  f"stitch {r['stitch_s']:.1f} s, whole {r['whole_s']:.0f} s; one topology: "
                  f"{r['one_topology']}")
            for seam in r["seams"]:
                print(f"    seam at frame {seam['frame_id']}: garments up to "
                      f"{max(seam['garments_mm'].values()):.2f} mm apart, single mesh "
                      f"{seam['alignment_mm']:.2f} mm")
            for name, figures in r["figures"].items():
                print(f"    {name}: " + ", ".join(
                    f"{k} {v['mean'] if isinstance(v, dict) else v}" for k, v in figures.items()))
        if "vs_every_round" in r:
            print(f"  {r['case']}: {r['vs_every_round']:.2f}x stage 1 with every model round")
        if "vs_previous" in r:
            print(f"  {r['case']}: {r['vs_previous']:.2f}x the previous release's tracker")
        if "correspondence_s" in r:
            print(f"  {r['case']}: queries {r['correspondence_s']:.3f} s ({r['updates']:.0f} "
                  f"updates), evaluations {r['evaluation_s']:.3f} s ({r['evaluations']:.0f}), "
                  f"rest {r['other_s']:.3f} s")
    result = {"clothcap_torch": __version__, "torch": torch.__version__,
              "threads": args.threads, "blas_threads": args.blas_threads,
              "repeats": args.repeats,
              "machine": platform.machine(), "processor": platform.processor(), "rows": rows}
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"saved {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
