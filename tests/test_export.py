"""clothcap export (viz/export.py, viz/usd.py, viz/gltf.py): a finished run as one animated USD and
one GLB, read back by the real clients: Pixar's USD library and its validators, the Khronos glTF
validator (npm), Blender's own Python module (``bpy``, in a venv of its own: it pins another
numpy) and the ``smplx`` package; and a garment texture baked from scan colours of a known
pattern.

Blender runs where ``CLOTHCAP_BPY_PYTHON`` names a Python with ``bpy`` and the glTF validator
where ``CLOTHCAP_GLTF_VALIDATOR`` names the folder holding ``node_modules/gltf-validator``
(``.ci/run`` installs both and sets ``CLOTHCAP_REQUIRE_BPY`` / ``CLOTHCAP_REQUIRE_GLTF_VALIDATOR``,
so CI never skips them)."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from clothcap_torch.cli import main
from clothcap_torch.geometry.uv import (UVLayout, bake_scan_colours, rasterize, texel_positions,
                                        uv_layout)
from clothcap_torch.io.layout import artifact_path

HERE = Path(__file__).parent


def _require(env: str, what: str) -> None:
    message = f"{what} not available here ({env} unset)"
    if os.environ.get(f"CLOTHCAP_REQUIRE_{env}"):
        pytest.fail(message + f", but CLOTHCAP_REQUIRE_{env} is set")
    pytest.skip(message)


def _truth(out: Path) -> tuple[list[int], dict[str, np.ndarray], dict[str, UVLayout]]:
    """The frame ids, each exported mesh's (T, V, 3) vertices as the run wrote them, and the
    garments' UV layouts."""
    doc = json.loads((out / "garments" / "run.json").read_text())
    ids = [f["frame_id"] for f in doc["frames"] if f["status"] == "done"]
    with np.load(artifact_path(out, "track_garments", "template")) as t:
        names = [str(n) for n, lab in zip(t["part_names"], t["part_labels"]) if lab != 0]
    meshes: dict[str, list[np.ndarray]] = {n: [] for n in names + ["body"]}
    for i in ids:
        with np.load(artifact_path(out, "track_garments", "garments", i)) as data:
            for n in names:
                meshes[n].append(data[f"{n}__vertices"])
        body = trimesh.load(artifact_path(out, "undress", "body_mesh", i), process=False)
        meshes["body"].append(np.asarray(body.vertices, np.float32))
    layouts = {}
    for n in names:
        with np.load(artifact_path(out, "undress", "uv_layout", garment=n)) as data:
            layouts[n] = UVLayout.from_arrays(dict(data))
    return ids, {n: np.stack(v) for n, v in meshes.items()}, layouts


@pytest.fixture(scope="module")
def exported(undressed, tmp_path_factory):
    import shutil

    seq, out, model = undressed
    copy = tmp_path_factory.mktemp("export") / "out"
    shutil.copytree(out, copy)
    assert main(["export", str(copy), "--format", "usd,gltf"]) == 0
    return copy, _truth(copy)


# ----- USD -----------------------------------------------------------------------------------
def test_the_usd_holds_every_frame_of_every_mesh_with_its_uvs_and_texture(exported):
    from pxr import Sdf, Usd, UsdGeom, UsdShade, UsdValidation

    out, (ids, truth, layouts) = exported
    stage = Usd.Stage.Open(str(out / "export" / "capture.usd"))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    fps = json.loads((out / "alignment" / "run.json").read_text())["fps"]
    assert stage.GetTimeCodesPerSecond() == fps == stage.GetFramesPerSecond()
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (ids[0], ids[-1])
    meshes = {p.GetName(): UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)}
    assert set(meshes) == set(truth)
    for name, mesh in meshes.items():
        points = mesh.GetPointsAttr()
        assert points.GetTimeSamples() == [float(i) for i in ids]
        for t, frame_id in enumerate(ids):
            got = np.asarray(points.Get(Usd.TimeCode(frame_id)))
            np.testing.assert_array_equal(got, truth[name][t])
        if name == "body":
            continue
        st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
        assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying
        np.testing.assert_array_equal(np.asarray(st.GetIndices()),
                                      layouts[name].faces.reshape(-1))
        np.testing.assert_allclose(np.asarray(st.Get()), layouts[name].uv, atol=1e-7)
        material, _ = UsdShade.MaterialBindingAPI(mesh).ComputeBoundMaterial()
        texture = stage.GetPrimAtPath(material.GetPath().AppendChild("diffuseTexture"))
        file = UsdShade.Shader(texture).GetInput("file").Get()
        assert isinstance(file, Sdf.AssetPath) and file.resolvedPath
        from PIL import Image

        assert Image.open(file.resolvedPath).size == (layouts[name].resolution,) * 2
    # what usdchecker runs: every registered validator, no error
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = [e for e in UsdValidation.ValidationContext(validators).Validate(stage)
              if e.GetType() == UsdValidation.ValidationErrorType.Error]
    assert not errors, [e.GetMessage() for e in errors]


def test_each_retargeted_body_is_exported_with_the_captured_textures(exported):
    from pxr import Usd, UsdGeom, UsdShade

    out, (ids, truth, layouts) = exported
    assert main(["retarget", str(out), "--target", "random:2", "--frames", str(ids[0])]) == 0
    assert main(["export", str(out), "--format", "usd", "--target", "random_2"]) == 0
    summary = json.loads((out / "retarget" / "random_2" / "retarget.json").read_text())
    assert len(summary["frames"]) == 2
    for target in summary["frames"]:
        stage = Usd.Stage.Open(str(out / "export" / f"random_2_{target}.usd"))
        with np.load(artifact_path(out, "retarget", "dressed", ids[0], name="random_2",
                                   target=target)) as dressed:
            for name in layouts:
                mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"/capture/{name}"))
                np.testing.assert_array_equal(
                    np.asarray(mesh.GetPointsAttr().Get(ids[0])), dressed[f"{name}__vertices"])
                material, _ = UsdShade.MaterialBindingAPI(mesh).ComputeBoundMaterial()
                shader = stage.GetPrimAtPath(material.GetPath().AppendChild("diffuseTexture"))
                file = UsdShade.Shader(shader).GetInput("file").Get()
                assert Path(file.resolvedPath) == out / "export" / "textures" / f"{name}.png"
            body = UsdGeom.Mesh(stage.GetPrimAtPath("/capture/body"))
            np.testing.assert_array_equal(np.asarray(body.GetPointsAttr().Get(ids[0])),
                                          dressed["body"])


# ----- glTF ----------------------------------------------------------------------------------
def _accessor(gltf, blob: bytes, index: int) -> np.ndarray:
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    dtype = {5126: np.float32, 5125: np.uint32, 5121: np.uint8}[acc.componentType]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc.type]
    data = np.frombuffer(blob, dtype, acc.count * width, view.byteOffset)
    return data.reshape(acc.count, width) if width > 1 else data


def test_the_glb_plays_every_frame_as_the_run_wrote_it(exported):
    import pygltflib

    out, (ids, truth, layouts) = exported
    gltf = pygltflib.GLTF2().load(str(out / "export" / "capture.glb"))
    blob = gltf.binary_blob()
    meshes = {m.name: m for m in gltf.meshes}
    assert set(meshes) == set(truth)
    (animation,) = gltf.animations
    for name, mesh in meshes.items():
        (prim,) = mesh.primitives
        base = _accessor(gltf, blob, prim.attributes.POSITION)
        order = layouts[name].vertex if name in layouts else np.arange(len(base))
        assert len(prim.targets) == len(ids) - 1
        for t in range(len(ids)):
            frame = base + (_accessor(gltf, blob, prim.targets[t - 1]["POSITION"]) if t else 0)
            np.testing.assert_allclose(frame, truth[name][t][order], atol=1e-6)
        node = next(i for i, n in enumerate(gltf.nodes) if n.mesh == list(meshes).index(name))
        (channel,) = [c for c in animation.channels if c.target.node == node]
        sampler = animation.samplers[channel.sampler]
        assert sampler.interpolation == "STEP" and channel.target.path == "weights"
        times = _accessor(gltf, blob, sampler.input)     # each frame's, and the last's end
        np.testing.assert_allclose(times * gltf.extras["fps"],
                                   np.r_[np.asarray(ids) - ids[0], ids[-1] - ids[0] + 1],
                                   atol=1e-4)
        weights = _accessor(gltf, blob, sampler.output).reshape(len(ids) + 1, len(ids) - 1)
        np.testing.assert_array_equal(weights[1:-1], np.eye(len(ids) - 1))   # one frame each
        assert not weights[0].any() and (weights[-1] == weights[-2]).all()
        if name in layouts:
            uv = _accessor(gltf, blob, prim.attributes.TEXCOORD_0)
            np.testing.assert_allclose(uv[:, 1], 1 - layouts[name].uv[:, 1], atol=1e-6)
            material = gltf.materials[prim.material]
            assert material.pbrMetallicRoughness.baseColorTexture is not None
    assert len(gltf.images) == len(layouts)


def test_the_glb_passes_the_khronos_validator(exported, tmp_path):
    """The export's GLB, and the report's (the tracked parts with the garments' baked textures
    as a second material variant, ``KHR_materials_variants``)."""
    import pygltflib

    from clothcap_torch.config import load_config
    from clothcap_torch.io.sequence import load_sequence
    from clothcap_torch.viz.export import Animation, texture_garments, tracked_part_meshes
    from clothcap_torch.viz.gltf import VARIANTS, gltf_bytes

    folder = os.environ.get("CLOTHCAP_GLTF_VALIDATOR")
    if not folder:
        _require("GLTF_VALIDATOR", "the Khronos glTF validator (npm gltf-validator)")
    script = ("const v=require('gltf-validator');const fs=require('fs');"
              "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])))"
              ".then(r=>console.log(JSON.stringify(r)))"
              ".catch(e=>{console.error(e);process.exit(2)});")
    out, (ids, _, _) = exported
    seq = load_sequence(json.loads((out / "alignment" / "run.json").read_text())["input"]
                        ["manifest"])
    parts = tracked_part_meshes(out, ids)
    texture_garments(out, seq, parts, ids, load_config())
    variants = tmp_path / "variants.glb"
    variants.write_bytes(gltf_bytes(Animation(30.0, ids, parts), variants=True))
    for path in (out / "export" / "capture.glb", variants):
        run = subprocess.run(["node", "-e", script, str(path)], cwd=folder,
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr
        report = json.loads(run.stdout)
        assert report["issues"]["numErrors"] == 0, report["issues"]["messages"]
    assert "KHR_materials_variants" in report["info"]["extensionsUsed"]
    gltf = pygltflib.GLTF2().load(str(variants))
    names = gltf.extensions["KHR_materials_variants"]["variants"]
    assert [v["name"] for v in names] == list(VARIANTS)
    for mesh in gltf.meshes:       # a garment's second variant is its baked texture
        mappings = mesh.primitives[0].extensions["KHR_materials_variants"]["mappings"]
        scan = gltf.materials[mappings[1]["material"]].pbrMetallicRoughness
        assert (scan.baseColorTexture is not None) == (mesh.name != "skin"), mesh.name


# ----- Blender -------------------------------------------------------------------------------
def _blender(path: Path, fps: float, frames: list[int]) -> dict:
    python = os.environ.get("CLOTHCAP_BPY_PYTHON")
    if not python:
        _require("BPY", "Blender's bpy module")
    run = subprocess.run([python, str(HERE / "blender_probe.py"), str(path), str(fps)] +
                         [str(f) for f in frames], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    line = [s for s in run.stdout.splitlines() if s.startswith("BLENDER_PROBE ")]
    assert line, run.stdout[-2000:]
    return json.loads(line[-1][len("BLENDER_PROBE "):])


def _to_blender(vertices: np.ndarray) -> np.ndarray:
    """+Y up (the library, USD and glTF here) to Blender's +Z up, as its importers convert."""
    x, y, z = vertices[..., 0], vertices[..., 1], vertices[..., 2]
    return np.stack([x, -z, y], -1)


@pytest.mark.parametrize("fmt", ["usd", "glb"])
def test_blender_opens_the_export_and_plays_the_run(exported, fmt):
    out, (ids, truth, layouts) = exported
    fps = json.loads((out / "alignment" / "run.json").read_text())["fps"]
    # USD time codes are the frame ids; glTF's times start at 0 (Blender frame 0 + id - first)
    picks = [0, len(ids) // 2, len(ids) - 1]
    frames = [ids[t] if fmt == "usd" else ids[t] - ids[0] for t in picks]
    seen = _blender(out / "export" / f"capture.{fmt}", fps, frames)
    assert seen["fps"] == fps
    assert set(seen["objects"]) == set(truth)
    if fmt == "usd":
        assert (seen["frame_start"], seen["frame_end"]) == (ids[0], ids[-1])
    else:
        # the last frame held for one frame after it
        assert seen["action_ranges"]["capture"] == [0, ids[-1] - ids[0] + 1]
    for name, obj in seen["objects"].items():
        order = layouts[name].vertex if (name in layouts and fmt == "glb") else \
            np.arange(truth[name].shape[1])
        assert obj["vertices"] == len(order)
        for t, frame in zip(picks, frames):
            got = np.asarray(obj["positions"][str(frame)])
            np.testing.assert_allclose(got, _to_blender(truth[name][t][order]), atol=1e-5)
        if name in layouts:
            (size,) = obj["images"].values()
            assert size == [layouts[name].resolution] * 2


# ----- texture baking and the smplx parameters ------------------------------------------------
def _pattern(points: np.ndarray) -> np.ndarray:
    """A known colour field on the surface (sRGB 0-255): smooth bands in three directions."""
    p = np.asarray(points, np.float64)
    return np.stack([128 + 100 * np.sin(2 * np.pi * p[:, 1] / 0.25),
                     128 + 100 * np.cos(2 * np.pi * p[:, 0] / 0.3),
                     128 + 90 * np.sin(2 * np.pi * (p[:, 2] + p[:, 1]) / 0.35)], 1)


def test_a_known_pattern_comes_back_from_the_baked_texture():
    """A garment-sized tube scanned in three frames (moving, 3 mm spacing, colour noise,
    each frame seeing two thirds of it) is baked; 95% of the seen texels are within 10/255
    of the pattern at their surface point, and no texel is left black."""
    mesh = trimesh.creation.cylinder(radius=0.15, height=0.5, sections=48)
    mesh = mesh.subdivide().subdivide()
    layout = uv_layout(mesh.vertices, mesh.faces, 256)
    raster = rasterize(layout)
    rng = np.random.default_rng(0)
    rest = np.asarray(mesh.vertices)
    frames = []
    for k in range(3):
        shift = np.array([0.02 * k, 0.01 * k, 0.0])
        samples, _ = trimesh.sample.sample_surface_even(mesh, 30000, seed=k)
        colours = np.clip(_pattern(samples) + rng.normal(0, 4, (len(samples), 3)), 0, 255)
        angle = np.arctan2(samples[:, 2], samples[:, 0])
        seen = np.abs(((angle - 2.1 * k) + np.pi) % (2 * np.pi) - np.pi) < 2.1   # 2/3 around
        frames.append((rest + shift, samples[seen] + shift, colours[seen].astype(np.uint8)))
    image, seen = bake_scan_colours(layout, raster, frames, radius=0.01)
    where = texel_positions(raster, layout, rest)
    texel_seen = seen.reshape(-1)[raster.texel]
    got = image.reshape(-1, 3)[raster.texel][texel_seen].astype(np.float64)
    error = np.abs(got - _pattern(where[texel_seen])).max(1)
    assert texel_seen.mean() > 0.9
    assert (error <= 10).mean() >= 0.95, np.quantile(error, [0.5, 0.95])
    assert (image.reshape(-1, 3).max(1) > 0).all()       # holes and background filled


def test_the_generators_known_pattern_comes_back_from_the_captured_garments(undressed, tmp_path):
    """The fixture's sequence generated again with both garments in the generator's known
    pattern under flat light (``clothcap synth --pattern GARMENT=waves --lighting flat``: the
    same points, each coloured by its albedo plus camera noise) is baked onto the run's tracked
    garments, with the run's labels, as ``clothcap export`` bakes. A seen texel's truth is the
    pattern at the true garment surface point nearest the texel on the first frame; at least
    95% of the seen texels are within 10/255 of it."""
    import dataclasses

    from clothcap_torch.config import SynthConfig, load_config, load_garment_config
    from clothcap_torch.geometry.closest import closest_on_mesh
    from clothcap_torch.io.sequence import load_sequence
    from clothcap_torch.synth import synthesize
    from clothcap_torch.synth.generator import Generator, known_pattern
    from clothcap_torch.viz.export import bake_garment_texture

    seq_dir, out, _ = undressed
    gt = json.loads((seq_dir / "ground_truth" / "gt.json").read_text())
    settings = SynthConfig(**{k: tuple(v) if isinstance(v, list) else v
                              for k, v in gt["settings"].items()})
    garments = load_garment_config(settings.garments)
    names = [g.name for g in garments.garments]
    painted = dataclasses.replace(settings, lighting="flat",
                                  garment_patterns=tuple(f"{n}=waves" for n in names))
    synthesize(tmp_path / "painted", painted)
    seq, twin = load_sequence(seq_dir), load_sequence(tmp_path / "painted")
    assert np.array_equal(seq.read_frame(0).points, twin.read_frame(0).points)
    base = Generator(garments, painted).garment_base      # each garment's rest coordinates
    ids, meshes, layouts = _truth(out)
    index_of = {f.frame_id: i for i, f in enumerate(twin.frames)}
    config = load_config().export
    with np.load(seq_dir / "ground_truth" / "subject.npz") as subject, \
            np.load(seq_dir / "ground_truth" / "frames" / f"frame_{ids[0]:06d}.npz") as first:
        for g, name in enumerate(names):
            layout = layouts[name]
            image, seen = bake_garment_texture(out, twin, index_of, name, g + 1, layout, ids,
                                               meshes[name], config.texture_radius,
                                               config.texture_frames)
            raster = rasterize(layout)
            texel_seen = seen.reshape(-1)[raster.texel]
            where = texel_positions(raster, layout, meshes[name][0])[texel_seen]
            faces = subject[f"garment_{name}_faces"]
            outer = faces[subject[f"garment_{name}_sheet"] == 0]
            face, bary, _ = closest_on_mesh(where, first[f"garment_{name}"], outer)
            coords = np.einsum("nk,nkc->nc", bary,
                               np.concatenate([base[g], base[g]])[outer[face]])
            truth = 255 * known_pattern(coords)
            got = image.reshape(-1, 3)[raster.texel][texel_seen].astype(np.float64)
            error = np.abs(got - truth).max(1)
            assert texel_seen.mean() > 0.5, name
            assert (error <= 10).mean() >= 0.95, (name, np.quantile(error, [0.5, 0.9, 0.95]))


def test_smplx_reproduces_the_body_from_the_written_parameters(tmp_path):
    """The smplx package loads an SMPL-layout model file and, with the parameters
    :func:`smplx_parameters` writes from a run's alignment files, gives the run's body."""
    smplx = pytest.importorskip("smplx")
    from conftest import make_smpl_arrays

    from clothcap_torch.body import load_body_model
    from clothcap_torch.viz.export import smplx_parameters
    from clothcap_torch.io.writer import write_npz

    path = tmp_path / "SMPL_NEUTRAL.pkl"
    with open(path, "wb") as handle:
        pickle.dump(make_smpl_arrays(), handle, protocol=2)
    model = load_body_model(path)
    rng = np.random.default_rng(0)
    ids = [3, 4, 7]
    frames = []
    for i in ids:
        betas = rng.normal(size=10).astype(np.float32)
        pose = (0.4 * rng.normal(size=72)).astype(np.float32)
        transl = rng.normal(scale=0.5, size=3).astype(np.float32)
        write_npz(artifact_path(tmp_path / "out", "align", "alignment", i), betas=betas,
                  pose=pose, transl=transl)
        frames.append((betas, pose, transl))
    params = smplx_parameters(tmp_path / "out", model, ids)
    assert str(params["model_type"]) == "smpl" and params["body_pose"].shape == (3, 69)
    from smplx.vertex_ids import vertex_ids

    # the extra joints smplx reads off SMPL's own vertex ids, folded into the stand-in's 120
    reference = smplx.SMPL(model_path=str(path), num_betas=10, batch_size=len(ids),
                           vertex_ids={k: v % 120 for k, v in vertex_ids["smplh"].items()})
    with torch.no_grad():
        theirs = reference(**{k: torch.as_tensor(params[k]) for k in
                              ("betas", "global_orient", "body_pose", "transl")}).vertices
        ours = model(*(torch.as_tensor(np.stack(a)) for a in zip(*frames))).vertices
    assert (theirs - ours).abs().max() < 1e-5
    assert smplx_parameters(tmp_path / "out", load_body_model("open"), ids) is None


def test_a_body_only_export_of_an_alignment_and_the_errors_of_bad_requests(aligned, tmp_path,
                                                                            capsys):
    import pygltflib

    seq, out, model, _ = aligned
    stem = str(tmp_path / "capture")
    bad = [(["--format", "fbx"], "--format"),
           (["--format", "usd", "--what", "cloth"], "--what"),
           (["--format", "usd", "--what", "body", "--frames", "3"], "A:B"),
           (["--format", "usd", "--what", "body", "--frames", "7:9"], "no frame"),
           # the garments of a run without its multi-cloth alignment
           (["--format", "usd"], "no " + str(out / "garments" / "run.json"))]
    for args, message in bad:
        assert main(["export", str(out), "--file", stem] + args) == 2
        assert message in capsys.readouterr().err
    assert not list(tmp_path.iterdir()) and not (out / "export").exists()
    assert main(["export", str(out), "--format", "gltf", "--what", "body", "--frames", "1:2",
                 "--file", stem]) == 0
    gltf = pygltflib.GLTF2().load(stem + ".glb")
    blob = gltf.binary_blob()
    (mesh,) = gltf.meshes
    assert mesh.name == "body" and gltf.extras["frame_ids"] == [1, 2]
    base = _accessor(gltf, blob, mesh.primitives[0].attributes.POSITION)
    with np.load(artifact_path(out, "align", "alignment", 1)) as data:
        t = {k: torch.as_tensor(data[k])[None] for k in ("betas", "pose", "transl")}
    with torch.no_grad():
        body = model(t["betas"], t["pose"], t["transl"]).vertices[0].numpy()
    np.testing.assert_allclose(base, body, atol=1e-6)       # the body model of the alignment
    # the scan: a point cloud per frame (counts differ), each shown at its own frame only
    from pxr import Usd, UsdGeom

    from clothcap_torch.io.sequence import load_sequence

    assert main(["export", str(out), "--format", "usd,gltf", "--what", "scan", "--frames",
                 "0:1", "--file", stem + "_scan"]) == 0
    scans = [load_sequence(seq).read_frame(i) for i in (0, 1)]
    stage = Usd.Stage.Open(stem + "_scan.usd")     # (kept: a prim of a freed stage is invalid)
    points = UsdGeom.Points(stage.GetPrimAtPath("/capture/scan"))
    for i, scan in enumerate(scans):
        np.testing.assert_array_equal(np.asarray(points.GetPointsAttr().Get(i)), scan.points)
    gltf = pygltflib.GLTF2().load(stem + "_scan.glb")
    blob = gltf.binary_blob()
    assert [len(_accessor(gltf, blob, m.primitives[0].attributes.POSITION))
            for m in gltf.meshes] == [s.num_points for s in scans]
    scales = [_accessor(gltf, blob, s.output) for s in gltf.animations[0].samplers]
    np.testing.assert_array_equal(np.stack([s[:, 0] for s in scales]),
                                  [[1, 0, 0], [0, 1, 1]])     # the last held to its end
