"""Garment segmentation on the alignment's mesh graph (paper 5.2, Eq. 11-14), with evidence
beyond colour (issue 17).

Per frame k, with the aligned mesh A_k (model topology), its stage-1 body fit and the scan S_k:

1. every scan point is attached to its nearest vertex of A_k (points farther than
   ``segment.assign_radius`` are not attached: they have no vertex, see step 6);
2. appearance (Eq. 12): one colour GMM per class gives each point -log p(class | colour),
   floored; a vertex's unary is the sum over its points divided by the mean number of points per
   vertex, so weights do not depend on the scan density;
3. geometry (segmentation/geometry.py): each point's signed offset from the inner body (the body
   model refitted on the first frame to lie on the skin, under the cloth; later frames pose it
   with their own stage-1 fit) costs skin where it stands off and a garment where it lies on the
   body, weighted by how much colour confuses the pair and by how far the garment stands off,
   and the skin's cost by how well the inner body lies on the nearest sure skin (head, hands,
   feet: a bulge the body model cannot follow stands off like cloth); points next to a label
   boundary are all measured, the others a random subset;
4. the garment prior (Eq. 13) adds a cost per vertex from its body part's level for the class,
   and the time prior ``segment.w_time`` for a label other than the previous frame's;
5. Potts on mesh edges (Eq. 14), contrast-sensitive where colour is confused: the weight is
   raised where the offset is smooth and stays plain across an offset step (a hem);
   alpha-expansion with PyMaxflow minimises the sum (Eq. 11);
6. scan points take the label of their nearest vertex; where the few nearest vertices
   disagree (a boundary) the point takes the one of those labels its own evidence (colour and
   offset) favours most; points beyond ``assign_radius`` take the label of the labelled scan
   points they are connected to through the scan (``segment.grow_spacings``,
   segmentation/region_growing.py: a skirt's cloth between the legs);
7. each garment's piece is cut out, its boundary loops found and named (segmentation/rings.py);
   points near a ring vertex carry that ring's id.

The first frame's GMMs come from k-means voting and are refit from its own MRF labels
(``segment.first_frame_rounds``); later frames refit them from a pool of confident samples of
the previous ``segment.history`` frames plus the first frame (segmentation/appearance.py).
Where the offsets were measured, the first frame is then labelled again, all of it, with
offsets from the skin level its labels found (segmentation/geometry.py :func:`skin_level`:
where a body leaves the model's shape space), which later frames keep.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from pykdtree.kdtree import KDTree

from ...body import BodyModel
from ...body.parts import LIMB_ENDS, PART_NAMES
from ...config import GarmentConfig, SegmentConfig
from ...geometry.closest import SurfaceIndex
from ...geometry.topology import surface_face_mask, unique_edges
from ...segmentation.appearance import (AppearancePool, ClassGMMs, SegmentationError,
                                       balanced_samples, colour_features, drift, kmeans_voting)
from ...segmentation.geometry import (BodyParameters, InnerBody, MinimalShape,
                                     colour_confusion, evidence_metrics, fit_inner_body,
                                     labels_in_doubt, offset_costs, offsets_from,
                                     skin_level, skin_probability)
from ...segmentation.layers import enclosed_pieces, layers_under, recessed
from ...segmentation.mrf import alpha_expansion, energy
from ...segmentation.prior import (prior_cost, prior_levels, prior_vote_weight,
                                    why_no_samples)
from ...segmentation.region_growing import grow_labels, point_spacing
from ...segmentation.rings import (GarmentRings, boundary_loops, name_rings, vertex_adjacency,
                                   vertex_rings)
from ...timing import timed
from .evidence import Evidence, Offsets, softmax_neg
from .quality import check_first_frame, frame_quality


@dataclass
class SegmentState:
    """What one frame hands the next: the appearance pool, the first frame's GMMs (the drift
    reference), the current GMMs, the vertex labels (the MRF's warm start and the time prior)
    and the inner body (fitted on the first frame)."""

    pool: AppearancePool
    reference: ClassGMMs
    gmms: ClassGMMs
    vertex_labels: np.ndarray
    inner: InnerBody | None = None


@dataclass
class Attachment:
    """Scan points attached to the alignment's vertices."""

    vertex: np.ndarray      # (N,) nearest vertex id
    distance: np.ndarray    # (N,) to it, m
    attached: np.ndarray    # (N,) bool, within segment.assign_radius
    tree: KDTree            # over the vertices, for boundary queries
    points: np.ndarray      # (N, 3) float32 query points


@dataclass
class FrameSegmentation:
    vertex_labels: np.ndarray          # (V,) int64 class per vertex (0 skin)
    point_labels: np.ndarray           # (N,) int64 class per scan point, file order; -1 none
    vertex_probabilities: np.ndarray   # (V, C) softmax of the vertex unaries
    point_probabilities: np.ndarray    # (N, C) posterior of each scan point from its own
    #                                    evidence: colour, and its offset with geometry on
    rings: list[GarmentRings]          # per garment, innermost first
    point_ring: np.ndarray             # (N,) int64 ring id (GarmentConfig.ring_table) or -1
    energy: float
    metrics: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


class Segmenter:
    """The MRF of paper 5.2 on the body model's mesh graph, for one garment configuration."""

    def __init__(self, model: BodyModel, garments: GarmentConfig, config: SegmentConfig,
                 seed: int = 0, minimal: MinimalShape | None = None) -> None:
        data = model.data
        self.model = model
        self.garments = garments
        self.config = config
        self.seed = seed
        self.minimal = minimal   # the subject's minimally clothed shape: the inner body's
        self.num_classes = len(garments.label_names)
        self.part_labels = data.part_labels
        self.rest = np.asarray(data.v_template, np.float64)   # where rings are expected
        levels = prior_levels(garments, data.part_labels)
        self.unlikely = levels == 2
        self.likely = levels == 0
        self.sure_skin = self.likely[:, 0] & self.unlikely[:, 1:].all(axis=1)
        self.limb_ends = self.sure_skin & np.isin(data.part_labels, LIMB_ENDS)  # hold limbs
        self.limb_end_groups = np.full(data.num_vertices, -1)   # each its own size
        for g, part in enumerate(LIMB_ENDS):
            self.limb_end_groups[self.limb_ends & (data.part_labels == part)] = g
        sure = np.flatnonzero(self.sure_skin)   # each vertex's nearest sure-skin part (rest)
        self.judged_by = None if not len(sure) else self.part_labels[sure[KDTree(
            self.rest[sure]).query(self.rest, k=1)[1].astype(np.int64)]]
        self.prior = prior_cost(levels, config.prior_costs)
        self.vote_weight = prior_vote_weight(levels)
        faces = data.faces.astype(np.int64)
        self.surface_faces = faces[surface_face_mask(faces, data.interior_mask)]
        self.edges = unique_edges(faces)
        self.adjacency = vertex_adjacency(self.edges, data.num_vertices)
        self.pair_weights = np.full(len(self.edges), float(config.w_pairwise))
        self.under = layers_under(garments) if config.layered_labels else None
        self.neighbours = config.boundary_neighbours

    # ----- the pieces of a frame ------------------------------------------------------------
    def attach(self, vertices: np.ndarray, points: np.ndarray) -> "Attachment":
        """Nearest vertex of every scan point, and which points are within ``assign_radius``."""
        with timed("correspondences"):
            tree = KDTree(np.ascontiguousarray(vertices, dtype=np.float32))
            query = np.ascontiguousarray(points, dtype=np.float32)
            dist, ids = tree.query(query, k=1)
        return Attachment(ids.astype(np.int64), dist, dist < self.config.assign_radius, tree,
                          query)

    def _log_prior(self, near: "Attachment") -> np.ndarray | None:
        """``(N, C)`` log class weights of each point from its vertex's prior cost (Eq. 13 read
        as -log p(class | body part)), or None when ``segment.prior_in_posterior`` is off."""
        return -self.prior[near.vertex] if self.config.prior_in_posterior else None

    def appearance_cost(self, posterior: np.ndarray) -> np.ndarray:
        """Eq. 12 per point: ``(N, C)`` -log posterior, capped at -log(posterior_floor)."""
        return -np.log(np.maximum(posterior, self.config.posterior_floor))

    def vertex_unary(self, cost: np.ndarray, vertex: np.ndarray, attached: np.ndarray,
                     num_vertices: int) -> np.ndarray:
        """``(M, C)`` per-point costs of points on ``vertex (M,)`` -> ``(V, C)``: summed over each
        vertex's ``attached`` points, over the mean count of those per vertex (vertices without
        points cost nothing), so the weights do not depend on how many points were used."""
        vid = vertex[attached]
        cost = cost[attached]
        unary = np.stack([np.bincount(vid, weights=cost[:, c], minlength=num_vertices)
                          for c in range(self.num_classes)], axis=1)
        counts = np.bincount(vid, minlength=num_vertices)
        per_vertex = counts[counts > 0].mean() if (counts > 0).any() else 1.0
        return unary / per_vertex

    def time_cost(self, previous: np.ndarray | None) -> np.ndarray | None:
        """``(V, C)`` cost ``w_time`` of every label but the previous frame's (the alignments
        share one topology, so vertex v is the same point of the body in both frames); None
        without a previous frame or with ``w_time`` 0."""
        if previous is None or self.config.w_time == 0:
            return None
        cost = np.full((len(previous), self.num_classes), float(self.config.w_time))
        cost[np.arange(len(previous)), previous] = 0.0
        return cost

    def solve(self, posterior: np.ndarray, near: "Attachment", num_vertices: int,
              init: np.ndarray | None, *vertex_costs: np.ndarray | None,
              pair_weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
        """Eq. 11: labels, unaries and energy of the MRF for one frame; ``vertex_costs``
        (``(V, C)`` each, or None: the geometric evidence, the time prior) join the appearance
        and the garment prior; ``pair_weights (E,)`` replace the plain Potts weights (the
        boundary evidence)."""
        cost = self.config.w_appearance * self.appearance_cost(posterior)
        unary = self.vertex_unary(cost, near.vertex, near.attached, num_vertices) + self.prior
        for extra in vertex_costs:
            if extra is not None:
                unary = unary + extra
        weights = self.pair_weights if pair_weights is None else pair_weights
        with timed("optimisation"):
            labels, value, _ = alpha_expansion(unary, self.edges, weights, init=init)
        return labels, unary, value

    def boundary_weights(self, offsets: "Offsets", near: "Attachment", num_vertices: int,
                         confusion: np.ndarray) -> np.ndarray:
        """``(E,)`` contrast-sensitive Potts weights from the scan's offset from the inner body:
        a hem stands off the skin by the cloth's thickness, so labels should change across a
        step in the offset and not where it is smooth. ``w_pairwise (1 + b exp(-delta^2 /
        (2 step^2)))`` with delta the difference of the two vertices' offsets (the mean over
        each vertex's points and its neighbours') and b = ``w_boundary`` times the largest
        colour confusion over ``confusion_full``, at most 1 (where colours differ, their own
        edges separate the classes and the plain Potts weight stays)."""
        cfg = self.config
        keep = near.attached[offsets.rows]
        vid = near.vertex[offsets.rows][keep]
        counts = np.bincount(vid, minlength=num_vertices).astype(np.float64)
        sums = np.bincount(vid, weights=offsets.values[keep], minlength=num_vertices)
        counts, sums = counts + self.adjacency @ counts, sums + self.adjacency @ sums
        mean = sums / np.maximum(counts, 1.0)
        a, b = self.edges[:, 0], self.edges[:, 1]
        seen = (counts[a] > 0) & (counts[b] > 0)
        step = np.where(seen, mean[a] - mean[b], 0.0)
        strength = cfg.w_boundary * min(1.0, float(confusion[0]) / cfg.confusion_full)
        return self.pair_weights * (1.0 + strength * np.exp(
            -0.5 * (step / cfg.boundary_step) ** 2))

    # ----- geometric evidence -------------------------------------------------------------
    def inner_body(self, points: np.ndarray, body: BodyParameters, frame_id: int
                   ) -> BodyParameters:
        """The body under the cloth of the first frame, from its stage-1 fit
        (segmentation/geometry.py): the model's shape, or with a minimally clothed shape
        (:attr:`minimal`), that shape posed (its pose and translation fitted)."""
        cfg = self.config
        minimal = self.minimal
        sized = self.limb_end_groups if cfg.inner_limb_end_size and minimal is None else None
        return fit_inner_body(self.model, points,
                              body if minimal is None else minimal.start(self.model, body),
                              self.surface_faces, cfg.inner_sigma,
                              cfg.inner_inside_weight, cfg.inner_pose_weight,
                              cfg.inner_shape_weight, cfg.inner_rounds, cfg.inner_iterations,
                              cfg.inner_points, seed=self.seed + frame_id,
                              anchors=self.limb_ends, anchor_weight=cfg.inner_limb_end_weight,
                              sized=sized, rest=None if minimal is None else minimal.rest)

    def measure_offsets(self, points: np.ndarray, stage1: BodyParameters, frame_id: int,
                        carried: InnerBody, near: "Attachment") -> "Offsets":
        """Signed offsets (m) from the inner body ``carried`` of the frame whose stage-1 fit is
        ``stage1``, of at most ``segment.geometry_points`` scan
        points (a random subset, drawn with the frame's seed: the closest-point query is the
        geometric evidence's main cost), levelled by the sure skin's drift
        (:meth:`InnerBody.level_shift`); more rows on demand (:attr:`Offsets.more`)."""
        n = len(points)
        rows = np.arange(n) if n <= self.config.geometry_points else np.sort(
            np.random.default_rng(self.seed + frame_id).choice(
                n, self.config.geometry_points, replace=False))
        index = SurfaceIndex(carried.vertices(self.model, stage1), self.surface_faces)
        level = np.zeros(len(self.rest)) if carried.level is None else carried.level

        def measure(at: np.ndarray) -> np.ndarray:   # from the skin level, where fitted
            return offsets_from(index, points[at], self.config.offset_reach) \
                - level[near.vertex[at]]

        values = measure(rows)
        shift = carried.level_shift(values, near.attached[rows]
                                    & self.sure_skin[near.vertex[rows]])
        threshold = self.config.offset_threshold if carried.rest is None \
            else self.config.minimal_offset_threshold
        return Offsets(rows, values - shift, lambda more: measure(more) - shift, threshold)

    def evidence(self, features: np.ndarray, offsets: "Callable[[], Offsets] | None",
                 gmms: ClassGMMs, near: "Attachment", num_vertices: int,
                 metrics: dict | None = None) -> "Evidence":
        """A frame's evidence: the colour posterior and, with an inner body (``offsets`` gives
        its measured offsets, on demand), the geometric costs and Potts weights; ``metrics``
        receives the geometry's record.

        Colour keeps its full say even where its confusion with skin is high: a colour a few
        RGB levels off the skin is a weak cue per point but, summed over a vertex's points
        and the MRF, still a real one (docs/decisions.md). Where no garment's colour is
        confused with skin, the offsets are not measured at all."""
        cfg = self.config
        posterior = gmms.posterior(features, self._log_prior(near))
        if offsets is None and metrics is None:
            return Evidence(posterior)
        confusion = colour_confusion(gmms, seed=self.seed)
        trust = cfg.w_geometry * np.minimum(1.0, confusion / cfg.confusion_full)
        if offsets is None or trust[1:].max(initial=0.0) < 1e-3:
            if metrics is not None:
                metrics.update(evidence_metrics(self.garments.label_names, confusion, None,
                                                cfg.confusion_full, cfg.offset_threshold))
            return Evidence(posterior)
        measured = offsets()
        tau = self._threshold(measured)
        vertex, attached = near.vertex[measured.rows], near.attached[measured.rows]
        standoff = np.zeros(self.num_classes)
        for g in range(1, self.num_classes):
            on = attached & self.likely[vertex, g]
            standoff[g] = float(np.median(measured.values[on])) if on.any() else 0.0
        weights = trust * np.clip(standoff / (2.0 * tau), 0.0, 1.0)
        weights[0] = weights[1:].max(initial=0.0)
        reliability = self.skin_reliability(measured, vertex, attached)

        def costs(values: np.ndarray, rows: np.ndarray) -> np.ndarray:
            cost = offset_costs(values, tau, cfg.offset_width, weights,
                                -np.log(cfg.posterior_floor), cfg.tight_cloth_cost)
            cost[:, 0] *= reliability[near.vertex[rows]]
            return cost

        cost = costs(measured.values, measured.rows)
        point_cost = np.zeros_like(posterior)
        point_cost[measured.rows] = cost
        done = np.zeros(len(posterior), dtype=bool)
        done[measured.rows] = True
        measure = None if measured.more is None else (
            lambda rows: costs(measured.more(rows), rows))
        pairs = self.boundary_weights(measured, near, num_vertices, confusion) \
            if cfg.w_boundary > 0 else None
        if metrics is not None:
            metrics["offset_median_mm"] = float(1e3 * np.median(measured.values[attached])) \
                if attached.any() else 0.0
            metrics["offset_reliability_least"] = float(reliability.min(initial=1.0))
            metrics.update(evidence_metrics(self.garments.label_names, confusion, standoff,
                                            cfg.confusion_full, tau))
        return Evidence(posterior, point_cost,
                        self.vertex_unary(cost, vertex, attached, num_vertices), pairs,
                        measure, done)

    def _threshold(self, measured: "Offsets") -> float:
        """The offset (m) between skin and cloth for ``measured``'s inner body."""
        return self.config.offset_threshold if measured.threshold is None \
            else measured.threshold

    def skin_reliability(self, measured: "Offsets", vertex: np.ndarray, attached: np.ndarray
                         ) -> np.ndarray:
        """``(V,)`` how far the offsets can be trusted to call a point standing off the body
        cloth, per vertex: the mean p(skin | offset) (:func:`skin_probability`)
        over the measured points of its nearest sure-skin part (head, hands, feet: no garment
        covers them), 1 where none was measured. Where the body model cannot follow the skin
        (a bulge out of its shape space), sure skin stands off it as cloth would, and so may
        the skin around it."""
        out = np.ones(len(self.rest))
        sure = attached & self.sure_skin[vertex]
        if self.judged_by is None or not sure.any():
            return out
        cfg = self.config
        parts = self.part_labels[vertex[sure]]
        tau = self._threshold(measured)
        sums = np.bincount(parts, weights=skin_probability(measured.values[sure], tau,
                                                            cfg.offset_width),
            minlength=len(PART_NAMES))
        counts = np.bincount(parts, minlength=len(PART_NAMES))
        per_part = np.where(counts > 0, sums / np.maximum(counts, 1), 1.0)
        return per_part[self.judged_by]

    def boundary_rows(self, vertex_labels: np.ndarray, near: "Attachment") -> np.ndarray:
        """The scan points next to a label boundary: on a vertex within one edge of a
        differently labelled vertex."""
        a, b = self.edges[:, 0], self.edges[:, 1]
        cut = vertex_labels[a] != vertex_labels[b]
        boundary = np.zeros(len(vertex_labels), dtype=bool)
        boundary[a[cut]] = boundary[b[cut]] = True
        boundary |= self.adjacency @ boundary.astype(np.float64) > 0   # one ring wider
        return np.flatnonzero(boundary[near.vertex])

    def label_points(self, vertex_labels: np.ndarray, seen: "Evidence", near: "Attachment"
                     ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`point_labels` from a frame's evidence, the points at a boundary measured
        first (:meth:`Evidence.measure_rows`); and the ``(N, C)`` scores used."""
        rows = self.boundary_rows(vertex_labels, near)
        seen.measure_rows(rows)
        scores = seen.scores()
        return self.point_labels(vertex_labels, scores, near, rows), scores

    def point_labels(self, vertex_labels: np.ndarray, posterior: np.ndarray,
                     near: "Attachment", rows: np.ndarray | None = None) -> np.ndarray:
        """Nearest-vertex labels, refined at boundaries by the point's own evidence
        (``posterior (N, C)``): a point next to a boundary (:meth:`boundary_rows`, or
        ``rows``) takes, of the labels of its ``segment.boundary_neighbours`` nearest
        vertices, the one its evidence favours most."""
        labels = vertex_labels[near.vertex].copy()
        if rows is None:
            rows = self.boundary_rows(vertex_labels, near)
        if len(rows):
            with timed("correspondences"):   # the nearest vertices, as in attach
                _, ids = near.tree.query(near.points[rows], k=self.neighbours)
            candidates = vertex_labels[ids.reshape(len(rows), -1).astype(np.int64)]
            allowed = np.zeros((len(rows), self.num_classes), dtype=bool)
            allowed[np.arange(len(rows))[:, None], candidates] = True
            labels[rows] = np.argmax(np.where(allowed, posterior[rows], -1.0), axis=1)
        labels[~near.attached] = -1
        if self.config.grow_spacings > 0 and not near.attached.all() and near.attached.any():
            radius = self.config.grow_spacings * point_spacing(near.points)
            # an unlabelled point lies assign_radius or more from A_k, so a point within
            # radius of it lies assign_radius - radius or more: the others cannot reach it
            far = np.flatnonzero(near.distance >= self.config.assign_radius - radius)
            labels[far] = grow_labels(near.points[far], labels[far], radius)
        return labels

    def rings(self, vertex_labels: np.ndarray) -> list[GarmentRings]:
        out = []
        for g, garment in enumerate(self.garments.garments, start=1):
            piece = self.surface_faces[(vertex_labels[self.surface_faces] == g).all(1)]
            out.append(name_rings(boundary_loops(piece), garment.rings, self.part_labels,
                                  self.adjacency, self.config.ring_band_hops,
                                  self.config.ring_min_vertices, self.config.ring_min_share,
                                  self.rest))
        return out

    def _samples(self, features: np.ndarray, labels: np.ndarray, posterior: np.ndarray,
                 near: "Attachment", rng: np.random.Generator) -> list[np.ndarray]:
        """Confident samples of every class: labelled points whose colour agrees (p > 0.5) on
        body parts where the prior calls their class likely (so that a class's model is not
        learnt from where it is only tolerated, which would let two similar colours swap)."""
        confident = labels.copy()
        ok = labels >= 0
        keep = (posterior[ok, labels[ok]] > 0.5) & self.likely[near.vertex[ok], labels[ok]]
        confident[ok] = np.where(keep, labels[ok], -1)
        return balanced_samples(features, confident, self.num_classes, self.config.gmm_samples,
                                rng)

    # ----- a frame ----------------------------------------------------------------------------
    def first_appearance(self, features: np.ndarray, near: Attachment) -> ClassGMMs:
        """GMMs of the first frame from k-means voting (no labels needed)."""
        weight = self.vote_weight[near.vertex] * near.attached[:, None]
        shared = tuple(c for c, g in enumerate(self.garments.garments, start=1)
                       if g.shared_parts)
        seeds = kmeans_voting(features, weight, self.config.clusters_per_class, seed=self.seed,
                              shared=shared)
        rng = np.random.default_rng(self.seed)
        samples = balanced_samples(features, seeds, self.num_classes, self.config.gmm_samples,
                                   rng)
        short = [c for c, s in enumerate(samples) if len(s) < 10 * self.config.gmm_components]
        if short:
            names = [self.garments.label_names[c] for c in short]
            raise SegmentationError(
                f"garment configuration {self.garments.name}: no colour of the first frame "
                f"is left to {names}", expected=f"{self.num_classes} distinguishable classes "
                f"{list(self.garments.label_names)}", got=why_no_samples(
                    self.garments.label_names, weight, short, 10 * self.config.gmm_components),
                fix="check that the configuration lists the garments the subject wears, "
                    "and no other")
        return ClassGMMs.fit(samples, self.config.gmm_components, self.seed)

    def _inner(self, points: np.ndarray, body: BodyParameters | None,
               state: SegmentState | None, frame_id: int) -> InnerBody | None:
        """The inner body carried from frame to frame (fitted on the first frame), or None
        without geometric evidence."""
        if self.config.w_geometry <= 0:
            return None
        if state is not None and state.inner is None:
            raise SegmentationError(f"frame {frame_id}: the previous frames were segmented "
                                    "without geometric evidence", expected="an inner body "
                                    "shape in the state", got="none (segment.w_geometry "
                                    "was 0)", fix="segment again with --force")
        if state is not None:
            return state.inner
        return InnerBody.between(self.inner_body(points, body, frame_id), body,
                                 None if self.minimal is None else self.minimal.rest)

    def _first_gmms(self, features: np.ndarray, voted: ClassGMMs,
                    offsets: Callable[[], Offsets] | None, near: Attachment,
                    rng: np.random.Generator, warnings: list[str]
                    ) -> tuple[ClassGMMs, np.ndarray | None]:
        """The first frame's GMMs: from k-means voting (``voted``, :meth:`first_appearance`),
        refit from the frame's own MRF labels ``segment.first_frame_rounds`` times; and the
        last labels (the MRF's warm start)."""
        gmms, init = voted, None
        for _ in range(self.config.first_frame_rounds):
            seen, init, _, _, plabels, _ = self._labelled(features, offsets, gmms, near, init,
                                                          None, {})
            gmms = self._refit(gmms, self._samples(features, plabels, seen.posterior, near,
                                                   rng), warnings)
        return gmms, init

    def _refit(self, gmms: ClassGMMs, samples: list[np.ndarray], warnings: list[str],
               warm: bool = False) -> ClassGMMs:
        """``gmms`` refit to ``samples`` (:meth:`ClassGMMs.refit`), a warning per class kept."""
        out, kept = gmms.refit(samples, self.config.gmm_components, self.seed, warm)
        warnings += [w for w in (f"{self.garments.label_names[c]}: colour model not refit: "
                                 f"{len(samples[c])} of its points are sure of their colour"
                                 for c in kept) if w not in warnings]
        return out

    def _updated_gmms(self, state: SegmentState, metrics: dict[str, float],
                      warnings: list[str]) -> ClassGMMs:
        """A later frame's GMMs: refit from the pool of recent confident samples unless a
        class would drift from the first frame's by more than ``segment.drift_tolerance``."""
        cfg, gmms, pool = self.config, state.gmms, state.pool
        if not pool.recent:
            return gmms
        candidate = self._refit(gmms, pool.samples(), warnings, warm=True)
        lost = drift(state.reference, candidate, pool.anchor)
        metrics["appearance_drift_nats"] = float(lost.max())
        if not lost.max() <= cfg.drift_tolerance:   # NaN: refused too
            warnings.append(f"appearance update refused: class "
                            f"{self.garments.label_names[int(lost.argmax())]} would "
                            f"drift by {lost.max():.2f} nats")
            metrics["appearance_updated"] = 0.0
            return gmms
        metrics["appearance_updated"] = 1.0
        return candidate

    def segment(self, vertices: np.ndarray, points: np.ndarray, colors: np.ndarray | None,
                state: SegmentState | None, frame_id: int = 0,
                body: BodyParameters | None = None) -> tuple[FrameSegmentation, SegmentState]:
        """Segment one frame. ``vertices (V, 3)`` of A_k, ``points (N, 3)`` and ``colors (N, 3)``
        of the scan (metres), ``body`` the frame's stage-1 body fit (needed for the geometric
        evidence, ``segment.w_geometry`` > 0); ``state`` None for the first frame."""
        if colors is None:
            raise SegmentationError(f"frame {frame_id}: the scan has no colours",
                                    expected="per-point or texture colours",
                                    fix="segmentation needs appearance; re-export with colours")
        cfg = self.config
        if cfg.w_geometry > 0 and body is None:
            raise SegmentationError(f"frame {frame_id}: no body fit for the geometric evidence",
                                    expected="the frame's stage-1 betas, pose and transl",
                                    fix="pass body=BodyParameters.of(alignment arrays), or "
                                        "set segment.w_geometry=0")
        rng = np.random.default_rng(self.seed + frame_id)
        features = colour_features(colors)
        near = self.attach(vertices, points)
        num_vertices = len(vertices)
        warnings: list[str] = []
        metrics: dict[str, float] = {}
        carried = self._inner(points, body, state, frame_id)

        def offsets_from_body(inner: InnerBody | None) -> Callable[[], Offsets] | None:
            return None if inner is None else functools.cache(
                lambda: self.measure_offsets(points, body, frame_id, inner, near))

        offsets = offsets_from_body(carried)
        if state is None:   # k-means votes on colour alone: both labellings start from it
            voted = self.first_appearance(features, near)
            gmms, init = self._first_gmms(features, voted, offsets, near, rng, warnings)
            pool, previous = None, None
        else:
            gmms = self._updated_gmms(state, metrics, warnings)
            pool, init = state.pool, state.vertex_labels
            previous = state.vertex_labels
        seen, labels, unary, value, plabels, scores = self._labelled(
            features, offsets, gmms, near, init, previous, metrics)
        if state is None and seen.point_cost is not None and cfg.skin_level_smoothing > 0:
            carried = self._with_skin_level(carried, offsets(), plabels, near)
            offsets = offsets_from_body(carried)   # the frame again, from its skin level
            gmms, init = self._first_gmms(features, voted, offsets, near, rng, warnings)
            seen, labels, unary, value, plabels, scores = self._labelled(
                features, offsets, gmms, near, init, previous, metrics)
        reference = gmms if state is None else state.reference
        if carried is not None and carried.level is not None:
            metrics["skin_level_p95_mm"] = float(1e3 * np.percentile(np.abs(carried.level), 95))
        posterior = seen.posterior
        rings = self.rings(labels)
        point_ring = np.where(near.attached, vertex_rings(
            self.garments, rings, num_vertices)[near.vertex], -1)
        samples = self._samples(features, plabels, posterior, near, rng)
        if pool is None:
            pool = AppearancePool(samples, history=cfg.history)
        else:
            pool.add(samples)
        warnings += [f"{name}: labels in doubt: {why}" for name, why in labels_in_doubt(
            metrics, self.garments.label_names[1:], cfg.min_label_evidence).items()]
        metrics.update(frame_quality(self.garments, cfg, self.unlikely, self.part_labels,
                                     labels, plabels, scores, rings, near.attached, warnings))
        metrics["energy"] = value
        result = FrameSegmentation(labels, plabels, softmax_neg(unary), scores, rings,
                                   point_ring, value, metrics, warnings)
        if state is None:
            check_first_frame(self.garments, cfg, metrics, warnings)
        return result, SegmentState(pool, reference, gmms, labels, carried)

    def _labelled(self, features: np.ndarray, offsets: Callable[[], Offsets] | None,
                  gmms: ClassGMMs, near: Attachment, init: np.ndarray | None,
                  previous: np.ndarray | None, metrics: dict[str, float]) -> tuple:
        """A frame's evidence, MRF labels, unaries, energy, point labels and their scores; with
        ``segment.layered_labels`` the labels read the garments' layering (segmentation/
        layers.py: ``enclosed_vertices`` in the metrics) and the energy is theirs."""
        seen = self.evidence(features, offsets, gmms, near, len(self.rest), metrics)
        labels, unary, value = self.solve(seen.posterior, near, len(self.rest), init,
                                          seen.vertex_cost, self.time_cost(previous),
                                          pair_weights=seen.pair_weights)
        if self.under is not None and offsets is not None:
            layered = enclosed_pieces(labels, self.edges, self.under, self.likely, lambda p, a: (
                recessed(offsets(), near.vertex, near.attached, p, a, self.config.boundary_step)))
            metrics["enclosed_vertices"] = metrics.get("enclosed_vertices", 0.0) + float(
                (layered != labels).sum())   # the first frame's GMM refits not counted
            weights = self.pair_weights if seen.pair_weights is None else seen.pair_weights
            labels, value = layered, energy(layered, unary, self.edges, weights)
        return (seen, labels, unary, value) + self.label_points(labels, seen, near)

    def _with_skin_level(self, inner: InnerBody, measured: Offsets, point_labels: np.ndarray,
                         near: Attachment) -> InnerBody:
        """``inner`` with the skin level through the first frame's points labelled skin
        (segmentation/geometry.py :func:`skin_level`), its sure-skin level to be set again."""
        cfg, rows = self.config, measured.rows
        with timed("optimisation"):
            level = skin_level(measured.values, near.vertex[rows],
                               near.attached[rows] & (point_labels[rows] == 0), self.rest,
                               self.surface_faces, self.adjacency, cfg.inner_sigma,
                               cfg.skin_level_smoothing, cfg.skin_level_reach)
        return dataclasses.replace(inner, level=level, skin_level=float("nan"))
