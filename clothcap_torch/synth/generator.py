"""Synthetic clothed 4D sequences with ground truth (``clothcap synth``).

The subject: the open body model with a random adult shape plus a smooth displacement field
that the model's shape space cannot represent (its projection onto the shape space is removed),
dressed in the garments of a configuration (:mod:`.garments`), moving through a 60 fps capture
motion from the A-pose (:mod:`.motion`), recorded by a virtual 4D scanner (:mod:`.scanner`).

Written, in exactly the pipeline's input format::

    OUT/sequence.json                       manifest (units, fps, frames, ground_truth)
    OUT/scans/frame_000000.ply ...          point clouds with colour, in ``units`` (default mm)
    OUT/ground_truth/gt.json                what was generated and how (metres, +Y up)
    OUT/ground_truth/subject.npz            betas, detail field, rest body, garment templates
    OUT/ground_truth/frames/frame_000000.npz  per-point labels and clean points, pose, posed
                                            body and garments (fixed topology over time)
    OUT/minimal/scan.ply                    a minimally clothed scan of the subject (the body
                                            alone, in the first frame's A-pose, same scanner)
    OUT/ground_truth/minimal.npz            its ground truth (as a frame's, without garments)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from .. import __version__
from ..body import BodyModel, load_body_model, lbs
from ..body.priors import sample_adult_betas
from ..config import GarmentConfig, SynthConfig, load_garment_config
from ..errors import ConfigError
from ..geometry.closest import closest_on_mesh, face_normals
from ..geometry.topology import surface_face_mask
from ..io.layout import GROUND_TRUTH, frame_name, ground_truth_path
from ..io.scans import UNIT_SCALE, Scan, write_scan_ply
from ..io.writer import write_json, write_npz
from .garments import (CUTS, GARMENT_TYPES, Garment, RestBody, apply_cuts, garment_offsets,
                       garment_rest_vertices, make_garment, make_skirt, rest_body,
                       sample_garment_params)
from .dress import make_dress
from .motion import FIRST_POSES, MOTIONS, capture_motion
from .scanner import Samples, Surface, camera_ring, sample_surfaces, shade, visibility

SKIN_TONES = np.array([[0.93, 0.80, 0.70], [0.87, 0.72, 0.60], [0.76, 0.57, 0.45],
                       [0.63, 0.45, 0.33], [0.47, 0.32, 0.22], [0.33, 0.22, 0.15]])
GARMENT_COLOURS = {
    "navy": (0.12, 0.16, 0.35), "red": (0.72, 0.12, 0.14), "white": (0.92, 0.92, 0.90),
    "black": (0.08, 0.08, 0.09), "grey": (0.50, 0.50, 0.52), "green": (0.18, 0.42, 0.25),
    "denim": (0.20, 0.30, 0.50), "khaki": (0.65, 0.58, 0.42), "beige": (0.85, 0.74, 0.62),
    "yellow": (0.90, 0.75, 0.20), "pink": (0.90, 0.60, 0.70), "teal": (0.10, 0.50, 0.50),
}
HAIR_COLOURS = {"black": (0.05, 0.04, 0.04), "dark_brown": (0.20, 0.12, 0.07),
                "brown": (0.40, 0.26, 0.15), "auburn": (0.50, 0.22, 0.10),
                "blonde": (0.82, 0.68, 0.42)}
COVERED_MAX_DEPTH = 0.06
INNER_MAX_DEPTH = 0.10


@dataclass
class Subject:
    betas: np.ndarray
    detail: np.ndarray            # (V, 3) rest-pose displacement outside the shape space
    rest_vertices: np.ndarray     # (V, 3) v_template + B_S(beta) + detail
    body_faces: np.ndarray        # the faces a scanner can see (no mouth / eye sockets)
    rest: RestBody
    garments: list[Garment]
    skin_tone: np.ndarray
    appearance: list[dict[str, Any]]


def check_names(settings: SynthConfig) -> None:
    """The names in ``settings`` that only the generator knows: a motion and first pose of
    :mod:`.motion`, cuts of :mod:`.garments`, a skin tone and garment colours of this module."""
    if settings.motion not in MOTIONS:
        raise ConfigError("synth.motion", expected=f"one of {list(MOTIONS)}",
                          got=repr(settings.motion))
    if settings.first_pose not in FIRST_POSES:
        raise ConfigError("synth.first_pose", expected=f"one of {list(FIRST_POSES)}",
                          got=repr(settings.first_pose))
    if settings.skin_tone is not None and not 0 <= settings.skin_tone < len(SKIN_TONES):
        raise ConfigError("synth.skin_tone", expected=f"null or 0..{len(SKIN_TONES) - 1}",
                          got=repr(settings.skin_tone))
    unknown = [c for c in settings.cuts if c not in CUTS]
    if unknown:
        raise ConfigError("synth.cuts", expected=f"names of {sorted(CUTS)}", got=repr(unknown))
    for key, word, entries, known in (
            ("garment_colours", "colour", settings.garment_colours, sorted(GARMENT_COLOURS)),
            ("garment_patterns", "pattern", settings.garment_patterns, list(PATTERNS))):
        for entry in entries:
            name, _, value = entry.partition("=")
            if not name or value not in known:
                raise ConfigError(f"synth.{key}", expected=f"garment={word} with a {word} of "
                                  f"{known}", got=repr(entry))
    if settings.lighting not in LIGHTING:
        raise ConfigError("synth.lighting", expected=f"one of {list(LIGHTING)}",
                          got=repr(settings.lighting))


#: Garment patterns: drawn per garment (the first three) or chosen (``--pattern``).
PATTERNS = ("solid", "stripes", "print", "waves")
#: Scan lighting: ``directional`` a moving light plus ambient (the default); ``flat`` none, so a
#: scan point's colour is its albedo plus camera noise (a known pattern comes out as itself).
LIGHTING = {"directional": 0.45, "flat": 1.0}     # the ambient share
#: The known pattern's period (m) along each rest-pose axis and its amplitude around 0.5.
WAVES_PERIOD, WAVES_AMPLITUDE = 0.3, 0.3


def known_pattern(coords: np.ndarray) -> np.ndarray:
    """The ``waves`` albedo (n, 3) in [0.2, 0.8] at rest-pose coordinates ``coords`` (n, 3),
    metres: channel c is ``0.5 + 0.3 sin(2 pi x_c / 0.3)``, smooth (a few mm of blur change it
    by under 1/255) and different in every 15 cm, so a texture that puts colour in the wrong
    place shows it."""
    return 0.5 + WAVES_AMPLITUDE * np.sin(2 * np.pi * np.asarray(coords, np.float64)
                                          / WAVES_PERIOD)


def detail_field(model: BodyModel, rest: np.ndarray, normals: np.ndarray,
                 rng: np.random.Generator, bumps: int = 14) -> np.ndarray:
    """Smooth random displacement along the normals (a few mm to ~1.5 cm), with its least-
    squares projection onto the model's shape space removed."""
    field = np.zeros(len(rest))
    for _ in range(bumps):
        centre = rest[rng.integers(len(rest))]
        radius = rng.uniform(0.05, 0.15)
        field += rng.uniform(-0.012, 0.012) * np.exp(-((rest - centre) ** 2).sum(1)
                                                     / (2 * radius ** 2))
    disp = field[:, None] * normals
    dirs = model.data.shapedirs.reshape(-1, model.num_betas)
    coef = np.linalg.lstsq(dirs, disp.reshape(-1), rcond=None)[0]
    return disp - (dirs @ coef).reshape(-1, 3)


def _appearance(config: GarmentConfig, settings: SynthConfig, skin: np.ndarray,
                rng: np.random.Generator) -> list[dict[str, Any]]:
    names = list(GARMENT_COLOURS)
    chosen = rng.choice(len(names), size=2 * len(config.garments), replace=False)
    colours = dict(entry.split("=", 1) for entry in settings.garment_colours)
    patterns = dict(entry.split("=", 1) for entry in settings.garment_patterns)
    out = []
    for k, g in enumerate(config.garments):
        base = np.array(GARMENT_COLOURS[names[chosen[2 * k]]])
        second = np.array(GARMENT_COLOURS[names[chosen[2 * k + 1]]])
        pattern = str(rng.choice(["solid", "stripes", "print"], p=[0.4, 0.35, 0.25]))
        if g.type in ("hair", "shoes"):   # one colour (hair: a hair colour)
            pattern = "solid"
        if g.type == "hair":
            base = np.array(list(HAIR_COLOURS.values())[rng.integers(len(HAIR_COLOURS))])
        if g.name == settings.skin_like_garment:   # one colour, about 5 RGB levels off the skin
            base, pattern = np.clip(skin + rng.uniform(-0.02, 0.02, size=3), 0, 1), "solid"
        if g.name in colours:
            base, pattern = np.array(GARMENT_COLOURS[colours[g.name]]), "solid"
        pattern = patterns.get(g.name, pattern)
        out.append({"base": base, "second": second, "pattern": pattern,
                    "period": float(rng.uniform(0.03, 0.08)),
                    "print_radius": float(rng.uniform(0.06, 0.1)),
                    "print_side": float(rng.choice([-1.0, 1.0]))})
    return out


def make_subject(model: BodyModel, config: GarmentConfig, settings: SynthConfig,
                 rng: np.random.Generator) -> Subject:
    data = model.data
    betas = sample_adult_betas(model.num_betas, 1, rng)[0]
    with torch.no_grad():
        shaped, joints = model.shape(torch.as_tensor(betas, dtype=model.v_template.dtype)[None])
    shaped, joints = shaped[0].double().numpy(), joints[0].double().numpy()
    from .garments import vertex_normals

    detail = detail_field(model, shaped, vertex_normals(shaped, data.faces), rng)
    rest_vertices = shaped + detail
    body_faces = surface_face_mask(data.faces, data.interior_mask)
    rest = rest_body(rest_vertices, data.faces, data.weights, joints, data.joint_names,
                     keep_faces=body_faces)
    makers = {"skirt": make_skirt, "dress": make_dress}
    garments = [makers.get(g.type, make_garment)(
        g.name, rest, apply_cuts(sample_garment_params(g.type, rng), settings.cuts, rng), rng)
        for g in config.garments]
    tone = rng.integers(len(SKIN_TONES))
    skin = SKIN_TONES[tone if settings.skin_tone is None else settings.skin_tone] \
        * rng.uniform(0.95, 1.05, size=3)
    appearance = _appearance(config, settings, skin, rng)
    return Subject(betas, detail, rest_vertices, data.faces[body_faces], rest, garments,
                   np.clip(skin, 0, 1), appearance)


def _albedo(label: int, coords: np.ndarray, subject: Subject, inner: bool,
            rng: np.random.Generator) -> np.ndarray:
    n = len(coords)
    if label == 0:
        albedo = np.tile(subject.skin_tone, (n, 1))
    else:
        look = subject.appearance[label - 1]
        albedo = np.tile(look["base"], (n, 1))
        if not inner and look["pattern"] == "stripes":
            stripe = np.floor(coords[:, 1] / look["period"]).astype(int) % 2 == 1
            albedo[stripe] = look["second"]
        elif look["pattern"] == "waves":   # inside too (seen through the openings, darker)
            albedo = known_pattern(coords)
        elif not inner and look["pattern"] == "print":
            centre = subject.rest.joint("spine3")
            side = look["print_side"]
            d = np.hypot(coords[:, 0] - centre[0], coords[:, 1] - (centre[1] - 0.05))
            albedo[(d < look["print_radius"]) & (side * (coords[:, 2] - centre[2]) > 0)] = \
                look["second"]
        if inner:
            albedo *= 0.85
    return np.clip(albedo * rng.uniform(0.97, 1.03, size=(n, 1)), 0, 1)


def push_outside(points: np.ndarray, body: np.ndarray, faces: np.ndarray, margin: float
                 ) -> np.ndarray:
    """Points (N, 3) inside or closer than ``margin`` to the body moved out along the nearest
    face normal to ``margin`` outside it."""
    face, bary, _ = closest_on_mesh(points, body, faces)
    closest = np.einsum("nk,nkj->nj", bary, body[faces[face]])
    normal = face_normals(body, faces)[face]
    signed = ((points - closest) * normal).sum(1)   # < 0 inside
    move = signed < margin
    out = points.copy()
    out[move] = closest[move] + margin * normal[move]
    return out


class Generator:
    """Makes one synthetic subject and renders its frames (see the module docstring)."""

    def __init__(self, garments: GarmentConfig, settings: SynthConfig,
                 model: BodyModel | None = None) -> None:
        settings.validate()
        check_names(settings)
        if settings.skin_like_garment is not None and settings.skin_like_garment not in [
                g.name for g in garments.garments]:
            raise ConfigError("synth.skin_like_garment",
                              expected=str([g.name for g in garments.garments]),
                              got=repr(settings.skin_like_garment))
        names = [g.name for g in garments.garments]
        if not set(settings.leave_out) <= set(names):
            raise ConfigError("synth.leave_out", expected=f"garments of {names}",
                              got=repr(sorted(set(settings.leave_out) - set(names))))
        for key, entries in (("garment_colours", settings.garment_colours),
                             ("garment_patterns", settings.garment_patterns)):
            chosen = [e.split("=", 1)[0] for e in entries]
            if not set(chosen) <= set(names):
                raise ConfigError(f"synth.{key}", expected=f"garments of {names}",
                                  got=repr(sorted(set(chosen) - set(names))))
        idle = [c for c in settings.cuts
                if not any(g.type in CUTS[c][0] for g in garments.garments)]
        if idle:
            raise ConfigError(f"synth.cuts {idle}", expected="a cut for a garment type of "
                              f"{garments.name}: {[g.type for g in garments.garments]}",
                              got=str({c: list(CUTS[c][0]) for c in idle}),
                              fix="choose a configuration with that garment type")
        unknown = [g.type for g in garments.garments if g.type not in GARMENT_TYPES]
        if unknown:
            raise ConfigError(f"garment configuration {garments.name}: the synthetic generator "
                              f"cannot cut {unknown}", expected=f"types in {GARMENT_TYPES}",
                              got=str(unknown), fix="choose a configuration of those types")
        self.config = garments
        self.settings = settings
        self.model = model if model is not None else load_body_model("open",
                                                                     dtype=torch.float64)
        self.rng = np.random.default_rng(settings.seed)
        self.subject = make_subject(self.model, garments, settings, self.rng)
        a_pose = self.model.pose_prior().mean
        self.poses, drift, self.yaw = capture_motion(
            self.model.joint_names, a_pose, settings.frames, settings.fps, self.rng,
            settings.motion, settings.speed, settings.start, settings.first_pose)
        self.activity = np.minimum(1.0, np.linalg.norm(self.poses - self.poses[:1], axis=1)
                                   / 1.5)
        place = np.array([self.rng.uniform(-0.3, 0.3), 0.0, self.rng.uniform(-0.3, 0.3)])
        self.transl = drift + place
        self.light_phase = float(self.rng.uniform(0, 2 * math.pi))
        self.ambient = LIGHTING[settings.lighting]     # the share of light that is not shading
        self.camera_rotation = float(self.rng.uniform(0, 2 * math.pi))
        root = np.zeros(self.model.num_joints)
        root[0] = 1.0
        weights = [g.weights if g.weights is not None else
                   np.tile(root, (g.num_vertices, 1)) if g.attach == "root"
                   else np.asarray(g.embedding @ self.subject.rest.weights)
                   for g in self.subject.garments]
        self.garment_weights = [np.concatenate([w, w]) for w in weights]
        self.garment_faces = [g.surface_faces() for g in self.subject.garments]
        self.garment_base = [g.template if g.template is not None
                             else g.embedding @ self.subject.rest.vertices
                             for g in self.subject.garments]

    # ----- geometry of one frame ---------------------------------------------------------
    def pose_frame(self, k: int) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        """Posed body (V, 3), posed garments [(2 Vg, 3)], translation (3,) of frame k, with the
        feet (or the shoes' soles) on the floor (y = 0)."""
        model, subject = self.model, self.subject
        betas = torch.as_tensor(subject.betas)[None]
        pose = torch.as_tensor(self.poses[k])[None]
        with torch.no_grad():
            body = model.pose_vertices(torch.as_tensor(subject.rest_vertices)[None], betas,
                                       pose)[0].numpy()
            transforms = model.joint_transforms(betas, pose)
        offsets = garment_offsets(subject.garments, subject.rest, k / self.settings.fps,
                                  float(self.activity[k]))
        garments = []
        for g, off, w in zip(subject.garments, offsets, self.garment_weights):
            rest = torch.as_tensor(garment_rest_vertices(g, subject.rest, off))[None]
            with torch.no_grad():
                posed = lbs.skin(rest, torch.as_tensor(w), transforms)[0].numpy()
            # a skirt (a dress's) on the root joint: the legs push it out where they swing
            rigid = (w[:, 0] > 1.0 - 1e-9) & (g.template is not None)
            if rigid.any():
                posed[rigid] = push_outside(posed[rigid], body, subject.body_faces,
                                            g.params.thickness + 0.003)
            garments.append(posed)
        transl = self.transl[k].copy()
        transl[1] = -min([body[:, 1].min()] + [g[:, 1].min() for g in garments])  # soles
        return body + transl, [g + transl for g in garments], transl

    def surfaces(self, body: np.ndarray, garments: list[np.ndarray]) -> list[Surface]:
        """The scanned surfaces: the body (where garments cover it, at a depth), then each
        garment's inner and outer sheet. No garments: the body alone, nothing covered."""
        subject = self.subject
        rest = subject.rest
        worn = [g.name not in self.settings.leave_out for g in subject.garments]
        regions = [g.region() if on else np.ones(len(rest.vertices))   # left out: nowhere
                   for g, on in zip(subject.garments, worn)] if garments else []
        sub_body = rest.subdivision @ body
        covered = np.max([np.maximum(0.0, -r) for r in regions], axis=0) if regions else \
            np.zeros(len(sub_body))
        out = [Surface(sub_body, rest.faces, 0, 0, 0, np.zeros(len(rest.faces), bool),
                       covered, COVERED_MAX_DEPTH, rest.vertices)]
        for i, (g, verts, (faces, sheet)) in enumerate(zip(subject.garments, garments,
                                                           self.garment_faces)):
            if not worn[i]:
                continue
            n = g.num_vertices
            base = self.garment_base[i]
            outer_cover = np.zeros(n)
            for j in range(i + 1, len(regions)):
                outer_cover = np.maximum(outer_cover, np.maximum(0.0, -(g.embedding
                                                                         @ regions[j])))
            own = np.maximum(0.0, -(g.embedding @ regions[i]))
            coords = np.concatenate([base, base])
            outer_faces = faces[sheet != 1]
            inner_faces = faces[sheet == 1]
            depth_outer = np.concatenate([outer_cover, outer_cover])
            depth_inner = np.concatenate([np.maximum(own, outer_cover * INNER_MAX_DEPTH
                                                     / COVERED_MAX_DEPTH)] * 2)
            out.append(Surface(verts, inner_faces, i + 1, 1 + 2 * i, 1 + 2 * i,
                               np.zeros(len(inner_faces), bool), depth_inner, INNER_MAX_DEPTH,
                               coords))
            out.append(Surface(verts, outer_faces, i + 1, 2 + 2 * i, 2 + 2 * i,
                               sheet[sheet != 1] == 2, depth_outer, COVERED_MAX_DEPTH, coords))
        return out

    # ----- scanning -----------------------------------------------------------------------
    def scan_frame(self, k: int, dressed: bool = True) -> tuple[Scan, dict[str, np.ndarray]]:
        """The scan of frame k (metres, +Y up) and its ground truth; ``dressed`` False scans the
        subject minimally clothed (the body alone) in frame k's pose."""
        settings = self.settings
        rng = np.random.default_rng([settings.seed, k] if dressed else [settings.seed, k, 1])
        body, garments, transl = self.pose_frame(k)
        if not dressed:
            garments = []
        surfaces = self.surfaces(body, garments)
        num_layers = 1 + 2 * len(garments)
        area = sum(float(np.linalg.norm(np.cross(s.vertices[s.faces[:, 1]] - s.vertices[
            s.faces[:, 0]], s.vertices[s.faces[:, 2]] - s.vertices[s.faces[:, 0]]),
            axis=1).sum() / 2) for s in surfaces)
        n_occ = int(np.clip(6 * settings.points, 300_000, 1_500_000))
        pixel = 2.5 * math.sqrt(area / n_occ)
        occluders = sample_surfaces(surfaces, n_occ, rng)
        occ_layer = np.array([s.layer for s in surfaces])[occluders.surface]
        target = body.mean(0)
        cams = camera_ring(target, 0.0, pixel, rotation=self.camera_rotation)
        n_surface = settings.points - int(round(settings.outlier_fraction * settings.points))
        kept: list[tuple[Samples, np.ndarray, np.ndarray]] = []
        have = 0
        for _ in range(6):
            cand = sample_surfaces(surfaces, int(1.8 * (n_surface - have)) + 1000, rng)
            layer = np.array([s.layer for s in surfaces])[cand.surface]
            seen, cam = visibility(cams, occluders, occ_layer, cand, layer, num_layers, pixel)
            kept.append((cand, seen, cam))
            have += int(seen.sum())
            if have >= n_surface:
                break
        def visible(get) -> np.ndarray:
            return np.concatenate([get(cand)[seen] for cand, seen, _ in kept])

        pts, nrm = visible(lambda c: c.points), visible(lambda c: c.normals)
        sid, face, bary = visible(lambda c: c.surface), visible(lambda c: c.face), \
            visible(lambda c: c.bary)
        cam_of = np.concatenate([cam[seen] for _, seen, cam in kept])
        n = min(n_surface, len(pts))
        keep = rng.permutation(len(pts))[:n]  # candidates come grouped by surface
        pts, nrm, sid, cam_of, face, bary = (a[keep] for a in (pts, nrm, sid, cam_of, face, bary))
        cam_pos = np.stack([c.position for c in cams])[cam_of]
        ray = pts - cam_pos
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        nrm = np.where(((nrm * ray).sum(1) > 0)[:, None], -nrm, nrm)  # face the camera
        noisy = pts + rng.normal(scale=settings.noise_sigma, size=(n, 1)) * ray
        labels = np.array([s.label for s in surfaces])[sid]
        surface_id = np.array([s.surface_id for s in surfaces])[sid]
        albedo = np.zeros((n, 3))
        for s_index, surf in enumerate(surfaces):
            mask = sid == s_index
            if mask.any():
                coords = np.einsum("nk,nkj->nj", bary[mask],
                                   surf.albedo_coords[surf.faces[face[mask]]])
                albedo[mask] = _albedo(surf.label, coords, self.subject,
                                       inner=surf.layer % 2 == 1, rng=rng)
        t = k / settings.fps
        angle = self.light_phase + 2 * math.pi * 0.15 * t
        light = np.array([math.cos(angle), 0.8, math.sin(angle)])
        colors = shade(albedo, nrm, light / np.linalg.norm(light), rng, self.ambient)
        # outliers
        n_out = settings.points - n
        lo, hi = noisy.min(0) - 0.15, noisy.max(0) + 0.15
        out_pts = rng.uniform(lo, hi, size=(n_out, 3))
        out_col = np.repeat(rng.integers(40, 200, size=(n_out, 1)), 3, 1).astype(np.uint8)
        order = rng.permutation(settings.points)
        all_pts = np.concatenate([noisy, out_pts])[order].astype(np.float32)
        all_col = np.concatenate([colors, out_col])[order]
        gt = {
            "labels": np.concatenate([labels, -np.ones(n_out, int)])[order].astype(np.int16),
            "surface": np.concatenate([surface_id, -np.ones(n_out, int)])[order].astype(np.int8),
            "clean_points": np.concatenate([pts, out_pts])[order].astype(np.float32),
            "outlier": np.concatenate([np.zeros(n, bool), np.ones(n_out, bool)])[order],
            "pose": self.poses[k].astype(np.float32), "transl": transl.astype(np.float32),
            "body_vertices": body.astype(np.float32), "time": np.float64(t),
            "light": light.astype(np.float32),
            "cameras": np.stack([c.position for c in cams]).astype(np.float32),
        }
        for g, verts in zip(self.subject.garments, garments):
            gt[f"garment_{g.name}"] = verts.astype(np.float32)
        return Scan(points=all_pts, colors=all_col), gt

    # ----- writing ------------------------------------------------------------------------
    def subject_arrays(self) -> dict[str, np.ndarray]:
        s = self.subject
        arrays = {"betas": s.betas.astype(np.float32), "detail": s.detail.astype(np.float32),
                  "rest_vertices": s.rest_vertices.astype(np.float32),
                  "poses": self.poses.astype(np.float32), "yaw": np.float64(self.yaw)}
        for g, (faces, sheet) in zip(s.garments, self.garment_faces):
            emb = g.embedding @ s.rest.subdivision  # onto body model vertices
            emb = emb.tocoo()
            arrays[f"garment_{g.name}_faces"] = faces.astype(np.int32)
            arrays[f"garment_{g.name}_sheet"] = sheet
            arrays[f"garment_{g.name}_embedding"] = np.stack(
                [emb.row, emb.col]).astype(np.int32)
            arrays[f"garment_{g.name}_embedding_weights"] = emb.data.astype(np.float32)
            for ring, loop in g.rings.items():
                arrays[f"garment_{g.name}_ring_{ring}"] = loop.astype(np.int32)
        return arrays

    def description(self) -> dict[str, Any]:
        s = self.subject
        return {
            "clothcap_torch": __version__, "generator": "clothcap_torch.synth",
            "settings": asdict(self.settings), "garment_config": self.config.name,
            "label_names": list(self.config.label_names), "ignore_label": -1,
            "units": "m", "up_axis": "+y", "fps": self.settings.fps,
            "body_model": {"name": self.model.name,
                           "fingerprint": self.model.data.fingerprint()},
            "facing_yaw_rad": self.yaw,
            "skin_tone": s.skin_tone.round(4).tolist(),
            "garments": [{"name": g.name, "type": g.params.type, "vertices": g.num_vertices,
                          "rings": sorted(g.rings), "thickness_m": g.params.thickness,
                          "base_ease_m": g.params.base_ease, "hem_ease_m": g.params.hem_ease,
                          "hem": g.params.hem,
                          "look": {k: (v.round(4).tolist() if isinstance(v, np.ndarray) else v)
                                   for k, v in look.items()}}
                         for g, look in zip(s.garments, s.appearance)],
            "scanner": {"cameras": 24, "noise_sigma_m": self.settings.noise_sigma,
                        "outlier_fraction": self.settings.outlier_fraction},
            "detail_rms_m": float(np.sqrt((s.detail ** 2).sum(1).mean())),
            "files": dict(GROUND_TRUTH),
        }


def synthesize(out: str | Path, settings: SynthConfig | None = None, force: bool = False,
               progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Write a synthetic sequence folder (see the module docstring); finished frames are kept
    on a rerun with the same settings."""
    out = Path(out)
    settings = settings or SynthConfig()
    config = load_garment_config(settings.garments)
    gen = Generator(config, settings)
    gt_dir = out / "ground_truth"
    write_json(gt_dir / "gt.json", gen.description())
    write_npz(gt_dir / GROUND_TRUTH["subject"], **gen.subject_arrays())
    scale = UNIT_SCALE[settings.units]
    frames, written = [], []
    for k in range(settings.frames):
        scan_name = f"scans/{frame_name(k)}.ply"
        scan_path, gt_path = out / scan_name, ground_truth_path(gt_dir, k)
        frames.append({"frame_id": k, "scan": {"path": scan_name, "format": "ply"}})
        if not force and scan_path.exists() and gt_path.exists():
            continue
        scan, gt = gen.scan_frame(k)
        write_npz(gt_path, **gt)
        scan.points = (scan.points / scale).astype(np.float32)
        write_scan_ply(scan_path, scan)
        written.append(k)
        if progress is not None:
            progress(k)
    minimal_path = out / "minimal" / "scan.ply"
    if force or not minimal_path.exists() or not (gt_dir / "minimal.npz").exists():
        scan, gt = gen.scan_frame(0, dressed=False)
        write_npz(gt_dir / "minimal.npz", **gt)
        scan.points = (scan.points / scale).astype(np.float32)
        write_scan_ply(minimal_path, scan)
    manifest = {
        "schema_version": "1.0", "name": out.name, "fps": settings.fps, "units": settings.units,
        "up_axis": "+y",
        "source": {"dataset": "generic", "subject": f"synthetic_seed{settings.seed}"},
        "garments": config.name, "label_set": {"names": list(config.label_names),
                                               "ignore_index": -1},
        "ground_truth": "ground_truth", "frames": frames,
        "minimal_scan": {"path": "minimal/scan.ply", "format": "ply"},
    }
    write_json(out / "sequence.json", manifest)
    return {"out": str(out), "frames": settings.frames, "written": written,
            "garments": config.name}
