"""Multi-cloth alignment: one tracked mesh per garment plus the skin (paper section 5.3).

1. The segmented cloth template: the body model's mesh cut with the first frame's vertex
   labels into the skin and one piece per garment. Each face goes to the label most of its
   vertices carry; label islands smaller than ``multi_cloth.min_island_faces`` are merged into
   their surroundings and a garment keeps one connected piece. Vertices on a cut are duplicated,
   so every piece has its own open boundary; a garment's boundary loops are named after its rings
   (segmentation/rings.py). A garment of another topology (type ``skirt``) is a template mesh
   of its own attached to the root joint (paper 6.1), built from the first frame
   (:func:`skirt_template`).
2. Stage 1, the multi-cloth template on the A-pose frame (Eq. 15), over every part's vertices
   L, from the single-mesh alignment A_0 and at its pose theta_0:
   ``w_g E'_g + w_b E_bound + w_c E''_c + w_s E_lap + w_a E_smth`` with E'_g each part against
   the scan points segmented as its class (Eq. 16), E_bound each garment ring against the scan's
   hem points of that garment (Eq. 17), E''_c the edge coupling of every part to the posed body
   M(beta, theta) (Eq. 18), E_lap the Laplacian of each part's displacement (Eq. 19; on the
   skin as well as the garments: without it ~20 of the skin's 19k small triangles on hands,
   feet and face flipped per frame, measured on a 30-frame sequence) and
   E_smth the second differences along every ordered boundary loop (Eq. 20). The result is
   unposed (Eq. 8) into the multi-cloth template L_bar, posable with the body model.
3. Stage 2 tracks every frame: pose and translation from the previous frame with L =
   C(L_bar, theta), then L free with the coupling to C(L_bar, theta_k) (Eq. 21). The pose
   rounds also keep the spine's joints turning alike (``multi_cloth.w_spine_evenness``, not in
   the paper): the parts' data hardly see the model's spine joints turning against each other,
   and on the loose jersey they did, by +3.2 and -2.5 degrees about the vertical over 30
   frames as the arms rose (the true spine stayed straight), and the torso's cloth slid with
   them. Measured, 30 frames, 150k points, tangential drift of the cloth tied to both
   alignments: jersey 2.87 -> 1.96 mm (single mesh 2.82), spine error 3.4 -> 0.6 degrees. The
   A-pose prior of 5.1 straightened the spine too, but held a fast knee bend back: a 150-frame
   sequence lost frames 118-121 with it in every pose round at 5.1's weight, and 41 of its
   frames 100-142 with ten times that weight in the last pose round only; with the evenness
   term it loses none.

The pose is not optimised together with free vertices (the paper optimises both in Eq. 15):
E''_c compares edge vectors and E_lap the Laplacian of the displacement, and a rotation of the
body changes neither much (the Laplacian of a rigid motion is zero), so with L free the pose
drifts (measured: 0.1 rad at the root in stage 1, growing in tracking) and L_bar comes out
turned against the body. Stage 1 keeps the single-mesh model fit's theta_0; stage 2 finds theta_k
with L = C(L_bar, theta) first, then frees L at that pose.

The scan's hem points of garment g (:func:`scan_boundary_points`) are points of g on an edge of
g's point cloud (their neighbours' centroid lies off to one side) with skin or an inner garment
just past that edge: where an outer garment begins instead, g is hidden, not ended. The point past
the edge must be sure of its label by colour: a patch of g's cloth that the segmentation gave to
the garment beneath (similar colours) has an edge too, and it is no hem; so must the hem point
itself (skin the segmentation gave to a sleeve, down the arm, has an edge). And the edge must face
out of the garment through its nearest ring: inside a loose sleeve the cameras see the inner
sheet, whose edge (where the arm hides it) faces back into the sleeve (or sideways, towards
the arm: the edge must face out within ``multi_cloth.hem_opening_cosine``). Each hem point
is matched to the nearest segment of g's rings, and each ring vertex to its nearest hem point
(no_grad; farther than the round's radius: left out), and their distances stay
differentiable. Both ways: the first frame's cut can leave a stretch of a ring centimetres
from the hem (a loose sleeve hanging below the arm is labelled on the single mesh's bridge),
and no hem point is nearest to that stretch (measured over 30 frames: the jersey's left
sleeve ring 7.5 mm from its hem one way, 6.7 mm both ways).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import scipy.sparse as sp
import torch
from pykdtree.kdtree import KDTree

from ..body import BodyModel
from ..body.parts import PART_INDEX
from ..config import Config, GarmentConfig, MultiClothConfig, SegmentConfig
from ..energies.cloth import (boundary_term, closest_on_segments, edge_difference,
                              flip_barrier, garment_laplacian, robust_point_to_surface_sum,
                              ring_smoothness)
from ..energies.terms import chain_unevenness
from ..errors import ClothCapError
from ..geometry.closest import closest_on_mesh
from ..geometry.metrics import flipped_faces, scan_to_mesh
from ..geometry.topology import surface_face_mask, unique_edges
from ..geometry.tube import radial_envelope, tube_mesh
from ..io.schema import read_arrays
from ..io.writer import locks_output, write_json, write_npz, write_ply
from ..segmentation.rings import boundary_loops, name_rings, vertex_adjacency
from .single_mesh import RoundRecord, _lbfgs, find_correspondences, make_lbfgs

MM2 = 1e6   # (1000 mm / m)^2: the paper's weights of squared lengths are per mm^2


class MultiClothError(ClothCapError):
    """The multi-cloth template or a tracked frame could not be built."""


# ----- the segmented cloth template ------------------------------------------------------
@dataclass
class Part:
    """One piece of the multi-cloth template: the skin or a garment.

    Attributes (Vp part vertices):
        name, label: the class (0 skin, i the i-th garment of the configuration);
        source: (Vp,) the body model vertex each part vertex was cut from (-1 for a garment
            template of its own topology);
        faces: (Fp, 3) into the part's vertices;
        rings: ring name -> ordered part vertex ids (a garment's named boundary loops);
        loops: the part's other boundary loops (the skin's, unnamed ones);
        weights: (Vp, K) skinning weights;
        rest: (Vp, 3) rest-pose vertices: the coupling target of stage 1 (the shaped body at
            ``source``, or the garment template), then L_bar after stage 1;
        attach: "body" (cut from the body model) or "root" (a template on the root joint).
    """

    name: str
    label: int
    source: np.ndarray
    faces: np.ndarray
    rings: dict[str, np.ndarray]
    loops: list[np.ndarray]
    weights: np.ndarray
    rest: np.ndarray
    attach: str = "body"

    @property
    def num_vertices(self) -> int:
        return len(self.source)

    def all_loops(self) -> list[np.ndarray]:
        return list(self.rings.values()) + self.loops


def face_adjacency(faces: np.ndarray) -> sp.csr_matrix:
    """``(F, F)`` 0/1 adjacency of faces sharing an edge."""
    pairs = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    _, edge_id = np.unique(pairs, axis=0, return_inverse=True)
    edge_id = edge_id.reshape(-1)
    face_id = np.tile(np.arange(len(faces)), 3)
    incidence = sp.csr_matrix((np.ones(len(face_id)), (face_id, edge_id)))
    adj = (incidence @ incidence.T).tocsr()
    adj.setdiag(0)
    adj.eliminate_zeros()
    return (adj > 0).astype(np.float64).tocsr()


def open_garments(faces: np.ndarray, labels: np.ndarray, num_classes: int, rings: int
                  ) -> np.ndarray:
    """A morphological opening of every garment's faces (labels (F,) >= 1; the skin is left
    as it is: fingers are thin): eroded by ``rings`` rings of faces sharing a vertex, then
    dilated back inside the garment by ``rings + 1`` (on a triangle strip ``rings`` leave out
    the row of faces along a straight hem). What the opening removes, strips and tongues up to about
    2 ``rings`` faces wide, takes the label most of its neighbouring faces of other classes
    carry. A hem is a smooth curve; a tongue of the segmentation (a loose sleeve's label run
    down the arm on the single mesh's bridge) becomes a ring that stage 1 cannot straighten
    (measured: a 14 cm tongue left a sleeve ring 24 mm from its hem)."""
    if rings <= 0:
        return labels
    rows = np.repeat(np.arange(len(faces)), 3)
    incidence = sp.csr_matrix((np.ones(len(rows)), (rows, faces.reshape(-1))))
    around = (incidence @ incidence.T).tocsr()     # faces sharing a vertex, itself included
    out = labels.copy()
    for label in range(1, num_classes):
        mine = labels == label
        kept = mine.copy()
        for _ in range(rings):
            kept = (around @ (~kept).astype(np.float64)) == 0
        for _ in range(rings + 1):   # one ring more: a straight hem comes back whole
            kept = (around @ kept.astype(np.float64)) > 0
        removed = np.flatnonzero(mine & ~kept)
        out[removed] = -1
        while len(removed):
            votes = np.asarray(around[removed] @ np.eye(num_classes + 1)[out + 1])[:, 1:]
            votes[:, label] = 0
            decided = votes.max(1) > 0
            if not decided.any():
                out[removed] = label     # nothing else around: the garment keeps it
                break
            out[removed[decided]] = votes[decided].argmax(1)
            removed = removed[~decided]
    return out


def face_labels(faces: np.ndarray, vertex_labels: np.ndarray, num_classes: int,
                min_island_faces: int, max_rounds: int = 10, opening_rings: int = 0
                ) -> np.ndarray:
    """``(F,)`` label of every face: the label most of its vertices carry (three different
    labels: the outermost, the largest), garments opened by ``opening_rings``
    (:func:`open_garments`). Islands smaller than ``min_island_faces`` take the
    label most of their neighbouring faces carry, and every garment keeps only its largest
    connected piece; the skin may have several pieces (head, hands, feet)."""
    lab = vertex_labels[faces]
    a, b, c = lab.T
    out = np.where(a == b, a, np.where(b == c, b, np.where(a == c, a, lab.max(1))))
    out = open_garments(faces, out, num_classes, opening_rings)
    adj = face_adjacency(faces)
    for _ in range(max_rounds):
        changed = False
        for label in range(num_classes):
            mine = np.flatnonzero(out == label)
            if len(mine) == 0:
                continue
            sub = adj[mine][:, mine]
            count, comp = sp.csgraph.connected_components(sub, directed=False)
            sizes = np.bincount(comp, minlength=count)
            largest = sizes.argmax()
            for k in range(count):
                if k == largest or (label == 0 and sizes[k] >= min_island_faces):
                    continue
                island = mine[comp == k]
                around = adj[island].indices
                around = around[out[around] != label]
                if len(around) == 0:
                    continue
                out[island] = np.bincount(out[around], minlength=num_classes).argmax()
                changed = True
        if not changed:
            break
    return out


#: garment types whose topology is not the body's: a template mesh on the root joint (6.1)
TEMPLATE_TYPES = ("skirt",)


def skirt_template(points: np.ndarray, label: int, num_joints: int, name: str = "skirt",
                   columns: int = 64, row_step: float = 0.015) -> Part:
    """A skirt's template (paper 6.1): a tube around the vertical axis between the top and the
    bottom of ``points`` (M, 3), the garment's scan points of the first frame brought into the
    rest pose by the root joint, as wide in every direction as they reach and never narrower
    going down; rings ``waist`` and ``hem``; skinned to the root joint alone."""
    if len(points) < 50:
        raise MultiClothError(f"the {name} covers too little of the first frame for its "
                              "template", expected="at least 50 of its scan points",
                              got=str(len(points)), fix="check the segmentation")
    top, bottom = np.quantile(points[:, 1], [0.99, 0.01])
    rows = max(6, int(round((top - bottom) / row_step)) + 1)
    heights = np.linspace(top, bottom, rows)
    centre = np.median(points[:, [0, 2]], axis=0)
    envelope = radial_envelope(points, centre, heights, columns, band=row_step)
    envelope = np.where(np.isnan(envelope), np.nanmax(envelope), envelope)
    envelope = np.maximum.accumulate(envelope, axis=0)
    vertices, faces, waist, hem = tube_mesh(centre, heights, envelope)
    weights = np.zeros((len(vertices), num_joints))
    weights[:, 0] = 1.0
    return Part(name, label, -np.ones(len(vertices), dtype=np.int64), faces,
                {"waist": waist, "hem": hem}, [], weights, vertices, attach="root")


def cut_template(model: BodyModel, rest: np.ndarray, vertex_labels: np.ndarray,
                 garments: GarmentConfig, config: MultiClothConfig, segment: SegmentConfig,
                 template_points: dict[int, np.ndarray] | None = None) -> list[Part]:
    """Cut the body model's mesh into the skin and one part per garment (see the module
    docstring). ``rest`` (V, 3) is the coupling target of stage 1 in the rest pose (the
    subject's shaped body); ``vertex_labels`` (V,) the first frame's segmentation;
    ``template_points`` the rest-pose scan points of each garment of a template type (label ->
    (M, 3)), which its template is built from."""
    data = model.data
    faces = data.faces[surface_face_mask(data.faces, data.interior_mask)].astype(np.int64)
    names = garments.label_names
    labels = face_labels(faces, vertex_labels, len(names), config.min_island_faces,
                         opening_rings=config.garment_opening_rings)
    adjacency = vertex_adjacency(unique_edges(data.faces), data.num_vertices)
    parts = []
    for label, name in enumerate(names):
        if label > 0 and garments.garments[label - 1].type in TEMPLATE_TYPES:
            if not template_points or label not in template_points:
                raise MultiClothError(f"garment {name} needs its template's points",
                                      expected="its rest-pose scan points (template_points)")
            parts.append(skirt_template(template_points[label], label, model.num_joints,
                                        name))
            continue
        piece = faces[labels == label]
        if len(piece) == 0:
            raise MultiClothError(f"the segmented template has no {name} part",
                                  expected=f"faces labelled {name} in the first frame",
                                  fix="check the segmentation of the first frame")
        loops = boundary_loops(piece)
        if label == 0:
            rings: dict[str, np.ndarray] = {}
            other = [lp for lp in loops if len(lp) >= 3]
        else:
            entry = garments.garments[label - 1]
            found = name_rings(loops, entry.rings, data.part_labels, adjacency,
                               segment.ring_band_hops, segment.ring_min_vertices,
                               segment.ring_min_share, data.v_template)
            rings, other = found.named, [lp for lp in found.unnamed if len(lp) >= 3]
        used = np.unique(piece)
        local = -np.ones(data.num_vertices, dtype=np.int64)
        local[used] = np.arange(len(used))
        parts.append(Part(name, label, used, local[piece], {r: local[lp] for r, lp in
                                                            rings.items()},
                          [local[lp] for lp in other], data.weights[used].astype(np.float64),
                          rest[used].astype(np.float64)))
    return parts


def cloth_labels(labels: np.ndarray, probabilities: np.ndarray | None,
                 config: MultiClothConfig) -> np.ndarray:
    """The labels the stage fits to (N,), from the segmentation's point labels (N,) and colour
    posteriors (N, C): a point whose colour gives its own label less than
    ``min_colour_agreement`` (arm skin under a loose sleeve, labelled as the sleeve by its
    nearest vertex, would pull the sleeve in and look like a hem) takes the label its colour
    gives at least ``relabel_confidence``, or none (-1). The same holds for points the
    segmentation left unlabelled, too far from the single mesh: the cloth of a skirt, which the
    single mesh cannot span."""
    if probabilities is None:
        return labels
    own = probabilities[np.arange(len(labels)), np.maximum(labels, 0)]
    agree = (labels >= 0) & (own >= config.min_colour_agreement)
    best = probabilities.argmax(1)
    sure = probabilities[np.arange(len(labels)), best] >= config.relabel_confidence
    return np.where(agree, labels, np.where(sure, best, -1))


def colour_sure(labels: np.ndarray, probabilities: np.ndarray | None,
                config: MultiClothConfig) -> np.ndarray | None:
    """(N,) bool: labelled points whose colour posterior of their label (N,) is at least
    ``hem_confidence``; None without posteriors."""
    if probabilities is None:
        return None
    own = probabilities[np.arange(len(labels)), np.maximum(labels, 0)]
    return (labels >= 0) & (own >= config.hem_confidence)


# ----- hem points of the scan --------------------------------------------------------------
def ring_openings(vertices: np.ndarray, rings: dict[str, np.ndarray]
                  ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per ring of a garment mesh (vertices (V, 3), rings name -> ordered vertex ids): its
    vertices (n, 3) and the unit direction out of the garment through it (from the centroid of
    the garment's vertices around the ring's centre to that centre)."""
    openings = []
    for ids in rings.values():
        ring = vertices[ids]
        centre = ring.mean(0)
        radius = np.linalg.norm(ring - centre, axis=1).mean()
        around = vertices[np.linalg.norm(vertices - centre, axis=1) < 1.5 * radius]
        out = centre - around.mean(0)
        openings.append((ring, out / max(np.linalg.norm(out), 1e-12)))
    return openings


def scan_boundary_points(points: np.ndarray, labels: np.ndarray, label: int,
                         config: MultiClothConfig, rings: np.ndarray | None = None,
                         band: float = 0.08, sure: np.ndarray | None = None,
                         openings: list[tuple[np.ndarray, np.ndarray]] | None = None
                         ) -> np.ndarray:
    """Indices of the scan points on a hem of class ``label`` (see the module docstring).

    Args:
        points: (N, 3) the scan, metres; labels: (N,) its segmentation (-1 unlabelled).
        rings: (M, 3) where the garment's rings are expected (the previous frame's), or None:
            then only points within ``band`` m of them are tested (the test's neighbourhoods
            reach ``boundary_radius`` further), which is what makes tracking frames cheap.
        sure: (N,) bool, the points whose colour is sure of their label (see
            :func:`colour_sure`), or None (all): only those are hem points, and only those
            count as skin or inner cloth past an edge.
        openings: the garment's rings near this frame with the direction out of the garment
            through each (:func:`ring_openings`), or None: an edge must face out of the
            garment through its nearest ring (cosine above ``hem_opening_cosine``). Inside a
            loose sleeve the cameras see the inner sheet, whose edge, where the arm hides it,
            faces back into the sleeve.
    """
    own = np.flatnonzero(labels == label)
    lower = np.flatnonzero((labels >= 0) & (labels < label) & (True if sure is None else sure))
    candidate = None
    if rings is not None and len(own) and len(lower):
        near = KDTree(np.ascontiguousarray(rings, dtype=np.float32))
        d_own, _ = near.query(np.ascontiguousarray(points[own], dtype=np.float32))
        d_low, _ = near.query(np.ascontiguousarray(points[lower], dtype=np.float32))
        keep = d_own < band + config.boundary_radius
        own, candidate = own[keep], d_own[keep] < band
        lower = lower[d_low < band + config.boundary_reach]
    k = config.boundary_neighbours
    if len(own) <= k or len(lower) == 0:
        return np.zeros(0, dtype=np.int64)
    p = np.ascontiguousarray(points[own], dtype=np.float32)
    tested = own if candidate is None else own[candidate]   # their neighbours: all of own
    q = p if candidate is None else np.ascontiguousarray(p[candidate])
    dist, idx = KDTree(p).query(q, k=k, distance_upper_bound=config.boundary_radius)
    valid = np.isfinite(dist)
    count = valid.sum(1)
    neighbours = p[np.where(valid, idx, 0)]
    centroid = (neighbours * valid[..., None]).sum(1) / np.maximum(count, 1)[:, None]
    offset = centroid - q
    size = np.linalg.norm(offset, axis=1)
    spread = np.where(valid, dist, 0.0).sum(1) / np.maximum(count - 1, 1)  # self at distance 0
    edge = (size > config.boundary_offset * spread) & (count >= k // 2)
    if sure is not None:      # the hem point itself sure of its label (skin the segmentation
        edge &= sure[tested]  # gave to a sleeve has an edge too; measured: 32 of 34 such points)
    if not edge.any():
        return np.zeros(0, dtype=np.int64)
    candidates, outward = tested[edge], -offset[edge] / size[edge, None]
    if openings:
        near = np.stack([KDTree(np.ascontiguousarray(ring, dtype=np.float32)).query(
            np.ascontiguousarray(points[candidates], dtype=np.float32))[0]
            for ring, _ in openings])
        direction = np.stack([out for _, out in openings])[near.argmin(0)]
        facing = (outward * direction).sum(1) > config.hem_opening_cosine
        candidates, outward = candidates[facing], outward[facing]
        if not len(candidates):
            return np.zeros(0, dtype=np.int64)
    q = np.ascontiguousarray(points[lower], dtype=np.float32)
    d_low, i_low = KDTree(q).query(np.ascontiguousarray(points[candidates], dtype=np.float32),
                                   k=4, distance_upper_bound=config.boundary_reach)
    ok = np.isfinite(d_low)
    past = ((q[np.where(ok, i_low, 0)] - points[candidates][:, None]) * outward[:, None]
            ).sum(-1) > 0
    return candidates[(ok & past).any(1)]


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
    edge_weights: torch.Tensor    # (E,) coupling weight (larger on hands, feet and head)
    degree: torch.Tensor          # (P,) neighbours of every vertex in its part
    vertex_weights: torch.Tensor  # (P,) Laplacian weight (larger on hands, feet and head)
    ring_prev: torch.Tensor       # second differences along every loop
    ring_centre: torch.Tensor
    ring_next: torch.Tensor
    rings: list[list[tuple[str, torch.Tensor]]]   # per part: (ring name, packed ids)

    @classmethod
    def of(cls, parts: list[Part], extremity: np.ndarray, extremity_weight: float,
           dtype: torch.dtype, device: torch.device) -> "_Packed":
        """``extremity`` (V,) bool marks the body model's hand, foot and head vertices, whose
        part vertices are held ``extremity_weight`` times more firmly by the coupling and the
        Laplacian (as the coupling of paper 5.1)."""
        offsets = np.cumsum([0] + [p.num_vertices for p in parts]).tolist()
        as_long = lambda a: torch.as_tensor(np.asarray(a, dtype=np.int64), device=device)  # noqa
        as_float = lambda a: torch.as_tensor(a, dtype=dtype, device=device)  # noqa
        edges, edge_weights, vertex_weights, prev, centre, nxt, rings, faces = \
            [], [], [], [], [], [], [], []
        for part, start in zip(parts, offsets):
            faces.append(as_long(part.faces + start))
            local = unique_edges(part.faces)
            firm = np.zeros(part.num_vertices, dtype=bool) if part.attach != "body" else \
                extremity[part.source]
            vertex_weights.append(np.where(firm, extremity_weight, 1.0))
            edge_weights.append(np.where(firm[local].any(1), extremity_weight, 1.0))
            edges.append(local + start)
            for loop in part.all_loops():
                loop = loop + start
                prev.append(np.roll(loop, 1))
                centre.append(loop)
                nxt.append(np.roll(loop, -1))
            rings.append([(name, as_long(loop + start)) for name, loop in part.rings.items()])
        all_edges = np.concatenate(edges)
        degree = np.bincount(all_edges.reshape(-1), minlength=offsets[-1])
        return cls(offsets, as_long(np.concatenate([p.source for p in parts])),
                   as_float(np.concatenate([p.weights for p in parts])), faces,
                   as_long(all_edges), as_float(np.concatenate(edge_weights)),
                   as_float(degree), as_float(np.concatenate(vertex_weights)),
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

    def _rest_of(self, parts: list[Part]) -> torch.Tensor:
        ref = self.model.v_template
        return torch.as_tensor(np.concatenate([p.rest for p in parts]), dtype=ref.dtype,
                               device=ref.device)[None]

    # ----- posing --------------------------------------------------------------------------
    def pose(self, rest: torch.Tensor, pose: torch.Tensor, transl: torch.Tensor
             ) -> torch.Tensor:
        """C(rest, theta) + transl of every part (1, P, 3)."""
        return self.model.pose_points(rest, self.packed.weights, self.packed.source,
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
        posteriors ``probabilities`` (N, C), see :func:`cloth_labels`); hem points per garment
        (near the rings of ``previous``, the last frame's fit, when given). The rings' opening
        directions for the hem test come from ``surface`` (1, P, 3), default ``previous``'s
        vertices."""
        labels = cloth_labels(labels, probabilities, self.config)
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
        if surface is None and previous is not None:
            surface = previous.vertices
        shapes = None if surface is None else self.packed.split(surface[0].detach().cpu())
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
                correspondences: list, matches: list, sigma: float, template: bool
                ) -> dict[str, torch.Tensor]:
        """Eq. 15 (stage 1, ``target`` = M(beta, theta)) or Eq. 21 (stage 2, ``target`` =
        C(L_bar, theta_k)) in the paper's scale; ``vertices``, ``target`` (P, 3). Without a
        target (L = C(L_bar, theta) itself, the pose rounds) only the data term: coupling and
        Laplacian vanish there."""
        c, pk = self.config, self.packed
        data = vertices.new_zeros(())
        for faces, pts, corr in zip(pk.faces, frame.points, correspondences):
            if corr is not None:
                data = data + robust_point_to_surface_sum(pts, vertices, faces, corr.face_ids,
                                                          corr.bary, sigma, corr.valid)
        if target is None:
            return {"data": c.w_data * frame.scale * data}
        bound = vertices.new_zeros(())
        for match in matches:
            if match is not None:
                pts, a, b, tt, weights = match
                bound = bound + boundary_term(pts, vertices, a, b, tt, weights)
        lap = garment_laplacian(vertices, target, pk.edges, pk.degree, pk.vertex_weights)
        flip = {} if not c.w_flip else {"flip": c.w_flip * sum(
            flip_barrier(vertices, target, faces) for faces in pk.faces)}
        return {**flip, "data": c.w_data * frame.scale * data,
                "boundary": (c.w_boundary_template if template else c.w_boundary) * MM2
                * frame.boundary_scale * bound,
                "coupling": c.w_coupling * MM2 * edge_difference(vertices, target, pk.edges,
                                                                 pk.edge_weights),
                "laplacian": (c.w_laplacian_template if template else c.w_laplacian) * MM2
                * lap,
                "ring_smoothness": c.w_ring_smoothness * MM2 * ring_smoothness(
                    vertices, pk.ring_prev, pk.ring_centre, pk.ring_next)}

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
        params = optimizer.param_groups[0]["params"]
        start = time.perf_counter()
        with torch.no_grad():
            current = surface()[0]
            correspondences = [find_correspondences(pts, current, faces,
                                                    self.config.correspondence_radius)
                               if len(pts) else None
                               for pts, faces in zip(frame.points, self.packed.faces)]
            matches = [self._boundary_match(current, hems, i, boundary_radius,
                                            frame.boundary_scale)
                       for i, hems in enumerate(frame.boundary)]
        query = time.perf_counter() - start
        norm = self._normaliser(frame)
        for p in params:
            p.requires_grad_(True)

        def energy() -> dict[str, torch.Tensor]:
            terms = self._energy(surface()[0], None if target is None else target[0], frame,
                                 correspondences, matches, sigma, template)
            return {**{k: v / norm for k, v in terms.items()},
                    **({} if prior is None else prior())}

        terms, evaluating, evaluations = _lbfgs(optimizer, energy)
        for p in params:
            p.requires_grad_(False)
        state.history.append(RoundRecord(phase, sigma, optimizer.defaults["max_iter"],
                                         {k: v * norm for k, v in terms.items()},
                                         time.perf_counter() - start, query, evaluating,
                                         evaluations))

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
        optimizer = make_lbfgs([state.vertices], c.template_iterations)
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
        another place (measured: tangential drift of the shirt 2.9 -> see the closing note)."""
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
        determined directions along (measured drift on a slow sequence). ``proposal``, the
        single-mesh fit's (pose, transl) of this frame, is the preferred start: the pose rounds
        begin there unless its data term over the parts that follow the body exceeds the warm
        start's by more than the factor ``multi_cloth.single_mesh_start_tolerance`` (where the
        single mesh lost the body; a skirt on the root joint is left out of the comparison:
        the single mesh's bridge across the legs says little about where it hangs). The
        parts' data hardly determine the pose directions along which the cloth drifts (a
        limb's twist), and the single mesh's pose, fitted with its prior to the whole scan,
        holds them better (measured)."""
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

        prior = None
        if c.w_spine_evenness:
            def prior() -> dict[str, torch.Tensor]:
                return {"spine_evenness": c.w_spine_evenness
                        * chain_unevenness(state.pose, self.spine)[0]}

        optimizer = make_lbfgs([state.pose, state.transl], c.track_pose_iterations)
        for sigma in c.track_pose_sigmas:   # the parts' data (L = C(L_bar, theta)), the spine
            self._round(frame, state, optimizer, "track_pose", cloth, None, sigma, 0.0,
                        template=False, prior=prior)
        with torch.no_grad():
            target = cloth()
            state.vertices = target.clone()
        optimizer = make_lbfgs([state.vertices], c.track_iterations)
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


# ----- the template on disk ----------------------------------------------------------------
def template_arrays(parts: list[Part], betas: np.ndarray, frame_id: int) -> dict[str, np.ndarray]:
    """The multi-cloth template as npz arrays ``<part>__rest``, ``__faces``, ``__source``,
    ``__weights``, ``__ring__<name>``, ``__loop_<i>`` plus ``part_names``, ``part_labels``,
    ``part_attach``, ``betas`` and ``frame_id``."""
    arrays: dict[str, np.ndarray] = {
        "part_names": np.array([p.name for p in parts]),
        "part_labels": np.array([p.label for p in parts], dtype=np.int64),
        "part_attach": np.array([p.attach for p in parts]),
        "betas": np.asarray(betas, dtype=np.float32), "frame_id": np.int64(frame_id)}
    for p in parts:
        arrays[f"{p.name}__rest"] = p.rest.astype(np.float32)
        arrays[f"{p.name}__faces"] = p.faces.astype(np.int32)
        arrays[f"{p.name}__source"] = p.source.astype(np.int32)
        arrays[f"{p.name}__weights"] = p.weights.astype(np.float32)
        for name, ring in p.rings.items():
            arrays[f"{p.name}__ring__{name}"] = ring.astype(np.int32)
        for i, loop in enumerate(p.loops):
            arrays[f"{p.name}__loop_{i}"] = loop.astype(np.int32)
    return arrays


def parts_from_arrays(arrays: dict[str, np.ndarray]) -> list[Part]:
    """The inverse of :func:`template_arrays`."""
    parts = []
    for name, label, attach in zip(arrays["part_names"], arrays["part_labels"],
                                   arrays["part_attach"]):
        name = str(name)
        rings = {k.split("__ring__", 1)[1]: arrays[k].astype(np.int64) for k in arrays
                 if k.startswith(f"{name}__ring__")}
        loops = [arrays[f"{name}__loop_{i}"].astype(np.int64) for i in range(
            sum(k.startswith(f"{name}__loop_") for k in arrays))]
        parts.append(Part(name, int(label), arrays[f"{name}__source"].astype(np.int64),
                          arrays[f"{name}__faces"].astype(np.int64), rings, loops,
                          arrays[f"{name}__weights"].astype(np.float64),
                          arrays[f"{name}__rest"].astype(np.float64), str(attach)))
    return parts


# ----- the sequence driver (clothcap track-garments) -------------------------------------------
FRAME = "frame_{frame:06d}"
ARTIFACTS: dict[str, dict[str, Any]] = {
    "template": {"path": "garments/template.npz", "format": "npz",
                 "description": "the multi-cloth template L_bar in the rest pose: per part "
                                "<part>__rest, __faces, __source (body vertex it was cut from, "
                                "-1 none), __weights (skinning), __ring__<ring> ordered vertex "
                                "ids; part_names, part_labels, betas, frame_id",
                 "arrays": {"part_labels": {"dtype": "int64", "shape": ["P"]},
                            "betas": {"dtype": "float32", "shape": ["S"]}}},
    "template_mesh": {"path": "garments/template_{part}.ply", "format": "ply",
                      "description": "one part of the multi-cloth template (rest pose)"},
    "part_mesh": {"path": f"garments/frames/{FRAME}" + "_{part}.ply", "format": "ply",
                  "description": "one tracked part; vertex i is vertex i of its template"},
    "garments": {"path": f"garments/frames/{FRAME}.npz", "format": "npz",
                 "description": "pose, transl, <part>__vertices of every part and "
                                "<part>__ring__<ring> ordered vertex ids (template order)",
                 "arrays": {"pose": {"dtype": "float32", "shape": ["P"]},
                            "transl": {"dtype": "float32", "shape": [3]}}},
    "energies": {"path": f"garments/frames/{FRAME}_energies.json", "format": "json",
                 "description": "per-round energies (paper scale) of the frame's fit"},
}


def _path(out: Path, artifact: str, frame_id: int | None = None, part: str | None = None
          ) -> Path:
    pattern = ARTIFACTS[artifact]["path"]
    return out / pattern.format(frame=frame_id, part=part)


def _write_frame(out: Path, frame_id: int, aligner: MultiClothAligner, state: ClothState
                 ) -> None:
    arrays: dict[str, np.ndarray] = {
        "pose": state.pose[0].detach().cpu().numpy().reshape(-1).astype(np.float32),
        "transl": state.transl[0].detach().cpu().numpy().astype(np.float32)}
    for part, verts in zip(aligner.parts, aligner.packed.split(state.vertices[0].detach())):
        v = verts.cpu().numpy()
        write_ply(_path(out, "part_mesh", frame_id, part.name), v, part.faces)
        arrays[f"{part.name}__vertices"] = v.astype(np.float32)
        for name, ring in part.rings.items():
            arrays[f"{part.name}__ring__{name}"] = ring.astype(np.int32)
    write_json(_path(out, "energies", frame_id), history_records(state))
    write_npz(_path(out, "garments", frame_id), **arrays)   # last: marks the frame finished


def _load_state(out: Path, frame_id: int, aligner: MultiClothAligner) -> ClothState:
    ref = aligner.model.v_template
    with np.load(_path(out, "garments", frame_id)) as data:
        t = lambda a: torch.as_tensor(a, dtype=ref.dtype, device=ref.device)[None]  # noqa
        verts = np.concatenate([data[f"{p.name}__vertices"] for p in aligner.parts])
        return ClothState(t(data["pose"]), t(data["transl"]), t(verts))


@locks_output
def track_garments_sequence(out: str | Path, model: BodyModel, config: Config,
                            force: bool = False, workers: int = 1, fail_fast: bool = False
                            ) -> dict[str, Any]:
    """Multi-cloth alignment of every segmented frame of ``out`` (the folder of ``clothcap
    align`` and ``clothcap segment``): stage 1 on the first frame, stage 2 on the others.

    Writes ``OUT/garments/`` (see :data:`ARTIFACTS`) and its manifest ``OUT/garments/run.json``;
    a rerun resumes after the last finished frame. A frame without segmentation, whose scan
    cannot be read, or where a part's mean scan-to-mesh distance exceeds
    ``multi_cloth.max_mean_residual`` fails; tracking goes on from the last good frame. The
    template frame (the first) failing stops the stage with that error: no frame is ever
    tracked from a template that does not exist.
    """
    from .segment import segment_run
    from ..io.layout import stage_manifest
    from .sequence import RunManifest, drive_frames

    out = Path(out)
    spine_chain(model, config.multi_cloth)   # a model without those joints: before any write
    seq, garments, seg_status, _ = segment_run(out, model)
    ids = [f.frame_id for f in seq.frames]
    run = RunManifest(stage_manifest(out, "track_garments"), seq.manifest, ids, seq.fps,
                      garments.label_names, model, config, force, stage="track_garments",
                      artifacts=ARTIFACTS, inputs={"garments": garments.name})
    first_id = ids[0]
    template_path = _path(out, "template")
    aligner: MultiClothAligner | None = None
    previous: ClothState | None = None   # the last good frame's fit
    before: ClothState | None = None     # and the one before it (failed frames skipped)
    start = 0
    if not force and template_path.is_file():
        with np.load(template_path) as data:
            arrays = dict(data)
        aligner = MultiClothAligner(model, parts_from_arrays(arrays),
                                    torch.as_tensor(arrays["betas"])[None], config.multi_cloth)
        aligner.templated = True
        for i in ids:
            entry = run.frame(i)
            if entry["status"] == "done" and _path(out, "garments", i).is_file():
                before, previous = previous, _load_state(out, i, aligner)
            elif entry["status"] != "failed":
                break
            start += 1
        if previous is None:
            # a run killed after writing the template but before recording its frame: the
            # template is unfinished work, made again from the first frame
            aligner, start = None, 0
    run.write()

    def process(item: dict[str, Any]) -> tuple[dict[str, Any], dict[str, str]]:
        nonlocal aligner, previous, before
        frame_id = item["frame_id"]
        if seg_status.get(frame_id) != "done":
            raise MultiClothError(f"frame {frame_id} has no segmentation",
                                  got=f"segmentation status {seg_status.get(frame_id)}",
                                  fix="rerun `clothcap segment` for it")
        seg = read_arrays(out / "segmentation" / "frames" / f"frame_{frame_id:06d}.npz",
                          ("point_labels", "vertex_labels", "point_probabilities"),
                          f"clothcap segment {out} --garments {garments.name}")
        labels = seg["point_labels"].astype(np.int64)
        vertex_labels = seg["vertex_labels"].astype(np.int64)
        probabilities = seg["point_probabilities"].astype(np.float32)
        points = item["points"].numpy()
        templating = aligner is None
        if templating:
            if frame_id != first_id:
                raise MultiClothError("the multi-cloth template needs the first frame",
                                      got=f"frame {frame_id}",
                                      fix="rerun from the first frame (--force)")
            current = _template_aligner(out, frame_id, vertex_labels, model, garments, config,
                                        points, cloth_labels(labels, probabilities,
                                                             config.multi_cloth))
            fit = _first_fit(out, frame_id, model)
            frame = current.frame_data(points, labels, probabilities, seed=frame_id,
                                       surface=current.initial_vertices(*fit))
            state = current.fit_template(frame, *fit)
        else:
            current = aligner
            frame = current.frame_data(points, labels, probabilities, seed=frame_id,
                                       previous=previous)
            _, pose, transl = _first_fit(out, frame_id, model)
            state = current.track_frame(frame, previous, before, proposal=(pose, transl))
        if not (torch.isfinite(state.vertices).all() and torch.isfinite(state.pose).all()):
            raise MultiClothError(f"frame {frame_id}: the multi-cloth fit is not finite",
                                  expected="finite vertices and pose", got="NaN or inf",
                                  fix="check the frame's scan and segmentation")
        stats = current.summary(state, frame)
        means = [p["scan_to_mesh_mean_mm"] for p in stats["parts"].values()
                 if "scan_to_mesh_mean_mm" in p]       # (a part without points has none)
        worst = float(np.max(means)) if means else 0.0   # np.max keeps a NaN
        if not worst <= 1e3 * config.multi_cloth.max_mean_residual:
            raise MultiClothError(f"frame {frame_id}: implausible multi-cloth fit"
                                  + (" of the template frame: no frame can be tracked"
                                     if templating else ""),
                                  expected="every part's mean scan-to-mesh distance below "
                                  f"{1e3 * config.multi_cloth.max_mean_residual:.0f} mm",
                                  got=f"{worst:.1f} mm", fix="check the segmentation")
        if templating:   # the template only from a frame that passed the checks
            write_npz(template_path, **template_arrays(
                current.parts, current.betas[0].cpu().numpy(), frame_id))
            for part in current.parts:
                write_ply(_path(out, "template_mesh", part=part.name), part.rest, part.faces)
        _write_frame(out, frame_id, current, state)
        aligner = current
        metrics = {f"{name}__{key}": float(value) for name, entry in stats["parts"].items()
                   for key, value in entry.items()}
        metrics["pose_start_single_mesh"] = float(state.start == "single_mesh")
        if math.isfinite(state.start_cost_ratio):
            metrics["pose_start_cost_ratio"] = state.start_cost_ratio
        before, previous = previous, state
        return {"metrics": metrics}, {"worst_mm": f"{worst:.2f}"}

    results: dict[str, Any] = {"done": [], "failed": [], "skipped": ids[:start]}
    return drive_frames(run, seq, start, "track_garments", process, results, workers,
                        fail_fast, lambda: aligner is None or not aligner.templated)


def _first_fit(out: Path, frame_id: int, model: BodyModel
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The single-mesh alignment of the template frame: A_0, theta_0, transl_0 (1, ...)."""
    ref = model.v_template
    with np.load(out / "alignment" / "frames" / f"frame_{frame_id:06d}.npz") as fit:
        t = lambda a: torch.as_tensor(a, dtype=ref.dtype, device=ref.device)[None]  # noqa
        return t(fit["vertices"]), t(fit["pose"]), t(fit["transl"])


def _template_aligner(out: Path, frame_id: int, vertex_labels: np.ndarray, model: BodyModel,
                      garments: GarmentConfig, config: Config, points: np.ndarray,
                      labels: np.ndarray) -> MultiClothAligner:
    """The aligner of a new multi-cloth template: the body cut with the first frame's labels,
    coupled to the subject's shaped body (betas of the single-mesh fit); a template garment
    from its scan points ``points[labels == label]``, unposed by the root joint."""
    ref = model.v_template
    with np.load(out / "alignment" / "frames" / f"frame_{frame_id:06d}.npz") as fit:
        t = lambda a: torch.as_tensor(a, dtype=ref.dtype, device=ref.device)[None]  # noqa
        betas, pose, transl = t(fit["betas"]), t(fit["pose"]), t(fit["transl"])
    with torch.no_grad():
        shaped = model.shape(betas)[0][0].cpu().numpy()
    root = torch.zeros(1, model.num_joints, dtype=ref.dtype, device=ref.device)
    root[0, 0] = 1.0
    template_points = {}
    for label, entry in enumerate(garments.garments, start=1):
        if entry.type in TEMPLATE_TYPES:
            mine = t(points[labels == label])
            with torch.no_grad():
                rest = model.unpose_points(mine, root.expand(mine.shape[1], -1), None, betas,
                                           pose, transl)
            template_points[label] = rest[0].cpu().numpy().astype(np.float64)
    parts = cut_template(model, shaped, vertex_labels, garments, config.multi_cloth,
                         config.segment, template_points)
    return MultiClothAligner(model, parts, betas, config.multi_cloth)


def history_records(state: ClothState) -> list[dict[str, Any]]:
    return [asdict(r) for r in state.history]


__all__ = ["ClothState", "FrameData", "MultiClothAligner", "MultiClothError", "Part",
           "cloth_labels", "colour_sure", "cut_template", "face_labels", "parts_from_arrays",
           "scan_boundary_points", "skirt_template", "template_arrays",
           "track_garments_sequence"]
