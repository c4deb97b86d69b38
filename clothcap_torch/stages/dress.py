"""Dressing bodies in captured clothing (paper 5.4, Eq. 24-25; 6.2-6.5): ``clothcap retarget``.

A target body ``N_bar_t`` (the subject, a sampled population, a betas file or a body mesh) is
dressed as ``N_bar_t + D_dyna_k`` (Eq. 24) and ``U^g (N_bar_t + D_dyna_k) + D_cloth_k^g``
(Eq. 25), posed with the captured ``theta_k`` or a new pose, then interpenetrations are
resolved (:func:`resolve_interpenetration`: garments out of the body, each outer garment
outside the ones beneath). Retargeting the subject onto itself gives back its multi-cloth
alignment. Writes ``OUT/retarget/<name>/<target>/frame_<id>_*.ply|npz`` and
``OUT/retarget/<name>/retarget.json``."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..body import BodyModel
from ..body.priors import sample_adult_betas
from ..config import Config, RetargetConfig
from ..geometry.closest import SurfaceIndex
from ..io.layout import artifact_path, load_stage_run, stage_manifest
from ..io.schema import read_arrays
from ..io.writer import locks_output, write_npz, write_ply
from .align.correspondences import Topology
from .captured import (CapturedGarment, RetargetError, load_captured_garments,
                       tracked_garments)


# ----- dressing ----------------------------------------------------------------------------
def resolve_interpenetration(body: np.ndarray, body_faces: np.ndarray,
                             garments: list[tuple[np.ndarray, np.ndarray]], margin: float,
                             rounds: int = 3, reach: float = 0.05) -> list[np.ndarray]:
    """Garment vertices out of the body, and each outer garment outside the ones beneath
    (garments listed inner to outer, ``[(vertices (Vg, 3), faces)]``, posed, metres).

    A garment vertex inside the body moves out along the normal of its closest body face to
    ``margin`` outside; a vertex of an outer garment within ``reach`` of an inner garment and
    not ``margin`` outside it moves out along the inner garment's normal (the inner garment
    stays on the body, the outer one gives way); an inner vertex still outside the outer
    garment's faces moves in beneath them (the next pass takes it out of the body again if
    that went too far). ``rounds`` passes, and where they did not settle a last pass out of the
    body. Returns the new vertices."""
    skin = SurfaceIndex(body, body_faces)
    out = [np.array(v, np.float64) for v, _ in garments]
    for _ in range(rounds):
        moved = 0
        for g, (_, faces) in enumerate(garments):
            moved += _out_of_body(out[g], skin, margin)
            for inner in range(g):
                inner_v = out[inner]
                s, n, near = _signed_offset(out[g], SurfaceIndex(inner_v, garments[inner][1]),
                                            skin, reach)
                fix = near & (s < margin)
                out[g][fix] += (margin - s[fix])[:, None] * n[fix]
                moved += int(fix.sum())
                # what the outer garment's faces still leave poking through: the inner
                # vertices move in under it, as far as the body lets them
                s, n, near = _signed_offset(inner_v, SurfaceIndex(out[g], faces), skin, reach)
                poke = near & (s > 0)
                inner_v[poke] -= (s[poke] + 0.5 * margin)[:, None] * n[poke]
                moved += int(poke.sum())
        if moved == 0:
            break
    else:   # the last pass may have moved inner vertices in under an outer garment, into
        for vertices in out:   # the body: the body wins (a shoe's top under tight trousers)
            _out_of_body(vertices, skin, margin)
    return out


def _out_of_body(vertices: np.ndarray, skin: SurfaceIndex, margin: float) -> int:
    """Move the vertices (V, 3) the body's normal test calls inside out along the normal at
    their closest body point to ``margin`` outside, in place; how many moved."""
    depth, normal = skin.depth(vertices, confirm=False)
    inside = depth > 0
    vertices[inside] += (depth[inside] + margin)[:, None] * normal[inside]
    return int(inside.sum())


def _signed_offset(points: np.ndarray, surface: SurfaceIndex, skin: SurfaceIndex,
                   reach: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How far points (N, 3) lie outside a garment ``surface`` along its normal turned away
    from the body ``skin`` (N,), that normal (N, 3), and which points count: within ``reach``
    of it and closest to a point inside one of its triangles (not on an edge, where a garment
    ends)."""
    face, bary, dist, closest = surface.closest(points)
    n = surface.normals[face]
    body_normal, _, _ = skin.normal(closest)
    n = np.where(((n * body_normal).sum(1) < 0)[:, None], -n, n)
    s = ((points - closest) * n).sum(1)
    return s, n, (dist < reach) & _interior(bary)


def _interior(bary: np.ndarray) -> np.ndarray:
    """Closest points strictly inside their triangle (not on an edge, where a garment ends)."""
    return bary.min(axis=1) > 1e-6


def garment_body_distance(garment: np.ndarray, skin: SurfaceIndex) -> float:
    """Mean distance (m) of garment vertices (Vg, 3) to the body surface ``skin``."""
    return float(skin.closest(garment)[2].mean())


# ----- targets, poses and dressing ------------------------------------------------------------
@dataclass
class TargetBody:
    """A body to dress: its rest vertices (1, V, 3) in the model's topology and betas (1, S)
    (whose joints pose it)."""

    name: str
    rest: torch.Tensor
    betas: torch.Tensor
    kind: str


def load_targets(spec: str, model: BodyModel, mcs: torch.Tensor, mcs_betas: torch.Tensor,
                 seed: int = 0) -> list[TargetBody]:
    """Targets from ``spec``: ``self`` (the MCS), ``betas.npz`` (key ``betas``), a mesh
    (``.ply``/``.obj``) in the model's topology and rest pose, or ``random:N``."""
    ref = model.v_template
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=ref.dtype, device=ref.device)  # noqa
    if spec == "self":
        return [TargetBody("self", mcs, mcs_betas, "self")]
    if spec.startswith("random:"):
        try:
            count = int(spec.split(":", 1)[1])
        except ValueError:
            count = 0
        if count < 1:
            raise RetargetError(f"target {spec!r}", expected="random:N with N >= 1",
                                fix="e.g. --target random:50")
        betas = sample_adult_betas(model.num_betas, count, np.random.default_rng(seed))
        with torch.no_grad():
            rest = model.shape(t(betas))[0]
        return [TargetBody(f"random_{i:03d}", rest[i:i + 1], t(betas[i:i + 1]), "random")
                for i in range(count)]
    path = Path(spec)
    if not path.is_file():
        raise RetargetError(f"target {spec} does not exist",
                            expected="self, random:N, a betas .npz or a body mesh .ply/.obj",
                            fix="check the --target argument")
    if path.suffix.lower() == ".npz":
        with np.load(path) as data:
            if "betas" not in data.files:
                raise RetargetError(f"{path} has no 'betas' array", got=str(data.files),
                                    fix="save the shape as np.savez(path, betas=...)")
            betas = np.asarray(data["betas"], np.float64).reshape(-1)
        if len(betas) > model.num_betas:
            raise RetargetError(f"{path}: more betas than body model '{model.name}' has",
                                expected=f"at most {model.num_betas}", got=str(len(betas)),
                                fix="use betas of this body model")
        betas = np.pad(betas, (0, model.num_betas - len(betas)))[None]
        with torch.no_grad():
            rest = model.shape(t(betas))[0]
        return [TargetBody(path.stem, rest, t(betas), "betas")]
    import trimesh

    mesh = trimesh.load(path, process=False, force="mesh")
    verts = np.asarray(mesh.vertices, np.float64)
    if verts.shape != (model.num_vertices, 3):
        raise RetargetError(f"target mesh {path} is not in the topology of body model "
                            f"'{model.name}'", expected=f"{model.num_vertices} vertices",
                            got=f"{len(verts)}", fix="fit the body model to it first "
                            "(`clothcap align`), and pass its template or a betas file")
    rest = t(verts)[None]
    betas = fit_betas(model, rest)
    return [TargetBody(path.stem, rest, betas, "mesh")]


def fit_betas(model: BodyModel, rest: torch.Tensor) -> torch.Tensor:
    """Betas (1, S) whose shape ``T(beta)`` is closest to rest vertices (1, V, 3) (their
    joints pose a mesh of the model's topology; least squares, one solve).

    The solve is in float64 with the SVD driver: the shape directions' condition number is
    ~1e5, and a float32 rank-revealing QR (torch's default CPU driver) counts them as rank
    deficient and drops directions, which directions depending on the CPU's rounding."""
    dirs = model.shapedirs.reshape(-1, model.num_betas).double().cpu()
    target = (rest - model.v_template[None]).reshape(-1, 1).double().cpu()
    solution = torch.linalg.lstsq(dirs, target, driver="gelsd").solution
    return solution.reshape(1, -1).to(device=rest.device, dtype=rest.dtype)


def read_pose_file(path: str | Path, model: BodyModel) -> tuple[np.ndarray, np.ndarray | None]:
    """Poses (T, 3 K) and translations (T, 3) or None from an smplx-style npz
    (``global_orient`` (T, 3), ``body_pose`` (T, 3 (K - 1)), optional ``transl``) or one with
    ``poses`` (T, 3 K) (and ``trans``)."""
    path = Path(path)
    if not path.is_file():
        raise RetargetError(f"pose file {path} does not exist",
                            fix="pass an npz with global_orient and body_pose")
    K = model.num_joints
    with np.load(path) as data:
        keys = set(data.files)
        if {"global_orient", "body_pose"} <= keys:
            poses = np.concatenate([np.asarray(data["global_orient"]).reshape(-1, 3),
                                    np.asarray(data["body_pose"]).reshape(
                                        len(np.asarray(data["global_orient"]).reshape(-1, 3)),
                                        -1)], axis=1)
        elif "poses" in keys:
            poses = np.asarray(data["poses"])
        else:
            raise RetargetError(f"pose file {path} has no poses",
                                expected="global_orient + body_pose (smplx layout) or poses",
                                got=str(sorted(keys)))
        transl = next((np.asarray(data[k]).reshape(-1, 3) for k in ("transl", "trans")
                       if k in keys), None)
    poses = np.asarray(poses, np.float64).reshape(len(poses), -1)
    if poses.shape[1] != 3 * K:
        raise RetargetError(f"pose file {path} does not fit body model '{model.name}'",
                            expected=f"{3 * K} pose values per frame ({K} joints)",
                            got=f"{poses.shape[1]}", fix="convert the poses to this model")
    if transl is not None and len(transl) != len(poses):
        raise RetargetError(f"pose file {path}: transl and poses differ in length",
                            got=f"{len(transl)} and {len(poses)}")
    return poses, transl


@dataclass
class Displacements:
    """One captured frame's displacements: ``d_dyna`` (1, V, 3) and ``d_cloth`` per garment
    (1, Vg, 3), all in the rest pose."""

    frame_id: int
    d_dyna: torch.Tensor
    d_cloth: dict[str, torch.Tensor]


def dress_frame(model: BodyModel, target: TargetBody, garments: list[CapturedGarment],
                shift: Displacements, pose: torch.Tensor, transl: torch.Tensor,
                body_faces: torch.Tensor, config: RetargetConfig, resolve: bool = True
                ) -> tuple[np.ndarray, list[np.ndarray], dict[str, float]]:
    """Eq. 24-25 for one frame: the posed body (V, 3) and garments [(Vg, 3)] (listed inner to
    outer) of ``target`` dressed with ``shift``, posed with ``pose`` (1, P) and ``transl``
    (1, 3), interpenetrations resolved unless not ``resolve``; statistics of the
    resolution."""
    rest_body = target.rest + shift.d_dyna
    ref = rest_body
    with torch.no_grad():
        body = model.pose_vertices(rest_body, target.betas, pose, transl)[0]
        posed = []
        for g in garments:
            rest = g.attach(rest_body, body_faces) + shift.d_cloth[g.name]
            posed.append(model.pose_points(
                rest, torch.as_tensor(g.part.weights, dtype=ref.dtype, device=ref.device),
                torch.as_tensor(g.part.source, device=ref.device), target.betas, pose,
                transl)[0].cpu().numpy())
    body_np = body.cpu().numpy().astype(np.float64)
    faces_np = body_faces.cpu().numpy()
    before = [p.copy() for p in posed]
    resolved = resolve_interpenetration(
        body_np, faces_np, [(p, g.part.faces) for p, g in zip(posed, garments)],
        config.margin, config.resolve_rounds) if resolve else [p.astype(np.float64)
                                                               for p in posed]
    stats = {f"{g.name}__resolved_mean_mm": float(np.linalg.norm(r - b, axis=1).mean() * 1e3)
             for g, r, b in zip(garments, resolved, before)}
    return body_np, resolved, stats


def dressing_metrics(body: np.ndarray, body_faces: np.ndarray,
                     garments: list[tuple[str, np.ndarray, np.ndarray]], limit: float = 0.003
                     ) -> dict[str, float]:
    """Per garment (listed inner to outer, ``(name, vertices, faces)``): the share of its
    vertices inside the body, its mean distance to the body (mm), and for an inner garment
    the share of its vertices outside an outer garment covering them by more than ``limit``
    (m) and the largest such excess (mm)."""
    skin = SurfaceIndex(body, body_faces)
    metrics: dict[str, float] = {}
    for i, (name, verts, faces) in enumerate(garments):
        depth, _ = skin.depth(verts)
        metrics[f"{name}__inside_body_share"] = float((depth > 0).mean())
        metrics[f"{name}__body_distance_mm"] = garment_body_distance(verts, skin) * 1e3
        worst, share = 0.0, 0.0
        for _, outer_v, outer_f in garments[i + 1:]:
            s, _, under = _signed_offset(verts, SurfaceIndex(outer_v, outer_f), skin, 0.05)
            excess = np.where(under, s, -np.inf)
            worst = max(worst, float(excess.max()) * 1e3 if under.any() else 0.0)
            share = max(share, float((excess > limit).mean()))
        if i + 1 < len(garments):
            metrics[f"{name}__outside_outer_share"] = share
            metrics[f"{name}__outside_outer_max_mm"] = max(worst, 0.0)
    return metrics


class Dresser:
    """Everything ``clothcap retarget`` needs of one undressed capture ``OUT/undress``."""

    def __init__(self, out: str | Path, model: BodyModel, config: Config) -> None:
        out = Path(out)
        self.out, self.model, self.config = out, model, config
        run = load_stage_run(stage_manifest(out, "undress"), model, f"clothcap undress {out}")
        _, parts, _, _ = tracked_garments(out, model)
        ref = model.v_template
        t = lambda a: torch.as_tensor(np.asarray(a), dtype=ref.dtype, device=ref.device)  # noqa
        with np.load(artifact_path(out, "undress", "mcs")) as data:
            self.mcs, self.mcs_betas = t(data["vertices"])[None], t(data["betas"])[None]
        garments = load_captured_garments(artifact_path(out, "undress", "garments"), parts)
        self.garments = sorted(garments, key=lambda g: g.part.label)   # inner to outer
        self.frame_ids = [f["frame_id"] for f in run["frames"] if f["status"] == "done"]
        if not self.frame_ids:
            raise RetargetError(f"{out}: no undressed frame", fix="run `clothcap undress`")
        self.body_faces = Topology.of(model, 1.0).surface_faces

    def captured(self, frame_id: int) -> tuple[Displacements, torch.Tensor, torch.Tensor]:
        """A captured frame's displacements, pose (1, P) and transl (1, 3)."""
        ref = self.model.v_template
        t = lambda a: torch.as_tensor(np.asarray(a), dtype=ref.dtype, device=ref.device)[None]  # noqa
        keys = ("pose", "transl", "d_dyna", *(f"{g.name}__d_cloth" for g in self.garments))
        data = read_arrays(artifact_path(self.out, "undress", "undressed", frame_id), keys,
                           f"clothcap undress {self.out}")
        shift = Displacements(frame_id, t(data["d_dyna"]),
                              {g.name: t(data[f"{g.name}__d_cloth"]) for g in self.garments})
        return shift, t(data["pose"]), t(data["transl"])

    def floor_shift(self, target: TargetBody, shift: Displacements, pose: torch.Tensor,
                    transl: torch.Tensor) -> torch.Tensor:
        """``transl`` with the target's lowest point where the subject's was (the feet stay
        on the captured floor)."""
        with torch.no_grad():
            mine = self.model.pose_vertices(self.mcs + shift.d_dyna, self.mcs_betas, pose,
                                            transl)[0, :, 1].min()
            theirs = self.model.pose_vertices(target.rest + shift.d_dyna, target.betas, pose,
                                              transl)[0, :, 1].min()
        out = transl.clone()
        out[0, 1] += mine - theirs
        return out

    def dress(self, target: TargetBody, frame_id: int, pose: torch.Tensor | None = None,
              transl: torch.Tensor | None = None
              ) -> tuple[np.ndarray, list[np.ndarray], dict[str, float]]:
        """``target`` in captured frame ``frame_id``'s clothing and pose, or in ``pose`` (1, P)
        with that frame's displacements."""
        shift, captured_pose, captured_transl = self.captured(frame_id)
        pose = captured_pose if pose is None else pose
        transl = captured_transl if transl is None else transl
        if target.kind != "self":
            transl = self.floor_shift(target, shift, pose, transl)
        # the subject itself gets its capture back: nothing to resolve that was not captured
        body, garments, stats = dress_frame(self.model, target, self.garments, shift, pose,
                                            transl, self.body_faces, self.config.retarget,
                                            resolve=target.kind != "self")
        faces = self.body_faces.cpu().numpy()
        stats.update(dressing_metrics(body, faces, [(g.name, v, g.part.faces)
                                                    for g, v in zip(self.garments, garments)]))
        return body, garments, stats

    def write(self, name: str, target: str, frame_id: int, body: np.ndarray,
              garments: list[np.ndarray], pose: torch.Tensor | None = None) -> None:
        """One dressed frame of ``target`` in retargeting ``name``: its body and garment PLYs
        (vertex colours) and, last, its npz of every vertex array."""
        where = {"name": name, "target": target}
        write_ply(artifact_path(self.out, "retarget", "dressed_body", frame_id, **where), body,
                  self.model.data.faces)
        arrays = {"body": body.astype(np.float32)}
        for g, verts in zip(self.garments, garments):
            write_ply(artifact_path(self.out, "retarget", "dressed_garment", frame_id,
                                    garment=g.name, **where), verts, g.part.faces, g.colours)
            arrays[f"{g.name}__vertices"] = verts.astype(np.float32)
        if pose is not None:
            arrays["pose"] = pose[0].cpu().numpy().astype(np.float32)
        write_npz(artifact_path(self.out, "retarget", "dressed", frame_id, **where), **arrays)


@locks_output
def retarget(out: str | Path, model: BodyModel, config: Config, target: str = "self",
             poses: str = "captured", name: str | None = None, seed: int = 0,
             force: bool = False, frames: list[int] | None = None,
             reshape: dict[int, float] | None = None) -> dict[str, Any]:
    """``clothcap retarget OUT``: dress every target of ``target`` (see :func:`load_targets`)
    in the captured garments, posed with the captured poses (``captured``: each undressed
    frame with its own displacements) or a pose file (its frames with the first captured
    frame's displacements). Writes ``OUT/retarget/<name>/<target>/frame_<id>_*.ply|npz`` and
    ``OUT/retarget/<name>/retarget.json``; finished frames are kept on a rerun. ``frames``
    limits the captured frames; ``reshape`` (beta index -> change) dresses the reshaped subject
    instead of ``target``."""
    from ..io.writer import write_json

    out = Path(out)
    dresser = Dresser(out, model, config)
    if reshape:
        targets = [reshape_target(dresser, reshape)]
        target = targets[0].name
    else:
        targets = load_targets(target, model, dresser.mcs, dresser.mcs_betas, seed)
    ref = model.v_template
    captured = dresser.frame_ids if frames is None else [k for k in dresser.frame_ids
                                                         if k in frames]
    if not captured:
        raise RetargetError("no undressed frame among those asked for",
                            expected=str(dresser.frame_ids[:10]), got=str(frames))
    if poses == "captured":
        jobs = [(k, k, None, None) for k in captured]
    else:
        pose_array, transl_array = read_pose_file(poses, model)
        first = captured[0]
        jobs = [(j, first, torch.as_tensor(pose_array[j:j + 1], dtype=ref.dtype,
                                           device=ref.device),
                 None if transl_array is None else torch.as_tensor(
                     transl_array[j:j + 1], dtype=ref.dtype, device=ref.device))
                for j in range(len(pose_array))]
    name = name or (Path(target).stem if Path(target).suffix else target.replace(":", "_"))
    summary_path = artifact_path(out, "retarget", "summary", name=name)
    root = summary_path.parent
    doc: dict[str, Any] = {"target": target, "poses": poses, "seed": seed,
                           "garments": [g.name for g in dresser.garments], "frames": {}}
    if summary_path.is_file() and not force:
        old = json.loads(summary_path.read_text())
        if (old.get("target"), old.get("poses"), old.get("seed")) != (target, poses, seed):
            raise RetargetError(f"{root} holds another retargeting",
                                expected=f"target {target}, poses {poses}",
                                got=f"target {old.get('target')}, poses {old.get('poses')}",
                                fix="choose another --name, or pass --force")
        doc["frames"] = old.get("frames", {})
    began = time.perf_counter()
    written = 0
    from tqdm import tqdm

    for body_target in tqdm(targets, desc="retarget", unit="body", disable=len(targets) < 2):
        records = doc["frames"].setdefault(body_target.name, {})
        for frame_id, source_frame, pose, transl in jobs:
            if not force and str(frame_id) in records and artifact_path(
                    out, "retarget", "dressed", frame_id, name=name,
                    target=body_target.name).is_file():
                continue
            body, garments, stats = dresser.dress(body_target, source_frame, pose, transl)
            dresser.write(name, body_target.name, frame_id, body, garments, pose)
            records[str(frame_id)] = stats
            written += 1
        write_json(summary_path, doc)
    seconds = time.perf_counter() - began
    return {"out": str(root), "targets": [b.name for b in targets], "frames": len(jobs),
            "written": written, "seconds": round(seconds, 3),
            "seconds_per_dressed_frame": round(seconds / max(written, 1), 4)}


def reshape_target(dresser: "Dresser", changes: dict[int, float]) -> TargetBody:
    """The subject made fatter or thinner (paper Fig. 13): the MCS with ``changes`` (beta index
    -> amount added) applied through the shape space, its own detail kept."""
    model = dresser.model
    bad = [k for k in changes if not 0 <= k < model.num_betas]
    if bad:
        raise RetargetError(f"--beta index {bad} out of range",
                            expected=f"0 to {model.num_betas - 1}", fix="e.g. --beta 0=+2")
    delta = torch.zeros_like(dresser.mcs_betas)
    for k, v in changes.items():
        delta[0, k] = v
    with torch.no_grad():
        rest = dresser.mcs + (model.shape(dresser.mcs_betas + delta)[0]
                              - model.shape(dresser.mcs_betas)[0])
    name = "reshape_" + "_".join(f"b{k}{v:+g}" for k, v in sorted(changes.items()))
    return TargetBody(name, rest, dresser.mcs_betas + delta, "reshape")
