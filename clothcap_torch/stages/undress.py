"""Undressing and retargeting captured clothing (paper section 5.4, Eq. 22-25; 6.2-6.5).

Every shape lives in the body model's rest pose and is posed by the body model's skinning
(``C(., theta)``, Eq. 8) with the joints ``J(beta_mcs)`` of the minimally clothed shape:

1. **Minimally clothed shape** ``N_bar_mcs = T(beta) + D`` (:meth:`Undresser.mcs_from_frames`):
   on a minimally clothed scan (started from the single-mesh stage's model-only fit,
   :func:`.minimal_scan.mcs_from_scan`, fitted once a sequence), or, without one, over
   several tracked frames: on their visible skin, inside the cloth and pulled out to where it
   is tight (:mod:`..energies.shape`).
2. **Undressed shape per frame** ``N_bar_k = N_bar_mcs + D_dyna_k`` (Eq. 22,
   :meth:`Undresser.undress_frame`): inside frame k's cloth, on its visible skin, close to the
   MCS. ``D_dyna_k`` are the dynamic shape displacements. The pose is refined with it, held
   near the tracking's and its knees near their hinge (:func:`..energies.shape.knee_hinge`:
   under a long skirt the single mesh's knees bent sideways to fill it).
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from pykdtree.kdtree import KDTree

from ..body import BodyModel
from ..config import Config, RetargetConfig
from ..energies.shape import (knee_hinge, offset_laplacian, offset_magnitude, outside_cloth,
                              signed_cloth_distance, tight_to_cloth)
from ..energies.terms import data_term, geman_mcclure
from ..geometry.closest import (MeshIndex, closest_on_mesh, closest_point_on_triangles,
                                vertex_normals)
from ..geometry.uv import bake
from ..io.chunk import is_seeded
from ..io.exr import write_vector_map
from ..io.schema import read_arrays
from ..io.writer import locks_output, write_npz, write_ply
from ..io.layout import artifact_path, frame_finished
from ..optim import RoundRecord, make_lbfgs, run_round
from .align.correspondences import Topology, find_correspondences
from .captured import (CapturedGarment, RetargetError, covered_vertices, garment_layouts,
                       load_captured_garments, save_captured_garments, tracked_garments,
                       vertex_colours)
from .garments.template import Part
from .minimal_scan import mcs_of_scan, minimal_scan_source, scan_doubts
from .runner import RunManifest, drive_frames, require_done, resume_walk


# ----- the undressed shapes ----------------------------------------------------------------
@dataclass
class ClothTarget:
    """Frame k's cloth as seen by the covered body vertices near enough to count (within
    ``retarget.cloth_radius``): their ids ``vertices`` (C,) into the body, their closest
    points ``closest`` (C, 3) on the garments and the outward normals there ``normals``
    (C, 3); fixed for a round."""

    vertices: torch.Tensor
    closest: torch.Tensor
    normals: torch.Tensor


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
        names = model.joint_names
        if config.w_knee_hinge > 0 and not {"left_knee", "right_knee"} <= set(names):
            raise RetargetError("retarget.w_knee_hinge needs the body model's knee joints",
                                expected="joints named left_knee and right_knee",
                                got=f"{len(names)} joints without them",
                                fix="set retarget.w_knee_hinge=0 for this body model")
        self.knees = torch.as_tensor([names.index(n) for n in ("left_knee", "right_knee")
                                      if n in names], device=ref.device)

    def transl_for(self, frame: "FrameCloth", betas: torch.Tensor,
                   transl: torch.Tensor | None = None, own: torch.Tensor | None = None
                   ) -> torch.Tensor:
        """The translation (1, 3) that puts a body of ``betas`` (1, S), posed with ``frame``'s
        pose, where ``frame``'s translation (or ``transl``, one of the frame's betas) put the
        frame's own body: their centroids coincide. The translation moves the root joint
        J_0(beta), which moves with the shape, so the same translation puts a body of other
        betas centimetres off (a tracking whose legs were shortened to stand in thick-soled
        shoes, against the MCS's true legs: 25 mm, docs/decisions.md). ``own``: the frame's own
        body's centroid (3,) where already known (:meth:`posed_centroid`)."""
        start = frame.transl if transl is None else transl
        if own is None:
            with torch.no_grad():
                own = self.posed_centroid(frame)
        return start + (own - self.model(betas, frame.pose).vertices[0].mean(0))[None]

    def pose_frames(self, rest: torch.Tensor, betas: torch.Tensor, poses: torch.Tensor,
                    starts: torch.Tensor, owns: torch.Tensor) -> torch.Tensor:
        """(F, V, 3): ``rest`` (1, V, 3) of ``betas`` (1, S) posed with each of F frames' poses
        (F, P), each translated as :meth:`transl_for` does from ``starts`` (F, 3) and the
        frames' own centroids ``owns`` (F, 3): one batched posing of all the frames."""
        many = betas.expand(len(poses), -1)
        centroid = self.model(many, poses).vertices.mean(1)
        return self.model.pose_vertices(rest.expand(len(poses), -1, -1), many, poses,
                                        starts + owns - centroid)

    def posed_centroid(self, frame: "FrameCloth") -> torch.Tensor:
        """(3,) the centroid of ``frame``'s own body (its betas and pose, no translation)."""
        return self.model(frame.betas, frame.pose).vertices[0].mean(0)

    # ----- correspondences ---------------------------------------------------------------
    def cloth_target(self, body: torch.Tensor, cloth: "ClothMesh | None"
                     ) -> ClothTarget | None:
        """The closest points on ``cloth`` (a frame's posed garments, :meth:`FrameCloth.cloth`)
        of the covered vertices of ``body`` (V, 3), normals oriented like the body's; None
        without garments (a minimally clothed scan)."""
        if cloth is None:
            return None
        with torch.no_grad():
            mine = body.detach()[self.covered]
            ids = torch.as_tensor(cloth.index.nearest_faces(mine.cpu()), device=body.device)
            tri = cloth.vertices[cloth.faces[ids]]
            closest, _ = closest_point_on_triangles(mine, tri)
            normal = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            normal = normal / normal.norm(dim=1, keepdim=True).clamp(min=1e-15)
            own = vertex_normals(body.detach(), self.topology.surface_faces)[self.covered]
            normal = torch.where(((normal * own).sum(1) < 0)[:, None], -normal, normal)
            near = (closest - mine).norm(dim=1) < self.config.cloth_radius
        return ClothTarget(self.covered[near], closest[near], normal[near])

    def _terms(self, posed: torch.Tensor, skin: torch.Tensor | None, corr: Any,
               cloth: ClothTarget | None, tight: bool, sigma: float,
               reverse: tuple[torch.Tensor, torch.Tensor] | None = None
               ) -> dict[str, torch.Tensor]:
        c = self.config
        terms: dict[str, torch.Tensor] = {}
        if skin is not None and len(skin):
            terms["skin"] = c.w_skin * data_term(skin, posed, corr.surface, sigma, corr.valid)
        if reverse is not None and c.w_skin_reverse > 0:
            ids, targets = reverse
            sq = ((posed[ids] - targets) ** 2).sum(-1)
            terms["skin_reverse"] = c.w_skin_reverse * geman_mcclure(sq, sigma).mean()
        if cloth is None:
            return terms
        if len(cloth.vertices):
            body = posed[cloth.vertices]
            terms["outside"] = c.w_outside * outside_cloth(body, cloth.closest, cloth.normals)
            if tight:
                terms["tight"] = c.w_tight * tight_to_cloth(body, cloth.closest, cloth.normals,
                                                            c.tight_sigma)
        return terms

    def _reverse(self, posed: torch.Tensor, skin: torch.Tensor, tree: KDTree | None
                 ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The reverse skin correspondences: the uncovered vertices of ``posed`` (V, 3) and
        their nearest skin scan points (no_grad; ``tree`` over ``skin``, :meth:`_skin_tree`);
        with the skin term they make the data term two-sided, so the body cannot grow where
        the scan has no point (robust, with the round's bandwidth: a sole on the floor, far
        from every point, costs little)."""
        if tree is None:
            return None
        ids = self.skin_ids
        _, nearest = tree.query(posed.detach()[ids].cpu().numpy().astype(np.float64))
        return ids, skin[torch.as_tensor(nearest.astype(np.int64), device=skin.device)]

    @staticmethod
    def _skin_tree(skin: torch.Tensor) -> KDTree | None:
        """A kd-tree over a frame's skin points (M, 3), built once for its rounds."""
        return KDTree(skin.detach().cpu().numpy().astype(np.float64)) if len(skin) else None

    def _skin_subset(self, skin: np.ndarray, seed: int) -> torch.Tensor:
        ref = self.model.v_template
        if len(skin) > self.config.skin_points:
            skin = skin[np.random.default_rng(seed).choice(len(skin), self.config.skin_points,
                                                           replace=False)]
        return torch.as_tensor(skin, dtype=ref.dtype, device=ref.device)

    # ----- the MCS from the sequence ---------------------------------------------------------
    def mcs_from_frames(self, frames: list["FrameCloth"], betas: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor, list[RoundRecord]]:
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
        trees = [self._skin_tree(s) for s in skins]
        optimizer = make_lbfgs([beta, detail, *poses, *transls], c.mcs_iterations)
        with torch.no_grad():   # each frame's translation keeps its body in place (transl_for)
            owns = torch.stack([self.posed_centroid(f) for f in frames])

        def posed() -> torch.Tensor:   # (F, V, 3), all the frames in one batch
            return self.pose_frames(model.shape(beta)[0] + detail, beta, torch.cat(poses),
                                    torch.cat(transls), owns)

        history = []
        for sigma in c.mcs_sigmas:
            def refresh(sigma: float = sigma) -> Callable[[], dict[str, torch.Tensor]]:
                bodies = posed()
                corr = [find_correspondences(s, p, topo.surface_faces, 0.05)
                        for s, p in zip(skins, bodies)]
                cloth = [self.cloth_target(p, f.cloth(p)) for p, f in zip(bodies, frames)]
                reverse = [self._reverse(p, s, t) for p, s, t in zip(bodies, skins, trees)]

                def energy() -> dict[str, torch.Tensor]:
                    total: dict[str, torch.Tensor] = {}
                    for f, p, body, s, co, cl, rv in zip(frames, poses, posed(), skins, corr,
                                                         cloth, reverse):
                        for k, v in self._terms(body, s, co, cl, True, sigma, rv).items():
                            total[k] = total.get(k, 0.0) + v / len(frames)
                        total["pose"] = total.get("pose", 0.0) + c.w_pose * (
                            (p - f.pose) ** 2).sum() / len(frames)
                    total["detail"] = c.w_detail * offset_magnitude(detail[0])
                    total["laplacian"] = c.w_laplacian * offset_laplacian(detail[0],
                                                                          topo.laplacian)
                    total["shape_prior"] = c.w_shape_prior * (beta ** 2).sum()
                    return total
                return energy

            history.append(run_round(optimizer, "mcs", sigma, refresh))
        with torch.no_grad():
            rest = model.shape(beta)[0] + detail
        return rest.detach(), beta.detach(), history

    # ----- one frame -------------------------------------------------------------------------
    def undress_frame(self, mcs: torch.Tensor, betas: torch.Tensor, frame: "FrameCloth",
                      seed: int = 0
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[RoundRecord]]:
        """``N_bar_k`` (1, V, 3) in the rest pose: inside ``frame``'s cloth, on its skin, close
        to the MCS ``mcs`` (1, V, 3) (Eq. 22: ``D_dyna_k = N_bar_k - N_bar_mcs``), started
        from the MCS. Each frame starts there, not from the previous frame's: warm started,
        D_dyna grew frame after frame under cloth no data holds (a dress's skirt, shoes; 2 to
        12 mm over 30 frames, docs/decisions.md). The pose and translation
        are refined with it, held near the tracking's by ``w_pose``: the tracking posed the
        single-mesh fit's skeleton, and on the MCS's joints its hands and feet land a little
        off (docs/decisions.md). Returns ``N_bar_k``,
        the pose (1, P), the translation (1, 3) and the energies of every round."""
        c, topo, model = self.config, self.topology, self.model
        dyna = torch.zeros_like(mcs)
        with torch.no_grad():
            transl = self.transl_for(frame, betas).detach().clone()
        pose = frame.pose.detach().clone()
        for p in (dyna, pose, transl):
            p.requires_grad_(True)
        skin = self._skin_subset(frame.skin, seed)
        tree = self._skin_tree(skin)
        optimizer = make_lbfgs([dyna, pose, transl], c.undress_iterations,
                               c.undress_history)
        history = []
        for sigma in c.undress_sigmas:
            def refresh(sigma: float = sigma) -> Callable[[], dict[str, torch.Tensor]]:
                posed = model.pose_vertices(mcs + dyna, betas, pose, transl)[0]
                corr = find_correspondences(skin, posed, topo.surface_faces, 0.05)
                cloth = self.cloth_target(posed, frame.cloth(posed))
                reverse = self._reverse(posed, skin, tree)

                def energy() -> dict[str, torch.Tensor]:
                    posed = model.pose_vertices(mcs + dyna, betas, pose, transl)[0]
                    terms = self._terms(posed, skin, corr, cloth, False, sigma, reverse)
                    terms["mcs"] = c.w_mcs * offset_magnitude(dyna[0])
                    terms["laplacian"] = c.w_laplacian * offset_laplacian(dyna[0],
                                                                          topo.laplacian)
                    terms["pose"] = c.w_pose * ((pose - frame.pose) ** 2).sum()
                    if c.w_knee_hinge > 0:
                        terms["knee_hinge"] = c.w_knee_hinge * knee_hinge(pose, self.knees)[0]
                    return terms
                return energy

            history.append(run_round(optimizer, "undress", sigma, refresh))
        return (mcs + dyna).detach(), pose.detach(), transl.detach(), history

    def outside_share(self, posed: torch.Tensor, frame: "FrameCloth", tolerance: float = 0.002
                      ) -> float:
        """Share of the covered vertices near the cloth that lie outside it by more than
        ``tolerance`` (m)."""
        cloth = self.cloth_target(posed, frame.cloth(posed))
        s = signed_cloth_distance(posed[cloth.vertices], cloth.closest, cloth.normals)
        return float((s > tolerance).to(torch.float64).mean()) if len(s) else 0.0


@dataclass
class FrameCloth:
    """What undressing needs of one tracked frame: pose (1, P), transl (1, 3), the posed
    garments ``[(vertices (Vg, 3), faces (Fg, 3))]``, the skin's scan points (N, 3) and the
    betas (1, S) the pose and translation were fitted with (the tracking's)."""

    frame_id: int
    pose: torch.Tensor
    transl: torch.Tensor
    garments: list[tuple[np.ndarray, np.ndarray]]
    skin: np.ndarray
    betas: torch.Tensor
    _cloth: "ClothMesh | None" = field(default=None, repr=False, compare=False)

    def cloth(self, like: torch.Tensor) -> "ClothMesh | None":
        """The union of the garments in ``like``'s dtype and device with its BVH, built on first
        use: the garments stay where they are while a body is fitted inside them."""
        if self._cloth is None and self.garments:
            offsets = np.cumsum([0] + [len(v) for v, _ in self.garments[:-1]])
            verts = torch.as_tensor(np.concatenate([np.asarray(v, np.float64)
                                                    for v, _ in self.garments]),
                                    dtype=like.dtype, device=like.device)
            faces = torch.as_tensor(np.concatenate([np.asarray(f, np.int64) + o for (_, f), o
                                                    in zip(self.garments, offsets)]),
                                    device=like.device)
            self._cloth = ClothMesh(verts, faces, MeshIndex(verts.cpu(), faces.cpu()))
        return self._cloth


@dataclass
class ClothMesh:
    """A frame's posed garments as one mesh: vertices (Vc, 3), faces (Fc, 3), its BVH."""

    vertices: torch.Tensor
    faces: torch.Tensor
    index: MeshIndex


def frame_cloth(out: Path, frame_id: int, parts: list[Part], points: np.ndarray,
                model: BodyModel, betas: np.ndarray) -> FrameCloth:
    """Frame ``frame_id``'s tracked garments, pose and skin points (``points`` its scan);
    ``betas`` (S,) the tracking's."""
    ref = model.v_template
    data = read_arrays(artifact_path(out, "track_garments", "garments", frame_id),
                       ("pose", "transl", *(f"{p.name}__vertices" for p in parts)),
                       f"clothcap track-garments {out}")
    seg = read_arrays(artifact_path(out, "segment", "segmentation", frame_id),
                      ("point_labels",), f"clothcap segment {out}")
    t = lambda a: torch.as_tensor(a, dtype=ref.dtype, device=ref.device)[None]  # noqa: E731
    garments = [(data[f"{p.name}__vertices"], p.faces) for p in parts if p.label > 0]
    return FrameCloth(frame_id, t(data["pose"]), t(data["transl"]), garments,
                      points[seg["point_labels"] == 0], t(np.asarray(betas)))


def _mcs_source(seq: Any, mcs_scan: str | Path | None, from_sequence: bool) -> str:
    """Where the MCS comes from: a scan's resolved path, or ``sequence`` (estimated)."""
    if mcs_scan is not None and from_sequence:
        raise RetargetError("a minimally clothed scan and an estimate from the sequence were "
                            "both asked for", fix="pass --mcs-scan or --mcs-from-sequence")
    return "sequence" if from_sequence else (minimal_scan_source(seq, mcs_scan) or "sequence")


def _make_mcs(out: Path, seq: Any, model: BodyModel, config: Config, undresser: Undresser,
              source: str, mcs_scan: str | Path | None, parts: list[Part], done: list[int],
              track_betas: np.ndarray) -> list[str]:
    """The MCS from its ``source``, written to ``OUT/undress/mcs.npz`` and ``mcs.ply``; the
    warnings on a minimally clothed scan's (:func:`.minimal_scan.scan_doubts`)."""
    ref = model.v_template
    ids = [f.frame_id for f in seq.frames]
    doubts: list[str] = []
    if source != "sequence":   # the segmentation's fit where it made one of this scan
        mcs, betas, stats, fitted = mcs_of_scan(out, seq, mcs_scan, source, model, config)
        stats["fitted_by"] = "undress" if fitted else "segment"
        doubts = scan_doubts(model, config, source, stats, betas[0].cpu().double().numpy(),
                             np.asarray(track_betas, np.float64))
        stats["warnings"] = doubts
    else:
        chosen = np.unique(np.linspace(0, len(done) - 1, config.retarget.mcs_frames)
                           .round().astype(int))
        frames = [frame_cloth(out, done[i], parts, seq.read_frame(ids.index(done[i])).points,
                              model, track_betas) for i in chosen]
        betas0 = torch.as_tensor(track_betas, dtype=ref.dtype, device=ref.device)[None]
        mcs, betas, history = undresser.mcs_from_frames(frames, betas0)
        stats = {"frames": [f.frame_id for f in frames],
                 "energies": [r.energies for r in history]}
    write_npz(artifact_path(out, "undress", "mcs"),
              vertices=mcs[0].cpu().numpy().astype(np.float32),
              faces=model.data.faces.astype(np.int32),
              betas=betas[0].cpu().numpy().astype(np.float32), source=np.array(source),
              stats=np.array(json.dumps(stats)))
    write_ply(artifact_path(out, "undress", "mcs_mesh"), mcs[0].cpu().numpy(),
              model.data.faces)
    return doubts


def _capture_garments(out: Path, frame_id: int, item: dict[str, Any], frame: FrameCloth,
                      garment_parts: list[Part], rest_garments: dict[str, torch.Tensor],
                      mcs: torch.Tensor, body_faces: torch.Tensor) -> list[CapturedGarment]:
    """The association U (each garment vertex's closest point on the MCS, in the rest pose)
    and the garments' colours, from the first tracked frame; written to
    ``OUT/undress/garments.npz``."""
    seg = read_arrays(artifact_path(out, "segment", "segmentation", frame_id),
                      ("point_labels",), f"clothcap segment {out}")
    labels = seg["point_labels"]
    points = item["points"].numpy()
    colours = item.get("colors")
    colours = colours.numpy() if torch.is_tensor(colours) else colours
    captured = []
    for p, (verts, _) in zip(garment_parts, frame.garments):
        face, bary, _ = closest_on_mesh(rest_garments[p.name][0].cpu().numpy(),
                                        mcs[0].cpu().numpy(), body_faces.cpu().numpy())
        mine = labels == p.label
        captured.append(CapturedGarment(p, face, bary, vertex_colours(
            verts, points[mine], None if colours is None else colours[mine])))
    save_captured_garments(artifact_path(out, "undress", "garments"), captured)
    return captured


@dataclass
class Undressing:
    """What the frames of ``clothcap undress`` share: the MCS and its betas (1, V, 3), (1, S),
    the tracking's betas (S,) (its poses' and translations'), the captured garments and their
    UV layouts (None until the first frame made them)."""

    mcs: torch.Tensor
    betas: torch.Tensor
    track_betas: np.ndarray
    captured: list[CapturedGarment] | None = None
    layouts: dict[str, tuple[Any, Any]] | None = None


def undress_one(out: Path, item: dict[str, Any], model: BodyModel, config: Config,
                undresser: Undresser, parts: list[Part], shared: Undressing
                ) -> dict[str, float]:
    """One tracked frame: its undressed shape N_bar_k, D_dyna (Eq. 22) and every garment's
    D_cloth (Eq. 23) with its displacement map, written; returns the frame's metrics."""
    ref = model.v_template
    frame_id = item["frame_id"]
    garment_parts = [p for p in parts if p.label > 0]
    body_faces = undresser.topology.surface_faces
    frame = frame_cloth(out, frame_id, parts, item["points"].numpy(), model,
                        shared.track_betas)
    began = time.perf_counter()
    mcs, betas = shared.mcs, shared.betas
    undressed, pose, transl, history = undresser.undress_frame(mcs, betas, frame, frame_id)
    if not (torch.isfinite(undressed).all() and torch.isfinite(pose).all()):
        raise RetargetError(f"frame {frame_id}: the undressed shape is not finite",
                            expected="finite vertices and pose", got="NaN or inf",
                            fix="check the frame's multi-cloth alignment")
    frame.pose, frame.transl, frame.betas = pose, transl, betas
    rest_garments = {}
    with torch.no_grad():
        for p, (verts, _) in zip(garment_parts, frame.garments):
            g = torch.as_tensor(verts, dtype=ref.dtype, device=ref.device)[None]
            rest_garments[p.name] = model.unpose_points(
                g, torch.as_tensor(p.weights, dtype=ref.dtype, device=ref.device),
                torch.as_tensor(p.source, device=ref.device), betas, frame.pose, frame.transl)
    if shared.captured is None:   # the association U, from the first tracked frame
        shared.captured = _capture_garments(out, frame_id, item, frame, garment_parts,
                                            rest_garments, mcs, body_faces)
        shared.layouts = garment_layouts(out, shared.captured, config.retarget.uv_resolution)
    arrays: dict[str, np.ndarray] = {
        "pose": frame.pose[0].cpu().numpy().astype(np.float32),
        "transl": frame.transl[0].cpu().numpy().astype(np.float32),
        "undressed": undressed[0].cpu().numpy().astype(np.float32),
        "d_dyna": (undressed - mcs)[0].cpu().numpy().astype(np.float32)}
    for g in shared.captured:
        attached = g.attach(undressed, body_faces)
        arrays[f"{g.name}__rest"] = rest_garments[g.name][0].cpu().numpy().astype(np.float32)
        arrays[f"{g.name}__d_cloth"] = (rest_garments[g.name] - attached)[0].cpu().numpy(
            ).astype(np.float32)
    with torch.no_grad():
        posed = model.pose_vertices(undressed, betas, frame.pose, frame.transl)[0]
    for g in shared.captured:
        layout, raster = shared.layouts[g.name]
        write_vector_map(artifact_path(out, "undress", "displacement_map", frame_id,
                                       garment=g.name),
                         bake(layout, arrays[f"{g.name}__d_cloth"], raster),
                         {"garment": g.name, "frame_id": str(frame_id), "units": "m",
                          "quantity": "D_cloth (paper Eq. 23), rest pose",
                          "uv_layout": f"undress/uv/{g.name}.npz"})
    write_ply(artifact_path(out, "undress", "body_mesh", frame_id), posed.cpu().numpy(),
              model.data.faces)
    write_npz(artifact_path(out, "undress", "undressed", frame_id), **arrays)
    metrics = {"outside_cloth_share": undresser.outside_share(posed, frame),
               "d_dyna_mean_mm": float((undressed - mcs)[0].norm(dim=1).mean() * 1e3),
               "seconds_optimising": time.perf_counter() - began}
    for k, v in history[-1].energies.items():
        metrics[f"energy_{k}"] = v
    return metrics


def _resume(out: Path, run: RunManifest, ids: list[int], model: BodyModel, config: Config,
            parts: list[Part], track_betas: np.ndarray, force: bool) -> tuple[int, Undressing]:
    """The MCS, the captured garments and their layouts where earlier work made them, and
    where an earlier run of the stage left off."""
    ref = model.v_template
    t = lambda a: torch.as_tensor(a, dtype=ref.dtype, device=ref.device)[None]  # noqa: E731
    with np.load(artifact_path(out, "undress", "mcs")) as data:
        shared = Undressing(t(data["vertices"]), t(data["betas"]), track_betas)
    garments_path = artifact_path(out, "undress", "garments")
    if force:
        return 0, shared
    if garments_path.is_file():
        shared.captured = load_captured_garments(garments_path, parts)
        shared.layouts = garment_layouts(out, shared.captured, config.retarget.uv_resolution)
    start, _ = resume_walk(run, ids, lambda i: frame_finished(out, "undress", i))
    return start, shared


@locks_output
def undress_sequence(out: str | Path, model: BodyModel, config: Config,
                     mcs_scan: str | Path | None = None, from_sequence: bool = False,
                     force: bool = False, workers: int = 1, fail_fast: bool = False
                     ) -> dict[str, Any]:
    """``clothcap undress OUT``: the MCS (from ``mcs_scan``, else the sequence manifest's
    ``minimal_scan``, else, or when ``from_sequence``, estimated from the tracked frames),
    every tracked frame's undressed shape and the displacements D_dyna and D_cloth (see the
    module docstring)."""
    out = Path(out)
    seq, parts, track_betas, status = tracked_garments(out, model)
    if not any(p.label > 0 for p in parts):
        raise RetargetError(f"{out}: the multi-cloth alignment has no garment",
                            fix="track garments with a configuration that names some")
    ids = [f.frame_id for f in seq.frames]
    done = [i for i in ids if status.get(i) == "done"]
    if not done:
        raise RetargetError(f"{out}: no tracked frame", fix="run `clothcap track-garments`")
    source = _mcs_source(seq, mcs_scan, from_sequence)
    run = RunManifest(out, "undress", seq, model, config, force, seq.label_names,
                      inputs={"mcs": source})
    undresser = Undresser(model, config.retarget, covered_vertices(parts, model))
    seeded = is_seeded(out)    # a later chunk: chunk 0's MCS and garments, even with force
    if seeded and not artifact_path(out, "undress", "garments").is_file():
        raise RetargetError(f"{out}: a seeded chunk without chunk 0's MCS and garments",
                            expected="undress/mcs.npz and garments.npz copied from chunk 0",
                            fix="run the chunk through its plan (clothcap run --plan)")
    doubts: list[str] = []   # the MCS's, on the first frame undressed with it
    if (force and not seeded) or not artifact_path(out, "undress", "mcs").is_file():
        doubts = _make_mcs(out, seq, model, config, undresser, source, mcs_scan, parts, done,
                           track_betas)
    start, shared = _resume(out, run, ids, model, config, parts, track_betas,
                            force and not seeded)
    run.write()

    def process(item: dict[str, Any]) -> tuple[dict[str, Any], dict[str, str]]:
        require_done(status, item["frame_id"], "track_garments", RetargetError)
        metrics = undress_one(out, item, model, config, undresser, parts, shared)
        entry: dict[str, Any] = {"metrics": metrics}
        if doubts:
            entry["warnings"] = doubts.copy()
            doubts.clear()
        return entry, {"outside": f"{metrics['outside_cloth_share']:.3f}"}

    results: dict[str, Any] = {"done": [], "failed": [], "flagged": [],
                               "skipped": ids[:start]}
    return drive_frames(run, seq, start, "undress", process, results, workers, fail_fast,
                        lambda: shared.layouts is None)   # no frame goes on without garments


__all__ = ["ClothTarget", "FrameCloth", "Undresser", "Undressing", "frame_cloth",
           "undress_one",
           "undress_sequence"]
