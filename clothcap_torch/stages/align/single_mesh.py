"""The single-mesh aligner of paper 5.1: stage 1 (the cloth template from the first frame, any
pose) and stage 2 (tracking), with the re-initialisation of a lost frame."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
import torch
from pykdtree.kdtree import KDTree
from scipy.spatial.transform import Rotation

from ...body import BodyModel
from ...body import lbs
from ...config import AlignConfig
from ...energies.terms import data_term, displacement_laplacian, edge_coupling, model_to_scan
from ...optim import RoundRecord, make_lbfgs, run_round
from .checks import AlignmentError, LostFrame, surface_centroid
from .correspondences import ReverseMatch, Topology, find_correspondences
from .robust_pose import (LIMBS, PartReport, ScanMatch, SearchRecord, limbs_of, part_report,
                          search_limbs, search_root)


#: A searched frame's pose rounds are run again while a pass lowers their data term by more
#: than this share (4x walk-turn frame 29 at 150k: 0.444, 0.398, 0.371 over three passes).
CONVERGED = 0.01
#: The spine's joints, which the root search also tries straight (the prior mean's).
SPINE = ("spine1", "spine2", "spine3")


@dataclass
class FitState:
    """Parameters of one frame's fit. The shape is optimised as ``shape = beta / beta_scale``:
    a unit of beta moves the body by millimetres to centimetres while a radian of pose moves a
    limb by decimetres, and the rescaling lets LBFGS move both (see ``align.beta_scale``)."""

    shape: torch.Tensor           # (1, S) beta / beta_scale
    pose: torch.Tensor            # (1, 3K)
    transl: torch.Tensor          # (1, 3)
    beta_scale: float = 1.0
    free: torch.Tensor | None = None   # (1, V, 3) the free-form mesh A
    history: list[RoundRecord] = field(default_factory=list)
    report: PartReport | None = None   # the per-part judgement of the pose (tracking)
    joint_step: float = 0.0            # largest joint displacement from the start frame, m
    frames_since: int = 1              # frames since the frame tracking started from
    chamfer: float = float("nan")      # two-way chamfer of C(A_bar, theta) on its own scan
    search: SearchRecord | None = None  # what the tracking's searches did, if they ran

    @classmethod
    def from_betas(cls, betas: torch.Tensor, pose: torch.Tensor, transl: torch.Tensor,
                   beta_scale: float = 1.0, free: torch.Tensor | None = None) -> "FitState":
        return cls(betas.detach() / beta_scale, pose, transl, beta_scale, free)

    @property
    def betas(self) -> torch.Tensor:
        return self.shape * self.beta_scale


# ----- stage 1 -----------------------------------------------------------------------------
class SingleMeshAligner:
    """Both stages for one sequence; state between frames is kept explicitly on the object."""

    def __init__(self, model: BodyModel, config: AlignConfig) -> None:
        config.validate()
        self.model = model
        self.config = config
        self.topology = Topology.of(model, config.coupling_extremity_weight)
        prior = model.pose_prior()
        self.pose_mean = torch.as_tensor(prior.mean, dtype=model.v_template.dtype,
                                         device=model.v_template.device)[None]
        self.template: torch.Tensor | None = None   # A_bar (1, V, 3)
        self.betas: torch.Tensor | None = None
        data = model.data
        self.visible = visible = np.ones(data.num_vertices, bool) \
            if data.interior_mask is None else ~np.asarray(data.interior_mask, bool)
        #: the vertices the two-way terms use: every third visible one
        self.match_vertices = np.flatnonzero(visible)[::3]
        self._match_index = torch.as_tensor(self.match_vertices, device=model.v_template.device)

    # energies ----------------------------------------------------------------------------
    def _priors(self, state: FitState) -> dict[str, torch.Tensor]:
        c = self.config
        prior = self.model.pose_prior()
        return {"pose_prior": c.w_pose_prior * prior.mahalanobis_sq(state.pose)[0],
                "shape_prior": c.w_shape_prior * (state.betas ** 2).sum()}

    def subset(self, points: torch.Tensor, seed: int = 0) -> torch.Tensor:
        """At most ``align.max_points`` of ``points`` (N, 3), drawn with ``seed``."""
        if len(points) <= self.config.max_points:
            return points
        gen = torch.Generator().manual_seed(seed)
        pick = torch.randperm(len(points), generator=gen)[: self.config.max_points]
        return points[pick.to(points.device)]

    def _round(self, points: torch.Tensor, state: FitState, sigma: float,
               optimizer: torch.optim.LBFGS, phase: str, surface: Callable[[], torch.Tensor],
               extra: Callable[[torch.Tensor], dict[str, torch.Tensor]] | None = None,
               reverse: ReverseMatch | None = None) -> None:
        """One round: correspondences of ``points`` on ``surface()`` (V, 3) (and, with
        ``reverse``, of the surface's vertices on the scan), then LBFGS on the robust data
        term(s) plus ``extra(surface)`` over the optimiser's parameters; the energies are
        recorded."""
        faces = self.topology.surface_faces

        def refresh() -> Callable[[], dict[str, torch.Tensor]]:
            current = surface()
            corr = find_correspondences(points, current, faces,
                                        self.config.correspondence_radius)
            targets = reverse.targets(current) if reverse is not None else None

            def energy() -> dict[str, torch.Tensor]:
                verts = surface()
                terms = {"data": data_term(points, verts, corr.surface, sigma, corr.valid)}
                if targets is not None:
                    terms["model_to_scan"] = self.config.w_model_to_scan * model_to_scan(
                        verts[reverse.subset], targets, sigma)
                if extra is not None:
                    terms.update(extra(verts))
                return terms
            return energy

        state.history.append(run_round(optimizer, phase, sigma, refresh))

    def _model_rounds(self, points: torch.Tensor, state: FitState, sigmas: tuple,
                      rounds: int, iterations: int, phase: str, with_shape: bool = True,
                      reverse: ReverseMatch | None = None, every_round: bool = False) -> None:
        """Model-only rounds (A = M(beta, theta) + transl, with the priors): at most
        ``rounds`` per bandwidth in ``sigmas``, one LBFGS optimiser throughout. Unless
        ``every_round``, a bandwidth ends early when a round lowers the total energy by less
        than ``align.model_round_tolerance`` of the round before's (0: never; the energies of
        one bandwidth are comparable, those of two are not)."""
        params = [state.pose, state.transl] + ([state.shape] if with_shape else [])
        optimizer = make_lbfgs(params, iterations, self.config.lbfgs_history)
        tolerance = 0.0 if every_round else self.config.model_round_tolerance
        for sigma in sigmas:
            previous = math.inf
            for _ in range(rounds):
                self._round(points, state, sigma, optimizer, phase,
                            lambda: self.model(state.betas, state.pose, state.transl).vertices[0],
                            lambda _: self._priors(state), reverse)
                total = sum(state.history[-1].energies.values())
                if tolerance > 0 and previous - total < tolerance * previous:
                    break
                previous = total

    def _free_rounds(self, points: torch.Tensor, state: FitState, sigmas: tuple,
                     couplings: tuple, iterations: int, phase: str,
                     target: Callable[[], torch.Tensor], priors: bool,
                     with_pose: bool = True) -> None:
        """Free-form rounds: A (and, ``with_pose``, pose and translation) against the data,
        coupled to ``target()`` (M in stage 1, C(A_bar, theta) in stage 2) with weight
        ``couplings[k]`` in round k."""
        topo = self.topology
        params = [state.free] + ([state.pose, state.transl] if with_pose else [])
        optimizer = make_lbfgs(params, iterations, self.config.lbfgs_history)
        for sigma, coupling in zip(sigmas, couplings):
            def extra(free: torch.Tensor, coupling: float = coupling
                      ) -> dict[str, torch.Tensor]:
                model = target()[0]
                terms = {"coupling": coupling * edge_coupling(
                    free, model, topo.differences, topo.edge_weights, topo.edge_scale),
                    "laplacian": self.config.w_laplacian * displacement_laplacian(
                        free, model, topo.laplacian, topo.edge_scale)}
                if priors:
                    terms.update(self._priors(state))
                return terms

            self._round(points, state, sigma, optimizer, phase, lambda: state.free[0], extra)

    # global alignment ----------------------------------------------------------------------
    def initial_states(self, points: torch.Tensor) -> list[FitState]:
        """Beta = 0, the prior's A-pose, stood on the scan's floor (with ``align.any_pose``, its
        head at the scan's top when the scan is much shorter than the model: a crouch) and
        centred, for each facing candidate."""
        model = self.model
        dtype, device = model.v_template.dtype, model.v_template.device
        betas = torch.zeros(1, model.num_betas, dtype=dtype, device=device)
        # robust statistics: a few outliers float around every scan
        low, high = torch.quantile(points[:, 1], torch.tensor([0.005, 0.995], dtype=dtype))
        body = points[(points[:, 1] >= low) & (points[:, 1] <= high)]
        centre = body[:, [0, 2]].median(0).values
        xz = body[:, [0, 2]] - centre
        _, vecs = torch.linalg.eigh(xz.T @ xz / len(xz))
        wide = vecs[:, -1]  # widest horizontal direction: the arms of an A-pose
        base = math.atan2(-float(wide[1]), float(wide[0]))  # the model's x axis along it
        states = []
        for offset in (0.0, math.pi, math.pi / 2, -math.pi / 2)[: self.config.yaw_candidates]:
            pose = self.pose_mean.clone()
            pose[0, 1] = base + offset
            with torch.no_grad():
                turned = model(betas, pose).vertices[0]
            transl = torch.zeros(1, 3, dtype=dtype, device=device)
            transl[0, [0, 2]] = centre - surface_centroid(turned, self.topology.surface_faces)[
                [0, 2]]
            transl[0, 1] = low - turned[:, 1].min()
            model_height = float(turned[:, 1].max() - turned[:, 1].min())
            if self.config.any_pose and float(high - low) < 0.9 * model_height:
                # a crouching subject (a squat, a deep knee bend): head to the scan's top,
                # and the legs, through the floor, are bent by the limb search
                transl[0, 1] = high - turned[:, 1].max()
            states.append(FitState.from_betas(betas, pose, transl, self.config.beta_scale))
        return states

    # stage 1 -----------------------------------------------------------------------------
    def reverse_match(self, points: torch.Tensor) -> ReverseMatch | None:
        """The reverse data term's matcher for ``points``, or None when its weight is 0."""
        if self.config.w_model_to_scan <= 0:
            return None
        return ReverseMatch(points, self._match_index)

    def fit_model(self, points: torch.Tensor) -> FitState:
        """Global alignment, then the model-only fit (A = M) of stage 1.

        The paper's A-pose start first: a short fit per facing candidate, the one of lowest
        data energy fitted fully. With ``align.any_pose``, when that fit leaves a limb lost
        (:meth:`judge`, the ``align.lost_*`` thresholds: a first frame far from the A-pose),
        the ``align.search_candidates`` facing candidates of lowest two-way chamfer have
        their doubtful limbs placed by the grid search (:func:`.robust_pose.search_limbs`)
        and are fitted again; of the best of these and the A-pose fit, the one of lowest
        chamfer wins, and is refitted once more (:meth:`refit`)."""
        c = self.config
        candidates = self.initial_states(points)
        for state in candidates:
            self._model_rounds(points, state, c.init_sigmas, 1, c.model_iterations, "facing",
                               with_shape=False)
        paper = min(candidates, key=lambda s: s.history[-1].energies["data"])
        if c.any_pose:   # the facing states stay as they are for the search
            paper = FitState(paper.shape.clone(), paper.pose.clone(), paper.transl.clone(),
                             paper.beta_scale, history=list(paper.history))
        self._model_rounds(points, paper, c.model_sigmas, c.model_rounds, c.model_iterations,
                           "model")
        if not c.any_pose:
            return paper

        def body(s: FitState) -> torch.Tensor:
            """The posed body model of ``s``, (1, V, 3), without gradients."""
            with torch.no_grad():
                return self.model(s.betas, s.pose, s.transl).vertices

        match = ScanMatch(points, self.match_vertices, c.search_sigma)
        reverse = self.reverse_match(points)

        def chamfer(s: FitState) -> float:
            return float(match.cost(body(s))[0])

        paper.report = self.judge(points, body(paper)[0])
        if not set(paper.report.lost) & set(LIMBS):   # (the body inside loose clothes or
            return self.refit(points, paper, match, reverse)   # hair leaves some far)
        doubtful = paper.report.lost
        searched = sorted(candidates, key=chamfer)[: c.search_candidates]
        for state in searched:
            _, limbs = self.doubtful_regions(points, body(state)[0])
            with torch.no_grad():
                rest = self.model.shape(state.betas)[0]
            self.place_limbs(state, match, self.posed_surface(rest, state.betas, state.transl),
                             limbs_of(limbs or doubtful))
            self._model_rounds(points, state, c.init_sigmas[-2:], 1, c.model_iterations,
                               "facing", with_shape=False, reverse=reverse)
        state = min(searched, key=chamfer)
        self._model_rounds(points, state, c.model_sigmas, c.model_rounds, c.model_iterations,
                           "model")
        return self.refit(points, min((paper, state), key=chamfer), match, reverse)

    def refit(self, points: torch.Tensor, state: FitState, match: ScanMatch,
              reverse: ReverseMatch | None) -> FitState:
        """The any-pose fit's last step: a copy of ``state`` turned and shifted by the root
        search, its limbs placed again by the limb search, and fitted again coarse to fine
        (``align.model_sigmas`` from the widest); of it and ``state``, the one of lower
        two-way chamfer is returned, judged. One annealing from a start far from the pose
        ends before it has converged (a squat with its pelvis tilted 0.26 rad back, MPJPE
        38 mm; refitted 12 mm). The refit runs every model round: from a far start a bandwidth
        can gain little for rounds and then move again (the tilted squat of the tests, MPJPE
        8.7 mm with every round, 19.4 with ``align.model_round_tolerance`` 0.003)."""
        c = self.config
        start = time.perf_counter()
        refit = FitState(state.shape.detach().clone(), state.pose.detach().clone(),
                         state.transl.detach().clone(), state.beta_scale, history=[])
        with torch.no_grad():
            rest = self.model.shape(refit.betas)[0]
        self.place_root(refit, match, lambda pose: self.model(refit.betas, pose,
                                                               refit.transl).vertices)
        self.place_limbs(refit, match, self.posed_surface(rest, refit.betas, refit.transl),
                         tuple(LIMBS), passes=1)
        self._model_rounds(points, refit, c.init_sigmas[-2:], 1, c.model_iterations,
                           "facing", with_shape=False, reverse=reverse)
        self._model_rounds(points, refit, c.model_sigmas, c.model_rounds, c.model_iterations,
                           "model", every_round=True)
        with torch.no_grad():
            costs = match.cost(torch.cat([self.model(s.betas, s.pose, s.transl).vertices
                                          for s in (state, refit)]))
        kept = bool(costs[1] < costs[0])
        # its rounds are recorded either way: what it cost, and whether it won
        record = RoundRecord("refit", match.sigma, 0, {
            "chamfer_before": float(costs[0]), "chamfer": float(min(costs)),
            "kept": float(kept)}, time.perf_counter() - start)
        best = refit if kept else state
        best.history = state.history + [replace(r, phase=f"refit_{r.phase}")
                                        for r in refit.history] + [record]
        with torch.no_grad():
            best.report = self.judge(points, self.model(best.betas, best.pose,
                                                        best.transl).vertices[0])
        return best

    def posed_surface(self, rest: torch.Tensor, betas: torch.Tensor, transl: torch.Tensor
                      ) -> Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor]:
        """``(pose (B, 3K), ids (n,) or None) -> (B, n or V, 3)``: the rest vertices ``rest``
        (1, V, 3) skinned by the body's joints J(betas) and translated, only the vertices
        ``ids`` where given (without pose correctives: the limb search's surface)."""
        weights = self.model.weights

        def surface(pose: torch.Tensor, ids: torch.Tensor | None) -> torch.Tensor:
            n = len(pose)
            transforms = self.model.joint_transforms(betas.expand(n, -1), pose)
            part = rest if ids is None else rest[:, ids]
            w = weights if ids is None else weights[ids]
            return lbs.skin(part.expand(n, -1, -1), w, transforms) + transl[:, None]
        return surface

    def place_limbs(self, state: FitState, match: ScanMatch,
                    surface: Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor],
                    limbs: tuple[str, ...] | None = None, passes: int = 2
                    ) -> dict[str, float]:
        """The limb search on ``state`` (its pose replaced in place); the costs before and
        after are recorded in its history."""
        start = time.perf_counter()
        kwargs = {} if limbs is None else {"limbs": limbs}
        pose, costs = search_limbs(surface, state.pose, match, self.model.joint_names,
                                   self.model.data.part_labels, reset=self.pose_mean,
                                   passes=passes, **kwargs)
        with torch.no_grad():
            state.pose.copy_(pose)
        state.history.append(RoundRecord("limb_search", match.sigma, 0,
                                         {"chamfer_before": costs["before"],
                                          "chamfer": costs["after"]},
                                         time.perf_counter() - start))
        return costs

    def place_root(self, state: FitState, match: ScanMatch,
                   posed: Callable[[torch.Tensor], torch.Tensor]) -> dict[str, float]:
        """The root search (:func:`.robust_pose.search_root`) on ``state``, whose posed surface
        for a pose (1, 3K) is ``posed(pose)`` (1, V, 3), with its spine as it is and with the
        spine of the pose prior's mean (a trunk left turned bends the spine to hold the data;
        turned back, the bend is wrong). Its pose and translation are replaced in place by the
        best; the costs before and after are recorded in its history."""
        start = time.perf_counter()
        spine = [i for i, n in enumerate(self.model.joint_names) if n in SPINE]
        straight = state.pose.detach().clone()
        for i in spine:
            straight[0, 3 * i:3 * i + 3] = self.pose_mean[0, 3 * i:3 * i + 3]
        before, best = None, None
        for pose in (state.pose.detach().clone(), straight):
            with torch.no_grad():
                pivot = self.model(state.betas, pose, state.transl).joints[0, 0]
                found = search_root(posed(pose), pivot, match)
            if before is None:
                before = found[2]["before"]
            if best is None or found[2]["after"] < best[3]["after"]:
                best = (pose, *found)
        pose, rotation, shift, costs = best
        root = Rotation.from_rotvec(pose[0, :3].cpu().numpy().astype(np.float64))
        pose[0, :3] = torch.as_tensor((Rotation.from_matrix(rotation) * root).as_rotvec(),
                                      dtype=pose.dtype, device=pose.device)
        if costs["after"] < before:
            with torch.no_grad():
                state.pose.copy_(pose)
                state.transl[0] += torch.as_tensor(shift, dtype=state.transl.dtype,
                                                   device=state.transl.device)
        state.history.append(RoundRecord("root_search", match.sigma, 0,
                                         {"chamfer_before": before,
                                          "chamfer": min(before, costs["after"])},
                                         time.perf_counter() - start))
        return {"before": before, "after": min(before, costs["after"])}

    def fit_first_frame(self, scan_points: torch.Tensor) -> FitState:
        """Stage 1 on the A-pose frame; sets the cloth template A_bar and the shape."""
        c = self.config
        if len(scan_points) < c.min_points:
            raise AlignmentError("too few scan points for stage 1",
                                 expected=f"at least {c.min_points}", got=str(len(scan_points)),
                                 fix="check the first frame of the sequence")
        points = self.subset(scan_points)
        state = self.fit_model(points)
        with torch.no_grad():
            state.free = self.model(state.betas, state.pose, state.transl).vertices.clone()

        def target() -> torch.Tensor:
            return self.model(state.betas, state.pose, state.transl).vertices

        # the pose stays the model-only fit's: free, it drifted under the cloth towards the
        # pose prior's A-pose while A held the data (a first frame with arms raised: MPJPE
        # 17 -> 104 mm)
        self._free_rounds(points, state, c.free_sigmas, c.free_couplings, c.free_iterations,
                          "free", target, priors=False, with_pose=False)
        with torch.no_grad():
            self.template = self.model.unpose(state.free, state.betas, state.pose,
                                              state.transl)
        self.betas = state.betas.detach().clone()
        match = ScanMatch(points, self.match_vertices, c.search_sigma)
        with torch.no_grad():
            state.chamfer = float(match.cost(self.cloth(state))[0])
        return state

    # stage 2 -----------------------------------------------------------------------------
    def cloth(self, state: FitState) -> torch.Tensor:
        """C(A_bar, theta) + transl, (1, V, 3)."""
        return self.model.pose_vertices(self.template, self.betas, state.pose, state.transl)

    def cloth_poses(self, pose: torch.Tensor, transl: torch.Tensor) -> torch.Tensor:
        """C(A_bar, theta) + transl for a batch of poses (B, 3K), one translation (1, 3):
        (B, V, 3)."""
        n = len(pose)
        return self.model.pose_vertices(self.template.expand(n, -1, -1),
                                        self.betas.expand(n, -1), pose, transl.expand(n, -1))

    def judge(self, points: torch.Tensor, surface: torch.Tensor) -> PartReport:
        """The per-part judgement (:func:`.robust_pose.part_report`) of the posed surface
        (V, 3) against ``points`` (N, 3), with the ``align.lost_*`` thresholds."""
        c = self.config
        faces = self.topology.surface_faces
        with torch.no_grad():
            corr = find_correspondences(points, surface, faces, float("inf"))
            closest = corr.surface(surface)
            dist = (closest - points).norm(dim=1).cpu().numpy()
        parts = self.model.data.part_labels
        point_part = parts[faces[corr.face_ids, 0].cpu().numpy()]
        tree = KDTree(np.ascontiguousarray(points.cpu().numpy(), dtype=np.float32))
        return part_report(dist, point_part, surface.detach().cpu().numpy(), parts,
                           self.visible, tree, c.lost_far, c.lost_far_share, c.lost_vertex_gap,
                           points=points.detach().cpu().numpy())

    def doubtful_regions(self, points: torch.Tensor, surface: torch.Tensor
                         ) -> tuple[PartReport, list[str]]:
        """:meth:`judge` of ``surface`` (V, 3), and the regions whose limbs the search should
        place again: those judged lost, and the limbs with more than
        ``align.search_far_share`` of their points far (not the head or trunk below the lost
        threshold: hair or a loose top leaves their points off the body, and a search of
        every limb would follow each frame)."""
        report = self.judge(points, surface)
        return report, sorted(set(report.lost) | {
            r for r in LIMBS if report.far_share[r] > self.config.search_far_share})

    def _pose_rounds(self, points: torch.Tensor, state: FitState,
                     reverse: ReverseMatch | None, wide: bool = True) -> None:
        """Stage 2's pose rounds, one per ``align.track_sigmas``; without ``wide`` the first."""
        c = self.config
        lbfgs = make_lbfgs([state.pose, state.transl], c.track_pose_iterations, c.lbfgs_history)
        for sigma in (c.track_sigmas if wide or len(c.track_sigmas) < 2 else
                      c.track_sigmas[1:]):
            self._round(points, state, sigma, lbfgs, "track_pose",
                        lambda: self.cloth(state)[0], reverse=reverse)

    def _converge_pose(self, points: torch.Tensor, state: FitState,
                       reverse: ReverseMatch | None) -> None:
        """The pose rounds of a searched frame, repeated (``align.search_pose_passes`` at
        most) while a pass lowers the data term at the last bandwidth by more than
        :data:`CONVERGED`: a frame that moved fast is not converged after one pass. A pass
        that raised it (new correspondences) is undone."""
        previous = float("inf")
        for _ in range(self.config.search_pose_passes):
            kept = state.pose.detach().clone(), state.transl.detach().clone()
            self._pose_rounds(points, state, reverse)
            data = state.history[-1].energies["data"]
            if data > previous:
                with torch.no_grad():
                    state.pose.copy_(kept[0])
                    state.transl.copy_(kept[1])
            if data > (1.0 - CONVERGED) * previous:
                break
            previous = data

    def _reinitialise(self, points: torch.Tensor, state: FitState, match: ScanMatch,
                      reverse: ReverseMatch | None) -> FitState:
        """A frame whose trunk is lost after the limb search (the whole body left behind: a
        fast squat or turn) fitted again from no pose at all, as stage 1 fits the first frame
        (:meth:`fit_model`), then posed with the cloth template; whichever of it and
        ``state`` has the lower two-way chamfer is returned, judged."""
        start = time.perf_counter()
        found = self.fit_model(points)
        fresh = FitState.from_betas(self.betas, found.pose.detach().clone(),
                                    found.transl.detach().clone())
        fresh.history = [replace(r, phase=f"reinit_{r.phase}") for r in found.history]
        self._pose_rounds(points, fresh, reverse)
        with torch.no_grad():
            costs = match.cost(torch.cat([self.cloth(state), self.cloth(fresh)]))
        # recorded either way: what it cost, and whether it won
        record = RoundRecord("reinit", match.sigma, 0, {
            "chamfer_before": float(costs[0]), "chamfer": float(min(costs)),
            "kept": float(costs[1] < costs[0])}, time.perf_counter() - start)
        if costs[1] >= costs[0]:
            state.history.append(record)
            return state
        with torch.no_grad():
            fresh.report = self.judge(points, self.cloth(fresh)[0])
        fresh.history = state.history + fresh.history + [record]
        return fresh

    def _start(self, match: ScanMatch, previous: FitState, before: FitState | None,
               latest: FitState | None, frames_since: int
               ) -> tuple[torch.Tensor, torch.Tensor, bool]:
        """A tracked frame's start (:meth:`track_frame`): the pose and translation of lowest
        two-way chamfer among the starts, and whether its pose rounds begin with the wide
        one (not when that chamfer is within ``align.wide_round_skip`` of the previous fit's
        on its own scan: no limb moved far, and the wide round has nothing to bring back)."""
        c = self.config
        pose, transl = previous.pose.detach(), previous.transl.detach()
        starts = [(pose, transl)]
        if c.predict_motion and before is not None:   # carried over frames_since frames
            predicted = pose + frames_since * (pose - before.pose.detach())
            moved = transl + frames_since * (transl - before.transl.detach())
            starts.append((predicted, moved))
            # the predicted root and translation with the limbs of the latest frame: a turn
            # extrapolates, walking legs swing back (4x walk-turn, 30 frames: the start that
            # won was the lost frame's whole pose, its yaw 0.13 rad behind, and frames 21-29
            # stayed lost; with this start all nine were held)
            limbs = (latest if latest is not None else previous).pose.detach()
            starts.append((torch.cat([predicted[:, :3], limbs[:, 3:]], 1), moved))
        if latest is not None:
            starts.append((latest.pose.detach(), latest.transl.detach()))
        if len(starts) == 1 and not (c.wide_round_skip > 0 and math.isfinite(previous.chamfer)):
            return pose, transl, True
        with torch.no_grad():
            costs = [float(match.cost(self.cloth_poses(p, t))[0]) for p, t in starts]
        best = int(np.argmin(costs))
        return (*starts[best], not costs[best] <= c.wide_round_skip * previous.chamfer)

    def track_frame(self, scan_points: torch.Tensor, previous: FitState, seed: int = 0,
                    before: FitState | None = None, latest: FitState | None = None,
                    frames_since: int = 1, jump_reference_mm: float = float("inf")
                    ) -> FitState:
        """Stage 2 for one frame, warm-started from ``previous`` (the last good frame), or
        from whichever of these matches the scan better (two-way chamfer, :meth:`_start`):
        with ``align.predict_motion`` and ``before`` (the good frame just before ``previous``)
        the constant-velocity prediction (``frames_since`` frames ahead) and its root and
        translation with the joints of ``latest`` (else ``previous``), and ``latest``, the pose
        of a lost frame tracked since ``previous`` (often nearer the motion than the last good
        one). ``frames_since`` is how many frames ago ``previous`` was.

        The pose rounds match both ways (scan to C(A_bar, theta) and its vertices to the scan).
        Their result is judged per body region (:meth:`doubtful_regions`): a region judged
        lost (every limb for the trunk or head), or a limb with more than
        ``align.search_far_share`` of its points far, is searched (:meth:`_search`); every
        limb is when the p95 distance of the scan to C(A_bar, theta) jumped more than
        ``align.lost_p95_margin`` above ``jump_reference_mm`` (``inf``: no jump test, see
        :class:`.checks.JumpTrust`). A trunk still lost, the frame is fitted again from no
        pose (:meth:`_reinitialise`). The free-form rounds follow; ``state.report`` holds the
        last judgement."""
        if self.template is None:
            raise AlignmentError("tracking needs the cloth template of stage 1",
                                 fix="run fit_first_frame on the A-pose frame first")
        c = self.config
        points = self.subset(scan_points, seed)
        reverse = self.reverse_match(points)
        match = ScanMatch(points, self.match_vertices, c.search_sigma, seed=seed)
        pose, transl, wide = self._start(match, previous, before, latest, frames_since)
        state = FitState.from_betas(self.betas, pose.clone(), transl.clone())
        self._pose_rounds(points, state, reverse, wide)
        with torch.no_grad():
            state.report, doubtful = self.doubtful_regions(points, self.cloth(state)[0])
        # searched in doubt, or when the residual jumped (a fast turn: no limb far)
        if doubtful or state.report.p95_mm > jump_reference_mm + 1e3 * c.lost_p95_margin:
            state.search = self._search(points, state, match, reverse, doubtful)
        if c.any_pose and "trunk" in state.report.lost:
            state = self._reinitialise(points, state, match, reverse)
        with torch.no_grad():
            state.free = self.cloth(state).clone()
        self._free_rounds(points, state, (c.track_sigmas[-1],), (c.track_coupling,),
                          c.track_free_iterations, "track_free", lambda: self.cloth(state),
                          priors=False)
        with torch.no_grad():
            joints = self.model(self.betas, torch.cat([state.pose, previous.pose]),
                                torch.cat([state.transl, previous.transl])).joints
        state.joint_step = float((joints[0] - joints[1]).norm(dim=-1).max())
        state.frames_since = frames_since
        with torch.no_grad():
            state.chamfer = float(match.cost(self.cloth(state))[0])
        return state

    def _search(self, points: torch.Tensor, state: FitState, match: ScanMatch,
                reverse: ReverseMatch | None, doubtful: list[str]) -> SearchRecord:
        """A tracked frame's searches, on ``state`` in place: :meth:`place_root`, the limb grid
        search (the ``doubtful`` regions' limbs, all if none) and :meth:`_converge_pose`."""
        before = state.report.p95_mm
        with torch.no_grad():
            joints = self.model(self.betas, state.pose, state.transl).joints.clone()
        self.place_root(state, match, lambda pose: self.cloth_poses(pose, state.transl))
        surface = self.posed_surface(self.template, self.betas, state.transl)
        self.place_limbs(state, match, surface, limbs_of(doubtful) if doubtful else tuple(LIMBS),
                         passes=1)
        self._converge_pose(points, state, reverse)
        with torch.no_grad():
            state.report = self.judge(points, self.cloth(state)[0])
            moved = self.model(self.betas, state.pose, state.transl).joints - joints
        return SearchRecord(list(doubtful), before, state.report.p95_mm,
                            1e3 * float(moved.norm(dim=-1).max()))


__all__ = ["AlignmentError", "FitState", "LostFrame", "SingleMeshAligner"]
