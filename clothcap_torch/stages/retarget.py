"""Undressing and retargeting captured clothing (paper section 5.4, Eq. 22-25; 6.2-6.5).

Every shape lives in the body model's rest pose and is posed by the body model's skinning
(``C(., theta)``, Eq. 8) with the joints ``J(beta_mcs)`` of the minimally clothed shape:

1. **Minimally clothed shape** ``N_bar_mcs = T(beta) + D`` (:meth:`Undresser.mcs_from_frames`):
   on a minimally clothed scan (started from the single-mesh stage's model-only fit,
   :func:`mcs_from_scan`), or, without one, over several tracked frames: on their visible skin,
   inside the cloth and pulled out to where it is tight (:mod:`..energies.shape`).
2. **Undressed shape per frame** ``N_bar_k = N_bar_mcs + D_dyna_k`` (Eq. 22,
   :meth:`Undresser.undress_frame`): inside frame k's cloth, on its visible skin, close to the
   MCS. ``D_dyna_k`` are the dynamic shape displacements.
3. **Cloth displacements** ``D_cloth_k^g = G_bar_k^g - U^g N_bar_k`` (Eq. 23): ``G_bar_k^g``
   is garment g of the multi-cloth alignment unposed with the MCS's joints, ``U^g`` the
   garment-to-body association (each garment vertex's closest point on the MCS, barycentric).
4. **Dressing** a target body ``N_bar_t`` (:func:`dress_frame`): ``N_bar_t + D_dyna_k``
   (Eq. 24) and ``U^g (N_bar_t + D_dyna_k) + D_cloth_k^g`` (Eq. 25), posed with the captured
   ``theta_k`` or a new pose, then interpenetrations resolved
   (:func:`resolve_interpenetration`: garments out of the body, each outer garment outside the
   ones beneath). Retargeting the subject onto itself gives back its multi-cloth alignment.

Outputs of ``clothcap undress OUT`` (its manifest ``OUT/undress/run.json``)::

    OUT/undress/mcs.npz, mcs.ply        the MCS in the rest pose (vertices, betas, how found)
    OUT/undress/garments.npz            per garment: rest template, faces, weights, the
                                        association U (face, barycentrics), vertex colours
    OUT/undress/frames/frame_<id>.npz   pose, transl, undressed (N_bar_k), d_dyna,
                                        <garment>__d_cloth, <garment>__rest (G_bar_k)
    OUT/undress/frames/frame_<id>_body.ply  the posed undressed shape N_k
    OUT/undress/uv/<garment>.npz, .obj      the garment's UV layout (xatlas, texel-centred)
    OUT/undress/frames/frame_<id>_<garment>_d_cloth.exr  D_cloth baked into that layout
                                        (float32 channels X, Y, Z, metres, rest pose)
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pykdtree.kdtree import KDTree

from ..body import BodyModel
from ..body.priors import sample_adult_betas
from ..config import Config, RetargetConfig
from ..energies.shape import (offset_laplacian, offset_magnitude, outside_cloth,
                              signed_cloth_distance, tight_to_cloth)
from ..energies.terms import data_term, geman_mcclure
from ..errors import ClothCapError
from ..geometry.closest import (MeshIndex, SurfaceIndex, closest_on_mesh,
                                closest_point_on_triangles)
from ..geometry.uv import bake
from ..io.exr import write_vector_map
from ..io.schema import read_arrays
from ..io.sequence import load_sequence
from ..io.writer import locks_output, write_npz, write_ply
from .multi_cloth import Part, parts_from_arrays
from .single_mesh import Topology, find_correspondences, make_lbfgs, _lbfgs


class RetargetError(ClothCapError):
    """Undressing or retargeting cannot run on what it was given."""


# ----- the garments in the rest pose -----------------------------------------------------------
@dataclass
class CapturedGarment:
    """One captured garment (a multi-cloth part other than the skin), ready to dress bodies.

    Attributes (Vg garment vertices, V body vertices):
        part: the multi-cloth part (faces, skinning weights, source vertices, rings);
        face, bary: (Vg,), (Vg, 3) the association U: each vertex's closest point on the MCS
            (a face of the body's surface faces and its barycentrics);
        colours: (Vg, 3) uint8 from the template frame's scan.
    """

    part: Part
    face: np.ndarray
    bary: np.ndarray
    colours: np.ndarray

    @property
    def name(self) -> str:
        return self.part.name

    def attach(self, rest_body: torch.Tensor, body_faces: torch.Tensor) -> torch.Tensor:
        """``U^g N_bar`` (B, Vg, 3): the associated points on rest bodies (B, V, 3)."""
        tri = rest_body[:, body_faces[torch.as_tensor(self.face, device=rest_body.device)]]
        bary = torch.as_tensor(self.bary, dtype=rest_body.dtype, device=rest_body.device)
        return (bary[None, :, :, None] * tri).sum(2)


def vertex_colours(vertices: np.ndarray, points: np.ndarray, colours: np.ndarray | None,
                   k: int = 8) -> np.ndarray:
    """(Vg, 3) uint8: the median colour of each vertex's ``k`` nearest scan points (their own
    label's); grey where the scan had no colours."""
    if colours is None or len(points) == 0:
        return np.full((len(vertices), 3), 160, np.uint8)
    k = min(k, len(points))
    _, idx = KDTree(points.astype(np.float64)).query(vertices.astype(np.float64), k=k)
    idx = idx.reshape(len(vertices), k)
    return np.median(colours[idx].astype(np.float64), axis=1).round().astype(np.uint8)


# ----- the undressed shapes ----------------------------------------------------------------
@dataclass
class ClothTarget:
    """Frame k's cloth as seen by the covered body vertices: closest points ``closest``
    (C, 3) on the garments, outward normals ``normals`` (C, 3) and which covered vertices are
    near enough to count, ``near`` (C,) bool."""

    closest: torch.Tensor
    normals: torch.Tensor
    near: torch.Tensor


class Undresser:
    """Minimally clothed and undressed shapes of one subject (paper 5.4)."""

    def __init__(self, model: BodyModel, config: RetargetConfig, covered: np.ndarray) -> None:
        config.validate()
        self.model = model
        self.config = config
        self.topology = Topology.of(model, 1.0)
        ref = model.v_template
        self.covered = torch.as_tensor(np.flatnonzero(covered), device=ref.device)
        usable = ~covered if model.data.interior_mask is None else (
            ~covered & ~model.data.interior_mask)
        self.skin_ids = torch.as_tensor(np.flatnonzero(usable), device=ref.device)

    # ----- correspondences ---------------------------------------------------------------
    def cloth_target(self, body: torch.Tensor, garments: list[tuple[np.ndarray, np.ndarray]]
                     ) -> ClothTarget | None:
        """The closest points on the union of the posed garments ``[(vertices, faces)]`` of
        the covered vertices of ``body`` (V, 3), normals oriented like the body's; None
        without garments (a minimally clothed scan)."""
        if not garments:
            return None
        ref = body
        offset, verts, faces = 0, [], []
        for v, f in garments:
            verts.append(np.asarray(v, np.float64))
            faces.append(np.asarray(f, np.int64) + offset)
            offset += len(v)
        cloth = torch.as_tensor(np.concatenate(verts), dtype=ref.dtype, device=ref.device)
        cloth_faces = torch.as_tensor(np.concatenate(faces), device=ref.device)
        with torch.no_grad():
            mine = body.detach()[self.covered]
            ids = torch.as_tensor(MeshIndex(cloth.cpu(), cloth_faces.cpu()).nearest_faces(
                mine.cpu()), device=ref.device)
            tri = cloth[cloth_faces[ids]]
            closest, _ = closest_point_on_triangles(mine, tri)
            normal = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            normal = normal / normal.norm(dim=1, keepdim=True).clamp(min=1e-15)
            own = _vertex_normals(body.detach(), self.topology.surface_faces)[self.covered]
            normal = torch.where(((normal * own).sum(1) < 0)[:, None], -normal, normal)
            near = (closest - mine).norm(dim=1) < self.config.cloth_radius
        return ClothTarget(closest, normal, near)

    def _terms(self, posed: torch.Tensor, skin: torch.Tensor | None, corr: Any,
               cloth: ClothTarget | None, tight: bool, sigma: float,
               reverse: tuple[torch.Tensor, torch.Tensor] | None = None
               ) -> dict[str, torch.Tensor]:
        c = self.config
        terms: dict[str, torch.Tensor] = {}
        if skin is not None and len(skin):
            terms["skin"] = c.w_skin * data_term(skin, posed, self.topology.surface_faces,
                                                 corr.face_ids, corr.bary, sigma, corr.valid)
        if reverse is not None and c.w_skin_reverse > 0:
            ids, targets = reverse
            sq = ((posed[ids] - targets) ** 2).sum(-1)
            terms["skin_reverse"] = c.w_skin_reverse * geman_mcclure(sq, sigma).mean()
        if cloth is None:
            return terms
        body = posed[self.covered][cloth.near]
        if len(body):
            terms["outside"] = c.w_outside * outside_cloth(body, cloth.closest[cloth.near],
                                                           cloth.normals[cloth.near])
            if tight:
                terms["tight"] = c.w_tight * tight_to_cloth(
                    body, cloth.closest[cloth.near], cloth.normals[cloth.near], c.tight_sigma)
        return terms

    def _reverse(self, posed: torch.Tensor, skin: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The reverse skin correspondences: the uncovered vertices of ``posed`` (V, 3) and
        their nearest skin scan points (no_grad); with the skin term they make the data term
        two-sided, so the body cannot grow where the scan has no point (robust, with the
        round's bandwidth: a sole on the floor, far from every point, costs little)."""
        if not len(skin):
            return None
        ids = self.skin_ids
        _, nearest = KDTree(skin.detach().cpu().numpy().astype(np.float64)).query(
            posed.detach()[ids].cpu().numpy().astype(np.float64))
        return ids, skin[torch.as_tensor(nearest.astype(np.int64), device=skin.device)]

    def _skin_subset(self, skin: np.ndarray, seed: int) -> torch.Tensor:
        ref = self.model.v_template
        if len(skin) > self.config.skin_points:
            skin = skin[np.random.default_rng(seed).choice(len(skin), self.config.skin_points,
                                                           replace=False)]
        return torch.as_tensor(skin, dtype=ref.dtype, device=ref.device)

    # ----- the MCS from the sequence ---------------------------------------------------------
    def mcs_from_frames(self, frames: list["FrameCloth"], betas: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor, list[dict[str, float]]]:
        """The MCS ``T(beta) + D`` (1, V, 3) and ``beta`` (1, S), from ``betas`` (1, S): on the
        skin points of ``frames``, inside their cloth and pulled out to where it is tight (a
        minimally clothed scan is one frame with no garments, all of it skin). Each frame's
        pose is refined with it, held near its start by ``w_pose``; one round per bandwidth of
        ``mcs_sigmas``, coarse to fine."""
        c, topo, model = self.config, self.topology, self.model
        beta = betas.detach().clone().requires_grad_(True)
        detail = torch.zeros_like(model.v_template)[None].requires_grad_(True)
        poses = [f.pose.detach().clone().requires_grad_(True) for f in frames]
        transls = [f.transl.detach().clone().requires_grad_(True) for f in frames]
        skins = [self._skin_subset(f.skin, i) for i, f in enumerate(frames)]
        optimizer = make_lbfgs([beta, detail, *poses, *transls], c.mcs_iterations)
        history = []
        for sigma in c.mcs_sigmas:
            with torch.no_grad():
                rest = model.shape(beta)[0] + detail
                posed = [model.pose_vertices(rest, beta, p, t)[0]
                         for p, t in zip(poses, transls)]
                corr = [find_correspondences(s, p, topo.surface_faces, 0.05)
                        for s, p in zip(skins, posed)]
                cloth = [self.cloth_target(p, f.garments) for p, f in zip(posed, frames)]
                reverse = [self._reverse(p, s) for p, s in zip(posed, skins)]

            def energy(sigma: float = sigma) -> dict[str, torch.Tensor]:
                rest = model.shape(beta)[0] + detail
                total: dict[str, torch.Tensor] = {}
                for f, p, t, s, co, cl, rv in zip(frames, poses, transls, skins, corr, cloth,
                                                  reverse):
                    posed = model.pose_vertices(rest, beta, p, t)[0]
                    for k, v in self._terms(posed, s, co, cl, True, sigma, rv).items():
                        total[k] = total.get(k, 0.0) + v / len(frames)
                    total["pose"] = total.get("pose", 0.0) + c.w_pose * (
                        (p - f.pose) ** 2).sum() / len(frames)
                total["detail"] = c.w_detail * offset_magnitude(detail[0])
                total["laplacian"] = c.w_laplacian * offset_laplacian(detail[0], topo.edges,
                                                                      topo.degree)
                total["shape_prior"] = c.w_shape_prior * (beta ** 2).sum()
                return total

            terms, _, _ = _lbfgs(optimizer, energy)
            history.append({k: float(v) for k, v in terms.items()})
        with torch.no_grad():
            rest = model.shape(beta)[0] + detail
        return rest.detach(), beta.detach(), history

    # ----- one frame -------------------------------------------------------------------------
    def undress_frame(self, mcs: torch.Tensor, betas: torch.Tensor, frame: "FrameCloth",
                      start: torch.Tensor | None = None, seed: int = 0
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[dict[str, float]]]:
        """``N_bar_k`` (1, V, 3) in the rest pose: inside ``frame``'s cloth, on its skin, close
        to the MCS ``mcs`` (1, V, 3) (Eq. 22: ``D_dyna_k = N_bar_k - N_bar_mcs``); warm
        started from ``start`` (the previous frame's, or the MCS). The pose and translation
        are refined with it, held near the tracking's by ``w_pose``: the tracking posed the
        single-mesh fit's skeleton, and on the MCS's joints its hands and feet land a little
        off (measured: 8 mm on the left hand without the refinement). Returns ``N_bar_k``,
        the pose (1, P), the translation (1, 3) and the energies of every round."""
        c, topo, model = self.config, self.topology, self.model
        dyna = ((start - mcs) if start is not None else torch.zeros_like(mcs)).detach().clone()
        pose, transl = frame.pose.detach().clone(), frame.transl.detach().clone()
        for p in (dyna, pose, transl):
            p.requires_grad_(True)
        skin = self._skin_subset(frame.skin, seed)
        optimizer = make_lbfgs([dyna, pose, transl], c.undress_iterations)
        history = []
        for sigma in c.undress_sigmas:
            with torch.no_grad():
                posed = model.pose_vertices(mcs + dyna, betas, pose, transl)[0]
                corr = find_correspondences(skin, posed, topo.surface_faces, 0.05)
                cloth = self.cloth_target(posed, frame.garments)
                reverse = self._reverse(posed, skin)

            def energy(sigma: float = sigma) -> dict[str, torch.Tensor]:
                posed = model.pose_vertices(mcs + dyna, betas, pose, transl)[0]
                terms = self._terms(posed, skin, corr, cloth, False, sigma, reverse)
                terms["mcs"] = c.w_mcs * offset_magnitude(dyna[0])
                terms["laplacian"] = c.w_laplacian * offset_laplacian(dyna[0], topo.edges,
                                                                      topo.degree)
                terms["pose"] = c.w_pose * ((pose - frame.pose) ** 2).sum()
                return terms

            terms, _, _ = _lbfgs(optimizer, energy)
            history.append({k: float(v) for k, v in terms.items()})
        return (mcs + dyna).detach(), pose.detach(), transl.detach(), history

    def outside_share(self, posed: torch.Tensor, frame: "FrameCloth", tolerance: float = 0.002
                      ) -> float:
        """Share of the covered vertices near the cloth that lie outside it by more than
        ``tolerance`` (m)."""
        cloth = self.cloth_target(posed, frame.garments)
        s = signed_cloth_distance(posed[self.covered], cloth.closest, cloth.normals)[cloth.near]
        return float((s > tolerance).to(torch.float64).mean()) if len(s) else 0.0


def _vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    tri = vertices[faces]
    fn = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = torch.zeros_like(vertices)
    for k in range(3):
        normals.index_add_(0, faces[:, k], fn)
    return normals / normals.norm(dim=1, keepdim=True).clamp(min=1e-15)


@dataclass
class FrameCloth:
    """What undressing needs of one tracked frame: pose (1, P), transl (1, 3), the posed
    garments ``[(vertices (Vg, 3), faces (Fg, 3))]`` and the skin's scan points (N, 3)."""

    frame_id: int
    pose: torch.Tensor
    transl: torch.Tensor
    garments: list[tuple[np.ndarray, np.ndarray]]
    skin: np.ndarray


# ----- the MCS from a minimally clothed scan -------------------------------------------------
def mcs_from_scan(points: np.ndarray, model: BodyModel, config: Config,
                  undresser: Undresser) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """The MCS of a minimally clothed scan (N, 3), metres: the single-mesh stage's model-only
    fit (global alignment, then pose and shape, paper 5.1) starts ``T(beta) + D`` on every
    scan point (:meth:`Undresser.mcs_from_frames` with one frame, no cloth). Returns the rest
    vertices (1, V, 3), betas (1, S) and statistics."""
    from ..geometry.metrics import scan_to_mesh
    from .single_mesh import SingleMeshAligner

    ref = model.v_template
    pts = torch.as_tensor(points, dtype=ref.dtype, device=ref.device)
    aligner = SingleMeshAligner(model, config.align)
    state = aligner.fit_model(aligner.subset(pts))
    frame = FrameCloth(-1, state.pose.detach(), state.transl.detach(), [], points)
    rest, betas, history = undresser.mcs_from_frames([frame], state.betas.detach())
    with torch.no_grad():
        posed = model.pose_vertices(rest, betas, state.pose, state.transl)[0]
    residual = scan_to_mesh(pts, posed, aligner.topology.surface_faces)
    stats = {"scan_to_mesh_mean_mm": float(residual.mean() * 1e3), "energies": history}
    return rest, betas, stats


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
    that went too far). ``rounds`` passes. Returns the new vertices."""
    skin = SurfaceIndex(body, body_faces)
    out = [np.array(v, np.float64) for v, _ in garments]
    for _ in range(rounds):
        moved = 0
        for g, (_, faces) in enumerate(garments):
            depth, normal = skin.depth(out[g])
            inside = depth > 0
            out[g][inside] += (depth[inside] + margin)[:, None] * normal[inside]
            moved += int(inside.sum())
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
    return out


def _signed_offset(points: np.ndarray, surface: SurfaceIndex, skin: SurfaceIndex,
                   reach: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How far points (N, 3) lie outside a garment ``surface`` along its normal turned away
    from the body ``skin`` (N,), that normal (N, 3), and which points count: within ``reach``
    of it and closest to a point inside one of its triangles (not on an edge, where a garment
    ends)."""
    face, bary, dist, closest = surface.closest(points)
    n = surface.normals[face]
    _, body_normal = skin.depth(closest)
    n = np.where(((n * body_normal).sum(1) < 0)[:, None], -n, n)
    s = ((points - closest) * n).sum(1)
    return s, n, (dist < reach) & _interior(bary)


def _interior(bary: np.ndarray) -> np.ndarray:
    """Closest points strictly inside their triangle (not on an edge, where a garment ends)."""
    return bary.min(axis=1) > 1e-6


def garment_body_distance(garment: np.ndarray, skin: SurfaceIndex) -> float:
    """Mean distance (m) of garment vertices (Vg, 3) to the body surface ``skin``."""
    return float(skin.closest(garment)[2].mean())


# ----- the stage driver -------------------------------------------------------------------
ARTIFACTS: dict[str, dict[str, Any]] = {
    "mcs": {"path": "undress/mcs.npz", "format": "npz",
            "description": "the minimally clothed shape in the rest pose: vertices (V, 3), "
                           "faces, betas, source (scan or sequence)"},
    "mcs_mesh": {"path": "undress/mcs.ply", "format": "ply",
                 "description": "the minimally clothed shape (rest pose)"},
    "garments": {"path": "undress/garments.npz", "format": "npz",
                 "description": "per garment <g>__rest (template), __faces, __weights, "
                                "__source, __face and __bary (association U to the MCS), "
                                "__colours; names"},
    "undressed": {"path": "undress/frames/frame_{frame:06d}.npz", "format": "npz",
                  "description": "pose, transl, undressed (N_bar_k), d_dyna (Eq. 22), "
                                 "<g>__d_cloth (Eq. 23), <g>__rest (G_bar_k)"},
    "body_mesh": {"path": "undress/frames/frame_{frame:06d}_body.ply", "format": "ply",
                  "description": "the posed undressed shape N_k"},
    "uv_layout": {"path": "undress/uv/{garment}.npz", "format": "npz",
                  "description": "a garment's UV layout: uv (A, 2) at texel centres, vertex "
                                 "(A,) its mesh vertex, faces (F, 3) into uv, resolution"},
    "uv_mesh": {"path": "undress/uv/{garment}.obj", "format": "obj",
                "description": "the garment's rest template with its UV layout (vt)"},
    "displacement_map": {"path": "undress/frames/frame_{frame:06d}_{garment}_d_cloth.exr",
                         "format": "exr",
                         "description": "D_cloth of one garment and frame in its UV layout: "
                                        "float32 channels X, Y, Z in metres (rest pose)"},
}


def _path(out: Path, artifact: str, frame_id: int | None = None, garment: str | None = None
          ) -> Path:
    return out / ARTIFACTS[artifact]["path"].format(frame=frame_id, garment=garment)


def garment_layouts(out: Path, garments: list["CapturedGarment"], resolution: int
                    ) -> dict[str, tuple[Any, Any]]:
    """Each garment's UV layout and raster: read from ``OUT/undress/uv/`` or made (xatlas on
    its rest template) and written there with an OBJ for DCC tools."""
    from ..geometry.uv import UVLayout, obj_with_uvs, rasterize, uv_layout
    from ..io.writer import atomic_path

    layouts = {}
    for g in garments:
        path = _path(out, "uv_layout", garment=g.name)
        if path.is_file():
            with np.load(path) as data:
                layout = UVLayout.from_arrays(dict(data))
        else:
            layout = uv_layout(g.part.rest, g.part.faces, resolution)
            with atomic_path(_path(out, "uv_mesh", garment=g.name)) as tmp:
                tmp.write_text(obj_with_uvs(g.part.rest, layout))
            write_npz(path, **layout.to_arrays())
        layouts[g.name] = (layout, rasterize(layout))
    return layouts


def read_cloth_displacements(out: str | Path, garment: str, frame_id: int) -> np.ndarray:
    """D_cloth (Vg, 3) of ``garment`` in frame ``frame_id``, read back from its EXR map."""
    from ..geometry.uv import UVLayout, vertex_values
    from ..io.exr import read_vector_map

    out = Path(out)
    layout_path = _path(out, "uv_layout", garment=garment)
    if not layout_path.is_file():
        raise RetargetError(f"no UV layout of garment {garment!r} in {out}",
                            fix="run `clothcap undress` first")
    with np.load(layout_path) as data:
        layout = UVLayout.from_arrays(dict(data))
    image, _ = read_vector_map(_path(out, "displacement_map", frame_id, garment))
    return vertex_values(layout, image, int(layout.vertex.max()) + 1)


def _tracked(out: Path, model: BodyModel) -> tuple[Any, list[Part], np.ndarray, dict[int, str]]:
    """The sequence, the multi-cloth parts, the tracking's betas and each frame's status."""
    from ..io.layout import load_stage_run, stage_manifest

    run = load_stage_run(stage_manifest(out, "track_garments"), model,
                         f"clothcap track-garments {out}")
    with np.load(out / "garments" / "template.npz") as data:
        arrays = dict(data)
    seq = load_sequence(run["input"]["manifest"])
    status = {f["frame_id"]: f["status"] for f in run["frames"]}
    return seq, parts_from_arrays(arrays), arrays["betas"], status


def frame_cloth(out: Path, frame_id: int, parts: list[Part], points: np.ndarray,
                model: BodyModel) -> FrameCloth:
    """Frame ``frame_id``'s tracked garments, pose and skin points (``points`` its scan)."""
    ref = model.v_template
    data = read_arrays(out / "garments" / "frames" / f"frame_{frame_id:06d}.npz",
                       ("pose", "transl", *(f"{p.name}__vertices" for p in parts)),
                       f"clothcap track-garments {out}")
    seg = read_arrays(out / "segmentation" / "frames" / f"frame_{frame_id:06d}.npz",
                      ("point_labels",), f"clothcap segment {out}")
    t = lambda a: torch.as_tensor(a, dtype=ref.dtype, device=ref.device)[None]  # noqa: E731
    garments = [(data[f"{p.name}__vertices"], p.faces) for p in parts if p.label > 0]
    return FrameCloth(frame_id, t(data["pose"]), t(data["transl"]), garments,
                      points[seg["point_labels"] == 0])


def covered_vertices(parts: list[Part], model: BodyModel) -> np.ndarray:
    """(V,) bool: body vertices under cloth (not in the skin part, not interior)."""
    skin = [p for p in parts if p.label == 0]
    covered = np.ones(model.num_vertices, bool)
    if skin:
        covered[skin[0].source[skin[0].source >= 0]] = False
    if model.data.interior_mask is not None:
        covered &= ~model.data.interior_mask
    return covered


@locks_output
def undress_sequence(out: str | Path, model: BodyModel, config: Config,
                     mcs_scan: str | Path | None = None, from_sequence: bool = False,
                     force: bool = False, workers: int = 1, fail_fast: bool = False
                     ) -> dict[str, Any]:
    """``clothcap undress OUT``: the MCS (from ``mcs_scan``, else the sequence manifest's
    ``minimal_scan``, else, or when ``from_sequence``, estimated from the tracked frames),
    every tracked frame's undressed shape and the displacements D_dyna and D_cloth (see the
    module docstring)."""
    from ..io.scans import read_scan
    from ..io.layout import stage_manifest
    from .sequence import RunManifest, drive_frames

    out = Path(out)
    seq, parts, track_betas, status = _tracked(out, model)
    ref = model.v_template
    garment_parts = [p for p in parts if p.label > 0]
    if not garment_parts:
        raise RetargetError(f"{out}: the multi-cloth alignment has no garment",
                            fix="track garments with a configuration that names some")
    ids = [f.frame_id for f in seq.frames]
    done = [i for i in ids if status.get(i) == "done"]
    if not done:
        raise RetargetError(f"{out}: no tracked frame", fix="run `clothcap track-garments`")
    source = "sequence"
    if mcs_scan is not None and from_sequence:
        raise RetargetError("a minimally clothed scan and an estimate from the sequence were "
                            "both asked for", fix="pass --mcs-scan or --mcs-from-sequence")
    if mcs_scan is not None:
        if not Path(mcs_scan).is_file():
            raise RetargetError(f"minimally clothed scan {mcs_scan} does not exist",
                                expected="a PLY, OBJ or NPZ scan of the subject",
                                fix="check the --mcs-scan path")
        source = str(Path(mcs_scan).resolve())
    elif seq.minimal_scan is not None and not from_sequence:
        source = str(seq.minimal_scan.scan)
    run = RunManifest(stage_manifest(out, "undress"), seq.manifest, ids, seq.fps,
                      seq.label_names, model, config, force, stage="undress",
                      artifacts=ARTIFACTS, inputs={"mcs": source})
    undresser = Undresser(model, config.retarget, covered_vertices(parts, model))
    body_faces = undresser.topology.surface_faces
    mcs_path = _path(out, "mcs")
    if force or not mcs_path.is_file():
        if source != "sequence":
            scan = (read_scan(mcs_scan, units=seq.units, up_axis=seq.up_axis)
                    if mcs_scan is not None else seq.read_minimal_scan())
            mcs, betas, stats = mcs_from_scan(scan.points, model, config, undresser)
        else:
            chosen = np.unique(np.linspace(0, len(done) - 1, config.retarget.mcs_frames)
                               .round().astype(int))
            frames = [frame_cloth(out, done[i], parts,
                                  seq.read_frame(ids.index(done[i])).points, model)
                      for i in chosen]
            betas0 = torch.as_tensor(track_betas, dtype=ref.dtype, device=ref.device)[None]
            mcs, betas, history = undresser.mcs_from_frames(frames, betas0)
            stats = {"frames": [f.frame_id for f in frames], "energies": history}
        write_npz(mcs_path, vertices=mcs[0].cpu().numpy().astype(np.float32),
                  faces=model.data.faces.astype(np.int32),
                  betas=betas[0].cpu().numpy().astype(np.float32), source=np.array(source),
                  stats=np.array(json.dumps(stats)))
        write_ply(_path(out, "mcs_mesh"), mcs[0].cpu().numpy(), model.data.faces)
    with np.load(mcs_path) as data:
        mcs = torch.as_tensor(data["vertices"], dtype=ref.dtype, device=ref.device)[None]
        betas = torch.as_tensor(data["betas"], dtype=ref.dtype, device=ref.device)[None]
    garments_path = _path(out, "garments")
    captured: list[CapturedGarment] | None = None
    if not force and garments_path.is_file():
        captured = load_captured_garments(garments_path, parts)

    layouts = garment_layouts(out, captured, config.retarget.uv_resolution) if captured else None
    previous: torch.Tensor | None = None
    start = 0
    if not force:
        for i in ids:
            if run.frame(i)["status"] == "done" and _path(out, "undressed", i).is_file():
                with np.load(_path(out, "undressed", i)) as data:
                    previous = torch.as_tensor(data["undressed"], dtype=ref.dtype,
                                               device=ref.device)[None]
            elif run.frame(i)["status"] != "failed":
                break
            start += 1
    run.write()

    def process(item: dict[str, Any]) -> tuple[dict[str, Any], dict[str, str]]:
        nonlocal previous, captured, layouts
        frame_id = item["frame_id"]
        if status.get(frame_id) != "done":
            raise RetargetError(f"frame {frame_id} has no multi-cloth alignment",
                                got=f"track-garments status {status.get(frame_id)}",
                                fix="rerun `clothcap track-garments` for it")
        points = item["points"].numpy()
        frame = frame_cloth(out, frame_id, parts, points, model)
        began = time.perf_counter()
        undressed, pose, transl, history = undresser.undress_frame(mcs, betas, frame, previous,
                                                                   frame_id)
        if not (torch.isfinite(undressed).all() and torch.isfinite(pose).all()):
            raise RetargetError(f"frame {frame_id}: the undressed shape is not finite",
                                expected="finite vertices and pose", got="NaN or inf",
                                fix="check the frame's multi-cloth alignment")
        frame.pose, frame.transl = pose, transl
        rest_garments = {}
        with torch.no_grad():
            for p, (verts, _) in zip(garment_parts, frame.garments):
                g = torch.as_tensor(verts, dtype=ref.dtype, device=ref.device)[None]
                rest_garments[p.name] = model.unpose_points(
                    g, torch.as_tensor(p.weights, dtype=ref.dtype, device=ref.device),
                    torch.as_tensor(p.source, device=ref.device), betas, frame.pose,
                    frame.transl)
        if captured is None:   # the association U, from the first tracked frame
            seg = read_arrays(out / "segmentation" / "frames" / f"frame_{frame_id:06d}.npz",
                              ("point_labels",), f"clothcap segment {out}")
            labels = seg["point_labels"]
            colours = item.get("colors")
            colours = colours.numpy() if torch.is_tensor(colours) else colours
            captured = []
            for p, (verts, _) in zip(garment_parts, frame.garments):
                face, bary, _ = closest_on_mesh(rest_garments[p.name][0].cpu().numpy(),
                                                mcs[0].cpu().numpy(), body_faces.cpu().numpy())
                mine = labels == p.label
                captured.append(CapturedGarment(
                    p, face, bary, vertex_colours(verts, points[mine],
                                                  None if colours is None else colours[mine])))
            save_captured_garments(garments_path, captured)
            layouts = garment_layouts(out, captured, config.retarget.uv_resolution)
        arrays: dict[str, np.ndarray] = {
            "pose": frame.pose[0].cpu().numpy().astype(np.float32),
            "transl": frame.transl[0].cpu().numpy().astype(np.float32),
            "undressed": undressed[0].cpu().numpy().astype(np.float32),
            "d_dyna": (undressed - mcs)[0].cpu().numpy().astype(np.float32)}
        for g in captured:
            attached = g.attach(undressed, body_faces)
            arrays[f"{g.name}__rest"] = rest_garments[g.name][0].cpu().numpy().astype(
                np.float32)
            arrays[f"{g.name}__d_cloth"] = (rest_garments[g.name] - attached)[0].cpu().numpy(
                ).astype(np.float32)
        with torch.no_grad():
            posed = model.pose_vertices(undressed, betas, frame.pose, frame.transl)[0]
        for g in captured:
            layout, raster = layouts[g.name]
            write_vector_map(_path(out, "displacement_map", frame_id, g.name),
                             bake(layout, arrays[f"{g.name}__d_cloth"], raster),
                             {"garment": g.name, "frame_id": str(frame_id), "units": "m",
                              "quantity": "D_cloth (paper Eq. 23), rest pose",
                              "uv_layout": f"undress/uv/{g.name}.npz"})
        write_ply(_path(out, "body_mesh", frame_id), posed.cpu().numpy(), model.data.faces)
        write_npz(_path(out, "undressed", frame_id), **arrays)
        metrics = {"outside_cloth_share": undresser.outside_share(posed, frame),
                   "d_dyna_mean_mm": float((undressed - mcs)[0].norm(dim=1).mean() * 1e3),
                   "seconds_optimising": time.perf_counter() - began}
        for k, v in history[-1].items():
            metrics[f"energy_{k}"] = v
        previous = undressed
        return {"metrics": metrics}, {"outside": f"{metrics['outside_cloth_share']:.3f}"}

    results: dict[str, Any] = {"done": [], "failed": [], "skipped": ids[:start]}
    return drive_frames(run, seq, start, "undress", process, results, workers, fail_fast,
                        lambda: layouts is None)   # no frame can go on without the garments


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
        from ..io.layout import load_stage_run, stage_manifest

        out = Path(out)
        self.out, self.model, self.config = out, model, config
        run = load_stage_run(stage_manifest(out, "undress"), model, f"clothcap undress {out}")
        _, parts, _, _ = _tracked(out, model)
        ref = model.v_template
        t = lambda a: torch.as_tensor(np.asarray(a), dtype=ref.dtype, device=ref.device)  # noqa
        with np.load(_path(out, "mcs")) as data:
            self.mcs, self.mcs_betas = t(data["vertices"])[None], t(data["betas"])[None]
        garments = load_captured_garments(_path(out, "garments"), parts)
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
        data = read_arrays(_path(self.out, "undressed", frame_id), keys,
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

    def write(self, folder: Path, frame_id: int, body: np.ndarray, garments: list[np.ndarray],
              pose: torch.Tensor | None = None) -> None:
        """One dressed frame: ``frame_<id>_body.ply``, ``frame_<id>_<garment>.ply`` (vertex
        colours) and ``frame_<id>.npz`` (every vertex array), last."""
        name = f"frame_{frame_id:06d}"
        write_ply(folder / f"{name}_body.ply", body, self.model.data.faces)
        arrays = {"body": body.astype(np.float32)}
        for g, verts in zip(self.garments, garments):
            write_ply(folder / f"{name}_{g.name}.ply", verts, g.part.faces, g.colours)
            arrays[f"{g.name}__vertices"] = verts.astype(np.float32)
        if pose is not None:
            arrays["pose"] = pose[0].cpu().numpy().astype(np.float32)
        write_npz(folder / f"{name}.npz", **arrays)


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
    root = out / "retarget" / name
    summary_path = root / "retarget.json"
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
        folder = root / body_target.name
        records = doc["frames"].setdefault(body_target.name, {})
        for frame_id, source_frame, pose, transl in jobs:
            if not force and str(frame_id) in records and (
                    folder / f"frame_{frame_id:06d}.npz").is_file():
                continue
            body, garments, stats = dresser.dress(body_target, source_frame, pose, transl)
            dresser.write(folder, frame_id, body, garments, pose)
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


def save_captured_garments(path: Path, garments: list[CapturedGarment]) -> None:
    arrays: dict[str, np.ndarray] = {"names": np.array([g.name for g in garments])}
    for g in garments:
        arrays[f"{g.name}__rest"] = g.part.rest.astype(np.float32)
        arrays[f"{g.name}__faces"] = g.part.faces.astype(np.int32)
        arrays[f"{g.name}__weights"] = g.part.weights.astype(np.float32)
        arrays[f"{g.name}__source"] = g.part.source.astype(np.int32)
        arrays[f"{g.name}__face"] = g.face.astype(np.int32)
        arrays[f"{g.name}__bary"] = g.bary.astype(np.float32)
        arrays[f"{g.name}__colours"] = g.colours.astype(np.uint8)
    write_npz(path, **arrays)


def load_captured_garments(path: Path, parts: list[Part]) -> list[CapturedGarment]:
    by_name = {p.name: p for p in parts}
    with np.load(path) as data:
        names = [str(n) for n in data["names"]]
        missing = [n for n in names if n not in by_name]
        if missing:
            raise RetargetError(f"{path} names garments the multi-cloth template lacks",
                                got=str(missing), fix="rerun `clothcap undress --force`")
        return [CapturedGarment(by_name[n], data[f"{n}__face"].astype(np.int64),
                                data[f"{n}__bary"].astype(np.float64),
                                data[f"{n}__colours"]) for n in names]


__all__ = ["CapturedGarment", "Displacements", "Dresser", "FrameCloth", "RetargetError",
           "TargetBody", "Undresser", "covered_vertices", "dress_frame",
           "dressing_metrics", "garment_body_distance", "garment_layouts", "load_targets",
           "mcs_from_scan", "read_cloth_displacements", "read_pose_file", "reshape_target",
           "resolve_interpenetration", "retarget", "undress_sequence"]
