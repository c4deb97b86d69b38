"""Garment segmentation on the alignment's mesh graph (paper 5.2, Eq. 11-14).

Per frame k, with the aligned mesh A_k (model topology) and the scan S_k:

1. every scan point is attached to its nearest vertex of A_k (points farther than
   ``segment.assign_radius`` are left unlabelled, -1);
2. appearance (Eq. 12): one colour GMM per class gives each point -log p(class | colour),
   floored; a vertex's unary is the sum over its points divided by the mean number of points per
   vertex, so weights do not depend on the scan density;
3. the garment prior (Eq. 13) adds a cost per vertex from its body part's level for the class;
4. Potts on mesh edges (Eq. 14); alpha-expansion with PyMaxflow minimises the sum (Eq. 11);
5. scan points take the label of their nearest vertex; where the few nearest vertices
   disagree (a boundary) the point takes the one of those labels its colour favours most;
6. each garment's piece is cut out, its boundary loops found and named (segmentation/rings.py);
   points near a ring vertex carry that ring's id.

The first frame's GMMs come from k-means voting and are refit from its own MRF labels
(``segment.first_frame_rounds``); later frames refit them from a pool of confident samples of
the previous ``segment.history`` frames plus the first frame (segmentation/appearance.py).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pykdtree.kdtree import KDTree

from ..body import BodyModel
from ..body.parts import PART_NAMES
from ..config import Config, GarmentConfig, SegmentConfig, load_garment_config
from ..errors import ClothCapError
from ..geometry.topology import surface_face_mask, unique_edges
from ..io.schema import read_arrays
from ..io.sequence import load_sequence
from ..io.writer import locks_output, write_json, write_npz, write_ply
from ..viz.preview import label_colours
from ..segmentation.appearance import (AppearancePool, ClassGMMs, SegmentationError,
                                       balanced_samples, colour_features, drift, kmeans_voting)
from ..segmentation.mrf import alpha_expansion
from ..segmentation.prior import prior_cost, prior_levels, prior_vote_weight
from ..segmentation.rings import GarmentRings, boundary_loops, name_rings, vertex_adjacency


@dataclass
class SegmentState:
    """What one frame hands the next: the appearance pool, the first frame's GMMs (the drift
    reference), the current GMMs and the vertex labels (the MRF's warm start)."""

    pool: AppearancePool
    reference: ClassGMMs
    gmms: ClassGMMs
    vertex_labels: np.ndarray


@dataclass
class Attachment:
    """Scan points attached to the alignment's vertices."""

    vertex: np.ndarray      # (N,) nearest vertex id
    attached: np.ndarray    # (N,) bool, within segment.assign_radius
    tree: KDTree            # over the vertices, for boundary queries
    points: np.ndarray      # (N, 3) float32 query points


@dataclass
class FrameSegmentation:
    vertex_labels: np.ndarray          # (V,) int64 class per vertex (0 skin)
    point_labels: np.ndarray           # (N,) int64 class per scan point, file order; -1 none
    vertex_probabilities: np.ndarray   # (V, C) softmax of the vertex unaries
    point_probabilities: np.ndarray    # (N, C) colour posterior of each scan point
    rings: list[GarmentRings]          # per garment, innermost first
    point_ring: np.ndarray             # (N,) int64 ring id (GarmentConfig.ring_table) or -1
    energy: float
    metrics: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def _softmax_neg(cost: np.ndarray) -> np.ndarray:
    z = -(cost - cost.min(axis=1, keepdims=True))
    p = np.exp(z)
    return p / p.sum(axis=1, keepdims=True)


class Segmenter:
    """The MRF of paper 5.2 on the body model's mesh graph, for one garment configuration."""

    def __init__(self, model: BodyModel, garments: GarmentConfig, config: SegmentConfig,
                 seed: int = 0) -> None:
        data = model.data
        self.garments = garments
        self.config = config
        self.seed = seed
        self.num_classes = len(garments.label_names)
        self.part_labels = data.part_labels
        levels = prior_levels(garments, data.part_labels)
        self.unlikely = levels == 2
        self.likely = levels == 0
        self.prior = prior_cost(levels, config.prior_costs)
        self.vote_weight = prior_vote_weight(levels)
        faces = data.faces.astype(np.int64)
        self.surface_faces = faces[surface_face_mask(faces, data.interior_mask)]
        self.edges = unique_edges(faces)
        self.adjacency = vertex_adjacency(self.edges, data.num_vertices)
        self.pair_weights = np.full(len(self.edges), float(config.w_pairwise))
        self.neighbours = config.boundary_neighbours

    # ----- the pieces of a frame ------------------------------------------------------------
    def attach(self, vertices: np.ndarray, points: np.ndarray) -> "Attachment":
        """Nearest vertex of every scan point, and which points are within ``assign_radius``."""
        tree = KDTree(np.ascontiguousarray(vertices, dtype=np.float32))
        query = np.ascontiguousarray(points, dtype=np.float32)
        dist, ids = tree.query(query, k=1)
        return Attachment(ids.astype(np.int64), dist < self.config.assign_radius, tree, query)

    def _log_prior(self, near: "Attachment") -> np.ndarray | None:
        """``(N, C)`` log class weights of each point from its vertex's prior cost (Eq. 13 read
        as -log p(class | body part)), or None when ``segment.prior_in_posterior`` is off."""
        return -self.prior[near.vertex] if self.config.prior_in_posterior else None

    def appearance_unary(self, posterior: np.ndarray, near: "Attachment",
                         num_vertices: int) -> np.ndarray:
        """Eq. 12: ``(V, C)`` summed -log posterior of each vertex's points over the mean point
        count per vertex (vertices without points cost nothing)."""
        cost = -np.log(np.maximum(posterior[near.attached], self.config.posterior_floor))
        vid = near.vertex[near.attached]
        unary = np.stack([np.bincount(vid, weights=cost[:, c], minlength=num_vertices)
                          for c in range(self.num_classes)], axis=1)
        counts = np.bincount(vid, minlength=num_vertices)
        per_vertex = counts[counts > 0].mean() if (counts > 0).any() else 1.0
        return unary / per_vertex

    def solve(self, posterior: np.ndarray, near: "Attachment", num_vertices: int,
              init: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, float]:
        """Eq. 11: labels, unaries and energy of the MRF for one frame."""
        unary = (self.config.w_appearance
                 * self.appearance_unary(posterior, near, num_vertices) + self.prior)
        labels, value, _ = alpha_expansion(unary, self.edges, self.pair_weights, init=init)
        return labels, unary, value

    def point_labels(self, vertex_labels: np.ndarray, posterior: np.ndarray,
                     near: "Attachment") -> np.ndarray:
        """Nearest-vertex labels, refined at boundaries by the point's own colour: a point next
        to a vertex on a label boundary takes, of the labels of its
        ``segment.boundary_neighbours`` nearest vertices, the one its colour favours most
        (a vertex is next to a boundary within one edge of a differently labelled vertex)."""
        labels = vertex_labels[near.vertex].copy()
        a, b = self.edges[:, 0], self.edges[:, 1]
        cut = vertex_labels[a] != vertex_labels[b]
        boundary = np.zeros(len(vertex_labels), dtype=bool)
        boundary[a[cut]] = boundary[b[cut]] = True
        boundary |= self.adjacency @ boundary.astype(np.float64) > 0   # one ring wider
        rows = np.flatnonzero(boundary[near.vertex])
        if len(rows):
            _, ids = near.tree.query(near.points[rows], k=self.neighbours)
            candidates = vertex_labels[ids.reshape(len(rows), -1).astype(np.int64)]
            allowed = np.zeros((len(rows), self.num_classes), dtype=bool)
            allowed[np.arange(len(rows))[:, None], candidates] = True
            labels[rows] = np.argmax(np.where(allowed, posterior[rows], -1.0), axis=1)
        labels[~near.attached] = -1
        return labels

    def rings(self, vertex_labels: np.ndarray) -> list[GarmentRings]:
        out = []
        for g, garment in enumerate(self.garments.garments, start=1):
            piece = self.surface_faces[(vertex_labels[self.surface_faces] == g).all(1)]
            out.append(name_rings(boundary_loops(piece), garment.rings, self.part_labels,
                                  self.adjacency, self.config.ring_band_hops,
                                  self.config.ring_min_vertices, self.config.ring_min_share))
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
        seeds = kmeans_voting(features, weight, self.config.clusters_per_class, seed=self.seed)
        rng = np.random.default_rng(self.seed)
        samples = balanced_samples(features, seeds, self.num_classes, self.config.gmm_samples,
                                   rng)
        short = [self.garments.label_names[c] for c, s in enumerate(samples)
                 if len(s) < 10 * self.config.gmm_components]
        if short:
            raise SegmentationError(
                f"garment configuration {self.garments.name}: no colour cluster of the first "
                f"frame belongs to {short}", expected=f"{self.num_classes} distinguishable "
                f"classes {list(self.garments.label_names)}",
                got=f"too few samples for {short}",
                fix="check that the configuration lists the garments the subject wears")
        return ClassGMMs.fit(samples, self.config.gmm_components, self.seed)

    def segment(self, vertices: np.ndarray, points: np.ndarray, colors: np.ndarray | None,
                state: SegmentState | None, frame_id: int = 0
                ) -> tuple[FrameSegmentation, SegmentState]:
        """Segment one frame. ``vertices (V, 3)`` of A_k, ``points (N, 3)`` and ``colors (N, 3)``
        of the scan (metres); ``state`` None for the first frame."""
        if colors is None:
            raise SegmentationError(f"frame {frame_id}: the scan has no colours",
                                    expected="per-point or texture colours",
                                    fix="segmentation needs appearance; re-export with colours")
        cfg = self.config
        rng = np.random.default_rng(self.seed + frame_id)
        features = colour_features(colors)
        near = self.attach(vertices, points)
        num_vertices = len(vertices)
        warnings: list[str] = []
        metrics: dict[str, float] = {}
        if state is None:
            gmms = self.first_appearance(features, near)
            init = None
            for _ in range(cfg.first_frame_rounds):
                posterior = gmms.posterior(features, self._log_prior(near))
                labels, _, _ = self.solve(posterior, near, num_vertices, init)
                plabels = self.point_labels(labels, posterior, near)
                gmms = ClassGMMs.fit(self._samples(features, plabels, posterior, near, rng),
                                     cfg.gmm_components, self.seed)
                init = labels
            reference = gmms
            pool = None
        else:
            gmms, reference, pool, init = state.gmms, state.reference, state.pool, \
                state.vertex_labels
            if pool.recent:
                candidate = ClassGMMs.fit(pool.samples(), cfg.gmm_components, self.seed,
                                          init=gmms)
                lost = drift(reference, candidate, pool.anchor)
                metrics["appearance_drift_nats"] = float(lost.max())
                if lost.max() > cfg.drift_tolerance:
                    warnings.append(f"appearance update refused: class "
                                    f"{self.garments.label_names[int(lost.argmax())]} would "
                                    f"drift by {lost.max():.2f} nats")
                    metrics["appearance_updated"] = 0.0
                else:
                    gmms = candidate
                    metrics["appearance_updated"] = 1.0
        posterior = gmms.posterior(features, self._log_prior(near))
        labels, unary, value = self.solve(posterior, near, num_vertices, init)
        plabels = self.point_labels(labels, posterior, near)
        rings = self.rings(labels)
        ring_of_vertex = np.full(num_vertices, -1, dtype=np.int64)
        table = self.garments.ring_table
        for garment, found in zip(self.garments.garments, rings):
            for name, loop in found.named.items():
                ring_of_vertex[loop] = table.index((garment.name, name))
        point_ring = np.where(near.attached, ring_of_vertex[near.vertex], -1)
        samples = self._samples(features, plabels, posterior, near, rng)
        if pool is None:
            pool = AppearancePool(samples, history=cfg.history)
        else:
            pool.add(samples)
        metrics.update(self._quality(labels, plabels, posterior, rings, near.attached,
                                     warnings))
        metrics["energy"] = value
        result = FrameSegmentation(labels, plabels, _softmax_neg(unary), posterior, rings,
                                   point_ring, value, metrics, warnings)
        if state is None:
            self._check_first_frame(result)
        return result, SegmentState(pool, reference, gmms, labels)

    def _quality(self, labels: np.ndarray, plabels: np.ndarray, posterior: np.ndarray,
                 rings: list[GarmentRings], attached: np.ndarray, warnings: list[str]
                 ) -> dict[str, float]:
        cfg = self.config
        against = self.unlikely[np.arange(len(labels)), labels]
        violation = float(against.mean())
        if violation > cfg.max_prior_violation:
            parts = np.bincount(self.part_labels[against], minlength=len(PART_NAMES))
            worst = [PART_NAMES[i] for i in np.argsort(-parts)[:3] if parts[i]]
            warnings.append(f"the labels contradict the garment prior on {100 * violation:.1f}%"
                            f" of the vertices (mostly {worst}): check the configuration")
        labelled = plabels >= 0
        confidence = float(posterior[labelled, plabels[labelled]].mean()) if labelled.any() \
            else 0.0
        fractions = np.bincount(plabels[labelled], minlength=self.num_classes) / max(
            labelled.sum(), 1)
        expected = sum(len(g.rings) for g in self.garments.garments)
        found = sum(len(r.named) for r in rings)
        for garment, r in zip(self.garments.garments, rings):
            missing = [name for name in garment.ring_names if name not in r.named]
            if missing:
                warnings.append(f"{garment.name}: rings {missing} not found")
        for c, share in enumerate(fractions):
            if share < cfg.min_class_fraction:
                warnings.append(f"class {self.garments.label_names[c]} holds only "
                                f"{100 * share:.2f}% of the scan points")
        if confidence < cfg.min_confidence:
            warnings.append(f"low confidence: mean colour posterior {confidence:.3f} < "
                            f"{cfg.min_confidence}")
        metrics = {"confidence": confidence, "prior_violation": violation,
                   "rings_found": float(found),
                   "rings_expected": float(expected),
                   "unnamed_loops": float(sum(len(r.unnamed) for r in rings)),
                   "unattached_points": float((~attached).sum()),
                   "low_confidence": float(bool(warnings))}
        for c, name in enumerate(self.garments.label_names):
            metrics[f"fraction_{name}"] = float(fractions[c])
        return metrics

    def _check_first_frame(self, result: FrameSegmentation) -> None:
        """A configuration whose garment takes (almost) no part of the A-pose scan is wrong."""
        names = self.garments.label_names
        empty = [names[c] for c in range(1, self.num_classes)
                 if result.metrics[f"fraction_{names[c]}"] < self.config.min_class_fraction]
        if empty:
            raise SegmentationError(
                f"garment configuration {self.garments.name}: {empty} cover (almost) none of "
                "the first frame", expected=f"every garment of {list(names[1:])} on at least "
                f"{100 * self.config.min_class_fraction:.1f}% of the scan points",
                got=", ".join(f"{n} {100 * result.metrics[f'fraction_{n}']:.2f}%"
                              for n in names),
                fix="choose the configuration of the garments the subject wears")


# ----- the sequence driver (clothcap segment) -------------------------------------------------
def segment_run(out: str | Path, model: BodyModel) -> tuple[Any, GarmentConfig, dict[int, str],
                                                             dict[str, Any]]:
    """What a later stage needs of ``clothcap segment``'s output in ``out``: the scan sequence,
    the garment configuration, the status of every frame and the segmentation's run.json."""
    from .sequence import load_stage_run, stage_manifest

    out = Path(out)
    doc = load_stage_run(stage_manifest(out, "segment"), model,
                         f"clothcap segment {out} --garments CONFIG")
    used = json.loads(_path(out, "garments").read_text())
    garments = load_garment_config(used.get("source", used["name"]))
    if list(garments.label_names) != used["labels"]:
        raise ClothCapError(f"the garment configuration {used.get('source')} changed since "
                            f"{out} was segmented", expected=str(used["labels"]),
                            got=str(list(garments.label_names)),
                            fix="segment again (clothcap segment --force)")
    seq = load_sequence(doc["input"]["manifest"])
    return seq, garments, {f["frame_id"]: f["status"] for f in doc["frames"]}, doc



FRAME = "frame_{frame:06d}"
ARTIFACTS: dict[str, dict[str, Any]] = {
    "garments": {"path": "segmentation/garments.json", "format": "json",
                 "description": "the garment configuration used: label names, ring table "
                                "(ring id -> garment, ring), priors"},
    "segmentation": {
        "path": f"segmentation/frames/{FRAME}.npz", "format": "npz",
        "description": "labels (0 skin, i garment i; -1 unlabelled), per-class probabilities, "
                       "ring ids of the scan points and ring_<garment>__<ring> ordered vertex "
                       "ids of every ring found",
        "arrays": {"vertex_labels": {"dtype": "int16", "shape": ["V"]},
                   "point_labels": {"dtype": "int16", "shape": ["N"]},
                   "vertex_probabilities": {"dtype": "float32", "shape": ["V", "C"]},
                   "point_probabilities": {"dtype": "float16", "shape": ["N", "C"]},
                   "point_ring": {"dtype": "int16", "shape": ["N"]}}},
    "segmented_mesh": {"path": f"segmentation/frames/{FRAME}.ply", "format": "ply",
                       "description": "the alignment A_k coloured by vertex label"},
    "state": {"path": "segmentation/state.npz", "format": "npz",
              "description": "the appearance state after the last finished frame (resume)"},
}


def _path(out: Path, artifact: str, frame_id: int | None = None) -> Path:
    pattern = ARTIFACTS[artifact]["path"]
    return out / (pattern.format(frame=frame_id) if frame_id is not None else pattern)


def _state_arrays(state: SegmentState, frame_id: int) -> dict[str, np.ndarray]:
    arrays = {**state.pool.to_arrays(), **state.reference.to_arrays("reference_"),
              **state.gmms.to_arrays("gmm_"),
              "vertex_labels": state.vertex_labels.astype(np.int16),
              "frame_id": np.int64(frame_id)}
    return arrays


def _load_state(path: Path) -> tuple[SegmentState, int]:
    with np.load(path) as data:
        arrays = dict(data)
    state = SegmentState(AppearancePool.from_arrays(arrays),
                         ClassGMMs.from_arrays(arrays, "reference_"),
                         ClassGMMs.from_arrays(arrays, "gmm_"),
                         arrays["vertex_labels"].astype(np.int64))
    return state, int(arrays["frame_id"])


def _write_frame(out: Path, frame_id: int, result: FrameSegmentation, vertices: np.ndarray,
                 faces: np.ndarray, garments: GarmentConfig) -> None:
    rings = {f"ring_{garment.name}__{name}": loop.astype(np.int32)
             for garment, found in zip(garments.garments, result.rings)
             for name, loop in found.named.items()}
    write_ply(_path(out, "segmented_mesh", frame_id), vertices, faces,
              vertex_colors=label_colours(result.vertex_labels))
    write_npz(_path(out, "segmentation", frame_id),
              vertex_labels=result.vertex_labels.astype(np.int16),
              point_labels=result.point_labels.astype(np.int16),
              vertex_probabilities=result.vertex_probabilities.astype(np.float32),
              point_probabilities=result.point_probabilities.astype(np.float16),
              point_ring=result.point_ring.astype(np.int16), **rings)


@locks_output
def segment_sequence(out: str | Path, garments: str | Path, model: BodyModel, config: Config,
                     force: bool = False, workers: int = 1, fail_fast: bool = False
                     ) -> dict[str, Any]:
    """Segment every aligned frame of ``out`` (the folder of ``clothcap align``).

    Writes ``OUT/segmentation/`` (see :data:`ARTIFACTS`) and its manifest
    ``OUT/segmentation/run.json``. Frames run in order, since each frame's appearance model
    comes from the earlier ones; a rerun resumes after the last finished frame. A frame whose
    result is doubtful (a ring not found, a class almost absent, low colour confidence) is done
    but carries ``warnings``; a frame that was not aligned, or whose scan cannot be read, fails.
    """
    from .sequence import RunManifest, drive_frames, load_stage_run, stage_manifest

    out = Path(out)
    aligned = load_stage_run(stage_manifest(out, "align"), model,
                             f"clothcap align SCAN_DIR --out {out}")
    config_garments = load_garment_config(garments)
    seq = load_sequence(aligned["input"]["manifest"])
    ids = [f.frame_id for f in seq.frames]
    status = {f["frame_id"]: f["status"] for f in aligned["frames"]}
    config_doc = {"name": config_garments.name, "labels": list(config_garments.label_names),
                  "ring_table": [list(r) for r in config_garments.ring_table],
                  "priors": {name: dict(prior.levels) for name, prior in
                             zip(config_garments.label_names, config_garments.priors)}}
    run = RunManifest(stage_manifest(out, "segment"), seq.manifest, ids, seq.fps,
                      config_garments.label_names, model, config, force, stage="segment",
                      artifacts=ARTIFACTS, inputs={"garments": config_doc})
    write_json(_path(out, "garments"), {**config_doc, "source": str(garments)})
    segmenter = Segmenter(model, config_garments, config.segment)
    state: SegmentState | None = None
    start = 0
    state_path = _path(out, "state")
    if not force and state_path.is_file():  # resume after the frame the state belongs to
        loaded, last = _load_state(state_path)
        if last in ids and all(run.frame(i)["status"] in ("done", "failed")
                               for i in ids[:ids.index(last) + 1]):
            state, start = loaded, ids.index(last) + 1
    run.write()
    faces = model.data.faces

    def process(item: dict[str, Any]) -> tuple[dict[str, Any], dict[str, str]]:
        nonlocal state
        frame_id = item["frame_id"]
        if status.get(frame_id) != "done":
            raise ClothCapError(f"frame {frame_id} has no alignment",
                                got=f"alignment status {status.get(frame_id)}",
                                fix="rerun `clothcap align` for it")
        vertices = read_arrays(out / "alignment" / "frames" / f"frame_{frame_id:06d}.npz",
                               ("vertices",), f"clothcap align SCAN_DIR --out {out}"
                               )["vertices"].astype(np.float64)
        colors = item["colors"].numpy() if "colors" in item else None
        result, new_state = segmenter.segment(vertices, item["points"].numpy(), colors,
                                              state, frame_id)
        _write_frame(out, frame_id, result, vertices, faces, config_garments)
        write_npz(state_path, **_state_arrays(new_state, frame_id))
        entry: dict[str, Any] = {"metrics": result.metrics}
        if result.warnings:
            entry["warnings"] = result.warnings
        state = new_state
        return entry, {"confidence": f"{result.metrics['confidence']:.3f}"}

    results: dict[str, Any] = {"done": [], "failed": [], "flagged": [], "skipped": ids[:start]}
    return drive_frames(run, seq, start, "segment", process, results, workers, fail_fast,
                        lambda: state is None)
