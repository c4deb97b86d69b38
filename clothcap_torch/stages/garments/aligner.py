"""The multi-cloth aligner of paper 5.3: every part's mesh fitted to its scan points (stage 1,
Eq. 15, the template frame) and tracked (stage 2, Eq. 21)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

from ...body import BodyModel
from ...body.lbs import sparse_weights
from ...body.parts import PART_INDEX
from ...config import MultiClothConfig
from ...energies import MM2
from ...energies.cloth import (ClothWeights, closest_on_segments, flip_reference,
                               multi_cloth_energy)
from ...energies.terms import chain_unevenness
from ...geometry.closest import closest_on_mesh
from ...geometry.linear_maps import LinearMap
from ...geometry.metrics import flipped_faces, scan_to_mesh
from ...geometry.topology import surface_face_mask, unique_edges
from ...optim import RoundRecord, make_lbfgs, run_round
from ..align.correspondences import find_correspondences
from .hems import (cloth_labels, colour_sure, ring_openings, scan_boundary_points,
                   within_reach)
from .template import MultiClothError, Part


# ----- the packed template and its energies ------------------------------------------------
@dataclass
class _Packed:
    """All parts' vertices in one (P, 3) array: per-part index ranges, faces and edges in
    packed ids, per-edge and per-vertex weights and the loops' second-difference triples."""

    offsets: list[int]
    source: torch.Tensor          # (P,) body vertex or -1
    weights: torch.Tensor         # (P, K) skinning weights
    faces: list[torch.Tensor]     # per part (Fp, 3), packed ids
    edges: torch.Tensor           # (E, 2) every part's edges, packed ids
    differences: LinearMap        # x_i - x_j of every edge, (P, 3) -> (E, 3)
    edge_weights: torch.Tensor    # (E,) coupling weight (larger on hands, feet and head)
    degree: torch.Tensor          # (P,) neighbours of every vertex in its part
    laplacian: LinearMap          # the uniform graph Laplacian within each part
    vertex_weights: torch.Tensor  # (P,) Laplacian weight (larger on hands, feet and head)
    ring_prev: torch.Tensor       # second differences along every loop
    ring_centre: torch.Tensor
    ring_next: torch.Tensor
    rings: list[list[tuple[str, torch.Tensor]]]   # per part: (ring name, packed ids)

    @classmethod
    def of(cls, parts: list[Part], extremity: np.ndarray, extremity_weight: float,
           dtype: torch.dtype, device: torch.device) -> "_Packed":
        """``extremity`` (V,) bool marks the body model's hand, foot and head vertices, whose
        skin part vertices are held ``extremity_weight`` times more firmly by the coupling and
        the Laplacian (as the coupling of paper 5.1). A garment's vertices on them are not:
        shoes and hair stand off the feet and head by a sole and a volume the body model's
        shape cannot hold (held firmly, the shoe missed its sole by 8.5 mm, docs/decisions.md)."""
        offsets = np.cumsum([0] + [p.num_vertices for p in parts]).tolist()
        as_long = lambda a: torch.as_tensor(np.asarray(a, dtype=np.int64), device=device)  # noqa
        as_float = lambda a: torch.as_tensor(a, dtype=dtype, device=device)  # noqa
        edges, edge_weights, vertex_weights, prev, centre, nxt, rings, faces = \
            [], [], [], [], [], [], [], []
        for part, start in zip(parts, offsets):
            faces.append(as_long(part.faces + start))
            local = unique_edges(part.faces)
            firm = (part.label == 0) & (part.source >= 0) & extremity[np.maximum(part.source, 0)]
            vertex_weights.append(np.where(firm, extremity_weight, 1.0))
            edge_weights.append(np.where(firm[local].any(1), extremity_weight, 1.0))
            edges.append(local + start)
            for loop in part.all_loops():
                loop = loop + start
                prev.append(np.roll(loop, 1))
                centre.append(loop)
                nxt.append(np.roll(loop, -1))
            rings.append([(name, as_long(loop + start)) for name, loop in part.rings.items()])
        packed_edges = np.concatenate(edges)
        all_edges = as_long(packed_edges)
        degree = as_float(np.bincount(packed_edges.reshape(-1), minlength=offsets[-1]))
        return cls(offsets, as_long(np.concatenate([p.source for p in parts])),
                   as_float(np.concatenate([p.weights for p in parts])), faces, all_edges,
                   LinearMap.edge_differences(all_edges, offsets[-1], dtype),
                   as_float(np.concatenate(edge_weights)), degree,
                   LinearMap.uniform_laplacian(all_edges, degree),
                   as_float(np.concatenate(vertex_weights)),
                   as_long(np.concatenate(prev)), as_long(np.concatenate(centre)),
                   as_long(np.concatenate(nxt)), rings)

    def split(self, vertices: torch.Tensor) -> list[torch.Tensor]:
        return [vertices[a:b] for a, b in zip(self.offsets[:-1], self.offsets[1:])]


@dataclass
class FrameData:
    """One frame's scan as the stage sees it: the optimiser's subset per part (with the factor
    that scales its data sum to the whole segmented scan) and the hem points per garment."""

    points: list[torch.Tensor]            # per part (n_p, 3)
    scale: float                          # (reference) points / subset size
    boundary_scale: float                 # reference points / labelled points (or 1)
    boundary: list[torch.Tensor | None]   # per part (b_p, 3) hem points (None for the skin)
    all_points: list[torch.Tensor]        # per part, every labelled point (for statistics)


@dataclass
class ClothState:
    """Parameters of one frame: pose, translation and the packed part vertices L (1, P, 3)."""

    pose: torch.Tensor
    transl: torch.Tensor
    vertices: torch.Tensor
    history: list[RoundRecord] = field(default_factory=list)
    start: str = "previous"    # where stage 2's pose rounds began: previous or single_mesh
    start_cost_ratio: float = float("nan")   # single-mesh start's data term / warm start's


def spine_chain(model: BodyModel, config: MultiClothConfig) -> torch.Tensor:
    """Indices (n,) of ``multi_cloth.spine_joints`` in ``model``, parent first."""
    index = {name: i for i, name in enumerate(model.joint_names)}
    missing = [name for name in config.spine_joints if name not in index]
    if config.w_spine_evenness and (missing or len(config.spine_joints) < 2):
        raise MultiClothError(f"the body model has no spine joints {missing}",
                              expected="two or more joint names of the model in "
                              "multi_cloth.spine_joints",
                              got=f"{list(config.spine_joints)}; the model's joints: "
                              f"{', '.join(model.joint_names)}",
                              fix="name the model's spine joints, or set "
                              "multi_cloth.w_spine_evenness=0")
    return torch.as_tensor([index[n] for n in config.spine_joints if n in index],
                           dtype=torch.long, device=model.v_template.device)


class MultiClothAligner:
    """Both stages of paper 5.3 for one sequence (state between frames kept explicitly)."""

    def __init__(self, model: BodyModel, parts: list[Part], betas: torch.Tensor,
                 config: MultiClothConfig) -> None:
        config.validate()
        self.model = model
        self.config = config
        self.parts = parts
        ref = model.v_template
        self.betas = betas.to(dtype=ref.dtype, device=ref.device)
        extremity = np.isin(model.data.part_labels, [PART_INDEX[p] for p in (
            "head", "hand_l", "hand_r", "foot_l", "foot_r")])
        self.packed = _Packed.of(parts, extremity, config.extremity_weight, ref.dtype,
                                 ref.device)
        self.rest = self._rest_of(parts)          # coupling target in the rest pose
        self.spine = spine_chain(model, config)
        self.templated = False                    # True once rest is L_bar
        self._skinning: tuple[torch.Tensor, LinearMap] | None = None

    def _rest_of(self, parts: list[Part]) -> torch.Tensor:
        ref = self.model.v_template
        return torch.as_tensor(np.concatenate([p.rest for p in parts]), dtype=ref.dtype,
                               device=ref.device)[None]

    # ----- posing --------------------------------------------------------------------------
    def pose(self, rest: torch.Tensor, pose: torch.Tensor, transl: torch.Tensor
             ) -> torch.Tensor:
        """C(rest, theta) + transl of every part (1, P, 3)."""
        if self._skinning is None or self._skinning[0] is not self.packed.weights:
            self._skinning = (self.packed.weights, sparse_weights(self.packed.weights))
        return self.model.pose_points(rest, self._skinning[1], self.packed.source,
                                      self.betas, pose, transl)

    def unpose(self, posed: torch.Tensor, pose: torch.Tensor, transl: torch.Tensor
               ) -> torch.Tensor:
        return self.model.unpose_points(posed, self.packed.weights, self.packed.source,
                                        self.betas, pose, transl)

    # ----- data of a frame -----------------------------------------------------------------
    def frame_data(self, points: np.ndarray, labels: np.ndarray,
                   probabilities: np.ndarray | None = None, seed: int = 0,
                   previous: "ClothState | None" = None,
                   surface: torch.Tensor | None = None) -> FrameData:
        """Split a segmented scan (N, 3), labels (N,) by part (relabelled by their colour
        posteriors ``probabilities`` (N, C), see :func:`cloth_labels`, where the new class's
        part is within reach, :func:`within_reach`); hem points per garment
        (near the rings of ``previous``, the last frame's fit, when given). The rings' opening
        directions for the hem test come from ``surface`` (1, P, 3), default ``previous``'s
        vertices."""
        if surface is None and previous is not None:
            surface = previous.vertices
        shapes = None if surface is None else self.packed.split(surface[0].detach().cpu())
        relabelled = cloth_labels(labels, probabilities, self.config)
        if shapes is not None:   # a class's colour only where its part can reach
            reach = {p.label: np.concatenate([s.numpy() for q, s in zip(self.parts, shapes)
                                              if q.label == p.label]) for p in self.parts}
            relabelled = within_reach(points, labels, relabelled, reach,
                                      self.config.correspondence_radius)
        labels = relabelled
        sure = colour_sure(labels, probabilities, self.config)
        ref = self.model.v_template
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=ref.dtype,  # noqa
                                      device=ref.device)
        labelled = np.flatnonzero(labels >= 0)
        rng = np.random.default_rng(seed)
        subset = labelled if len(labelled) <= self.config.max_points else np.sort(
            rng.choice(labelled, self.config.max_points, replace=False))
        reference = self.config.reference_points
        density = reference / max(len(labelled), 1) if reference else 1.0
        scale = density * len(labelled) / max(len(subset), 1)
        per_part, every, hems = [], [], []
        placed = None if previous is None else self.packed.split(
            previous.vertices[0].detach().cpu())
        for index, part in enumerate(self.parts):
            mine = subset[labels[subset] == part.label]
            per_part.append(t(points[mine]))
            every.append(t(points[labels == part.label]))
            if part.label == 0 or not part.rings:
                hems.append(None)
                continue
            rings = None if placed is None else placed[index][
                np.concatenate(list(part.rings.values()))].numpy()
            openings = None if shapes is None else ring_openings(
                shapes[index].numpy().astype(np.float64), part.rings)
            hems.append(t(points[scan_boundary_points(points, labels, part.label, self.config,
                                                      rings, sure=sure, openings=openings)]))
        return FrameData(per_part, scale, density, hems, every)

    # ----- energies ------------------------------------------------------------------------
    def _boundary_match(self, vertices: torch.Tensor, hems: torch.Tensor | None,
                        part_index: int, radius: float, scale: float
                        ) -> tuple[torch.Tensor, ...] | None:
        """Each hem point's nearest segment of the part's rings (no_grad): the hem points
        within ``radius`` of it, segment ends, parameters and weights (1); with
        ``multi_cloth.boundary_both_ways`` also each ring vertex's nearest hem point within
        ``radius`` (weight ``1 / scale``, the frame's boundary_scale). None when there are
        none."""
        rings = self.packed.rings[part_index]
        if hems is None or len(hems) == 0 or not rings:
            return None
        with torch.no_grad():
            start = torch.cat([ids for _, ids in rings])
            end = torch.cat([torch.roll(ids, -1) for _, ids in rings])
            a, b = vertices[start], vertices[end]
            best = torch.full((len(hems),), math.inf, dtype=hems.dtype, device=hems.device)
            seg = torch.zeros(len(hems), dtype=torch.long, device=hems.device)
            tpar = torch.zeros(len(hems), dtype=hems.dtype, device=hems.device)
            for chunk in torch.split(torch.arange(len(a), device=hems.device), 256):
                n, m = len(hems), len(chunk)
                p = hems[:, None].expand(n, m, 3).reshape(-1, 3)
                tt, d2 = closest_on_segments(p, a[chunk].repeat(n, 1), b[chunk].repeat(n, 1))
                d2, tt = d2.view(n, m), tt.view(n, m)
                value, arg = d2.min(1)
                better = value < best
                best = torch.where(better, value, best)
                seg = torch.where(better, chunk[arg], seg)
                tpar = torch.where(better, tt.gather(1, arg[:, None])[:, 0], tpar)
            keep = best < radius ** 2
            points, seg_start, seg_end = hems[keep], start[seg[keep]], end[seg[keep]]
            tpar, weights = tpar[keep], torch.ones_like(tpar[keep])
            if self.config.boundary_both_ways:
                # and every ring vertex to its nearest hem point: a stretch of the ring with
                # no hem point nearest to it (the cut left it centimetres off) is pulled in too
                # (a zero-length segment at the vertex); one entry per vertex, not scaled by
                # the scan's density as the hem points' are (boundary_scale)
                dist, nearest = torch.cdist(vertices[start], hems).min(1)
                near = dist < radius
                points = torch.cat([points, hems[nearest[near]]])
                seg_start = torch.cat([seg_start, start[near]])
                seg_end = torch.cat([seg_end, start[near]])
                tpar = torch.cat([tpar, torch.zeros_like(dist[near])])
                weights = torch.cat([weights, torch.full_like(dist[near], 1.0 / scale)])
            if not len(points):
                return None
            return points, seg_start, seg_end, tpar, weights

    def _energy(self, vertices: torch.Tensor, target: torch.Tensor | None, frame: FrameData,
                correspondences: list, matches: list, sigma: float, template: bool,
                flips: list | None = None) -> dict[str, torch.Tensor]:
        """Eq. 15 (``template``) or Eq. 21 in the paper's scale
        (:func:`~clothcap_torch.energies.cloth.multi_cloth_energy`); ``vertices``, ``target``
        (P, 3); ``flips`` the round's flip references of the target."""
        c = self.config
        weights = ClothWeights(
            data=c.w_data * frame.scale,
            boundary=(c.w_boundary_template if template else c.w_boundary) * MM2
            * frame.boundary_scale,
            coupling=c.w_coupling * MM2,
            laplacian=(c.w_laplacian_template if template else c.w_laplacian) * MM2,
            ring_smoothness=c.w_ring_smoothness * MM2, flip=c.w_flip)
        return multi_cloth_energy(vertices, target, frame.points, correspondences, matches,
                                  self.packed, weights, sigma, flips)

    def _normaliser(self, frame: FrameData) -> float:
        return self.config.w_data * max(1.0, frame.scale * sum(len(p) for p in frame.points))

    def _round(self, frame: FrameData, state: ClothState, optimizer: torch.optim.LBFGS,
               phase: str, surface: Callable[[], torch.Tensor],
               target: torch.Tensor | None, sigma: float, boundary_radius: float,
               template: bool,
               prior: Callable[[], dict[str, torch.Tensor]] | None = None) -> None:
        """One round: correspondences of every part's points and of the hem points on the
        current surface (no_grad), then LBFGS on Eq. 15 (``template``) or Eq. 21. ``prior``
        gives terms already on the optimiser's scale (that of a mean data cost per point),
        added to the normalised total."""
        def refresh() -> Callable[[], dict[str, torch.Tensor]]:
            current = surface()[0]
            correspondences = [find_correspondences(pts, current, faces,
                                                    self.config.correspondence_radius)
                               if len(pts) else None
                               for pts, faces in zip(frame.points, self.packed.faces)]
            matches = [self._boundary_match(current, hems, i, boundary_radius,
                                            frame.boundary_scale)
                       for i, hems in enumerate(frame.boundary)]
            flips = None if target is None or not self.config.w_flip else [
                flip_reference(target[0], faces) for faces in self.packed.faces]

            def energy() -> dict[str, torch.Tensor]:
                terms = self._energy(surface()[0], None if target is None else target[0],
                                     frame, correspondences, matches, sigma, template, flips)
                return {**{k: v / norm for k, v in terms.items()},
                        **({} if prior is None else prior())}
            return energy

        norm = self._normaliser(frame)
        state.history.append(run_round(optimizer, phase, sigma, refresh, scale=norm))

    # ----- stage 1 -------------------------------------------------------------------------
    def initial_vertices(self, aligned: torch.Tensor, pose: torch.Tensor,
                         transl: torch.Tensor) -> torch.Tensor:
        """L at the start of stage 1 (1, P, 3): the single-mesh alignment A_0 at the parts
        cut from the body, the posed template for template garments."""
        with torch.no_grad():
            posed = self.pose(self.rest, pose, transl)
            src = self.packed.source
            from_body = aligned[:, src.clamp(min=0)]
            return torch.where((src >= 0)[None, :, None], from_body, posed)

    def fit_template(self, frame: FrameData, aligned: torch.Tensor, pose: torch.Tensor,
                     transl: torch.Tensor) -> ClothState:
        """Stage 1 on the A-pose frame (Eq. 15); sets L_bar (``self.rest``)."""
        c = self.config
        state = ClothState(pose.detach().clone(), transl.detach().clone(),
                           self.initial_vertices(aligned, pose, transl).clone())
        with torch.no_grad():   # the pose stays theta_0 (see the module docstring)
            target = self.pose(self.rest, state.pose, state.transl)
        optimizer = make_lbfgs([state.vertices], c.template_iterations, c.lbfgs_history)
        for sigma, radius in zip(c.template_sigmas, c.template_boundary_radii):
            self._round(frame, state, optimizer, "template", lambda: state.vertices, target,
                        sigma, radius, template=True)
        with torch.no_grad():
            self.rest = self.unpose(state.vertices, state.pose, state.transl)
            for _ in range(self.config.rebind_rounds):
                self._rebind_weights()
                self.rest = self.unpose(state.vertices, state.pose, state.transl)
        for part, r, w in zip(self.parts, self.packed.split(self.rest[0]),
                              self.packed.split(self.packed.weights)):
            part.rest = r.detach().cpu().numpy().astype(np.float64)
            part.weights = w.detach().cpu().numpy().astype(np.float64)
        self.templated = True
        return state

    def _rebind_weights(self) -> None:
        """Skin every part vertex cut from the body with the weights of the body surface point
        beneath it in the rest pose (barycentric on the subject's shaped body), instead of those
        of the vertex it was cut from: stage 1 moves garment vertices centimetres along the
        body (a hem slides onto the scan's hem), and the cut vertex's weights then belong to
        another place (docs/decisions.md)."""
        model = self.model
        data = model.data
        faces = data.faces[surface_face_mask(data.faces, data.interior_mask)]
        shaped = model.shape(self.betas)[0][0].cpu().numpy().astype(np.float64)
        from_body = (self.packed.source >= 0).cpu().numpy()
        rest = self.rest[0].cpu().numpy().astype(np.float64)[from_body]
        face, bary, _ = closest_on_mesh(rest, shaped, faces)
        body_weights = model.weights.cpu().numpy().astype(np.float64)
        blended = np.einsum("nk,nkj->nj", bary, body_weights[faces[face]])
        weights = self.packed.weights.clone()
        weights[torch.as_tensor(from_body, device=weights.device)] = torch.as_tensor(
            blended, dtype=weights.dtype, device=weights.device)
        self.packed.weights = weights

    # ----- stage 2 -------------------------------------------------------------------------
    def _body_data_cost(self, frame: FrameData, pose: torch.Tensor, transl: torch.Tensor,
                        sigma: float) -> float:
        """The data term of L = C(L_bar, theta) at ``pose``, ``transl`` over the parts that
        follow the body (a template garment on the root joint left out), no_grad."""
        with torch.no_grad():
            posed = self.pose(self.rest, pose, transl)[0]
            correspondences = [find_correspondences(pts, posed, faces,
                                                    self.config.correspondence_radius)
                               if len(pts) and part.attach == "body" else None
                               for pts, faces, part in zip(frame.points, self.packed.faces,
                                                           self.parts)]
            return float(self._energy(posed, None, frame, correspondences, [], sigma,
                                      False)["data"])

    def track_frame(self, frame: FrameData, previous: ClothState,
                    before: ClothState | None = None,
                    proposal: tuple[torch.Tensor, torch.Tensor] | None = None) -> ClothState:
        """Stage 2 for one frame (Eq. 21), warm-started from ``previous``: its pose and
        translation, moved on by ``multi_cloth.track_velocity`` times their change since
        ``before`` (the frame before it, when given). A fast motion (a knee bend) otherwise
        outruns the pose rounds; the full change (1.0) also carries the pose's poorly
        determined directions along (drift on a slow sequence). ``proposal``, the
        single-mesh fit's (pose, transl) of this frame, is the preferred start: the pose rounds
        begin there unless its data term over the parts that follow the body exceeds the warm
        start's by more than the factor ``multi_cloth.single_mesh_start_tolerance`` (where the
        single mesh lost the body; a skirt on the root joint is left out of the comparison:
        the single mesh's bridge across the legs says little about where it hangs). The
        parts' data hardly determine the pose directions along which the cloth drifts (a
        limb's twist), and the single mesh's pose, fitted with its prior to the whole scan,
        holds them better."""
        if not self.templated:
            raise MultiClothError("tracking needs the multi-cloth template of stage 1",
                                  fix="run fit_template on the A-pose frame first")
        c = self.config
        pose, transl = previous.pose.detach().clone(), previous.transl.detach().clone()
        if before is not None and c.track_velocity > 0:
            pose = pose + c.track_velocity * (previous.pose - before.pose).detach()
            transl = transl + c.track_velocity * (previous.transl - before.transl).detach()
        start, ratio = "previous", float("nan")
        if proposal is not None and c.track_pose_sigmas:
            sigma = c.track_pose_sigmas[0]
            other = proposal[0].detach().clone(), proposal[1].detach().clone()
            ratio = self._body_data_cost(frame, *other, sigma) / max(
                self._body_data_cost(frame, pose, transl, sigma), 1e-12)
            if ratio <= c.single_mesh_start_tolerance:
                pose, transl = other
                start = "single_mesh"
        state = ClothState(pose, transl, previous.vertices.detach().clone(), start=start,
                           start_cost_ratio=ratio)
        rest = self.rest

        def cloth() -> torch.Tensor:
            return self.pose(rest, state.pose, state.transl)

        def spine_prior() -> dict[str, torch.Tensor]:
            return {"spine_evenness": c.w_spine_evenness
                    * chain_unevenness(state.pose, self.spine)[0]}

        prior = spine_prior if c.w_spine_evenness else None

        optimizer = make_lbfgs([state.pose, state.transl], c.track_pose_iterations,
                               c.lbfgs_history)
        for sigma in c.track_pose_sigmas:   # the parts' data (L = C(L_bar, theta)), the spine
            self._round(frame, state, optimizer, "track_pose", cloth, None, sigma, 0.0,
                        template=False, prior=prior)
        with torch.no_grad():
            target = cloth()
            state.vertices = target.clone()
        optimizer = make_lbfgs([state.vertices], c.track_iterations, c.lbfgs_history)
        for sigma, radius in zip(c.track_sigmas, c.track_boundary_radii):
            self._round(frame, state, optimizer, "track", lambda: state.vertices, target,
                        sigma, radius, template=False)
        return state

    # ----- measurements --------------------------------------------------------------------
    def summary(self, state: ClothState, frame: FrameData) -> dict[str, Any]:
        """Per part: mean / p95 scan-to-mesh distance of its segmented points (mm) and the
        triangles flipped against the posed template; energies of the last round."""
        vertices = state.vertices[0].detach()
        with torch.no_grad():
            reference = self.pose(self.rest, state.pose, state.transl)[0]
        parts: dict[str, Any] = {}
        for part, faces, pts in zip(self.parts, self.packed.faces, frame.all_points):
            entry: dict[str, float] = {"points": float(len(pts))}
            if len(pts):
                dist = scan_to_mesh(pts, vertices, faces) * 1e3
                entry.update(scan_to_mesh_mean_mm=float(dist.mean()),
                             scan_to_mesh_p95_mm=float(np.quantile(dist, 0.95)))
            entry["flipped_faces"] = float(flipped_faces(vertices, reference, faces))
            parts[part.name] = entry
        return {"parts": parts, "energies": state.history[-1].energies,
                "seconds": float(sum(r.seconds for r in state.history))}


__all__ = ["ClothState", "FrameData", "MultiClothAligner", "spine_chain"]
