"""Geometric evidence of the garment MRF: how far each scan point stands off the body beneath.

Skin lies on the body's surface; cloth stands off it by its thickness and ease. Colour cannot
tell a beige top from light skin, but the offset can (issue 17).

The body beneath has to be found first. The stage-1 body M_k is fitted to the clothed scan,
so it lies between skin and cloth (on our generator, skin 2-8 mm inside it, cloth 1-9 mm
outside). The *inner body* is the body model refitted to the first frame so that it lies on
the skin and under the cloth (:func:`inner_body_energy`): scan points close outside it pull it
out, robustly (cloth farther out hardly pulls), and scan points inside it push it in, more
strongly (a scan cannot be inside the body it was taken of). Later frames pose the inner shape
with their own stage-1 fit, corrected as the first frame's was (:class:`InnerBody`), and level
their offsets by the sure skin's (:meth:`InnerBody.level_shift`).

A body is not in the model's shape space: a subject's arm can be 5-10 mm thinner or thicker
than any shape the model makes of the rest of her, and there the skin stands off the inner body
like cloth, or the cloth lies on it like skin. So the first frame's labels give a *skin level*
per vertex (:func:`skin_level`): a smooth field the skin-labelled points sit on, fading to 0
where no skin is seen; the frame is labelled again with the offsets measured from it, and later
frames keep it (the field lives on the body's vertices, like the shape).

Every scan point then has a signed offset from the inner body (:func:`signed_offsets`, metres,
positive outside), which :func:`offset_costs` turns into per-class costs, and
:func:`colour_confusion` says how much the colour models leave to geometry: the weight of the
offset costs for skin against a garment is that pair's measured colour confusion, so distinct
colours keep deciding where they separate.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.csgraph import laplacian
from scipy.sparse.linalg import spsolve

from ..geometry.closest import MeshIndex, SurfaceIndex, closest_points, vertex_normals
from ..geometry.linear_maps import gather_rows
from ..timing import timed
from .appearance import ClassGMMs


@dataclass
class BodyParameters:
    """One frame's body fit: ``betas (S,)``, ``pose (P,)``, ``transl (3,)`` (metres)."""

    betas: np.ndarray
    pose: np.ndarray
    transl: np.ndarray

    @classmethod
    def of(cls, arrays) -> "BodyParameters":
        """From the arrays of an alignment frame (``betas``, ``pose``, ``transl``)."""
        return cls(*(np.asarray(arrays[k], dtype=np.float64) for k in ("betas", "pose",
                                                                       "transl")))


@dataclass
class MinimalShape:
    """The subject's minimally clothed shape (the MCS, paper 5.4), fitted to a minimally
    clothed scan: rest vertices ``rest (V, 3)`` (metres, ``T(beta) + D``, the detail D off the
    shape space included) and the ``betas (S,)`` whose joints pose it."""

    rest: np.ndarray
    betas: np.ndarray

    def start(self, model, stage1: BodyParameters) -> BodyParameters:
        """The inner fit's start from a frame's stage-1 fit: its pose, and the translation that
        puts this shape's root joint where the stage-1 body's is (the root joint J_0(beta)
        moves with the betas, and the translation moves the root joint)."""
        dev, dtype = model.v_template.device, model.v_template.dtype
        with torch.no_grad():
            joints = model.joints(torch.as_tensor(np.stack([stage1.betas, self.betas]),
                                                  dtype=dtype, device=dev))
        root = (joints[0, 0] - joints[1, 0]).cpu().double().numpy()
        return BodyParameters(np.asarray(self.betas, np.float64), stage1.pose,
                              stage1.transl + root)


@dataclass
class InnerBody:
    """The first frame's inner body as a change of that frame's stage-1 fit: the shape
    ``betas (S,)`` and the pose and translation corrections ``pose_delta (P,)``,
    ``transl_delta (3,)``. A later frame's inner body is its own stage-1 fit, corrected alike
    (its stage-1 pose is as biased by the cloth as the first frame's was)."""

    betas: np.ndarray
    pose_delta: np.ndarray
    transl_delta: np.ndarray
    skin_level: float = float("nan")   # m; the first frame's median offset of sure skin
    level: np.ndarray | None = None    # (V,) m; the skin level (:func:`skin_level`) or none
    rest: np.ndarray | None = None     # (V, 3) m; the subject's minimally clothed shape, posed
    # in place of the model's T(betas) (``betas`` are then that shape's), or none

    @classmethod
    def between(cls, inner: BodyParameters, stage1: BodyParameters,
                rest: np.ndarray | None = None) -> "InnerBody":
        return cls(inner.betas, inner.pose - stage1.pose, inner.transl - stage1.transl,
                   rest=rest)

    def level_shift(self, offsets: np.ndarray, sure_skin: np.ndarray) -> float:
        """The drift (m) of the sure-skin points' median offset (``sure_skin (M,)`` marks them
        among ``offsets (M,)``: the parts no garment can cover) since the first frame, which
        sets that level and gets 0: a later frame's stage-1 fit drifts against the scan, and
        with it the posed inner body."""
        if not sure_skin.any():
            return 0.0
        level = float(np.median(offsets[sure_skin]))
        if np.isnan(self.skin_level):
            self.skin_level = level
            return 0.0
        return level - self.skin_level

    def at(self, stage1: BodyParameters) -> BodyParameters:
        """The inner body of a frame whose stage-1 fit is ``stage1``."""
        return BodyParameters(self.betas, stage1.pose + self.pose_delta,
                              stage1.transl + self.transl_delta)

    def vertices(self, model, stage1: BodyParameters) -> np.ndarray:
        """``(V, 3)`` float64: the inner body of a frame whose stage-1 fit is ``stage1``."""
        return body_vertices(model, self.at(stage1), self.rest)

    def to_arrays(self) -> dict[str, np.ndarray]:
        arrays = {"inner_betas": self.betas, "inner_pose_delta": self.pose_delta,
                  "inner_transl_delta": self.transl_delta}
        if not np.isnan(self.skin_level):   # unset until offsets are measured
            arrays["inner_skin_level"] = np.float64(self.skin_level)
        if self.level is not None:
            arrays["inner_level"] = self.level
        if self.rest is not None:
            arrays["inner_rest"] = self.rest
        return arrays

    @classmethod
    def from_arrays(cls, arrays) -> "InnerBody | None":
        if "inner_betas" not in arrays:
            return None
        return cls(*(np.asarray(arrays[k], np.float64) for k in
                     ("inner_betas", "inner_pose_delta", "inner_transl_delta")),
                   float(arrays["inner_skin_level"]) if "inner_skin_level" in arrays
                   else float("nan"),
                   np.asarray(arrays["inner_level"], np.float64) if "inner_level" in arrays
                   else None,
                   np.asarray(arrays["inner_rest"], np.float64) if "inner_rest" in arrays
                   else None)


def signed_residuals(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor,
                     face_ids: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
    """Signed distances ``(s - A(f, b)) . n_f`` of scan points from their corresponding surface
    points along the face normal (positive outside a closed, outward-oriented mesh).

    Args:
        points: (N, 3) scan points, metres; vertices: (V, 3); faces: (F, 3);
        face_ids: (N,) nearest face of each point; bary: (N, 3) its barycentrics (fixed).
    Returns:
        (N,) metres, differentiable in ``vertices``.
    """
    tri = gather_rows(vertices, faces[face_ids])
    surface = (bary[..., None] * tri).sum(1)
    normal = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=1)
    normal = normal / normal.norm(dim=1, keepdim=True).clamp(min=1e-12)
    return ((points - surface) * normal).sum(1)


def inner_body_energy(residuals: torch.Tensor, sigma: float, inside_weight: float,
                      anchored: torch.Tensor | None = None, anchor_weight: float = 1.0
                      ) -> torch.Tensor:
    """The inner body's data term: mean over scan points of
    ``w_out rho(max(r, 0)) + w_in rho(max(-r, 0))`` with the Geman-McClure ``rho`` of bandwidth
    ``sigma`` (paper Eq. 4's robustifier).

    Points just outside pull the surface out to them; cloth far outside hardly pulls; points
    inside push it in, ``inside_weight`` times as hard, and robustly, so that the few places the
    model's shape cannot follow (a face's features) do not shrink the whole body. Points on
    the limbs' ends (``anchored``: the hands and feet where no garment covers them) are skin
    wherever they lie, so they pull from outside ``anchor_weight`` times as hard (``w_out``; 1
    for the others): without them a limb the shape cannot make thin enough turns off the
    scan, its points inside the body costing more than outside it.

    Args:
        residuals: (N,) signed distances (m, positive outside); sigma: metres;
        anchored: (N,) bool or None.
    Returns:
        a scalar in [0, max(1, w_anchor) + w_in).
    """
    outside = torch.relu(residuals) ** 2
    inside = torch.relu(-residuals) ** 2
    s2 = sigma * sigma
    pull = outside / (outside + s2)
    if anchored is not None:
        pull = torch.where(anchored, anchor_weight * pull, pull)
    return (pull + inside_weight * inside / (inside + s2)).mean()


def fit_inner_body(model, points: np.ndarray, start: BodyParameters, faces: np.ndarray,
                   sigma: float, inside_weight: float, pose_weight: float, shape_weight: float,
                   rounds: int, iterations: int, max_points: int, seed: int = 0,
                   anchors: np.ndarray | None = None, anchor_weight: float = 1.0,
                   sized: np.ndarray | None = None, rest: np.ndarray | None = None
                   ) -> BodyParameters:
    """The inner body of one frame: shape, pose and translation from ``start`` (the stage-1
    fit), minimising :func:`inner_body_energy` plus ``pose_weight |theta - theta_0|^2`` and
    ``shape_weight |beta|^2``; ``rounds`` correspondence updates of ``iterations`` LBFGS steps
    on at most ``max_points`` of the scan ``points (N, 3)``; ``faces`` the model's surface.
    ``anchors (V,)`` marks the vertices that hold the body on both sides (the sure skin of the
    hands and feet): a point whose nearest face has all three is anchored with
    ``anchor_weight`` (:func:`inner_body_energy`). ``sized (V,)`` (ints, -1 for none) groups
    vertices that each get a size of their own during the fit: one offset (m) along their
    rest normals per group (a hand the shape space cannot make as big as the subject's then
    still lies on its points, and holds its arm there; the returned body is the model's,
    without the sizes). ``rest (V, 3)``: the subject's minimally clothed shape (the MCS,
    fitted to a minimally clothed scan), whose betas ``start.betas`` are; the shape is then
    held and only the pose and translation are fitted (``sized`` unused, the shape term a
    constant): an arm the shape space cannot make is in that shape already."""
    dev, dtype = model.v_template.device, model.v_template.dtype
    pts = torch.as_tensor(np.asarray(points), dtype=dtype, device=dev)
    if len(pts) > max_points:
        gen = torch.Generator().manual_seed(seed)
        pts = pts[torch.randperm(len(pts), generator=gen)[:max_points].to(dev)]
    faces_t = torch.as_tensor(faces, dtype=torch.int64, device=dev)
    anchor_faces = None if anchors is None else torch.as_tensor(
        np.asarray(anchors, bool)[np.asarray(faces)].all(axis=1), device=dev)
    betas, pose, transl = (torch.as_tensor(a, dtype=dtype, device=dev)[None].clone()
                           for a in (start.betas, start.pose, start.transl))
    pose0 = pose.clone()
    if rest is None:
        body, sizes = _sized_body(model, sized, betas, pose, transl, faces_t)
        params = [betas, pose, transl, *sizes]
    else:
        shape = torch.as_tensor(np.asarray(rest), dtype=dtype, device=dev)[None]
        body = lambda: model.pose_vertices(shape, betas, pose, transl)[0]  # noqa: E731
        params = [pose, transl]
    for p in params:
        p.requires_grad_(True)
    optimizer = torch.optim.LBFGS(params, lr=1.0, max_iter=iterations,
                                  line_search_fn="strong_wolfe")
    for _ in range(rounds):
        with torch.no_grad():
            current = body()
            ids, _, bary = closest_points(MeshIndex(current, faces_t), current, faces_t, pts)
            anchored = None if anchor_faces is None else anchor_faces[ids]

        def closure() -> torch.Tensor:
            optimizer.zero_grad()
            verts = body()
            energy = (inner_body_energy(signed_residuals(pts, verts, faces_t, ids, bary),
                                        sigma, inside_weight, anchored, anchor_weight)
                      + pose_weight * ((pose - pose0) ** 2).sum()
                      + shape_weight * (betas ** 2).sum())
            energy.backward()
            return energy

        with timed("optimisation"):
            optimizer.step(closure)
    return BodyParameters(*(p.detach()[0].cpu().double().numpy() for p in (betas, pose, transl)))


def _sized_body(model, sized: np.ndarray | None, betas: torch.Tensor, pose: torch.Tensor,
                transl: torch.Tensor, faces: torch.Tensor
                ) -> tuple[Callable[[], torch.Tensor], list[torch.Tensor]]:
    """The fit's posed vertices (V, 3) as a function of ``betas``, ``pose``, ``transl``: the
    model's, or with ``sized`` groups, the rest shape ``T(beta) + s_g n_i`` posed (``n_i`` the
    template's rest normals on the vertices of group ``g``, its size ``s_g`` in metres); and
    the sizes to optimise with them ((G,), or none)."""
    if sized is None or not (np.asarray(sized) >= 0).any():
        return (lambda: model(betas, pose, transl).vertices[0]), []
    group = torch.as_tensor(np.asarray(sized), device=betas.device)
    size = torch.zeros(int(group.max()) + 1, dtype=betas.dtype, device=betas.device)
    normal = vertex_normals(model.v_template, faces)
    direction = torch.where((group >= 0)[:, None], normal, torch.zeros_like(normal))
    which = group.clamp(min=0)

    def body() -> torch.Tensor:
        rest = model.shape(betas)[0] + (size[which][:, None] * direction)[None]
        return model.pose_vertices(rest, betas, pose, transl)[0]
    return body, [size]


def body_vertices(model, body: BodyParameters, rest: np.ndarray | None = None) -> np.ndarray:
    """``(V, 3)`` float64 vertices of the body model at ``body``; with ``rest`` (V, 3), that
    rest shape posed in place of ``T(betas)`` (on the joints of ``betas``)."""
    dev, dtype = model.v_template.device, model.v_template.dtype
    betas, pose, transl = (torch.as_tensor(a, dtype=dtype, device=dev)[None]
                           for a in (body.betas, body.pose, body.transl))
    with torch.no_grad():
        out = model(betas, pose, transl).vertices if rest is None else model.pose_vertices(
            torch.as_tensor(rest, dtype=dtype, device=dev)[None], betas, pose, transl)
    return out[0].cpu().double().numpy()


def signed_offsets(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(N,)`` signed distance (m, positive outside) of each point of ``points (N, 3)`` from
    the closed mesh ``vertices (V, 3)``, ``faces (F, 3)``, along its nearest face's normal."""
    return offsets_from(SurfaceIndex(vertices, faces), points)


def offsets_from(index: SurfaceIndex, points: np.ndarray, reach: float = float("inf")
                 ) -> np.ndarray:
    """:func:`signed_offsets` from the mesh's built ``index``, for more queries of one mesh; a
    point farther than ``reach`` (m) from the mesh reads as ``reach`` outside it. The offset
    along the nearest face's normal is the point's height above that face's plane, so any
    corner of the face gives it and the closest point itself is not needed."""
    points = np.asarray(points, np.float64)
    face = index.index.nearest_faces(points, reach)
    mine = face.clip(min=0)
    corner, normal = index.vertices[index.faces[mine, 0]], index.normals[mine]
    out = functools.reduce(np.add, ((points[:, k] - corner[:, k]) * normal[:, k]
                                    for k in range(3)))
    return np.where(face >= 0, out, reach)


def skin_level(offsets: np.ndarray, vertex: np.ndarray, skin: np.ndarray, rest: np.ndarray,
               faces: np.ndarray, adjacency: sp.csr_matrix, sigma: float, smoothing: float,
               reach: float, rounds: int = 5) -> np.ndarray:
    """The skin level ``delta (V,)`` (m): where the skin lies off the inner body, per vertex.

    Minimises ``sum_i w_i (offset_i - delta_{v_i})^2 / n + s sum_(a,b) (delta_a - delta_b)^2
    + z sum_v (A_v / A) delta_v^2`` by iteratively reweighted least squares (``rounds``
    sparse solves), ``w_i`` the Geman-McClure weight ``(sigma^2 / (e_i^2 + sigma^2))^2`` of
    the residual ``e_i`` of a point labelled skin (``skin``; cloth says nothing of where the
    skin is), ``n`` the mean number of those points per vertex they fall on. The first two
    solves take 4 and 2 times ``sigma`` (graduated: a bulge of skin wider than ``sigma`` is
    followed before the points beyond ``sigma`` count as outliers). The graph Laplacian's
    membrane energy approximates the integral of ``|grad delta|^2`` over the surface (its
    weights do not depend on the edge lengths), and the data and zero terms are area
    integrals too, so the field is smooth over ``smoothing`` (m) where skin is seen
    (``s = smoothing^2 / A``, ``A`` the mean vertex area and ``A_v`` vertex v's) and fades
    to 0 over ``reach`` (m) away from it (``z = s A / reach^2``).

    Args:
        offsets: (M,) signed offsets (m) of measured scan points from the inner body;
        vertex: (M,) the body vertex each is attached to; skin: (M,) bool, labelled skin;
        rest: (V, 3) rest vertices, faces: (F, 3) the surface (for the vertex areas);
        adjacency: (V, V) sparse 0/1 vertex adjacency.
    Returns:
        (V,) float64 metres.
    """
    num = len(rest)
    corner = rest[faces]
    area = 0.5 * np.linalg.norm(np.cross(corner[:, 1] - corner[:, 0],
                                         corner[:, 2] - corner[:, 0]), axis=1)
    vertex_area = np.bincount(faces.ravel(), np.repeat(area / 3.0, 3), minlength=num)
    mean_area = vertex_area[vertex_area > 0].mean()
    counts = np.bincount(vertex[skin], minlength=num)
    if not counts.any():
        return np.zeros(num)
    per_vertex = counts[counts > 0].mean()
    s = smoothing ** 2 / mean_area
    fixed = s * laplacian(adjacency) + sp.diags(s * vertex_area / reach ** 2)
    vid, values = vertex[skin], np.asarray(offsets, np.float64)[skin]
    level = np.zeros(num)
    for k in range(rounds):
        wide = sigma * max(1.0, 4.0 / 2 ** k)   # 4, 2, 1, 1, ... times sigma
        w = (wide ** 2 / ((values - level[vid]) ** 2 + wide ** 2)) ** 2
        data = np.bincount(vid, w, minlength=num) / per_vertex
        target = np.bincount(vid, w * values, minlength=num) / per_vertex
        level = spsolve((fixed + sp.diags(data)).tocsc(), target)
    return level


def skin_probability(offsets: np.ndarray, threshold: float, width: float) -> np.ndarray:
    """``(N,)`` offsets (m) -> p(skin | d) ``= sigmoid((tau - d) / width)``, the logistic
    :func:`offset_costs` takes the -log of."""
    z = (np.asarray(offsets, np.float64) - threshold) / width
    return 1.0 / (1.0 + np.exp(np.clip(z, -50.0, 50.0)))


def offset_costs(offsets: np.ndarray, threshold: float, width: float, weights: np.ndarray,
                 skin_cap: float, cloth_cap: float) -> np.ndarray:
    """``(N,)`` offsets -> ``(N, C)`` costs ``-log p`` of a logistic ``p(cloth | d) =
    sigmoid((d - tau) / width)``, each capped: skin ``w_0 min(softplus((d - tau) / width),
    skin_cap)`` (a point well outside the body is not skin, unless the model cannot follow the
    body there), garment c ``w_c min(softplus((tau - d) / width), cloth_cap)`` (a point on the
    body is not cloth, but cloth can touch the body, so ``cloth_cap`` is the smaller);
    ``weights (C,)`` per class, ``threshold`` tau and ``width`` in metres. Between two
    garments the offset says nothing (layers)."""
    z = (np.asarray(offsets, np.float64) - threshold) / width
    skin = np.minimum(np.logaddexp(0.0, z), skin_cap)
    cloth = np.minimum(np.logaddexp(0.0, -z), cloth_cap)
    cost = np.repeat(cloth[:, None], len(weights), axis=1)
    cost[:, 0] = skin
    return cost * np.asarray(weights, np.float64)[None]


def colour_confusion(gmms: ClassGMMs, samples: int = 2000, seed: int = 0) -> np.ndarray:
    """``(C,)`` how often colour alone would confuse each garment with skin: for class c the mean,
    over samples drawn from the skin and the garment GMMs, of the two-class posterior of the
    other class (0 for colours apart, 0.5 for the same colour); entry 0 (skin) is the largest
    garment's."""
    rng = np.random.default_rng(seed)
    drawn = [_sample(gmms, c, samples, rng) for c in range(len(gmms.weights))]
    confusion = np.zeros(len(drawn))
    for c in range(1, len(drawn)):
        pair = []
        for own, other, x in ((0, c, drawn[0]), (c, 0, drawn[c])):
            logp = gmms.log_likelihood(x)[:, [own, other]]
            pair.append(1.0 / (1.0 + np.exp(np.clip(logp[:, 0] - logp[:, 1], -50, 50))))
        confusion[c] = 0.5 * (pair[0].mean() + pair[1].mean())
    confusion[0] = confusion[1:].max(initial=0.0)
    return confusion


def label_evidence(confusion: np.ndarray, standoff: np.ndarray | None, confusion_full: float,
                   offset_threshold: float) -> np.ndarray:
    """``(C,)`` how much evidence other than the garment prior tells each garment from skin,
    0 (none: the prior alone drew the boundary) .. 1 (clear): the larger of colour's,
    ``1 - confusion / confusion_full`` (``confusion (C,)`` from :func:`colour_confusion`), and
    the offset's, ``standoff / (2 tau)`` (``standoff (C,)`` each garment's median offset from
    the inner body in metres, None where the offsets were not measured: geometry off), both
    clipped to [0, 1]; entry 0 (skin) is the least garment's."""
    colour = np.clip(1.0 - np.asarray(confusion, np.float64) / confusion_full, 0.0, 1.0)
    geometry = np.zeros_like(colour) if standoff is None else \
        np.clip(np.asarray(standoff, np.float64) / (2.0 * offset_threshold), 0.0, 1.0)
    evidence = np.maximum(colour, geometry)
    evidence[0] = evidence[1:].min(initial=1.0)
    return evidence


def evidence_metrics(names: tuple[str, ...] | list[str], confusion: np.ndarray,
                     standoff: np.ndarray | None, confusion_full: float,
                     offset_threshold: float) -> dict[str, float]:
    """A frame's record of each garment (``names``, skin first): its colour confusion with
    skin, its standoff (mm, where the offsets were measured) and its :func:`label_evidence`,
    as :func:`labels_in_doubt` reads them."""
    evidence = label_evidence(confusion, standoff, confusion_full, offset_threshold)
    metrics = {}
    for c, name in enumerate(names[1:], start=1):
        metrics[f"colour_confusion_{name}"] = float(confusion[c])
        if standoff is not None:
            metrics[f"standoff_mm_{name}"] = float(1e3 * standoff[c])
        metrics[f"label_evidence_{name}"] = float(evidence[c])
    return metrics


def labels_in_doubt(metrics: dict[str, float], garments: list[str], min_evidence: float
                    ) -> dict[str, str]:
    """The garments of a segmented frame (its ``metrics``) whose ``label_evidence`` is below
    ``min_evidence``, each with why: neither its colour nor its offset from the body tells it
    from skin, so where it ends is the garment prior's guess (a cap sleeve labelled down to
    where the configuration's t-shirt ends)."""
    doubt = {}
    for name in garments:
        evidence = metrics.get(f"label_evidence_{name}")
        if evidence is None or evidence >= min_evidence:
            continue
        standoff = metrics.get(f"standoff_mm_{name}")
        offset = "the offsets were not measured (segment.w_geometry is 0)" if standoff is None \
            else f"it stands off the body by {standoff:.1f} mm only"
        confusion = metrics.get(f"colour_confusion_{name}", 0.0)
        doubt[name] = (f"label evidence {evidence:.2f} < {min_evidence:g}: its colour is "
                       f"confused with skin (confusion {confusion:.2f}; the same colour: 0.5) "
                       f"and {offset}, so its boundaries are where the garment prior puts them")
    return doubt


def _sample(gmms: ClassGMMs, c: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 3)`` draws from class c's mixture (precision Cholesky L: x = mu + L^-T z)."""
    comp = rng.choice(len(gmms.weights[c]), size=n, p=gmms.weights[c] / gmms.weights[c].sum())
    z = rng.standard_normal((n, gmms.means.shape[-1]))
    out = np.empty_like(z)
    for k in np.unique(comp):
        rows = comp == k
        out[rows] = gmms.means[c, k] + np.linalg.solve(gmms.precision_chol[c, k].T,
                                                       z[rows].T).T
    return out
