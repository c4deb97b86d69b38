"""Single-mesh alignment and sequence tracking (paper section 5.1, Eq. 3-10).

Stage 1, the subject's cloth template from the A-pose frame (Eq. 3-8):

1. global alignment: the model in the A-pose of the prior, beta = 0, stood on the scan's floor
   and centred on it, turned to each of a few facings (the two directions perpendicular to the
   scan's widest horizontal axis, and the two along it); a short model-only fit per facing, the
   lowest data energy wins;
2. model-only fit (A = M, the coupling infinite): shape beta, pose theta and translation against
   the robust data term E_g, the pose prior E_theta and the shape prior E_beta, with the
   Geman-McClure bandwidth annealed;
3. free-form fit: A leaves the body to explain the cloth, held by the edge coupling E_c to
   M(beta, theta) whose weight decreases round by round (larger on hands, feet and head);
4. the cloth template A_bar = unpose(A) (Eq. 8), posable as C(A_bar, theta).

Stage 2 tracks every later frame (Eq. 9-10): pose and translation warm-started from the
previous frame with A = C(A_bar, theta), then A_k free with the coupling to C(A_bar, theta_k).

Correspondences (the nearest face of each scan point on the current surface) come from a BVH
query under no_grad at the start of every round; the distances stay differentiable through the
barycentric points on the mesh. Each round is one ``torch.optim.LBFGS`` run (strong Wolfe) and
records its per-term energies.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

from ..body import BodyModel
from ..body.parts import PART_INDEX
from ..config import AlignConfig
from ..energies.terms import data_term, displacement_laplacian, edge_coupling
from ..errors import ClothCapError
from ..geometry.closest import MeshIndex, closest_point_on_triangles
from ..geometry.topology import surface_face_mask, unique_edges


class AlignmentError(ClothCapError):
    """The alignment could not produce a plausible fit for a frame."""


# ----- set-up shared by both stages --------------------------------------------------------
@dataclass
class Topology:
    """What the energies need of the body model's mesh, built once."""

    faces: torch.Tensor           # (F, 3) all faces
    surface_faces: torch.Tensor   # faces a scan can see (no mouth / eye sockets)
    edges: torch.Tensor           # (E, 2) unique edges
    edge_weights: torch.Tensor    # (E,) coupling weight per edge
    edge_scale: torch.Tensor      # (E,) squared rest edge lengths of the template, m^2
    degree: torch.Tensor          # (V,) neighbours of each vertex

    @classmethod
    def of(cls, model: BodyModel, extremity_weight: float) -> "Topology":
        data = model.data
        faces = torch.as_tensor(data.faces)
        keep = surface_face_mask(data.faces, data.interior_mask)
        edges = unique_edges(data.faces)
        parts = data.part_labels
        extremity = np.isin(parts, [PART_INDEX[p] for p in ("head", "hand_l", "hand_r",
                                                            "foot_l", "foot_r")])
        vw = np.where(extremity, extremity_weight, 1.0)
        ew = 0.5 * (vw[edges[:, 0]] + vw[edges[:, 1]])
        scale = np.linalg.norm(data.v_template[edges[:, 0]]
                               - data.v_template[edges[:, 1]], axis=1) ** 2
        degree = np.bincount(edges.reshape(-1), minlength=data.num_vertices)
        dtype, device = model.v_template.dtype, model.v_template.device
        return cls(faces.to(device), torch.as_tensor(data.faces[keep]).to(device),
                   torch.as_tensor(edges).to(device),
                   torch.as_tensor(ew, dtype=dtype, device=device),
                   torch.as_tensor(scale, dtype=dtype, device=device),
                   torch.as_tensor(degree, dtype=dtype, device=device))


@dataclass
class Correspondences:
    face_ids: torch.Tensor    # (N,) into Topology.surface_faces
    bary: torch.Tensor        # (N, 3)
    valid: torch.Tensor       # (N,) float, 0 for points beyond the search radius


def find_correspondences(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor,
                         radius: float) -> Correspondences:
    """Nearest face of every point on the mesh (BVH, no_grad) and the barycentric
    coordinates of its closest point there."""
    with torch.no_grad():
        verts = vertices.detach()
        index = MeshIndex(verts.cpu(), faces.cpu())
        ids = torch.as_tensor(index.nearest_faces(points.cpu(), radius), device=points.device)
        valid = ids >= 0
        ids = ids.clamp(min=0)
        _, bary = closest_point_on_triangles(points, verts[faces[ids]])
    return Correspondences(ids, bary, valid.to(points.dtype))


@dataclass
class RoundRecord:
    """One round of a fit: its energies after LBFGS and where its time went (seconds:
    the BVH correspondence query, the energy + gradient evaluations, and in all)."""

    phase: str
    sigma: float
    iterations: int
    energies: dict[str, float]
    seconds: float
    correspondence_seconds: float = 0.0
    evaluation_seconds: float = 0.0
    evaluations: int = 0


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

    @classmethod
    def from_betas(cls, betas: torch.Tensor, pose: torch.Tensor, transl: torch.Tensor,
                   beta_scale: float = 1.0, free: torch.Tensor | None = None) -> "FitState":
        return cls(betas.detach() / beta_scale, pose, transl, beta_scale, free)

    @property
    def betas(self) -> torch.Tensor:
        return self.shape * self.beta_scale


def make_lbfgs(params: list[torch.Tensor], iterations: int) -> torch.optim.LBFGS:
    """``torch.optim.LBFGS`` with strong-Wolfe line search. One optimiser is kept over all the
    rounds of a phase: its curvature history survives the correspondence updates (which change
    the energy only a little), and that is what lets it scale pose and shape steps."""
    return torch.optim.LBFGS(params, lr=1.0, max_iter=iterations, history_size=20,
                             line_search_fn="strong_wolfe", tolerance_grad=1e-12,
                             tolerance_change=1e-14)


def _lbfgs(optimizer: torch.optim.LBFGS, energy: Callable[[], dict[str, torch.Tensor]]
           ) -> tuple[dict[str, float], float, int]:
    """``optimizer.max_iter`` LBFGS iterations on ``energy``'s total: the final terms, the
    seconds spent evaluating energy and gradient, and the number of evaluations.

    A step that leaves the parameters non-finite, or a line search that fails on a NaN energy
    (one that overshot into a region where a term is undefined; seen in multi-cloth stage 1
    on a 6k-point scan, which then tracked NaN vertices as done), is undone:
    the parameters go back to where the call started and the optimiser's history is cleared,
    so the next round starts afresh from finite values instead of carrying NaN on."""
    params = [p for group in optimizer.param_groups for p in group["params"]]
    saved = [p.detach().clone() for p in params]
    spent = [0.0, 0]

    def closure():
        start = time.perf_counter()
        optimizer.zero_grad()
        terms = energy()
        total = sum(terms.values())
        total.backward()
        spent[0] += time.perf_counter() - start
        spent[1] += 1
        return total

    try:
        optimizer.step(closure)
        diverged = not all(bool(torch.isfinite(p).all()) for p in params)
    except IndexError:   # torch's strong-Wolfe search fails so when the energy turns NaN
        diverged = True
    if diverged:
        with torch.no_grad():
            for p, before in zip(params, saved):
                p.copy_(before)
        optimizer.state.clear()
    with torch.no_grad():
        terms = energy()
    return {k: float(v) for k, v in terms.items()}, spent[0], spent[1]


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
               extra: Callable[[torch.Tensor], dict[str, torch.Tensor]] | None = None) -> None:
        """One round: correspondences of ``points`` on ``surface()`` (V, 3), then LBFGS on the
        robust data term plus ``extra(surface)`` over the optimiser's parameters; the energies
        are recorded."""
        params = optimizer.param_groups[0]["params"]
        start = time.perf_counter()
        faces = self.topology.surface_faces
        with torch.no_grad():
            corr = find_correspondences(points, surface(), faces,
                                        self.config.correspondence_radius)
        query = time.perf_counter() - start
        for p in params:
            p.requires_grad_(True)

        def energy() -> dict[str, torch.Tensor]:
            verts = surface()
            terms = {"data": data_term(points, verts, faces, corr.face_ids, corr.bary, sigma,
                                       corr.valid)}
            if extra is not None:
                terms.update(extra(verts))
            return terms

        terms, evaluating, evaluations = _lbfgs(optimizer, energy)
        for p in params:
            p.requires_grad_(False)
        state.history.append(RoundRecord(phase, sigma, optimizer.defaults["max_iter"], terms,
                                         time.perf_counter() - start, query, evaluating,
                                         evaluations))

    def _model_rounds(self, points: torch.Tensor, state: FitState, sigmas: tuple,
                      rounds: int, iterations: int, phase: str, with_shape: bool = True
                      ) -> None:
        """Model-only rounds (A = M(beta, theta) + transl, with the priors): ``rounds`` per
        bandwidth in ``sigmas``, one LBFGS optimiser throughout."""
        params = [state.pose, state.transl] + ([state.shape] if with_shape else [])
        optimizer = make_lbfgs(params, iterations)
        for sigma in sigmas:
            for _ in range(rounds):
                self._round(points, state, sigma, optimizer, phase,
                            lambda: self.model(state.betas, state.pose, state.transl).vertices[0],
                            lambda _: self._priors(state))

    def _free_rounds(self, points: torch.Tensor, state: FitState, sigmas: tuple,
                     couplings: tuple, iterations: int, phase: str,
                     target: Callable[[], torch.Tensor], priors: bool) -> None:
        """Free-form rounds: A (and pose, translation) against the data, coupled to
        ``target()`` (M in stage 1, C(A_bar, theta) in stage 2) with weight ``couplings[k]``
        in round k."""
        topo = self.topology
        optimizer = make_lbfgs([state.free, state.pose, state.transl], iterations)
        for sigma, coupling in zip(sigmas, couplings):
            def extra(free: torch.Tensor, coupling: float = coupling
                      ) -> dict[str, torch.Tensor]:
                model = target()[0]
                terms = {"coupling": coupling * edge_coupling(
                    free, model, topo.edges, topo.edge_weights, topo.edge_scale),
                    "laplacian": self.config.w_laplacian * displacement_laplacian(
                        free, model, topo.edges, topo.degree, topo.edge_scale)}
                if priors:
                    terms.update(self._priors(state))
                return terms

            self._round(points, state, sigma, optimizer, phase, lambda: state.free[0], extra)

    # global alignment ----------------------------------------------------------------------
    def initial_states(self, points: torch.Tensor) -> list[FitState]:
        """Beta = 0, the prior's A-pose, stood on the scan's floor and centred, for each facing
        candidate."""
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
            states.append(FitState.from_betas(betas, pose, transl, self.config.beta_scale))
        return states

    # stage 1 -----------------------------------------------------------------------------
    def fit_model(self, points: torch.Tensor) -> FitState:
        """Global alignment, then the model-only fit (A = M) of stage 1."""
        c = self.config
        candidates = self.initial_states(points)
        for state in candidates:
            self._model_rounds(points, state, c.init_sigmas, 1, c.model_iterations, "facing",
                               with_shape=False)
        state = min(candidates, key=lambda s: s.history[-1].energies["data"])
        self._model_rounds(points, state, c.model_sigmas, c.model_rounds, c.model_iterations,
                           "model")
        return state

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

        self._free_rounds(points, state, c.free_sigmas, c.free_couplings, c.free_iterations,
                          "free", target, priors=True)
        with torch.no_grad():
            self.template = self.model.unpose(state.free, state.betas, state.pose,
                                              state.transl)
        self.betas = state.betas.detach().clone()
        return state

    # stage 2 -----------------------------------------------------------------------------
    def cloth(self, state: FitState) -> torch.Tensor:
        """C(A_bar, theta) + transl, (1, V, 3)."""
        return self.model.pose_vertices(self.template, self.betas, state.pose, state.transl)

    def track_frame(self, scan_points: torch.Tensor, previous: FitState, seed: int = 0
                    ) -> FitState:
        """Stage 2 for one frame, warm-started from ``previous``."""
        if self.template is None:
            raise AlignmentError("tracking needs the cloth template of stage 1",
                                 fix="run fit_first_frame on the A-pose frame first")
        c = self.config
        points = self.subset(scan_points, seed)
        state = FitState.from_betas(self.betas, previous.pose.detach().clone(),
                                    previous.transl.detach().clone())
        optimizer = make_lbfgs([state.pose, state.transl], c.track_pose_iterations)
        for sigma in c.track_sigmas:
            self._round(points, state, sigma, optimizer, "track_pose",
                        lambda: self.cloth(state)[0])
        with torch.no_grad():
            state.free = self.cloth(state).clone()
        self._free_rounds(points, state, (c.track_sigmas[-1],), (c.track_coupling,),
                          c.track_free_iterations, "track_free", lambda: self.cloth(state),
                          priors=False)
        return state


# ----- measurements ------------------------------------------------------------------------
def surface_centroid(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted centroid (3,) of a mesh surface: comparable to the centroid of scan
    points, which sample the surface by area (a vertex mean would lean to the dense head and
    hands)."""
    tri = vertices[faces]
    area = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=1)
    return (area[:, None] * tri.mean(1)).sum(0) / area.sum()

def scan_to_mesh(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor
                 ) -> np.ndarray:
    """Distance (N,) of every scan point to the mesh, metres (exact, via the BVH)."""
    with torch.no_grad():
        index = MeshIndex(vertices.cpu(), faces.cpu())
        ids = torch.as_tensor(index.nearest_faces(points.cpu()), device=points.device)
        closest, _ = closest_point_on_triangles(points, vertices[faces[ids]])
        return (closest - points).norm(dim=1).cpu().numpy()


def flipped_faces(vertices: torch.Tensor, reference: torch.Tensor, faces: torch.Tensor,
                  sliver: float = 0.05) -> int:
    """Faces whose normal turned by more than 90 degrees from the reference mesh's. Slivers
    (reference area below ``sliver`` times the median face area) are not counted: their normals
    are numerically undefined."""
    def cross(v: torch.Tensor) -> torch.Tensor:
        tri = v[faces]
        return torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])

    with torch.no_grad():
        ref = cross(reference)
        area = ref.norm(dim=1)
        counted = area > sliver * area.median()
        return int((((cross(vertices) * ref).sum(1) < 0) & counted).sum())


def fit_summary(state: FitState, scan_points: torch.Tensor, topology: Topology,
                reference: torch.Tensor) -> dict[str, Any]:
    """Scan-to-alignment statistics (mm) and the energies of the last round."""
    dist = scan_to_mesh(scan_points, state.free[0].detach(), topology.surface_faces) * 1e3
    return {"scan_to_mesh_mean_mm": float(dist.mean()),
            "scan_to_mesh_median_mm": float(np.median(dist)),
            "scan_to_mesh_p95_mm": float(np.quantile(dist, 0.95)),
            "flipped_faces": flipped_faces(state.free[0], reference[0], topology.faces),
            "energies": state.history[-1].energies,
            "seconds": float(sum(r.seconds for r in state.history))}


__all__ = ["AlignmentError", "FitState", "SingleMeshAligner", "Topology", "fit_summary",
           "scan_to_mesh"]
