"""The segmented cloth template of paper 5.3: the body model's mesh cut with the first frame's
vertex labels into the skin and one piece per garment, and garments of another topology
(a skirt) from a template of their own.

Each face goes to the label most of its vertices carry; label islands smaller than
``multi_cloth.min_island_faces`` are merged into their surroundings, and a garment keeps one
connected piece. Vertices on a cut are duplicated, so every piece has its own open boundary; a
garment's boundary loops are named after its rings (segmentation/rings.py). A garment of type
``skirt`` is a template mesh of its own attached to the root joint (paper 6.1), built from the
first frame (:func:`skirt_template`)."""

from __future__ import annotations

from dataclasses import dataclass
import numpy as np
import scipy.sparse as sp
from ...body import BodyModel
from ...config import GarmentConfig, MultiClothConfig, SegmentConfig
from ...config.garments import SKIRT_RINGS
from ...errors import ClothCapError
from ...geometry.topology import surface_face_mask, unique_edges
from ...body.parts import PART_NAMES
from ...geometry.tube import (azimuth_sectors, column_azimuths, radial_envelope,
                              sheet_points, tube_mesh, zip_loops)
from ...segmentation.rings import boundary_loops, name_rings, vertex_adjacency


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
    the row of faces along a straight hem). What the opening removes, strips and tongues up to
    about 2 ``rings`` faces wide, takes the label most of its neighbouring faces of other classes
    carry. A hem is a smooth curve; a tongue of the segmentation (a loose sleeve's label run
    down the arm on the single mesh's bridge) becomes a ring that stage 1 cannot straighten
    (docs/decisions.md)."""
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
                min_island_faces: int, max_rounds: int = 10, opening_rings: int = 0,
                pieces: tuple[int, ...] = ()) -> np.ndarray:
    """``(F,)`` label of every face: the label most of its vertices carry (three different
    labels: the outermost, the largest), garments opened by ``opening_rings``
    (:func:`open_garments`). Islands smaller than ``min_island_faces`` take the
    label most of their neighbouring faces carry, and every garment keeps only its
    ``pieces[label - 1]`` largest connected pieces (default one; shoes: two); the skin may
    have several pieces (head, hands, feet)."""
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
            keep = 1 if label == 0 or label > len(pieces) else pieces[label - 1]
            largest = np.argsort(sizes)[::-1][:keep]
            for k in range(count):
                if k in largest or (label == 0 and sizes[k] >= min_island_faces):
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


#: garment types whose topology is not the body's, built from their rest-pose scan points: a
#: skirt (a template mesh on the root joint, paper 6.1) and a dress (a top cut from the body
#: joined to a skirt); the rings their skirts make are ``config.garments.SKIRT_RINGS``
TEMPLATE_TYPES = tuple(SKIRT_RINGS)


def hem_heights(points: np.ndarray, centre: np.ndarray, columns: int,
                low: float = 0.01, sectors: int = 16) -> np.ndarray:
    """``(C,)`` the height of a skirt's hem in each of ``columns`` azimuth sectors around
    ``centre`` (x, z), from its rest-pose points (M, 3): a plane ``y = c + a cos(phi) + b
    sin(phi)``, its tilt ``a, b`` fitted to the ``low`` quantile of height in each of
    ``sectors`` coarser sectors (those with 1 / ``low`` points or more), its level ``c`` the
    ``low`` quantile of the points' heights less the tilt. The points come into the
    rest pose by the root joint, so a fit whose pelvis is tilted by a few degrees tilts the
    hem: a level tube then starts its hem centimetres off the scan's at the front and back,
    beyond the boundary term's reach (the dress of tests/test_multi_cloth.py, seed 0: 11 mm
    from the true hem against 2.4 mm; docs/decisions.md). An untilted hem gives the level
    tube's height, ``low`` of all the points."""
    coarse = azimuth_sectors(points, centre, sectors)
    have = np.flatnonzero(np.bincount(coarse, minlength=sectors) >= np.ceil(1.0 / low))
    a = b = 0.0
    if len(have) >= 3:     # else too few sectors seen to tell a tilt: a level hem
        lows = np.array([np.quantile(points[coarse == c, 1], low) for c in have])
        phi = column_azimuths(sectors)[have]
        basis = np.stack([np.ones(len(have)), np.cos(phi), np.sin(phi)], 1)
        _, a, b = np.linalg.lstsq(basis, lows, rcond=None)[0]
    rel = points[:, [0, 2]] - centre
    angle = np.arctan2(rel[:, 1], rel[:, 0])
    level = np.quantile(points[:, 1] - a * np.cos(angle) - b * np.sin(angle), low)
    phi = column_azimuths(columns)
    return level + a * np.cos(phi) + b * np.sin(phi)


def skirt_template(points: np.ndarray, label: int, num_joints: int, name: str = "skirt",
                   columns: int = 64, row_step: float = 0.015, top: float | None = None
                   ) -> Part:
    """A skirt's template (paper 6.1): a tube around the vertical axis between the top (or
    ``top``) and the bottom of ``points`` (M, 3), the garment's scan points of the first frame
    brought into the rest pose by the root joint (their large connected pieces:
    :func:`~clothcap_torch.geometry.tube.sheet_points`), as wide in every direction as they
    reach and never narrower going down; rings ``waist`` and ``hem``; skinned to the root
    joint alone."""
    if len(points) < 50:
        raise MultiClothError(f"the {name} covers too little of the first frame for its "
                              "template", expected="at least 50 of its scan points",
                              got=str(len(points)), fix="check the segmentation")
    points = points[sheet_points(points)]
    high = np.quantile(points[:, 1], 0.99)
    top = high if top is None else top
    centre = np.median(points[:, [0, 2]], axis=0)
    bottom = hem_heights(points, centre, columns)
    rows = max(6, int(round((top - bottom.min()) / row_step)) + 1)
    heights = top + (bottom - top)[None] * np.linspace(0.0, 1.0, rows)[:, None]   # (R, C)
    envelope = radial_envelope(points, centre, heights, columns, band=row_step)
    envelope = np.where(np.isnan(envelope), np.nanmax(envelope), envelope)
    envelope = np.maximum.accumulate(envelope, axis=0)
    vertices, faces, waist, hem = tube_mesh(centre, heights, envelope)
    weights = np.zeros((len(vertices), num_joints))
    weights[:, 0] = 1.0
    return Part(name, label, -np.ones(len(vertices), dtype=np.int64), faces,
                {"waist": waist, "hem": hem}, [], weights, vertices, attach="root")


def dress_seam(rest: np.ndarray, part_labels: np.ndarray) -> float:
    """The height (m, rest pose) where a dress's top cut from the body meets its skirt: half way
    up the body model's ``hips`` part, above where the legs part and below the waist."""
    hips = rest[part_labels == PART_NAMES.index("hips"), 1]
    return float(0.5 * (hips.min() + hips.max()))


def dress_template(top: Part, seam_loop: np.ndarray, points: np.ndarray, seam: float,
                   num_joints: int) -> Part:
    """A dress's template: ``top``, its part cut from the body above the height ``seam``, joined
    along ``seam_loop`` (its boundary there) to a skirt tube from just below the
    seam to the bottom of ``points`` (the dress's rest-pose scan points, as
    :func:`skirt_template`'s). The top's vertices follow the body; the tube's, skinned to the
    root joint, hang from the hips (``source`` -1). Rings: the top's and ``hem``."""
    skirt = skirt_template(points[points[:, 1] < seam + 0.03], top.label, num_joints,
                           top.name, top=seam - 0.015)
    n = top.num_vertices
    centre = np.median(points[:, [0, 2]], axis=0)
    strip = zip_loops(top.rest[seam_loop], skirt.rest[skirt.rings["waist"]], centre)
    faces = np.concatenate([top.faces, np.concatenate([seam_loop, n + skirt.rings["waist"]])[
        strip], n + skirt.faces])
    hem = next(lp for lp in boundary_loops(faces) if n + skirt.rings["hem"][0] in lp)
    return Part(top.name, top.label, np.concatenate([top.source, skirt.source]), faces,
                {**top.rings, "hem": hem}, top.loops,
                np.concatenate([top.weights, skirt.weights]),
                np.concatenate([top.rest, skirt.rest]))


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
                         opening_rings=config.garment_opening_rings,
                         pieces=tuple(g.pieces for g in garments.garments))
    adjacency = vertex_adjacency(unique_edges(data.faces), data.num_vertices)
    parts = []
    for label, name in enumerate(names):
        kind = garments.garments[label - 1].type if label > 0 else "skin"
        if kind in TEMPLATE_TYPES and (not template_points or label not in template_points):
            raise MultiClothError(f"garment {name} needs its template's points",
                                  expected="its rest-pose scan points (template_points)")
        if kind == "skirt":
            parts.append(skirt_template(template_points[label], label, model.num_joints,
                                        name))
            continue
        piece, seam_loop = faces[labels == label], None
        if kind == "dress":   # the top above the seam here, the skirt below it after
            seam = dress_seam(rest, data.part_labels)
            piece, seam_loop = _above(piece, rest, seam, name)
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
            specs = entry.rings
            if seam_loop is not None:   # named by the skirt: the hem; never the seam
                loops = [lp for lp in loops if set(lp.tolist()) != set(seam_loop.tolist())]
                specs = tuple((r, parts) for r, parts in specs
                              if r not in SKIRT_RINGS[kind])
            found = name_rings(loops, specs, data.part_labels, adjacency,
                               segment.ring_band_hops, segment.ring_min_vertices,
                               segment.ring_min_share, data.v_template)
            rings, other = found.named, [lp for lp in found.unnamed if len(lp) >= 3]
        used = np.unique(piece)
        local = -np.ones(data.num_vertices, dtype=np.int64)
        local[used] = np.arange(len(used))
        part = Part(name, label, used, local[piece], {r: local[lp] for r, lp in rings.items()},
                    [local[lp] for lp in other], data.weights[used].astype(np.float64),
                    rest[used].astype(np.float64))
        if seam_loop is not None:
            part = dress_template(part, local[seam_loop], template_points[label], seam,
                                  model.num_joints)
        parts.append(part)
    return parts


def _above(piece: np.ndarray, rest: np.ndarray, seam: float, name: str
           ) -> tuple[np.ndarray, np.ndarray]:
    """A dress's faces (F, 3) with every vertex above the height ``seam`` in the rest body
    (V, 3), their largest connected piece, and the boundary loop along the seam (the one of
    most vertices next to the faces left out). Raises MultiClothError unless the cut goes
    round the hips in one loop."""
    high = (rest[piece, 1] >= seam).all(1)
    kept = piece[high]
    if len(kept) == 0:
        raise MultiClothError(f"the {name} has no faces above the hips", fix="check the "
                              "segmentation of the first frame")
    adj = face_adjacency(kept)
    _, comp = sp.csgraph.connected_components(adj, directed=False)
    kept = kept[comp == np.bincount(comp).argmax()]
    below = np.zeros(len(rest), bool)
    below[piece[~high].reshape(-1)] = True
    loops = boundary_loops(kept)
    share = [below[lp].mean() for lp in loops]
    seam_loop = loops[int(np.argmax(share))]
    centre = np.median(rest[seam_loop][:, [0, 2]], axis=0)
    rel = rest[seam_loop][:, [0, 2]] - centre
    turn = np.abs(np.diff(np.unwrap(np.arctan2(rel[:, 1], rel[:, 0]))).sum())
    if max(share, default=0.0) < 0.8 or turn < np.pi:
        raise MultiClothError(f"the {name}'s cut at the hips is not one loop round the body",
                              expected="the dress labelled all round the hips in the first "
                              "frame", got=f"{len(loops)} boundary loops, the best "
                              f"{max(share, default=0.0):.0%} along the seam",
                              fix="check the segmentation of the first frame")
    return kept, seam_loop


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
