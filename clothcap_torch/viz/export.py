"""A run as one animated file for the tools people use (``clothcap export``): USD and glTF.

:func:`collect_animation` gathers what a run made into an :class:`Animation`: per exported part
a fixed topology and one vertex array per frame (metres, +Y up, as everywhere in the library),
at the capture's fps. The garments are the tracked meshes of the multi-cloth alignment (paper
5.3), each with its UV layout (the displacement maps' xatlas layout of ``OUT/undress/uv/``) and a
colour texture baked from the scans (:func:`bake_garment_texture`); the body is the undressed
body N_k of ``clothcap undress`` (paper 5.4), or, where the run stopped before it, the posed body
model M(beta, theta_k) of the single-mesh alignment (5.1); the scan is each frame's points with
their colours. Only frames done in every stage an exported part needs are written; the others
are named in the result. The writers are :mod:`.usd` and :mod:`.gltf`.

Written under ``OUT/export/`` (atomically, like every output)::

    capture.usd               one UsdGeomMesh per garment and the body, time-sampled points
    capture.glb               the same meshes, morph-target animation, embedded textures
    textures/<garment>.png    each garment's baked colour texture (sRGB, its UV layout)
    capture_smplx.npz         the body's parameters in the smplx package's layout (SMPL-family
                              body models only, :func:`smplx_parameters`)
    <name>_<body>.usd, .glb   with ``--target NAME``: each body dressed into OUT/retarget/NAME/
                              (:func:`retargeted_animations`), the captured garments' textures
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from ..errors import ClothCapError
from ..geometry.uv import UVLayout, bake_scan_colours, rasterize, uv_layout
from ..io.layout import artifact_path, load_stage_run, stage_manifest
from ..io.sequence import load_sequence
from ..io.writer import atomic_path

#: The body's display colour (sRGB, 0-1).
BODY_COLOUR = (0.80, 0.66, 0.58)
#: What ``--what`` may name, in the order parts are written.
PARTS = ("garments", "body", "scan")
FORMATS = {"usd": ".usd", "gltf": ".glb"}


class ExportError(ClothCapError):
    """A run cannot be exported as asked (nothing finished, a part the run did not make)."""


@dataclass
class AnimatedMesh:
    """One exported mesh: ``faces`` (F, 3) into ``points`` (T, V, 3) float32 metres, one vertex
    array per exported frame; ``colour`` (3,) sRGB in [0, 1] (its display colour); a garment
    also has its ``uv`` layout and baked ``texture`` (R, R, 3) uint8, whose file under
    ``OUT/export/`` is ``texture_file``, and a tracked part its class ``label``."""

    name: str
    faces: np.ndarray
    points: np.ndarray
    colour: tuple[float, float, float]
    uv: UVLayout | None = None
    texture: np.ndarray | None = None
    texture_file: str | None = None
    label: int | None = None       # a tracked part's class (0 skin)


@dataclass
class AnimatedPoints:
    """The scan: per frame its points (N_k, 3) float32 and colours (N_k, 3) uint8 (counts
    differ between frames)."""

    name: str
    points: list[np.ndarray]
    colours: list[np.ndarray]


@dataclass
class Animation:
    """What one export holds: ``frame_ids`` (T,) at ``fps``, its meshes and point clouds."""

    fps: float
    frame_ids: list[int]
    meshes: list[AnimatedMesh] = field(default_factory=list)
    clouds: list[AnimatedPoints] = field(default_factory=list)

    @property
    def times(self) -> np.ndarray:
        """Seconds of each frame from the first exported one, (T,)."""
        return (np.asarray(self.frame_ids, np.float64) - self.frame_ids[0]) / self.fps


def _done(out: Path, stage: str) -> dict[int, bool]:
    path = stage_manifest(out, stage)
    if not path.is_file():
        return {}
    doc = json.loads(path.read_text())
    return {f["frame_id"]: f["status"] == "done" for f in doc["frames"]}


def parse_frames(text: str | None) -> tuple[int | None, int | None]:
    """``A:B`` (frame ids A to B inclusive; either may be left out) as ``(A, B)``."""
    if text is None:
        return None, None
    first, sep, last = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return (int(first) if first else None), (int(last) if last else None)
    except ValueError:
        raise ExportError("--frames", expected="A:B, frame ids A to B inclusive (A: or :B "
                          "leave an end open)", got=repr(text)) from None


def _frames(out: Path, stages: list[str], span: tuple[int | None, int | None]
            ) -> tuple[list[int], list[int]]:
    """The frame ids done in every one of ``stages`` within ``span`` and those left out."""
    statuses = [_done(out, s) for s in stages]
    ids = sorted(statuses[0])
    lo, hi = span
    ids = [i for i in ids if (lo is None or i >= lo) and (hi is None or i <= hi)]
    done = [i for i in ids if all(s.get(i, False) for s in statuses)]
    return done, [i for i in ids if i not in done]


def _stages_needed(out: Path, what: tuple[str, ...]) -> tuple[list[str], bool]:
    """The stages whose frames the parts ``what`` read, and whether the body is N_k (undress)."""
    undressed = stage_manifest(out, "undress").is_file()
    stages = ["align"]
    if "garments" in what:
        stages.append("track_garments")
    if "body" in what and undressed:
        stages.append("undress")
    for stage in stages:
        if not stage_manifest(out, stage).is_file():
            raise ExportError(f"no {stage_manifest(out, stage)}",
                              expected=f"a run with the stages {', '.join(stages)} for "
                              f"--what {','.join(what)}",
                              fix="run `clothcap run` (or the missing stage) first, or export "
                              "fewer parts (--what body)")
    return stages, undressed


def bake_garment_texture(out: Path, seq: Any, index_of: dict[int, int], name: str,
                         label: int, layout: UVLayout, frame_ids: list[int],
                         frame_vertices: np.ndarray, radius: float, max_frames: int
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Garment ``name``'s colour texture (R, R, 3) uint8 in its UV layout, baked
    (:func:`..geometry.uv.bake_scan_colours`) from the scan points segmented as it (label
    ``label``) over at most ``max_frames`` of the exported frames, evenly spaced, and the
    texels (R, R) some frame saw."""
    picks = np.unique(np.linspace(0, len(frame_ids) - 1, min(max_frames, len(frame_ids)))
                      .round().astype(int))

    def frames():
        for t in picks:
            frame_id = frame_ids[t]
            scan = seq.read_frame(index_of[frame_id])
            if scan.colors is None:
                continue
            with np.load(artifact_path(out, "segment", "segmentation", frame_id)) as data:
                mine = data["point_labels"] == label
            yield frame_vertices[t], scan.points[mine], scan.colors[mine]

    return bake_scan_colours(layout, rasterize(layout), frames(), radius)


def texture_garments(out: Path, seq: Any, parts: list[AnimatedMesh], frame_ids: list[int],
                     config: Any) -> None:
    """Give every garment of ``parts`` (:func:`tracked_part_meshes` over ``frame_ids``; the
    skin part has none) its UV layout (undress's, else one made from the template) and its
    colour texture baked from the scans of ``seq`` (:func:`bake_garment_texture`), in place."""
    with np.load(artifact_path(out, "track_garments", "template")) as template:
        rests = {str(n): template[f"{n}__rest"] for n in template["part_names"]}
    index_of = {f.frame_id: i for i, f in enumerate(seq.frames)}
    for part in parts:
        if part.label == 0:
            continue
        layout_path = artifact_path(out, "undress", "uv_layout", garment=part.name)
        if layout_path.is_file():
            with np.load(layout_path) as data:
                layout = UVLayout.from_arrays(dict(data))
        else:
            layout = uv_layout(rests[part.name], part.faces, config.retarget.uv_resolution)
        part.uv = layout
        part.texture, _ = bake_garment_texture(out, seq, index_of, part.name, part.label,
                                               layout, frame_ids, part.points,
                                               config.export.texture_radius,
                                               config.export.texture_frames)


def tracked_part_meshes(out: Path, frame_ids: list[int]) -> list[AnimatedMesh]:
    """Every part of the multi-cloth alignment (skin and garments) over ``frame_ids`` (done in
    ``clothcap track-garments``), in its part colour (the report's legend and previews)."""
    from ..segmentation.palette import label_colours

    with np.load(artifact_path(out, "track_garments", "template")) as template:
        parts = [(str(n), int(lab), np.asarray(template[f"{n}__faces"], np.int64))
                 for n, lab in zip(template["part_names"], template["part_labels"])]
    tracked: dict[str, list[np.ndarray]] = {name: [] for name, *_ in parts}
    for frame_id in frame_ids:
        with np.load(artifact_path(out, "track_garments", "garments", frame_id)) as data:
            for name in tracked:
                tracked[name].append(data[f"{name}__vertices"])
    return [AnimatedMesh(name, faces, np.stack(tracked[name]).astype(np.float32),
                         tuple(float(c) / 255 for c in label_colours(np.array([label]))[0]),
                         label=label) for name, label, faces in parts]


def collect_animation(out: str | Path, model: Any, config: Any,
                      what: tuple[str, ...] = ("garments", "body"),
                      frames: tuple[int | None, int | None] = (None, None)
                      ) -> tuple[Animation, list[int]]:
    """The parts ``what`` of the run in ``out`` (see the module docstring) over the frame ids
    in ``frames`` (inclusive; None: open), and the frame ids left out (not done in every stage
    the parts need). Garment textures are baked here and written to
    ``OUT/export/textures/``."""
    from PIL import Image

    out = Path(out)
    unknown = [w for w in what if w not in PARTS]
    if unknown or not what:
        raise ExportError("--what", expected=f"a comma-separated list of {', '.join(PARTS)}",
                          got=",".join(what))
    stages, undressed = _stages_needed(out, what)
    align = load_stage_run(stage_manifest(out, "align"), model, f"clothcap align SCAN_DIR "
                           f"--out {out}")
    ids, left_out = _frames(out, stages, frames)
    if not ids:
        raise ExportError(f"no frame of {out} to export",
                          expected=f"frames done in {', '.join(stages)} within --frames",
                          got=f"{len(left_out)} frames not done in all of them",
                          fix="finish the run (`clothcap run` resumes it) or widen --frames")
    anim = Animation(float(align["fps"]), ids)
    seq = load_sequence(align["input"]["manifest"])
    index_of = {f.frame_id: i for i, f in enumerate(seq.frames)}
    if "garments" in what:      # the skin part left out: the body stands for it
        garments = [p for p in tracked_part_meshes(out, ids) if p.label != 0]
        texture_garments(out, seq, garments, ids, config)
        for part in garments:
            part.texture_file = f"textures/{part.name}.png"
            with atomic_path(out / "export" / part.texture_file) as tmp:
                Image.fromarray(part.texture).save(tmp, format="png")
            anim.meshes.append(part)
    if "body" in what:     # N_k as undress posed it, else M(beta, theta_k) as align did
        stage = "undress" if undressed else "align"
        vertices = [np.asarray(trimesh.load(artifact_path(out, stage, "body_mesh", frame_id),
                                            process=False).vertices) for frame_id in ids]
        anim.meshes.append(AnimatedMesh("body", np.asarray(model.data.faces, np.int64),
                                        np.stack(vertices).astype(np.float32),
                                        BODY_COLOUR))
    if "scan" in what:
        cloud = AnimatedPoints("scan", [], [])
        for frame_id in ids:
            scan = seq.read_frame(index_of[frame_id])
            cloud.points.append(scan.points.astype(np.float32))
            cloud.colours.append(scan.colors if scan.colors is not None else
                                 np.full((scan.num_points, 3), 160, np.uint8))
        anim.clouds.append(cloud)
    return anim, left_out


def retargeted_animations(out: Path, model: Any, name: str, captured: Animation,
                          frames: tuple[int | None, int | None] = (None, None)
                          ) -> dict[str, Animation]:
    """Each body dressed by ``clothcap retarget`` / ``dress-population`` into
    ``OUT/retarget/<name>/`` as an animation (target name -> it): the dressed garments with
    the captured garments' UV layouts and textures (``captured``: their topology), and the
    dressed body, over the target's frames within ``frames``, at the capture's fps."""
    summary_path = artifact_path(out, "retarget", "summary", name=name)
    if not summary_path.is_file():
        made = sorted(p.parent.name for p in (out / "retarget").glob("*/retarget.json"))
        raise ExportError(f"no retarget {name!r} in {out}", expected=f"one of {made}"
                          if made else "a folder written by clothcap retarget",
                          fix=f"run `clothcap retarget {out} --target ...` first")
    summary = json.loads(summary_path.read_text())
    garments = {m.name: m for m in captured.meshes}
    lo, hi = frames
    result = {}
    for target, done in summary["frames"].items():
        ids = sorted(int(k) for k in done)
        ids = [i for i in ids if (lo is None or i >= lo) and (hi is None or i <= hi)]
        if not ids:
            continue
        dressed: dict[str, list[np.ndarray]] = {}
        for frame_id in ids:
            with np.load(artifact_path(out, "retarget", "dressed", frame_id, name=name,
                                       target=target)) as data:
                for key in data.files:
                    part = "body" if key == "body" else key.partition("__")[0]
                    if key == "body" or key.endswith("__vertices"):
                        dressed.setdefault(part, []).append(data[key])
        anim = Animation(captured.fps, ids)
        for garment in summary["garments"]:
            source = garments[garment]
            anim.meshes.append(AnimatedMesh(
                garment, source.faces, np.stack(dressed[garment]).astype(np.float32),
                source.colour, source.uv, source.texture, source.texture_file, source.label))
        anim.meshes.append(AnimatedMesh("body", np.asarray(model.data.faces, np.int64),
                                        np.stack(dressed["body"]).astype(np.float32),
                                        BODY_COLOUR))
        result[target] = anim
    if not result:
        raise ExportError(f"no dressed frame of retarget {name!r} within --frames",
                          got=str(frames), fix="widen --frames")
    return result


def _write(anim: Animation, formats: tuple[str, ...], stem: Path, texture_root: Path
           ) -> dict[str, dict[str, Any]]:
    from .gltf import write_gltf
    from .usd import write_usd

    files = {}
    for fmt in dict.fromkeys(formats):
        target = stem.with_name(stem.name + FORMATS[fmt])
        if fmt == "usd":
            write_usd(anim, target, texture_root)
        else:
            write_gltf(anim, target)
        files[fmt] = {"file": str(target), "bytes": target.stat().st_size}
    return files


def export_run(out: str | Path, model: Any, config: Any, formats: tuple[str, ...],
               what: tuple[str, ...] = ("garments", "body"),
               frames: tuple[int | None, int | None] = (None, None),
               stem: str | Path | None = None, retarget: str | None = None
               ) -> dict[str, Any]:
    """``clothcap export``: the run in ``out`` as one animated file per format of ``formats``
    (``usd``, ``gltf``; the parts gathered and the textures baked once for all), named
    ``stem`` + ``.usd`` / ``.glb`` (default ``OUT/export/capture``), and, for an SMPL-family
    body model, the body's smplx parameters as ``<stem>_smplx.npz``. With ``retarget`` (a
    folder of ``OUT/retarget/``), every body dressed there instead, one file per body and
    format, ``<stem>_<target>`` (default stem ``OUT/export/<retarget>``), each with the
    captured garments' textures. Returns what was written."""
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise ExportError("--format", expected=f"one or more of {', '.join(FORMATS)} "
                          "(comma-separated)", got=",".join(formats))
    out = Path(out)
    if retarget is not None:
        stem = Path(stem) if stem is not None else out / "export" / retarget
        captured, _ = collect_animation(out, model, config, ("garments",))
        bodies = retargeted_animations(out, model, retarget, captured, frames)
        return {"retarget": retarget, "fps": captured.fps, "targets": {
            target: {"files": _write(anim, formats, stem.with_name(f"{stem.name}_{target}"),
                                     out / "export"), "frames": anim.frame_ids}
            for target, anim in bodies.items()}}
    stem = Path(stem) if stem is not None else out / "export" / "capture"
    anim, left_out = collect_animation(out, model, config, what, frames)
    result: dict[str, Any] = {
        "files": _write(anim, formats, stem, out / "export"), "frames": anim.frame_ids,
        "left_out": left_out, "fps": anim.fps,
        "meshes": {m.name: int(m.points.shape[1]) for m in anim.meshes},
        "textures": [str(out / "export" / m.texture_file) for m in anim.meshes
                     if m.texture_file]}
    params = smplx_parameters(out, model, anim.frame_ids)
    if params is not None:
        from ..io.writer import write_npz

        params_path = stem.with_name(stem.name + "_smplx.npz")
        write_npz(params_path, **params)
        result["smplx"] = str(params_path)
    return result


#: The smplx package's model type for each SMPL-family joint count.
SMPL_FAMILY = {24: "smpl", 52: "smplh", 55: "smplx"}


def smplx_parameters(out: Path, model: Any, frame_ids: list[int]
                     ) -> dict[str, np.ndarray] | None:
    """Each frame's body in the ``smplx`` package's layout (``global_orient`` (T, 3),
    ``body_pose`` (T, 69 / 63), ``betas`` (T, S), ``transl`` (T, 3), and for SMPL+H / SMPL-X
    ``left_hand_pose`` / ``right_hand_pose`` (T, 45), SMPL-X's ``jaw_pose``, ``leye_pose``,
    ``reye_pose`` (T, 3)), axis-angle radians, metres; ``model_type`` names the smplx class.
    None for a body model outside the SMPL family (the open default)."""
    kind = SMPL_FAMILY.get(model.num_joints) if model.name != "open" else None
    if kind is None:
        return None
    poses, betas, transl = [], [], []
    for frame_id in frame_ids:
        with np.load(artifact_path(out, "align", "alignment", frame_id)) as data:
            poses.append(data["pose"].reshape(-1, 3))
            betas.append(data["betas"])
            transl.append(data["transl"])
    pose = np.stack(poses).astype(np.float32)               # (T, K, 3)
    T = len(frame_ids)
    params = {"global_orient": pose[:, 0], "betas": np.stack(betas).astype(np.float32),
              "transl": np.stack(transl).astype(np.float32),
              "model_type": np.array(kind), "frame_ids": np.asarray(frame_ids, np.int64)}
    body_joints = {"smpl": 23, "smplh": 21, "smplx": 21}[kind]
    params["body_pose"] = pose[:, 1:1 + body_joints].reshape(T, -1)
    rest = pose[:, 1 + body_joints:]
    if kind == "smplx":
        for i, key in enumerate(("jaw_pose", "leye_pose", "reye_pose")):
            params[key] = rest[:, i]
        rest = rest[:, 3:]
    if kind in ("smplh", "smplx"):
        params["left_hand_pose"] = rest[:, :15].reshape(T, -1)
        params["right_hand_pose"] = rest[:, 15:30].reshape(T, -1)
    return params


__all__ = ["AnimatedMesh", "AnimatedPoints", "Animation", "ExportError", "FORMATS", "PARTS",
           "bake_garment_texture", "collect_animation", "export_run", "parse_frames",
           "retargeted_animations", "smplx_parameters", "texture_garments",
           "tracked_part_meshes"]
