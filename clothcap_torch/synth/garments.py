"""Synthetic garments: layered cloth surfaces cut from the body at smooth boundaries.

A garment is the part of the (once subdivided) rest body surface where every one of its
boundary functions is negative: the neckline is a tilted plane, the waist hem a wavy height,
each sleeve (leg) hem a distance along the arm (leg) axis blended with the skinning weights. The
surface is cut at the zero crossings inside the triangles, so the boundaries do not follow body
edges, and each cut vertex knows which function made it: that names the garment's rings.

The cloth sits at an offset along the rest normal: a base ease that grows towards the hems (so
sleeves and hems stand away from the body with a visible gap), a smooth random variation, and
time-varying folds whose amplitude follows how much the body moves. An outer garment is kept
outside an inner one where they overlap. Each garment has an outer sheet, an inner sheet one
cloth thickness below it and a rim joining them along the boundaries. The garment is posed with
the skinning weights of the body points it was cut from.

Every garment vertex is a fixed linear combination of body vertices (``embedding``, a sparse
(Vg, V) matrix), so its correspondence across frames is exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp

from ..config.garments import TYPE_PIECES
from ..errors import ConfigError
from .cutting import boundary_loops, cut_surface, largest_component


# ----- body geometry in the rest pose -------------------------------------------------------
@dataclass
class RestBody:
    """The subject's rest body, subdivided once for cloth resolution (~1 cm edges).

    Attributes (S subdivided vertices):
        vertices (S, 3), normals (S, 3), weights (S, K): interpolated from the body;
        faces (Fs, 3); subdivision (S, V) sparse map from body vertices;
        joints (K, 3); joint_names.
    """

    vertices: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    faces: np.ndarray
    subdivision: sp.csr_matrix
    joints: np.ndarray
    joint_names: tuple[str, ...]

    def joint(self, name: str) -> np.ndarray:
        return self.joints[self.joint_names.index(name)]

    def weight(self, *names: str) -> np.ndarray:
        return self.weights[:, [self.joint_names.index(n) for n in names]].sum(1)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) of a triangle mesh."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], fn)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def subdivide(num_vertices: int, faces: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
    """One midpoint subdivision: faces (4F, 3) and the sparse map (V + E, V) to the new
    vertices (original vertices first, then one per edge)."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    unique, inverse = np.unique(edges, axis=0, return_inverse=True)
    inverse = inverse.reshape(3, -1).T + num_vertices  # (F, 3): midpoint of edges 01, 12, 20
    a, b, c = faces.T
    ab, bc, ca = inverse.T
    new_faces = np.concatenate([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
                                np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)])
    E = len(unique)
    rows = np.concatenate([np.arange(num_vertices), np.repeat(num_vertices + np.arange(E), 2)])
    cols = np.concatenate([np.arange(num_vertices), unique.reshape(-1)])
    vals = np.concatenate([np.ones(num_vertices), np.full(2 * E, 0.5)])
    return new_faces, sp.csr_matrix((vals, (rows, cols)), shape=(num_vertices + E, num_vertices))


def rest_body(vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray, joints: np.ndarray,
              joint_names: tuple[str, ...], keep_faces: np.ndarray | None = None) -> RestBody:
    """Subdivide the rest body (optionally only its ``keep_faces``) once."""
    faces = faces if keep_faces is None else faces[keep_faces]
    sub_faces, S = subdivide(len(vertices), faces)
    verts = S @ vertices
    return RestBody(vertices=verts, normals=vertex_normals(verts, sub_faces),
                    weights=np.asarray(S @ weights), faces=sub_faces, subdivision=S,
                    joints=joints, joint_names=joint_names)


# ----- garment types ------------------------------------------------------------------------
#: ring names of each garment type, in a fixed order
GARMENT_RINGS = {
    "tshirt": ("neck", "waist", "sleeve_l", "sleeve_r"),
    "jersey": ("neck", "waist", "sleeve_l", "sleeve_r"),
    "longsleeve": ("neck", "waist", "sleeve_l", "sleeve_r"),
    "longpants": ("waist", "ankle_l", "ankle_r"),
    "shorts": ("waist", "thigh_l", "thigh_r"),
    "shortpants": ("waist", "thigh_l", "thigh_r"),
    "skirt": ("waist", "hem"),
    "dress": ("neck", "sleeve_l", "sleeve_r", "hem"),
    "shoes": ("ankle_l", "ankle_r"),
    "hair": ("hairline",),
    "outer": ("opening", "sleeve_l", "sleeve_r"),
}
GARMENT_TYPES = tuple(GARMENT_RINGS)
#: garment types whose sleeve (leg) hems are a fraction of the arm (leg), not metres
_FRACTION_HEMS = ("longsleeve", "outer", "longpants", "shorts", "shortpants", "shoes")


@dataclass(frozen=True)
class GarmentParams:
    """Sampled shape of one garment (metres)."""

    type: str
    hem: dict[str, float]         # boundary parameter per ring (height / length)
    hem_ease: dict[str, float]    # cloth-to-body distance at each ring
    hem_scale: dict[str, float]   # how far from the ring the extra ease reaches
    base_ease: float
    thickness: float
    fold_amplitude: float
    neck_tilt: float = 0.35
    wave: float = 0.01
    width: float = 0.0            # hair: half the width it falls over the back with; outer:
    #                               half the width of the open front at the hem
    sole: float = 0.0             # shoes: the sole, extra ease under the foot (metres)


def sample_garment_params(garment_type: str, rng: np.random.Generator) -> GarmentParams:
    """Random but plausible proportions and looseness for ``garment_type``."""
    u = rng.uniform
    if garment_type in ("tshirt", "jersey", "longsleeve"):
        loose = garment_type == "jersey"
        sleeve = u(0.05, 0.09) if loose else u(0.10, 0.17)
        if garment_type == "longsleeve":     # a fraction of shoulder to wrist: at the wrist
            sleeve = u(0.93, 0.98)
        hem = {"neck": u(0.02, 0.04), "waist": u(-0.03, 0.05) - (0.05 if loose else 0.0),
               "sleeve_l": sleeve, "sleeve_r": sleeve}
        waist_ease = u(0.025, 0.045) if loose else u(0.015, 0.03)
        sleeve_ease = u(0.02, 0.035) if loose else u(0.012, 0.025)
        if garment_type == "longsleeve":     # closer at the cuff
            sleeve_ease = u(0.006, 0.012)
        hem_ease = {"neck": u(0.003, 0.006), "waist": waist_ease, "sleeve_l": sleeve_ease,
                    "sleeve_r": sleeve_ease}
        hem_scale = {"neck": 0.04, "waist": 0.15, "sleeve_l": 0.07, "sleeve_r": 0.07}
        return GarmentParams(garment_type, hem, hem_ease, hem_scale,
                             base_ease=u(0.008, 0.014) if loose else u(0.004, 0.008),
                             thickness=0.001 if loose else 0.0015,
                             fold_amplitude=u(0.003, 0.007) if loose else u(0.002, 0.005),
                             neck_tilt=u(0.5, 0.8) if loose else u(0.25, 0.45))
    if garment_type in ("longpants", "shorts", "shortpants"):
        long = garment_type == "longpants"
        length = u(0.93, 0.97) if long else (u(0.35, 0.45) if garment_type == "shorts"
                                                 else u(0.25, 0.33))
        side = "ankle" if long else "thigh"
        hem = {"waist": u(0.03, 0.08), f"{side}_l": length, f"{side}_r": length}
        leg_ease = u(0.015, 0.03) if garment_type != "shortpants" else u(0.025, 0.04)
        hem_ease = {"waist": u(0.002, 0.004), f"{side}_l": leg_ease, f"{side}_r": leg_ease}
        hem_scale = {"waist": 0.04, f"{side}_l": 0.25 if long else 0.1,
                     f"{side}_r": 0.25 if long else 0.1}
        return GarmentParams(garment_type, hem, hem_ease, hem_scale,
                             base_ease=u(0.004, 0.008) if garment_type != "shortpants"
                             else u(0.008, 0.014),
                             thickness=0.002 if long else 0.0015,
                             fold_amplitude=u(0.002, 0.005))
    if garment_type == "shoes":
        # hem: the shoe's opening as a fraction of hip to ankle (a few cm above the ankle)
        height = u(0.91, 0.95)
        opening = u(0.006, 0.012)
        return GarmentParams(garment_type, {"ankle_l": height, "ankle_r": height},
                             {"ankle_l": opening, "ankle_r": opening},
                             {"ankle_l": 0.05, "ankle_r": 0.05}, base_ease=u(0.006, 0.012),
                             thickness=0.003, fold_amplitude=u(0.0003, 0.0008),
                             sole=u(0.012, 0.025))
    if garment_type == "outer":
        # a jacket open at the front: "opening" is one boundary from the collar down the front
        # and round the hem (hem: metres below the pelvis joint); sleeves to the wrists
        sleeve = u(0.94, 0.99)
        return GarmentParams(garment_type, {"opening": u(0.05, 0.12), "sleeve_l": sleeve,
                                            "sleeve_r": sleeve},
                             {"opening": u(0.02, 0.035), "sleeve_l": u(0.015, 0.025),
                              "sleeve_r": u(0.015, 0.025)},
                             {"opening": 0.15, "sleeve_l": 0.1, "sleeve_r": 0.1},
                             base_ease=u(0.012, 0.02), thickness=0.003,
                             fold_amplitude=u(0.003, 0.006), neck_tilt=u(0.2, 0.4),
                             width=u(0.04, 0.08))
    if garment_type == "hair":
        # hem: how far below the neck joint long hair falls down the back (to the shoulder
        # blades); ease: its volume over the scalp, growing towards the ends
        return GarmentParams(garment_type, {"hairline": u(0.12, 0.2)}, {"hairline": u(0.02, 0.03)},
                             {"hairline": 0.06}, base_ease=u(0.008, 0.014), thickness=0.004,
                             fold_amplitude=u(0.002, 0.004), width=u(0.09, 0.12))
    if garment_type == "skirt":
        # hem: metres above the knees; hem_ease: distance from the body at the waist and the
        # extra flare (m) the hem stands away beyond the legs' envelope
        return GarmentParams(garment_type, {"waist": u(0.0, 0.05), "hem": u(0.0, 0.12)},
                             {"waist": u(0.004, 0.008), "hem": u(0.03, 0.07)},
                             {"waist": 0.04, "hem": 0.1}, base_ease=u(0.004, 0.008),
                             thickness=0.0015, fold_amplitude=u(0.002, 0.005))
    if garment_type == "dress":
        from .dress import sample_dress_params   # made of this module's parts
        return sample_dress_params(rng)
    raise ConfigError("garment type", expected=f"one of {list(GARMENT_TYPES)}",
                      got=repr(garment_type), fix="use a type the generator knows")


def _hems(rings: tuple[str, ...], low: float, high: float):
    """A cut that moves the hems ``rings`` to one length drawn in [low, high)."""
    def change(p: GarmentParams, rng: np.random.Generator) -> GarmentParams:
        return replace(p, hem={**p.hem, **dict.fromkeys(rings, rng.uniform(low, high))})
    return change


def _leggings(p: GarmentParams, rng: np.random.Generator) -> GarmentParams:
    ease = rng.uniform(0.001, 0.003)
    return replace(p, hem_ease={**p.hem_ease, "ankle_l": ease, "ankle_r": ease},
                   base_ease=rng.uniform(0.0005, 0.0015), thickness=0.001,
                   fold_amplitude=rng.uniform(0.0005, 0.001))


#: Cuts other than the garment configurations assume (``synth.cuts``), for segmentation's hard
#: cases: name -> (the garment types it applies to, what it changes). Sleeve lengths are metres
#: along the arm from the shoulder joint (the default t-shirt's: 0.10-0.17, past the deltoid;
#: the upper arm is about 0.28); leg lengths a fraction of hip to ankle (the knee at ~0.5; the
#: default shorts: 0.35-0.45); the crop top's hem 0.15-0.21 m above the pelvis joint (the
#: default: -0.03-0.05), above the navel; leggings: 1-3 mm of ease (long pants: 15-30 mm); a
#: long skirt's hem 0.2-0.3 m below the knees, mid-calf (the default: 0-0.12 m above them).
_SLEEVES, _THIGHS = ("sleeve_l", "sleeve_r"), ("thigh_l", "thigh_r")
CUTS = {
    "cap_sleeves": (("tshirt", "jersey"), _hems(_SLEEVES, 0.03, 0.06)),
    "three_quarter_sleeves": (("tshirt", "jersey"), _hems(_SLEEVES, 0.38, 0.45)),
    "crop_top": (("tshirt", "jersey", "longsleeve"), _hems(("waist",), 0.15, 0.21)),
    "long_shorts": (("shorts", "shortpants"), _hems(_THIGHS, 0.56, 0.64)),
    "long_skirt": (("skirt",), _hems(("hem",), -0.3, -0.2)),
    "leggings": (("longpants",), _leggings),
}


def apply_cuts(params: GarmentParams, cuts: tuple[str, ...], rng: np.random.Generator
               ) -> GarmentParams:
    """``params`` changed by every cut of ``cuts`` that applies to its type (see :data:`CUTS`);
    draws from ``rng`` only for a cut that applies."""
    for cut in cuts:
        types, change = CUTS[cut]
        if params.type in types:
            params = change(params, rng)
    return params


def _axis_coordinate(points: np.ndarray, chain: list[np.ndarray]) -> np.ndarray:
    """Arc length (m) along a joint polyline of the projection of each point (clamped to the
    polyline's segments, extrapolated past its ends)."""
    best_d = np.full(len(points), np.inf)
    best_s = np.zeros(len(points))
    offset = 0.0
    for k in range(len(chain) - 1):
        a, b = chain[k], chain[k + 1]
        seg = b - a
        length = float(np.linalg.norm(seg))
        t = (points - a) @ seg / length ** 2
        if k > 0:
            t = np.maximum(t, 0.0)
        if k < len(chain) - 2:
            t = np.minimum(t, 1.0)
        d = np.linalg.norm(points - (a + t[:, None] * seg), axis=1)
        better = d < best_d
        best_d[better] = d[better]
        best_s[better] = offset + t[better] * length
        offset += length
    return best_s


def _limb(body: RestBody, word: str, arm: bool) -> tuple[list[str], np.ndarray]:
    """The joint chain of the ``word`` ("left" / "right") arm (leg) from the shoulder (hip) to
    the wrist (ankle), and each subdivided vertex's skinning weight on the limb's joints."""
    names = ["shoulder", "elbow", "wrist", "hand"] if arm else ["hip", "knee", "ankle", "foot"]
    joints = [f"{word}_{n}" for n in names]
    return joints[:3], body.weight(*joints)


def _hair_region(body: RestBody, params: GarmentParams) -> np.ndarray:
    """Long hair: the scalp behind a hairline plane over the forehead and in front of the ears,
    the back of the neck and a strip of the upper back ``params.width`` to either side of the
    spine (widening above the neck joint, so the head's sides are never cut), down to ``params.hem["hairline"]`` below the neck joint; never on the arms.
    Negative inside (metres)."""
    v = body.vertices
    normal = np.array([0.0, -0.55, 1.0]) / np.linalg.norm([0.0, -0.55, 1.0])
    hairline = body.joint("head") + np.array([0.0, 0.07, 0.08])
    arms = sum(_limb(body, side, arm=True)[1] for side in ("left", "right"))
    return np.max(np.stack([(v - hairline) @ normal,
                            body.joint("neck")[1] - params.hem["hairline"] - v[:, 1],
                            np.abs(v[:, 0] - body.joint("neck")[0]) - params.width
                            - 2.0 * np.maximum(0.0, v[:, 1] - body.joint("neck")[1]),
                            arms - 0.3]), axis=0)


def _open_front(body: RestBody, params: GarmentParams, wave: np.ndarray) -> np.ndarray:
    """An open jacket's one boundary: below a collar just under the neck joint, above a hem
    ``params.hem["opening"]`` below the pelvis joint, and outside a strip down the front
    ``params.width`` to either side of the middle at the hem, widening upwards (lapels).
    Negative inside (metres)."""
    v = body.vertices
    normal = np.array([0.0, 1.0, params.neck_tilt]) / np.hypot(1.0, params.neck_tilt)
    collar = (v - (body.joint("neck") + np.array([0.0, -0.01, 0.02]))) @ normal
    pelvis = body.joint("pelvis")
    hem = (pelvis[1] - params.hem["opening"] + wave) - v[:, 1]
    half = params.width + 0.15 * np.maximum(0.0, v[:, 1] - pelvis[1])
    front = np.where(v[:, 2] > body.joint("spine3")[2], half - np.abs(v[:, 0] - pelvis[0]),
                     -0.3)
    return np.max(np.stack([collar, hem, front]), axis=0)


def boundary_functions(body: RestBody, params: GarmentParams) -> dict[str, np.ndarray]:
    """Per subdivided vertex, one function per ring of the garment, negative inside (metres,
    roughly the distance to the boundary)."""
    v = body.vertices
    azimuth = np.arctan2(v[:, 0], v[:, 2])
    wave = params.wave * np.sin(2 * azimuth + 1.3)
    pelvis_y = body.joint("pelvis")[1]
    out: dict[str, np.ndarray] = {}
    far = -0.3
    for ring in GARMENT_RINGS[params.type]:
        if ring == "hairline":
            out[ring] = _hair_region(body, params)
        elif ring == "opening":
            out[ring] = _open_front(body, params, wave)
        elif ring == "neck":
            normal = np.array([0.0, 1.0, params.neck_tilt])
            normal /= np.linalg.norm(normal)
            point = body.joint("neck") + np.array([0.0, -params.hem["neck"], 0.02])
            out[ring] = (v - point) @ normal
        elif ring == "waist" and params.type in ("tshirt", "jersey", "longsleeve"):
            out[ring] = (pelvis_y + params.hem["waist"] + wave) - v[:, 1]
        elif ring == "waist":
            out[ring] = v[:, 1] - (pelvis_y + params.hem["waist"] + wave)
        else:
            part, side = ring.rsplit("_", 1)
            word, other = ("left", "right") if side == "l" else ("right", "left")
            joints, limb = _limb(body, word, arm=part == "sleeve")
            chain = [body.joint(n) for n in joints]
            length = params.hem[ring]
            if params.type in _FRACTION_HEMS:
                limb_length = sum(np.linalg.norm(chain[k + 1] - chain[k]) for k in range(2))
                length = params.hem[ring] * limb_length  # a fraction of the arm (leg)
            s = _axis_coordinate(v, chain)
            if params.type == "shoes":   # below the opening on this foot's leg
                own = limb > _limb(body, other, arm=False)[1]
                out[ring] = np.where(own, limb * (length - s) + (1.0 - limb) * 0.3, far)
            else:
                out[ring] = limb * (s - length) + (1.0 - limb) * far
    if params.type == "shoes":   # nowhere but the legs
        out["_legs"] = 0.5 - np.maximum(_limb(body, "left", arm=False)[1],
                                        _limb(body, "right", arm=False)[1])
    if params.type in ("longpants", "shorts", "shortpants"):
        arms = body.weight("left_shoulder", "left_elbow", "left_wrist", "left_hand",
                           "right_shoulder", "right_elbow", "right_wrist", "right_hand")
        out["_no_arms"] = arms - 0.5
    return out


# ----- the garment ------------------------------------------------------------------------
@dataclass
class Garment:
    """One synthetic garment on one subject (rest pose; posed per frame by the generator)."""

    name: str
    params: GarmentParams
    embedding: sp.csr_matrix            # (Vg, S) outer-sheet vertices from subdivided body
    faces: np.ndarray                   # (Fg, 3) outer sheet
    rings: dict[str, np.ndarray]        # ring name -> ordered outer-sheet vertex ids
    functions: dict[str, np.ndarray]    # ring functions on the subdivided body (S,)
    ease: np.ndarray                    # (S,) cloth-to-body distance before folds, metres
    folds: list[dict[str, float | np.ndarray]] = field(default_factory=list)
    template: np.ndarray | None = None  # (Vg, 3) rest outer sheet of a garment not cut from
                                        # the body (a skirt: its embedding is then the nearest
                                        # body point, for fields on the body)
    template_normals: np.ndarray | None = None
    attach: str = "body"                # "root": posed rigidly with the pelvis (paper 6.1)
    weights: np.ndarray | None = None   # (Vg, K) skinning weights of a template garment that
                                        # follows the body in part (a dress); None: from
                                        # ``attach``

    @property
    def num_vertices(self) -> int:
        return int(self.embedding.shape[0])

    def region(self) -> np.ndarray:
        """(S,) max of the ring functions: < 0 where the garment covers the body."""
        return np.max(np.stack(list(self.functions.values())), axis=0)

    def surface_faces(self) -> tuple[np.ndarray, np.ndarray]:
        """Faces over the 2 Vg vertices [outer sheet, inner sheet]: outer, inner (reversed),
        rim; and the sheet of each face (0 outer, 1 inner, 2 rim)."""
        n = self.num_vertices
        rim = []
        for loop in self.rings.values():
            a, b = loop, np.roll(loop, -1)
            rim.append(np.stack([b, a, a + n], 1))
            rim.append(np.stack([b, a + n, b + n], 1))
        rim_faces = np.concatenate(rim) if rim else np.zeros((0, 3), np.int64)
        faces = np.concatenate([self.faces, self.faces[:, ::-1] + n, rim_faces])
        sheet = np.concatenate([np.zeros(len(self.faces)), np.ones(len(self.faces)),
                                np.full(len(rim_faces), 2)]).astype(np.int8)
        return faces, sheet


def random_folds(rng: np.random.Generator, count: int, wavelength: tuple[float, float],
                 amplitude: float) -> list[dict[str, float | np.ndarray]]:
    """``count`` travelling sine folds: a random direction, wavelength in ``wavelength`` (m),
    frequency (Hz), phase and an amplitude up to ``amplitude`` (m)."""
    folds = []
    for _ in range(count):
        direction = rng.normal(size=3)
        folds.append({"direction": direction / np.linalg.norm(direction),
                      "wavelength": rng.uniform(*wavelength), "frequency": rng.uniform(0.3, 1.0),
                      "phase": rng.uniform(0, 2 * math.pi),
                      "amplitude": rng.uniform(0.4, 1.0) * amplitude})
    return folds


def cut_garment(name: str, body: RestBody, functions: dict[str, np.ndarray],
                expected: tuple[str, ...], pieces: int = 1):
    """The body surface where every function of ``functions`` is negative, kept in its
    ``pieces`` largest pieces, and its boundary loops named after the function that cut most
    of each (ordered as ``expected``): (CutMesh, ring name -> loop). Raises ConfigError unless
    exactly the rings ``expected`` came out."""
    names = list(functions)
    cut = largest_component(cut_surface(body.faces, np.stack([functions[n] for n in names])),
                            pieces)
    rings: dict[str, np.ndarray] = {}
    for loop in boundary_loops(cut.faces):
        votes = cut.active[loop]
        votes = votes[votes >= 0]
        if len(loop) < 8 or len(votes) == 0:
            continue
        ring = names[int(np.bincount(votes).argmax())]
        if ring in rings:
            ring = f"{ring}_{len(rings)}"
        rings[ring] = loop
    missing = [r for r in expected if r not in rings]
    if missing or len(rings) != len(expected):
        raise ConfigError(f"garment {name} came out with rings {sorted(rings)}",
                          expected=str(list(expected)),
                          fix="the body shape or garment parameters cut the cloth apart; "
                              "try another seed")
    return cut, {r: rings[r] for r in expected}


def make_garment(name: str, body: RestBody, params: GarmentParams,
                 rng: np.random.Generator) -> Garment:
    functions = boundary_functions(body, params)
    expected = GARMENT_RINGS[params.type]
    cut, rings = cut_garment(f"{name!r} ({params.type})", body, functions, expected,
                             TYPE_PIECES.get(params.type, 1))
    ease = garment_ease(body, params, functions, expected, rng)   # before the folds' draws
    folds = random_folds(rng, 4, (0.06, 0.15), params.fold_amplitude)
    return Garment(name=name, params=params, embedding=cut.embedding, faces=cut.faces,
                   rings=rings, functions=functions, ease=ease, folds=folds)


def garment_ease(body: RestBody, params: GarmentParams, functions: dict[str, np.ndarray],
                 rings: tuple[str, ...], rng: np.random.Generator) -> np.ndarray:
    """(S,) cloth-to-body distance before folds (m): the base ease plus the extra towards each
    of ``rings`` (``hem_ease``, fading over ``hem_scale`` inside), a smooth random variation,
    the sole under the feet, and never less than the cloth's thickness + 1.5 mm."""
    ease = np.full(len(body.vertices), params.base_ease)
    for ring in rings:
        extra = params.hem_ease[ring] - params.base_ease
        ease += extra * np.exp(np.minimum(functions[ring], 0.0) / params.hem_scale[ring])
    centres = body.vertices[rng.choice(len(body.vertices), size=6, replace=False)]
    for c in centres:
        d2 = ((body.vertices - c) ** 2).sum(1)
        ease += rng.uniform(-0.002, 0.003) * np.exp(-d2 / (2 * 0.08 ** 2))
    ease += params.sole * np.clip(-body.normals[:, 1], 0.0, 1.0) ** 2   # under the feet
    return np.maximum(ease, params.thickness + 0.0015)


def garment_offsets(garments: list[Garment], body: RestBody, time: float,
                    activity: float) -> list[np.ndarray]:
    """Per garment, the (S,) offset field at ``time`` (s): ease plus folds, each outer garment
    kept at least a cloth thickness + 3 mm outside the inner ones where they overlap
    (garments are listed inner to outer)."""
    offsets = []
    for g in garments:
        off = g.ease.copy()
        for fold in g.folds:
            coord = body.vertices @ fold["direction"]
            off += fold["amplitude"] * (0.6 + 0.4 * activity) * np.sin(
                2 * math.pi * (coord / fold["wavelength"] + fold["frequency"] * time)
                + fold["phase"])
        off = np.maximum(off, g.params.thickness + 0.0015)
        inside = g.region() < 0.03
        for inner, inner_off in zip(garments, offsets):
            overlap = inside & (inner.region() < 0.03)
            off[overlap] = np.maximum(off[overlap], inner_off[overlap]
                                      + inner.params.thickness + 0.003)
        offsets.append(off)
    return offsets


def garment_rest_vertices(garment: Garment, body: RestBody, offset: np.ndarray) -> np.ndarray:
    """(2 Vg, 3) rest positions of the outer then inner sheet for one offset field (a template
    garment moves by the offset's departure from its ease: the folds)."""
    if garment.template is not None:
        off = garment.embedding @ (offset - garment.ease)
        outer = garment.template + off[:, None] * garment.template_normals
        inner = outer - garment.params.thickness * garment.template_normals
        return np.concatenate([outer, inner])
    base = garment.embedding @ body.vertices
    normal = garment.embedding @ body.normals
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    off = garment.embedding @ offset
    outer = base + off[:, None] * normal
    inner = base + (off - garment.params.thickness)[:, None] * normal
    return np.concatenate([outer, inner])


def skirt_tube(name: str, body: RestBody, params: GarmentParams, top: float,
               columns: int = 96, row_step: float = 0.01, below: int = 0
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A tube from the height ``top`` (or ``below`` rows under it, centred at ``top``) to the
    hem (``hem["hem"]`` above the knees) around the
    envelope of the hips and legs, never narrower going down, easing out towards the hem by
    ``hem_ease["hem"]`` beyond ``hem_ease["waist"]``: a skirt, or a dress's skirt. Returns its
    vertices, faces, top and bottom rows, the axis centre (x, z) and the body's (S,) mask of
    vertices that are not arms."""
    from ..geometry.tube import radial_envelope, tube_mesh

    v = body.vertices
    legs = body.weight("left_shoulder", "left_elbow", "left_wrist", "left_hand",
                       "right_shoulder", "right_elbow", "right_wrist", "right_hand") < 0.2
    knee_y = 0.5 * (body.joint("left_knee")[1] + body.joint("right_knee")[1])
    bottom = knee_y + params.hem["hem"]
    rows = max(8, int(round((top - bottom) / row_step)) + 1 - below)
    heights = np.linspace(top - below * row_step, bottom, rows)
    centre = np.median(v[legs & (np.abs(v[:, 1] - top) < 0.02)][:, [0, 2]], axis=0)
    envelope = radial_envelope(v[legs], centre, heights, columns, band=0.015)
    if np.isnan(envelope).any():
        raise ConfigError(f"{params.type} '{name}': the body has no hips or legs between its "
                          "top and hem", fix="try another seed")
    kernel = np.ones(5) / 5   # smooth around the circle, then never narrower going down
    envelope = np.stack([np.convolve(np.concatenate([r[-2:], r, r[:2]]), kernel, "valid")
                         for r in envelope])
    envelope = np.maximum.accumulate(envelope, axis=0)
    t = np.linspace(0.0, 1.0, rows)[:, None]
    radii = envelope + params.hem_ease["waist"] + params.hem_ease["hem"] * t ** 1.5
    vertices, faces, first, hem = tube_mesh(centre, heights, radii)
    return vertices, faces, first, hem, centre, legs


def make_skirt(name: str, body: RestBody, params: GarmentParams, rng: np.random.Generator
               ) -> Garment:
    """A skirt: a tube from the waist (``hem["waist"]`` above the pelvis) to the hem
    (``hem["hem"]`` above the knees) around the envelope of the hips and legs, easing out
    towards the hem, posed rigidly with the root joint (paper 6.1)."""
    v = body.vertices
    top = body.joint("pelvis")[1] + params.hem["waist"]
    knee_y = 0.5 * (body.joint("left_knee")[1] + body.joint("right_knee")[1])
    bottom = knee_y + params.hem["hem"]
    vertices, faces, waist, hem, _, legs = skirt_tube(name, body, params, top)
    # fields on the body: where the skirt covers it, and how far it stands off there
    functions = {"waist": v[:, 1] - top, "hem": bottom - v[:, 1],
                 "_no_arms": np.where(legs, -1.0, 1.0) * 0.5}
    from pykdtree.kdtree import KDTree

    legs_ids = np.flatnonzero(legs)
    _, nearest = KDTree(v[legs_ids]).query(vertices)
    embedding = sp.csr_matrix((np.ones(len(vertices)), (np.arange(len(vertices)),
                                                         legs_ids[nearest])),
                              shape=(len(vertices), len(v)))
    dist, _ = KDTree(vertices).query(v)
    ease = np.maximum(dist, params.base_ease)
    normals = vertex_normals(vertices, faces)
    folds = random_folds(rng, 3, (0.08, 0.2), params.fold_amplitude)
    return Garment(name=name, params=params, embedding=embedding, faces=faces,
                   rings={"waist": waist, "hem": hem}, functions=functions, ease=ease,
                   folds=folds, template=vertices, template_normals=normals, attach="root")
