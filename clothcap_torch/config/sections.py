"""The configuration's sections, one frozen dataclass per section of ``configs/default.yaml``,
each with its defaults, the range of each numeric field (``RANGES``) and the checks that span
fields (``validate``)."""

from __future__ import annotations

import dataclasses
import importlib
import math
import os
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch

from ..errors import ConfigError
from .ranges import check_at_least, check_same_lengths


def limit_blas_threads(threads: int) -> None:
    """At most ``threads`` threads in the BLAS of numpy and scipy (threadpoolctl; torch's own
    threads are :func:`torch.set_num_threads`'), for the rest of the process."""
    from threadpoolctl import threadpool_limits

    importlib.import_module("scipy.linalg")   # loads scipy's OpenBLAS, so that it is limited too
    threadpool_limits(limits=threads, user_api="blas")


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity: a Slurm task's allocation)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)


@dataclass(frozen=True)
class RuntimeConfig:
    device: str = "cpu"
    dtype: str = "float32"
    threads: int = 1
    blas_threads: int = 1
    exr_threads: int | None = None
    flush_denormal: bool = True

    RANGES: ClassVar[dict[str, str]] = {"threads": "count", "blas_threads": "count",
                                        "exr_threads": "count"}

    @property
    def torch_dtype(self) -> torch.dtype:
        return {"float32": torch.float32, "float64": torch.float64}[self.dtype]

    def validate(self) -> None:
        if self.dtype not in ("float32", "float64"):
            raise ConfigError("runtime.dtype", expected="float32 or float64", got=repr(self.dtype))
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as exc:
            raise ConfigError("runtime.device", expected="a torch device such as cpu or cuda:0",
                              got=repr(self.device)) from exc

    def apply(self) -> torch.device:
        """Set torch's thread count, OpenEXR's compression threads, numpy's and scipy's
        BLAS threads and denormal flushing; return the device.

        BLAS gets ``blas_threads`` (1 by default): after each call OpenBLAS's threads spin for
        a while, waiting for the next one, and take the cores from torch's threads (a colour
        model's log-likelihood took 60-90 ms right after an EM refit, 2.5 ms otherwise), while
        the library's numpy products are (N, 3) by (3, 3) and gain nothing from threads.
        OpenEXR gets ``exr_threads``, by default every core the process may use
        (:func:`available_cores`), not torch's: a map is written while torch is idle (a
        1024^2 map's ZIP on two cores 137-141 -> 75-83 ms, docs/decisions.md)."""
        import OpenEXR

        torch.set_num_threads(self.threads)
        OpenEXR.set_global_thread_count(self.exr_threads or available_cores())
        limit_blas_threads(self.blas_threads)
        if self.flush_denormal:
            torch.set_flush_denormal(True)
        device = torch.device(self.device)
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError("runtime.device", expected="an available device",
                              got=f"{self.device} but torch sees no CUDA device",
                              fix="use --device cpu")
        return device


@dataclass(frozen=True)
class BodyConfig:
    model: str = "open"
    num_betas: int | None = None

    RANGES: ClassVar[dict[str, str]] = {"num_betas": "count"}

    def validate(self) -> None:
        pass   # num_betas: RANGES


@dataclass(frozen=True)
class SynthConfig:
    """The synthetic sequence generator (``clothcap synth``; see clothcap_torch/synth)."""

    garments: str = "tshirt_longpants"
    frames: int = 30
    points: int = 150_000
    seed: int = 0
    fps: float = 60.0
    units: str = "mm"
    noise_sigma: float = 0.002
    outlier_fraction: float = 0.001
    skin_like_garment: str | None = None   # a garment of one colour within ~5 RGB levels of skin
    skin_tone: int | None = None      # 0 (lightest) .. 5 (darkest) of synth SKIN_TONES; None: drawn
    garment_colours: tuple[str, ...] = ()   # "garment=colour", a solid colour of GARMENT_COLOURS
    garment_patterns: tuple[str, ...] = ()  # "garment=pattern" of synth PATTERNS (``waves``: the
    #                                         known pattern of synth.generator.known_pattern)
    lighting: str = "directional"     # or "flat": scan colour = albedo + camera noise (no shading)
    cuts: tuple[str, ...] = ()        # cuts other than the configuration assumes (synth CUTS)
    leave_out: tuple[str, ...] = ()   # garments made but not worn: the same take without them
    motion: str = "capture"           # a motion of synth.motion.MOTIONS
    speed: float = 1.0                # motion speed factor (hands move this much farther a frame)
    start: float = 0.0                # seconds of the motion (natural speed) before frame 0
    first_pose: str = "a_pose"        # the stance the motion starts from and moves about

    RANGES: ClassVar[dict[str, str]] = {"frames": "count", "points": "count",
        "seed": "count_or_zero", "fps": "positive", "noise_sigma": "non_negative",
        "outlier_fraction": "share", "skin_tone": "count_or_zero", "speed": "positive",
        "start": "non_negative"}

    def validate(self) -> None:
        """Ranges across fields; the names (motion, first pose, cuts, colours, patterns,
        lighting, skin tone) are the generator's, checked by
        ``clothcap_torch.synth.generator.check_names``."""
        if not (math.isfinite(self.speed) and 0 < self.speed <= 20) or not (
                math.isfinite(self.start) and self.start >= 0) or not (
                math.isfinite(self.fps) and self.fps > 0):
            raise ConfigError("synth.speed / synth.start / synth.fps",
                              expected="0 < speed <= 20, start >= 0 s, fps > 0",
                              got=f"{self.speed}, {self.start}, {self.fps}")
        if self.frames < 1 or self.points < 1000:
            raise ConfigError("synth settings", expected="frames >= 1 and points >= 1000",
                              got=f"frames {self.frames}, points {self.points}")
        if self.units not in ("m", "cm", "mm"):
            raise ConfigError("synth.units", expected="m, cm or mm", got=repr(self.units))
        if not 0 <= self.outlier_fraction < 0.5 or self.noise_sigma < 0:
            raise ConfigError("synth noise", expected="noise_sigma >= 0, outlier_fraction in "
                              "[0, 0.5)", got=f"{self.noise_sigma}, {self.outlier_fraction}")


@dataclass(frozen=True)
class AlignConfig:
    """Single-mesh alignment (paper 5.1). Distances in metres; energies are means over points
    or edges, so weights do not depend on the point count (see energies/terms.py)."""

    max_points: int = 30_000          # scan points used by the optimiser (random subset)
    min_points: int = 1_000           # a frame with fewer points fails
    correspondence_radius: float = 0.08  # BVH search radius; points farther are ignored
    # stage 1 (A-pose frame)
    yaw_candidates: int = 4           # facings tried by the global alignment
    init_sigmas: tuple = (0.3, 0.1, 0.1, 0.05)  # rounds per facing candidate (no shape)
    model_sigmas: tuple = (0.1, 0.05, 0.03, 0.01, 0.005)  # Geman-McClure bandwidths
    model_rounds: int = 15            # rounds per bandwidth, one correspondence update each
    model_iterations: int = 5         # LBFGS iterations per round
    model_round_tolerance: float = 0.003  # before the refit, a bandwidth ends when a round
                                          # lowers the energy by less than this share
    beta_scale: float = 10.0          # shape is optimised as beta / beta_scale
    w_pose_prior: float = 0.0002
    w_shape_prior: float = 0.0005
    free_sigmas: tuple = (0.03, 0.01, 0.005, 0.005, 0.003, 0.003)  # free-form rounds
    free_couplings: tuple = (0.3, 0.1, 0.1, 0.05, 0.05, 0.05)  # w_c per round: A leaves the body
    free_iterations: int = 25
    coupling_extremity_weight: float = 10.0     # coupling on hands, feet, head
    w_laplacian: float = 3.0                    # smoothness of the displacement A - M
    # stage 2 (tracking)
    track_sigmas: tuple = (0.1, 0.03, 0.01, 0.005)  # the first wide: fast limbs come back
    track_pose_iterations: int = 20
    track_free_iterations: int = 20
    lbfgs_history: int = 20           # LBFGS curvature pairs kept by every fit of the stage
    track_coupling: float = 0.5
    # robust pose (stages/align/robust_pose.py; not in the paper)
    any_pose: bool = True             # stage 1 searches the limbs' poses (no A-pose needed)
    search_candidates: int = 2        # facing candidates (best by chamfer) whose limbs are searched
    predict_motion: bool = True       # tracking also starts from the constant-velocity pose
    wide_round_skip: float = 1.1      # the wide pose round is left out when the start's chamfer
                                      # is within this factor of the previous fit's (0: never)
    w_model_to_scan: float = 0.5      # the reverse data term in the model and pose rounds
    search_sigma: float = 0.05        # bandwidth of the two-way chamfer the limb search scores
    lost_far: float = 0.02            # a scan point farther than this from C(A_bar, theta) ...
    lost_far_share: float = 0.2       # ... in more than this share of a region's points: lost
    search_far_share: float = 0.1     # ... in more than this share: its limbs searched again
    lost_vertex_gap: float = 0.03     # a part whose vertices are farther from the scan: lost
    lost_p95_margin: float = 0.003    # a frame whose A_k's p95 exceeds stage 1's by more is lost
    lost_max_joint_step: float = 0.25  # m per frame: a joint that moved farther is lost
    search_same_pose: float = 0.002   # m: a jump's search that moved no joint farther kept
                                      # the pose ...
    search_trust_frames: int = 8      # ... and the jump test is left out for 1, 2, 4 ... (at
                                      # most this many) frames after such searches in a row
    search_pose_passes: int = 3       # pose-round passes at most on a searched frame, repeated
                                      # while one lowers the data term by > 1%
    # sanity
    max_mean_residual: float = 0.02   # a fit whose mean scan-to-mesh distance exceeds this fails
    max_body_residual: float = 0.06   # ... or the body model's own (it is under the cloth)
    min_coverage: float = 0.5         # ... or whose body surface has scan points near less of it

    RANGES: ClassVar[dict[str, str]] = {"max_points": "count", "min_points": "count",
        "correspondence_radius": "positive", "yaw_candidates": "count", "init_sigmas": "positive",
        "model_sigmas": "positive", "model_rounds": "count", "model_iterations": "count",
        "model_round_tolerance": "non_negative",
        "beta_scale": "positive", "w_pose_prior": "non_negative", "w_shape_prior": "non_negative",
        "free_sigmas": "positive", "free_couplings": "non_negative", "free_iterations": "count",
        "coupling_extremity_weight": "non_negative", "w_laplacian": "non_negative",
        "track_sigmas": "positive", "track_pose_iterations": "count", "lbfgs_history": "count",
        "track_free_iterations": "count", "track_coupling": "non_negative",
        "search_candidates": "count", "w_model_to_scan": "non_negative",
        "search_sigma": "positive", "wide_round_skip": "non_negative", "lost_far": "positive",
        "lost_far_share": "share",
        "search_far_share": "share", "lost_vertex_gap": "positive", "lost_p95_margin": "positive",
        "lost_max_joint_step": "positive", "search_same_pose": "positive",
        "search_trust_frames": "count_or_zero",
        "search_pose_passes": "count", "min_coverage": "share",
        "max_body_residual": "positive", "max_mean_residual": "positive"}

    def validate(self) -> None:
        check_same_lengths("align", self, ("free_sigmas", "free_couplings"))
        check_at_least("align", self, "max_points", 100)


@dataclass(frozen=True)
class SegmentConfig:
    """Garment segmentation (paper 5.2). Unary costs are per vertex: the appearance term is the
    summed -log posterior of the vertex's scan points divided by the mean number of points per
    vertex, so the weights do not depend on the scan density (see stages/segment.py)."""

    assign_radius: float = 0.05       # m; scan points farther from the alignment have no vertex
    grow_spacings: float = 3.0        # ... and take the label of a labelled point within this many
    #                                   scan spacings, transitively (0: they get label -1)
    boundary_neighbours: int = 6      # nearest vertices whose labels a boundary point chooses from
    clusters_per_class: int = 4       # first frame: k-means clusters per class for the voting
    gmm_components: int = 3           # Gaussians per class
    gmm_samples: int = 4000           # colour samples per class and frame behind a GMM
    posterior_floor: float = 0.001    # per-point -log posterior is at most -log(floor)
    layered_labels: bool = True       # an inner garment's piece inside one worn over it is that
    #                                   one's (segmentation/layers.py)
    prior_in_posterior: bool = True   # the colour posterior of a point weighs classes by prior
    w_appearance: float = 1.0
    prior_costs: tuple = (0.0, 1.0, 8.0)  # Eq. 13 cost of likely, agnostic, unlikely
    w_pairwise: float = 1.0           # Potts weight per mesh edge (Eq. 14)
    first_frame_rounds: int = 2       # refits of the GMMs from the first frame's MRF labels
    history: int = 5                  # previous frames whose labels update the GMMs
    drift_tolerance: float = 2.0      # nats/sample the anchor may lose before an update is refused
    min_class_fraction: float = 0.005  # a class with fewer scan points is not there
    ring_min_vertices: int = 8        # shorter boundary loops are holes or islands
    ring_band_hops: int = 3           # the neighbourhood of a loop that names it
    ring_min_share: float = 0.3       # share of the band in a ring's parts to take its name
    min_confidence: float = 0.85      # mean posterior of the chosen labels; below is flagged
    max_prior_violation: float = 0.01  # share of vertices labelled against an "unlikely" prior
    min_label_evidence: float = 0.5   # a garment that neither colour nor offset tells from skin
    #                                   better (label_evidence, 0..1) is flagged: its boundary
    #                                   is the prior's; multi-cloth refuses such a template frame
    # geometric evidence (segmentation/geometry.py): the offset of each scan point from the
    # inner body; its cost for skin against garment g is weighted by w_geometry times the
    # colour confusion of the pair over confusion_full (at most 1; 0 for colours apart) and by
    # the garment's separability (its standoff from the body over twice the threshold)
    w_geometry: float = 1.0
    confusion_full: float = 0.25      # colour confusion (0..0.5) that gives geometry full weight
    offset_threshold: float = 0.007   # m; skin lies within it of the inner body, cloth beyond
    offset_width: float = 0.0015      # m; the softness of that threshold
    tight_cloth_cost: float = 4.0     # the most a point on the body costs a garment (cloth can
    #                                   touch the body; skin's cap is -log posterior_floor)
    inner_sigma: float = 0.005        # m; Geman-McClure bandwidth of the inner body's fit
    inner_inside_weight: float = 10.0  # scan points inside the body push this much harder
    inner_limb_end_weight: float = 10.0  # sure skin of hands, feet: holds the body both sides
    inner_limb_end_size: bool = True   # each limb end sized on its own in the inner fit
    inner_from_minimal_scan: bool = True  # a minimally clothed scan's MCS is the inner body
    minimal_offset_threshold: float = 0.004  # m; offset_threshold from that inner body
    minimal_max_residual: float = 0.005  # m; that MCS's mean distance from its scan, at most
    inner_pose_weight: float = 1.0    # per rad^2 of pose change from the stage-1 fit
    inner_shape_weight: float = 0.001  # per unit beta^2
    inner_rounds: int = 6             # correspondence updates of the inner body's fit
    inner_iterations: int = 20        # LBFGS iterations per round
    inner_points: int = 15000         # scan points the inner body's fit uses at most
    geometry_points: int = 50000      # scan points per frame whose offset is measured at most
    offset_reach: float = 0.1         # m; a farther point's offset reads as this far out (every
    #                                   offset cost and weight is flat beyond 2 cm)
    # the skin level (segmentation/geometry.py skin_level): the first frame is labelled again
    # with offsets from where its skin-labelled points lie, a field smooth over
    # skin_level_smoothing (m; 0: not fitted) fading to 0 over skin_level_reach (m)
    skin_level_smoothing: float = 0.025
    skin_level_reach: float = 0.1
    # boundary: the extra Potts weight on edges without a step in the offset, where colour is
    # confused (0: plain Potts), and the step (m) across which the extra weight is gone
    w_boundary: float = 2.0
    boundary_step: float = 0.004      # m
    # time: cost per vertex of a label other than the previous frame's (0: no time prior)
    w_time: float = 1.0

    RANGES: ClassVar[dict[str, str]] = {"assign_radius": "positive",
        "grow_spacings": "non_negative",
        "boundary_neighbours": "count", "clusters_per_class": "count", "gmm_components": "count",
        "gmm_samples": "count", "posterior_floor": "open_share", "w_appearance": "non_negative",
        "prior_costs": "non_negative", "w_pairwise": "non_negative",
        "first_frame_rounds": "count_or_zero", "history": "count_or_zero",
        "drift_tolerance": "positive", "min_class_fraction": "share",
        "ring_min_vertices": "count", "ring_band_hops": "count", "ring_min_share": "share",
        "min_confidence": "share", "max_prior_violation": "share",
        "min_label_evidence": "share", "w_geometry": "non_negative",
        "confusion_full": "positive", "offset_threshold": "positive", "offset_width": "positive",
        "minimal_offset_threshold": "positive", "minimal_max_residual": "positive",
        "tight_cloth_cost": "non_negative", "inner_sigma": "positive",
        "inner_inside_weight": "non_negative", "inner_pose_weight": "non_negative",
        "inner_limb_end_weight": "non_negative",
        "inner_shape_weight": "non_negative", "inner_rounds": "count",
        "inner_iterations": "count", "inner_points": "count", "geometry_points": "count",
        "offset_reach": "positive",
        "skin_level_smoothing": "non_negative", "skin_level_reach": "positive",
        "w_boundary": "non_negative", "boundary_step": "positive", "w_time": "non_negative"}

    def validate(self) -> None:
        if len(self.prior_costs) != 3 or not (self.prior_costs[0] <= self.prior_costs[1]
                                               <= self.prior_costs[2]):
            raise ConfigError("segment.prior_costs", expected="three increasing costs for "
                              "likely, agnostic, unlikely", got=str(self.prior_costs))
        if not self.confusion_full <= 0.5:
            raise ConfigError("segment.confusion_full", expected="at most 0.5 (the confusion "
                              "of two equal colours)", got=str(self.confusion_full))


@dataclass(frozen=True)
class MultiClothConfig:
    """Multi-cloth alignment (paper 5.3, Eq. 15-21).

    The energies keep the paper's forms and, but for two, its weights (given for scans in
    millimetres):

    - the data term is a sum over scan points of the dimensionless Geman-McClure cost; the sum
      over the optimiser's random subset is scaled to the whole segmented scan, and then to a
      scan of ``reference_points`` points, so the balance of the weights does not depend on
      the scanner's density (the boundary sum is scaled alike);
    - the boundary, coupling, Laplacian and ring-smoothness terms are sums of squared lengths
      (the boundary's truncated: hem points farther than the round's radius from their ring are
      left out). Lengths are metres inside the library, so these sums are multiplied by
      (1000 mm/m)^2 = 1e6 before the paper's weights apply;
    - the optimiser minimises the total divided by ``w_data`` times the number of scan points
      (a constant, for conditioning); energies are recorded in the paper's scale.

    Two weights differ from the paper's (``w_boundary_template`` and ``w_laplacian_template``
    on the template frame): see docs/decisions.md for what was measured.
    """

    max_points: int = 30_000          # scan points per frame the optimiser uses (random subset)
    reference_points: int = 150_000   # data and boundary sums are scaled to a scan of this many
                                      # points (0: the scan's own count)
    correspondence_radius: float = 0.05   # m; scan points farther from their part are ignored
    w_data: float = 1000.0            # w_g, Eq. 15 / 21
    w_boundary: float = 20.0          # w_b when tracking
    w_boundary_template: float = 200.0  # w_b on the template frame (the paper: 20; see below)
    w_coupling: float = 1.5           # w_c (per mm^2)
    extremity_weight: float = 50.0    # w_c and w_s factor on hands, feet and head (cf. 5.1)
    w_laplacian: float = 200.0        # w_s when tracking (per mm^2)
    w_laplacian_template: float = 200.0   # w_s on the template frame (the paper: 2000)
    w_ring_smoothness: float = 20.0   # w_a (per mm^2)
    w_flip: float = 1e5               # triangle flip barrier (not in the paper)
    single_mesh_start_tolerance: float = 1.08  # stage 2 starts from the single mesh's pose
                                      # unless its data term is this many times the warm start's
    template_sigmas: tuple = (0.01, 0.005, 0.003, 0.003, 0.003)  # stage 1 rounds (m)
    template_boundary_radii: tuple = (0.05, 0.03, 0.02, 0.015, 0.015)  # m, per round
    template_iterations: int = 30
    lbfgs_history: int = 50           # LBFGS curvature pairs kept by every fit of the stage
    track_pose_sigmas: tuple = (0.03, 0.01, 0.005)  # stage 2: pose-only rounds per frame
    track_pose_iterations: int = 25   # per pose round (see configs/default.yaml)
    track_velocity: float = 0.8       # share of the last frame's pose change in the warm start
    w_spine_evenness: float = 1.0     # the spine joints' unevenness in the pose rounds (per
                                      # rad^2, against the mean data cost per point)
    spine_joints: tuple = ("spine1", "spine2", "spine3")   # parent first
    track_sigmas: tuple = (0.003, 0.003)       # stage 2: free rounds per frame
    track_boundary_radii: tuple = (0.02, 0.015)
    track_iterations: int = 20
    boundary_both_ways: bool = True   # E_bound also from each ring vertex to its nearest
                                      # hem point (see configs/default.yaml)
    boundary_radius: float = 0.03     # m; scan neighbourhood of the hem test
    boundary_neighbours: int = 32     # neighbours of a point in the hem test
    boundary_offset: float = 0.5      # neighbours' centroid offset over their mean distance
    boundary_reach: float = 0.03      # m; skin or inner cloth must be this close past the edge
    hem_confidence: float = 0.9       # ... and its colour posterior of its label at least this
    hem_opening_cosine: float = 0.5   # a hem edge faces out of the garment through its ring
                                      # (cosine above this; see configs/default.yaml)
    min_colour_agreement: float = 0.5  # points whose colour posterior of their own label is
                                      # lower are relabelled (skin labelled as a loose sleeve)
    relabel_confidence: float = 0.9   # ... to the label their colour gives this posterior,
                                      # else left out; so are unlabelled points
    min_island_faces: int = 30        # smaller label islands of the template are merged away
    garment_opening_rings: int = 2    # morphological opening of the template's garments
    rebind_rounds: int = 2            # L_bar's skinning weights from the body beneath it
    max_mean_residual: float = 0.02   # a part with a larger mean scan-to-mesh distance fails
    accept_labels_in_doubt: bool = False  # cut the template even from a frame whose labels
    #                                       segment.min_label_evidence calls in doubt

    RANGES: ClassVar[dict[str, str]] = {"max_points": "count", "reference_points": "count",
        "correspondence_radius": "positive", "w_data": "non_negative",
        "w_boundary": "non_negative", "w_boundary_template": "non_negative",
        "w_coupling": "non_negative", "extremity_weight": "non_negative",
        "w_laplacian": "non_negative", "w_laplacian_template": "non_negative",
        "w_ring_smoothness": "non_negative", "w_flip": "non_negative",
        "single_mesh_start_tolerance": "positive", "template_sigmas": "positive",
        "template_boundary_radii": "positive", "template_iterations": "count",
        "lbfgs_history": "count",
        "track_pose_sigmas": "positive", "track_pose_iterations": "count",
        "track_velocity": "share", "w_spine_evenness": "non_negative", "track_sigmas": "positive",
        "track_boundary_radii": "positive", "track_iterations": "count",
        "boundary_radius": "positive", "boundary_neighbours": "count",
        "boundary_offset": "non_negative", "boundary_reach": "positive",
        "hem_confidence": "share", "hem_opening_cosine": "cosine",
        "min_colour_agreement": "share", "relabel_confidence": "share",
        "min_island_faces": "count_or_zero", "garment_opening_rings": "count_or_zero",
        "rebind_rounds": "count_or_zero", "max_mean_residual": "positive"}

    def validate(self) -> None:
        check_same_lengths("multi_cloth", self, ("template_sigmas", "template_boundary_radii"),
                           ("track_sigmas", "track_boundary_radii"))
        check_at_least("multi_cloth", self, "max_points", 100)


@dataclass(frozen=True)
class RetargetConfig:
    """Undressing and retargeting (paper 5.4, Eq. 22-25; ``clothcap undress`` and
    ``clothcap retarget``). Energies are means over vertices or points of squared lengths in
    mm^2 (Geman-McClure costs for scan points), so the weights do not depend on resolution."""

    mcs_frames: int = 6             # frames the minimally clothed shape is estimated from
    mcs_sigmas: tuple = (0.015, 0.01, 0.005, 0.005)  # the MCS (from a minimally clothed
                                    # scan or the sequence): one round per skin bandwidth (m)
    mcs_iterations: int = 30        # LBFGS iterations per round
    mcs_max_skeleton_gap: float = 0.025  # m; a minimally clothed scan's MCS whose joints lie
                                    # farther (mean) from the clothed frames' fit's is flagged
                                    # as another subject's (docs/decisions.md)
    undress_sigmas: tuple = (0.015, 0.01, 0.005, 0.005)  # per frame: one round (a
                                    # correspondence update) per skin-term bandwidth (m)
    undress_iterations: int = 30
    undress_history: int = 50       # LBFGS curvature pairs kept (D_dyna: 3V unknowns under a
                                    # stiff Laplacian; docs/decisions.md)
    skin_points: int = 20000        # skin scan points per frame the optimiser uses
    w_skin: float = 100.0           # skin scan points on the body (tight to visible skin)
    w_skin_reverse: float = 20.0    # skin vertices on their nearest skin scan point: the skin
                                    # term alone lets the body grow where no point lies
    w_outside: float = 10.0         # body outside the cloth (it must stay inside)
    w_tight: float = 0.05           # body inside the cloth, robust (pulls it to tight cloth)
    tight_sigma: float = 0.01       # m; bandwidth of that pull: looser cloth hardly pulls
    w_mcs: float = 0.02             # per frame: N_bar_k close to the MCS
    w_pose: float = 10.0            # per frame: the refined pose near the tracking's (rad^2)
    w_knee_hinge: float = 100.0     # per frame: the knees turned off their flexion axis (rad^2)
    w_detail: float = 0.002         # MCS from the sequence: detail D off the shape space
    w_laplacian: float = 20.0       # smoothness of D (and of D_dyna) in the rest pose
    w_shape_prior: float = 0.001    # betas of the MCS estimate
    cloth_radius: float = 0.06      # m; covered body vertices farther from the cloth are free
    margin: float = 0.002           # m; interpenetration resolution keeps this clearance
    resolve_rounds: int = 3         # passes of the interpenetration resolution
    uv_resolution: int = 1024       # texels per side of a displacement map

    RANGES: ClassVar[dict[str, str]] = {"mcs_frames": "count", "mcs_sigmas": "positive",
        "mcs_iterations": "count", "mcs_max_skeleton_gap": "positive",
        "undress_sigmas": "positive", "undress_iterations": "count", "undress_history": "count",
        "skin_points": "count", "w_skin": "non_negative", "w_skin_reverse": "non_negative",
        "w_outside": "non_negative", "w_tight": "non_negative", "tight_sigma": "positive",
        "w_mcs": "non_negative", "w_pose": "non_negative", "w_knee_hinge": "non_negative",
        "w_detail": "non_negative", "w_laplacian": "non_negative", "w_shape_prior": "non_negative",
        "cloth_radius": "positive", "margin": "non_negative", "resolve_rounds": "count",
        "uv_resolution": "count"}

    def validate(self) -> None:
        if self.uv_resolution < 64 or self.uv_resolution > 8192:
            raise ConfigError("retarget.uv_resolution", expected="64 to 8192 texels",
                              got=str(self.uv_resolution))


@dataclass(frozen=True)
class QualityConfig:
    """The quality flags of a run without ground truth (:mod:`clothcap_torch.eval.quality`),
    raised on the figures the stages record per frame; a flag warns, it fails nothing."""

    max_far_share: float = 0.05       # share of scan points 2 cm or more from the tracked surface
    max_p95_mm: float = 20.0          # p95 scan-to-mesh distance of the aligned and garment meshes
    min_coverage: float = 0.9         # share of the aligned mesh's vertices with scan points near
    max_label_jump: float = 0.05      # change of a class's share of the points between frames
    max_grown_share: float = 0.05     # share of a garment's points beyond the aligned mesh
    max_outside_share: float = 0.05   # share of the undressed body outside the garments

    RANGES: ClassVar[dict[str, str]] = {"max_far_share": "share", "max_p95_mm": "positive",
        "min_coverage": "share", "max_label_jump": "share", "max_outside_share": "share",
        "max_grown_share": "share"}

    def validate(self) -> None:
        pass   # every field: RANGES


@dataclass(frozen=True)
class ExportConfig:
    """``clothcap export`` (:mod:`clothcap_torch.viz.export`): the garments' colour textures,
    baked from the scan points segmented as each garment."""

    texture_radius: float = 0.01   # m; a texel takes colour from scan points this near it
    texture_frames: int = 10       # frames (evenly spaced over the export) a texture reads

    RANGES: ClassVar[dict[str, str]] = {"texture_radius": "positive", "texture_frames": "count"}

    def validate(self) -> None:
        pass   # every field: RANGES


@dataclass(frozen=True)
class DemoConfig:
    """``clothcap demo``: a short synthetic sequence through every stage, moving: the generator's
    ``capture`` motion from the A-pose at ``fps`` and ``speed`` (12 frames at 30 fps and twice
    natural speed: the wrists rise 41 cm, the hands up to 64 mm a frame)."""

    frames: int = 12
    points: int = 150_000
    garments: str = "tshirt_longpants"
    seed: int = 0
    fps: float = 30.0
    speed: float = 2.0

    RANGES: ClassVar[dict[str, str]] = {"frames": "count", "points": "count",
        "seed": "count_or_zero", "fps": "positive", "speed": "positive"}

    def validate(self) -> None:
        pass   # frames, points, seed: RANGES


@dataclass(frozen=True)
class Config:
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    body: BodyConfig = field(default_factory=BodyConfig)
    synth: SynthConfig = field(default_factory=SynthConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    multi_cloth: MultiClothConfig = field(default_factory=MultiClothConfig)
    retarget: RetargetConfig = field(default_factory=RetargetConfig)
    quality: QualityConfig = field(default_factory=QualityConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    demo: DemoConfig = field(default_factory=DemoConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


