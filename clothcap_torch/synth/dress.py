"""A synthetic dress: one garment of one colour, a top cut from the body (neckline, armholes
or short sleeves) down to a seam below the pelvis joint, joined there to a skirt tube that
hangs freely around the hips and legs to the hem, like :func:`.garments.make_skirt`'s.

The top follows the body (its vertices are skinned with the weights of the body points they
were cut from, blended onto the root joint over the 12 cm above the seam); the tube is posed
rigidly with the root joint and pushed out of the legs where they swing (paper 6.1). Rings:
``neck``, ``sleeve_l``, ``sleeve_r`` and ``hem``; the seam is inside the garment."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import scipy.sparse as sp
from pykdtree.kdtree import KDTree

from ..geometry.tube import zip_loops
from .cutting import boundary_loops
from .garments import (GARMENT_RINGS, Garment, GarmentParams, RestBody, boundary_functions,
                       cut_garment, garment_ease, random_folds, skirt_tube, vertex_normals)

#: how far above the seam the top's skinning weights blend onto the root joint (m)
SEAM_BLEND = 0.12


def sample_dress_params(rng: np.random.Generator) -> GarmentParams:
    """Random but plausible proportions and looseness of a dress (metres): a top cut from
    the body down to a seam (``hem["waist"]``, below the pelvis joint) where a skirt tube
    hangs to the hem (``hem["hem"]``, above the knees); sleeveless (armholes at the
    shoulder) or short sleeves, even odds."""
    u = rng.uniform
    sleeve = u(0.0, 0.03) if rng.random() < 0.5 else u(0.08, 0.14)
    sleeve_ease = u(0.01, 0.02)
    return GarmentParams("dress", {"neck": u(0.02, 0.05), "sleeve_l": sleeve,
                                   "sleeve_r": sleeve, "waist": u(-0.07, -0.03),
                                   "hem": u(-0.05, 0.08)},
                         {"neck": u(0.003, 0.006), "sleeve_l": sleeve_ease,
                          "sleeve_r": sleeve_ease, "waist": u(0.008, 0.015),
                          "hem": u(0.03, 0.07)},
                         {"neck": 0.04, "sleeve_l": 0.07, "sleeve_r": 0.07, "waist": 0.1,
                          "hem": 0.1}, base_ease=u(0.005, 0.01), thickness=0.0015,
                         fold_amplitude=u(0.002, 0.005), neck_tilt=u(0.25, 0.45))


def make_dress(name: str, body: RestBody, params: GarmentParams, rng: np.random.Generator,
               columns: int = 96, row_step: float = 0.01) -> Garment:
    """The dress of ``params`` (type ``dress``) on the rest body (see the module docstring)."""
    v = body.vertices
    seam = body.joint("pelvis")[1] + params.hem["waist"]
    functions = boundary_functions(body, replace(params, type="tshirt", wave=0.0))
    top_rings = ("neck", "waist", "sleeve_l", "sleeve_r")
    cut, rings = cut_garment(f"{name!r} (dress)", body, functions, top_rings)
    top_ease = garment_ease(body, params, functions, top_rings, rng)
    normal = cut.embedding @ body.normals
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    top = cut.embedding @ v + (cut.embedding @ top_ease)[:, None] * normal
    tube, tube_faces, tube_top, hem, centre, legs = skirt_tube(name, body, params, seam,
                                                               columns, row_step, below=1)
    n = len(top)
    waist = rings["waist"]
    strip = zip_loops(top[waist], tube[tube_top], centre)
    joined = np.concatenate([waist, n + tube_top])[strip]
    vertices = np.concatenate([top, tube])
    faces = np.concatenate([cut.faces, joined, tube_faces + n])
    # the body beneath: the top's vertices where they were cut, the nearest leg point under
    # the tube (for the fields on the body); the ease there is the distance out to the tube
    legs_ids = np.flatnonzero(legs)
    _, nearest = KDTree(v[legs_ids]).query(tube)
    under = sp.csr_matrix((np.ones(len(tube)), (np.arange(len(tube)), legs_ids[nearest])),
                          shape=(len(tube), len(v)))
    dist, _ = KDTree(tube).query(v)
    ease = np.where(v[:, 1] > seam, top_ease, np.maximum(dist, params.base_ease))
    root = np.zeros(body.weights.shape[1])
    root[0] = 1.0
    blend = np.clip((top[:, 1] - seam) / SEAM_BLEND, 0.0, 1.0)[:, None]
    weights = np.concatenate([blend * (cut.embedding @ body.weights) + (1.0 - blend) * root,
                              np.tile(root, (len(tube), 1))])
    knee_y = 0.5 * (body.joint("left_knee")[1] + body.joint("right_knee")[1])
    region = {"neck": functions["neck"], "sleeve_l": functions["sleeve_l"],
              "sleeve_r": functions["sleeve_r"], "hem": knee_y + params.hem["hem"] - v[:, 1]}
    # the hem as the faces go round it (the rim between the sheets follows it)
    hem = next(lp for lp in boundary_loops(faces) if n + hem[0] in lp)
    dress_rings = {"neck": rings["neck"], "sleeve_l": rings["sleeve_l"],
                   "sleeve_r": rings["sleeve_r"], "hem": hem}
    folds = random_folds(rng, 4, (0.06, 0.2), params.fold_amplitude)
    return Garment(name=name, params=params, embedding=sp.vstack([cut.embedding, under]).tocsr(),
                   faces=faces, rings={r: dress_rings[r] for r in GARMENT_RINGS["dress"]},
                   functions=region, ease=ease, folds=folds, template=vertices,
                   template_normals=vertex_normals(vertices, faces), weights=weights)
