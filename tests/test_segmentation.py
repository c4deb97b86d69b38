"""Garment segmentation (paper 5.2): MRF solver against the exhaustive reference, appearance
models against scikit-learn and colorsys, boundary rings on meshes with known loops, garment
configurations, and the stage end to end against synthetic ground truth."""

from __future__ import annotations

import colorsys
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from sklearn.mixture import GaussianMixture

from clothcap_torch.body.parts import PART_INDEX
from clothcap_torch.cli import main
from clothcap_torch.config import garment_config_names, load_config, load_garment_config
from clothcap_torch.errors import ClothCapError, ConfigError
from clothcap_torch.eval.segmentation import curve_distance_mm, evaluate_segmentation
from clothcap_torch.io.schema import check_arrays, validate
from clothcap_torch.io.sequence import load_sequence
from clothcap_torch.segmentation.appearance import (ClassGMMs, SegmentationError,
                                                    colour_features, kmeans_voting, rgb_to_hsv)
from clothcap_torch.segmentation.geometry import BodyParameters
from clothcap_torch.segmentation.mrf import (alpha_expansion, energy, expansion_move,
                                             solve_exhaustive)
from clothcap_torch.segmentation.region_growing import grow_labels, point_spacing
from clothcap_torch.segmentation.rings import boundary_loops, name_rings, vertex_adjacency
from clothcap_torch.stages.segment import driver as segment_stage
from clothcap_torch.io.layout import STAGES
from clothcap_torch.stages.segment.driver import segment_sequence
from clothcap_torch.io.layout import stage_manifest

ARTIFACTS = STAGES["segment"].artifacts


# ----- MRF ---------------------------------------------------------------------------------------
def _random_mrf(rng, n, labels):
    edges = np.array([(i, j) for i in range(n) for j in range(i + 1, n)
                      if rng.random() < 0.4]).reshape(-1, 2)
    return rng.uniform(0, 3, (n, labels)), edges, rng.uniform(0, 2, len(edges))


def test_alpha_expansion_is_exact_for_two_labels_and_within_factor_two_otherwise():
    rng = np.random.default_rng(0)
    equal = 0
    for trial in range(120):
        labels = 2 if trial < 40 else 3
        unary, edges, weights = _random_mrf(rng, 8, labels)
        found, value, _ = alpha_expansion(unary, edges, weights)
        _, best = solve_exhaustive(unary, edges, weights)
        assert value == pytest.approx(energy(found, unary, edges, weights))
        assert best - 1e-9 <= value <= 2 * best + 1e-9
        if labels == 2:
            assert value == pytest.approx(best, abs=1e-9)
        equal += abs(value - best) < 1e-9
    assert equal >= 110  # in practice the expansion local minimum is nearly always global


def test_an_expansion_move_is_the_best_move_of_its_kind():
    rng = np.random.default_rng(1)
    unary, edges, weights = _random_mrf(rng, 7, 3)
    current = rng.integers(0, 3, 7)
    moved = expansion_move(current, 1, unary, edges, weights)
    # exhaustive over every subset of nodes switching to label 1
    best = np.inf
    for mask in range(1 << 7):
        take = np.array([(mask >> i) & 1 for i in range(7)], bool)
        best = min(best, energy(np.where(take, 1, current), unary, edges, weights))
    assert energy(moved, unary, edges, weights) == pytest.approx(best)


def test_mrf_rejects_bad_input():
    with pytest.raises(ClothCapError, match="finite"):
        alpha_expansion(np.full((3, 2), np.nan), np.zeros((0, 2), int), np.zeros(0))
    with pytest.raises(ClothCapError, match="non-negative"):
        alpha_expansion(np.zeros((3, 2)), np.array([[0, 1]]), np.array([-1.0]))


# ----- appearance --------------------------------------------------------------------------------
def _labels_by_part(model, garments, parts_of: dict[str, tuple[str, ...]]) -> np.ndarray:
    """Vertex labels of the body mesh: each class on the parts it is given, skin elsewhere."""
    labels = np.zeros(model.data.num_vertices, dtype=np.int64)
    for name, parts in parts_of.items():
        on = np.isin(model.data.part_labels, [PART_INDEX[p] for p in parts])
        labels[on] = garments.label_names.index(name)
    return labels


def _patch(model, part: str, near: tuple[float, float, float], radius: float) -> np.ndarray:
    """The vertices of ``part`` within ``radius`` (m, rest pose) of its vertex nearest to
    ``near`` (rest pose, m): a disc on its surface."""
    rest = np.asarray(model.data.v_template)
    on = np.flatnonzero(model.data.part_labels == PART_INDEX[part])
    centre = rest[on[np.argmin(np.linalg.norm(rest[on] - np.asarray(near), axis=1))]]
    return on[np.linalg.norm(rest[on] - centre, axis=1) < radius]


def test_a_piece_seen_through_a_garment_worn_over_it_takes_that_garments_label(open_model):
    from types import SimpleNamespace

    from clothcap_torch.geometry.topology import unique_edges
    from clothcap_torch.segmentation.layers import enclosed_pieces, recessed
    from clothcap_torch.stages.segment.segmenter import Segmenter

    edges = unique_edges(open_model.data.faces.astype(np.int64))
    num = open_model.data.num_vertices
    rest = np.asarray(open_model.data.v_template)
    step = load_config().segment.boundary_step

    def relabel(name, labels, offset):
        """One scan point on each vertex, ``offset (V,)`` m from the inner body."""
        seg = Segmenter(open_model, load_garment_config(name), load_config().segment)
        measured = SimpleNamespace(rows=np.arange(num), values=offset)
        return enclosed_pieces(labels, edges, seg.under, seg.likely, lambda p, a: recessed(
            measured, np.arange(num), np.ones(num, dtype=bool), p, a, step))

    coat = load_garment_config("outer_longsleeve_longpants")
    skin, lower, upper, outer = range(4)
    labels = _labels_by_part(open_model, coat, {
        "outer": ("torso", "upper_arm_l", "upper_arm_r", "forearm_l", "forearm_r"),
        "lower": ("hips", "thigh_l", "thigh_r", "calf_l", "calf_r")})
    back = _patch(open_model, "torso", (0, 0.47, -0.1), 0.05)           # the shoulder blades
    print_patch = _patch(open_model, "torso", (0, 0.3, -0.1), 0.04)     # the small of the back
    labels[back] = upper                         # a shirt-coloured print on the coat's back
    labels[print_patch] = skin                   # and a skin-coloured one
    torso = open_model.data.part_labels == PART_INDEX["torso"]
    front = torso & (np.abs(rest[:, 0]) < 0.04) & (rest[:, 2] > rest[back, 2].max() + 0.05)
    labels[front] = upper          # the shirt down the open front: it borders the neck's skin
    assert len(back) > 10 and len(print_patch) > 10 and front.sum() > 50
    apart = np.isin(edges, back).any(1) & np.isin(edges, print_patch).any(1)
    assert not apart.any()                       # two pieces, not one touching both
    offset = np.where(labels == outer, 0.015, 0.004)   # the coat stands 15 mm off the body
    offset[back] = offset[print_patch] = 0.015         # the prints lie on it
    out = relabel("outer_longsleeve_longpants", labels, offset)
    assert (out[back] == outer).all() and (out[print_patch] == outer).all()
    changed = np.zeros(num, dtype=bool)
    changed[back] = changed[print_patch] = True
    assert (out[~changed] == labels[~changed]).all()   # the front, hands, head, feet: kept
    # the coat closed around the neck: the shirt's front is enclosed, but lies 11 mm beneath
    # the coat's edge, seen through its opening: kept; the prints still go
    labels[open_model.data.part_labels == PART_INDEX["neck"]] = outer
    out = relabel("outer_longsleeve_longpants", labels, offset)
    assert (out[front] == upper).all()
    assert (out[back] == outer).all() and (out[print_patch] == outer).all()
    # a piece whose offsets are not measured cannot be told: kept
    no_points = SimpleNamespace(rows=np.zeros(0, dtype=np.int64), values=np.zeros(0))
    assert recessed(no_points, np.arange(num), np.ones(num, dtype=bool), back, front, step)

    # a shoe below a trouser leg is enclosed by the trousers on a closed mesh, but lies past
    # their end: kept; a skin cut-out in one layer (a dress's back) is kept, hair hides nothing
    flush = np.full(num, 0.01)
    shoes = load_garment_config("longsleeve_longpants_shoes")
    labels = _labels_by_part(open_model, shoes, {
        "shoe": ("foot_l", "foot_r"), "lower": ("hips", "thigh_l", "thigh_r", "calf_l",
                                                 "calf_r"), "upper": ("torso",)})
    assert (relabel("longsleeve_longpants_shoes", labels, flush) == labels).all()
    dress = load_garment_config("hair_dress_shoes")
    labels = _labels_by_part(open_model, dress, {
        "upper": ("torso", "hips", "thigh_l", "thigh_r"), "hair": ("head", "neck")})
    labels[back] = dress.label_names.index("skin")
    hair_patch = _patch(open_model, "head", (0, 1.0, -0.2), 0.03)
    labels[hair_patch] = dress.label_names.index("upper")
    assert len(hair_patch) > 3
    assert (relabel("hair_dress_shoes", labels, flush) == labels).all()


def test_hsv_matches_colorsys_and_the_cone_is_circular_in_hue():
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (500, 3)).astype(np.uint8)
    ref = np.array([colorsys.rgb_to_hsv(*(c / 255.0)) for c in rgb])
    assert np.allclose(rgb_to_hsv(rgb), ref, atol=1e-12)
    # hue 0.999 and 0.001 are neighbours in the cone, far apart in raw HSV
    a = colour_features(np.array([colorsys.hsv_to_rgb(0.999, 1, 1)]))
    b = colour_features(np.array([colorsys.hsv_to_rgb(0.001, 1, 1)]))
    assert np.linalg.norm(a - b) < 0.02


def test_gmm_likelihood_matches_scikit_learn():
    rng = np.random.default_rng(3)
    samples = [rng.normal(size=(400, 3)) * [0.1, 0.2, 0.05] + c for c in range(3)]
    gmms = ClassGMMs.fit(samples, 2)
    query = rng.normal(size=(50, 3))
    for c in range(3):
        ref = GaussianMixture(2, covariance_type="full", reg_covar=1e-4, random_state=0,
                              max_iter=100).fit(samples[c]).score_samples(query)
        assert np.allclose(gmms.log_likelihood(query)[:, c], ref, atol=1e-3)
    restored = ClassGMMs.from_arrays(gmms.to_arrays("x_"), "x_")
    assert np.allclose(restored.log_likelihood(query), gmms.log_likelihood(query))


def test_a_class_no_point_is_sure_of_keeps_its_colour_model_and_the_others_are_refit():
    """Hair the colour of the skin: no point of it is sure of its colour, so no sample of it is
    left to refit from; it keeps the model it had, and the others are refit as before."""
    rng = np.random.default_rng(5)
    samples = [rng.normal(size=(400, 3)) * 0.1 + c for c in range(3)]
    gmms = ClassGMMs.fit(samples, 2)
    moved = [s + 0.5 for s in samples]
    refit, kept = gmms.refit(moved, 2)
    assert kept == [] and np.allclose(refit.means, ClassGMMs.fit(moved, 2).means)
    short = moved[:2] + [moved[2][:19]]                  # fewer than 10 per component
    refit, kept = gmms.refit(short, 2, warm=True)
    assert kept == [2] and np.array_equal(refit.means[2], gmms.means[2])
    assert np.allclose(refit.means[:2], ClassGMMs.fit(moved[:2], 2, init=ClassGMMs(
        gmms.weights[:2], gmms.means[:2], gmms.precision_chol[:2])).means)


def test_row_reductions_equal_numpys_bit_for_bit():
    from clothcap_torch.segmentation.appearance import row_max, row_sum

    rng = np.random.default_rng(7)
    for columns in range(1, 8):
        a = rng.normal(size=(1000, columns)) * rng.uniform(1e-3, 1e3, (1000, 1))
        assert np.array_equal(row_max(a), a.max(axis=1, keepdims=True))
        assert np.array_equal(row_sum(a), a.sum(axis=1, keepdims=True))


def test_appearance_drift_is_how_much_less_likely_each_class_anchor_is_under_the_new_gmms():
    from clothcap_torch.segmentation.appearance import drift

    rng = np.random.default_rng(6)
    anchor = [rng.normal(size=(300 + 50 * c, 3)) * 0.1 + c for c in range(3)]
    reference = ClassGMMs.fit(anchor, 2)
    new = ClassGMMs.fit([a + [0.05 * c, 0, 0] for c, a in enumerate(anchor)], 2)
    slow = [reference.log_likelihood(a)[:, c].mean() - new.log_likelihood(a)[:, c].mean()
            for c, a in enumerate(anchor)]
    assert np.allclose(drift(reference, new, anchor), slow, atol=1e-12)
    assert np.allclose(drift(reference, reference, anchor), 0.0)
    assert drift(reference, new, [anchor[0], anchor[1][:0], anchor[2]])[1] == 0.0   # none seen


def test_kmeans_voting_finds_the_classes_without_seeds():
    rng = np.random.default_rng(4)
    centres = np.array([[0.3, 0.1, 0.8], [-0.3, 0.2, 0.3], [0.0, -0.4, 0.6]])
    truth = rng.integers(0, 3, 3000)
    features = centres[truth] + rng.normal(scale=0.03, size=(3000, 3))
    # the prior is right for most points, wrong (but not unlikely) for 30%
    weight = np.full((3000, 3), 0.1)
    voter = np.where(rng.random(3000) < 0.7, truth, rng.integers(0, 3, 3000))
    weight[np.arange(3000), voter] = 1.0
    labels = kmeans_voting(features, weight, clusters_per_class=2)
    kept = labels >= 0
    assert kept.mean() > 0.6 and (labels[kept] == truth[kept]).mean() > 0.99
    assert set(labels[kept]) == {0, 1, 2}
    # two classes of one colour: each keeps the votes of where it is the likely one
    same = np.where(truth == 2, 1, truth)
    labels = kmeans_voting(centres[same] + rng.normal(scale=0.03, size=(3000, 3)), weight, 2)
    kept = labels >= 0
    assert set(labels[kept]) == {0, 1, 2} and (labels[kept] == voter[kept]).all()


def test_kmeans_voting_learns_an_inner_layer_from_what_shows_where_it_ties():
    """A shirt (2) under an open jacket (3), both likely on the torso, the jacket alone on the
    arms, skin (0) on the head and hands, trousers (1) on the legs: the shirt is never the one
    most likely class, yet its colour is found (common on the torso, rare on the arms) when the
    configuration says it shares its parts; otherwise it gets no votes (a garment not worn).
    The shirt seen inside the jacket's cuffs, where the jacket alone is likely, trains
    neither: not the jacket, whose model would learn the shirt's colour."""
    rng = np.random.default_rng(7)
    colours = np.array([[0.3, 0.1, 0.8], [-0.3, 0.2, 0.3], [0.0, -0.4, 0.6], [0.2, 0.4, 0.2]])
    part = rng.choice(["head", "legs", "arms", "torso"], size=6000, p=[0.15, 0.35, 0.2, 0.3])
    truth = np.select([part == "head", part == "legs", part == "arms"], [0, 1, 3], 3)
    torso = np.flatnonzero(part == "torso")
    truth[torso[rng.random(len(torso)) < 0.25]] = 2        # the open front shows the shirt
    arms = np.flatnonzero(part == "arms")
    cuffs = arms[rng.random(len(arms)) < 0.05]
    truth[cuffs] = 2                                       # and so do the cuffs
    features = colours[truth] + rng.normal(scale=0.03, size=(6000, 3))
    weight = np.full((6000, 4), 0.1)
    weight[part == "head", 0] = weight[part == "legs", 1] = weight[part == "arms", 3] = 1.0
    weight[part == "torso", 2] = weight[part == "torso", 3] = 1.0
    assert (kmeans_voting(features, weight, clusters_per_class=2) != 2).all()  # not shared
    labels = kmeans_voting(features, weight, clusters_per_class=2, shared=(2,))
    shirt = labels == 2
    assert shirt.sum() > 0.8 * (truth == 2).sum() and (truth[shirt] == 2).all()
    assert (labels[cuffs] == -1).all()
    kept = labels >= 0
    assert (labels[kept] == truth[kept]).all()


# ----- rings -------------------------------------------------------------------------------------
def test_boundary_loops_of_an_open_cylinder():
    mesh = trimesh.creation.cylinder(radius=0.1, height=0.3, sections=24)
    keep = np.abs(mesh.face_normals[:, 2]) < 0.5            # drop the caps: a tube
    loops = boundary_loops(mesh.faces[keep])
    assert len(loops) == 2 and [len(loop) for loop in loops] == [24, 24]
    for loop in loops:
        z = mesh.vertices[loop, 2]
        assert np.ptp(z) < 1e-9
        steps = np.linalg.norm(np.diff(mesh.vertices[np.r_[loop, loop[:1]]], axis=0), axis=1)
        assert steps.max() < 0.03                               # walked in order
    assert boundary_loops(mesh.faces) == []                     # closed: no boundary


def test_rings_are_named_from_the_parts_they_cross():
    mesh = trimesh.creation.cylinder(radius=0.1, height=0.3, sections=24)
    keep = np.abs(mesh.face_normals[:, 2]) < 0.5
    edges = mesh.edges_unique
    parts = np.where(mesh.vertices[:, 2] > 0, PART_INDEX["neck"], PART_INDEX["hips"])
    loops = boundary_loops(mesh.faces[keep])
    rings = (("waist", ("hips",)), ("neck", ("neck", "head")))
    found = name_rings(loops, rings, parts, vertex_adjacency(edges, len(mesh.vertices)),
                       band_hops=1, min_vertices=8, min_share=0.3)
    assert sorted(found.named) == ["neck", "waist"]
    assert (mesh.vertices[found.named["neck"], 2] > 0).all()
    assert (mesh.vertices[found.named["waist"], 2] < 0).all()
    # a loop shorter than min_vertices is never named
    found = name_rings(loops, rings, parts, vertex_adjacency(edges, len(mesh.vertices)),
                       band_hops=1, min_vertices=30, min_share=0.3)
    assert found.named == {} and len(found.unnamed) == 2


def _tube(rows: int = 31, around: int = 24) -> trimesh.Trimesh:
    """An open tube of radius 0.1 m along z, from -0.15 to 0.15 m, ``rows`` rings of vertices."""
    t = 2 * np.pi * np.arange(around) / around
    vertices = np.stack([np.tile(0.1 * np.cos(t), rows), np.tile(0.1 * np.sin(t), rows),
                         np.repeat(np.linspace(-0.15, 0.15, rows), around)], 1)
    i, j = np.meshgrid(np.arange(rows - 1), np.arange(around), indexing="ij")
    a, b = i * around + j, i * around + (j + 1) % around
    faces = np.concatenate([np.stack([a, b, b + around], -1).reshape(-1, 3),
                            np.stack([a, b + around, a + around], -1).reshape(-1, 3)])
    return trimesh.Trimesh(vertices, faces, process=False)


def test_a_hem_cut_off_its_configured_parts_is_named_by_where_it_lies():
    """A crop top: the tube's lower loop lies on the torso, not the hips its waist ring lists.
    By parts alone it stays unnamed; with the rest pose the two loops are the garment's two
    openings and the lower one, nearer the waist's place, is the waist."""
    mesh = _tube()
    z = mesh.vertices[:, 2]
    parts = np.where(z > 0.1, PART_INDEX["neck"], np.where(z > -0.1, PART_INDEX["torso"],
                                                           PART_INDEX["hips"]))
    loops = boundary_loops(mesh.faces[mesh.triangles_center[:, 2] > -0.05])
    assert len(loops) == 2
    rings = (("neck", ("neck", "head", "torso")), ("waist", ("hips", "thigh_l", "thigh_r")))
    adjacency = vertex_adjacency(mesh.edges_unique, len(mesh.vertices))
    by_parts = name_rings(loops, rings, parts, adjacency, band_hops=1, min_vertices=8,
                          min_share=0.3)
    assert "waist" not in by_parts.named
    found = name_rings(loops, rings, parts, adjacency, band_hops=1, min_vertices=8,
                       min_share=0.3, rest=mesh.vertices)
    assert sorted(found.named) == ["neck", "waist"]
    assert z[found.named["neck"]].min() > 0.1
    assert z[found.named["waist"]].max() < 0.0


# ----- labels grown through the scan --------------------------------------------------------------
def _grow_reference(points, labels, radius):
    """Breadth first over all pairwise distances: each round, every unlabelled point within
    ``radius`` of a point labelled in the round before takes the nearest such point's label."""
    out = labels.copy()
    frontier = np.flatnonzero(out >= 0)
    while len(frontier):
        todo = np.flatnonzero(out < 0)
        if not len(todo):
            break
        d = np.linalg.norm(points[todo][:, None] - points[frontier][None], axis=-1)
        hit = d.min(1) <= radius
        out[todo[hit]] = out[frontier[d[hit].argmin(1)]]
        frontier = todo[hit]
    return out


def test_labels_grow_through_the_scan_as_the_breadth_first_reference_does():
    rng = np.random.default_rng(3)
    points = rng.uniform(0, 0.2, (600, 3))
    labels = np.where(rng.random(600) < 0.05, rng.integers(0, 3, 600), -1)
    for radius in (0.01, 0.02, 0.04):
        grown = grow_labels(points, labels, radius)
        assert np.array_equal(grown, _grow_reference(points, labels, radius))
        assert np.array_equal(grown[labels >= 0], labels[labels >= 0])   # labels stay


def test_a_skirt_beyond_the_mesh_takes_its_label_and_an_outlier_stays_unlabelled():
    step = 0.005   # a cloth sheet sampled every 5 mm, labelled 2 near the mesh only
    u, v = np.meshgrid(np.arange(0, 0.3, step), np.arange(0, 0.2, step))
    sheet = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], 1)
    points = np.concatenate([sheet, [[0.15, 0.1, 0.1]]])   # an outlier 10 cm off
    labels = np.where(points[:, 0] < 0.05, 2, -1)
    assert point_spacing(points) == pytest.approx(step, rel=1e-3)
    grown = grow_labels(points, labels, 3 * point_spacing(points))
    assert (grown[:-1] == 2).all() and grown[-1] == -1


def test_the_segmenter_grows_labels_beyond_the_mesh_as_growing_over_every_point_does(
        open_model):
    """Only points at least ``assign_radius`` - radius from A_k can reach an unattached one, so
    growing over those alone gives the labels growing over the whole scan gives."""
    import dataclasses

    from clothcap_torch.stages.segment.segmenter import Segmenter

    config = load_config().segment
    garments = load_garment_config("tshirt_skirt")
    rng = np.random.default_rng(0)
    rest = np.asarray(open_model.data.v_template, np.float64)
    on_mesh = rest[rng.choice(len(rest), 4000)] + rng.normal(0, 0.002, (4000, 3))
    hip = rest[np.argmin(rest[:, 1] + 5 * np.abs(rest[:, 0] - 0.1))]   # cloth off the side
    u, v = np.meshgrid(np.arange(0, 0.15, 0.004), np.arange(0, 0.1, 0.004))
    strip = hip + np.stack([u.ravel() + 0.01, -v.ravel(), np.zeros(u.size)], 1)
    points = np.concatenate([on_mesh, strip, [hip + [0.0, 0.0, 0.3]]])   # and an outlier
    vertex_labels = np.where(rest[:, 1] < np.median(rest[:, 1]), 1, 0)
    posterior = np.full((len(points), 3), 1 / 3)
    plain = Segmenter(open_model, garments, dataclasses.replace(config, grow_spacings=0.0))
    near = plain.attach(rest, points)
    assert (~near.attached).sum() > 300
    reference = grow_labels(points, plain.point_labels(vertex_labels, posterior, near),
                            config.grow_spacings * point_spacing(near.points))
    grown = Segmenter(open_model, garments, config).point_labels(vertex_labels, posterior, near)
    assert np.array_equal(grown, reference) and grown[-1] == -1 and (grown[len(on_mesh):-1]
                                                                      >= 0).mean() > 0.9


def test_curve_distance_of_a_shifted_circle():
    t = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    circle = np.stack([np.cos(t), np.zeros_like(t), np.sin(t)], 1) * 0.1
    assert curve_distance_mm(circle, circle) < 0.1
    assert curve_distance_mm(circle + [0, 0.01, 0], circle) == pytest.approx(10.0, abs=0.2)


# ----- garment configurations --------------------------------------------------------------------
def test_every_packaged_configuration_loads_with_priors_and_rings():
    names = garment_config_names()
    assert {"tshirt_longpants", "tshirt_shorts", "jersey_shortpants", "tshirt_skirt"} <= set(
        names)
    for name in names:
        config = load_garment_config(name)
        assert config.label_names[0] == "skin" and len(config.priors) == len(config.label_names)
        for prior in config.priors:
            assert "likely" in dict(prior.levels).values()
        for garment in config.garments:
            assert garment.ring_names
    pants = load_garment_config("tshirt_longpants").garments[0]
    assert pants.prior.level("calf_l") == "likely" and pants.prior.level("head") == "unlikely"
    assert pants.ring_names == ("waist", "ankle_l", "ankle_r")
    # rings a garment worn over may hide: not missed where segmentation does not find them
    assert load_garment_config("tshirt_longpants").coverable_rings(0) == ("waist",)
    jacket = load_garment_config("outer_longsleeve_longpants")
    assert jacket.coverable_rings(1) == ("waist", "sleeve_l", "sleeve_r")   # not the neck
    assert jacket.coverable_rings(2) == ()
    shoes = load_garment_config("longsleeve_longpants_shoes")
    assert shoes.garments[0].pieces == 2 and shoes.garments[1].pieces == 1


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "custom.yaml"
    path.write_text(text)
    return path


def test_a_user_configuration_file_and_its_errors(tmp_path):
    base = (Path(__file__).parents[1] / "configs" / "garments" / "tshirt_shorts.yaml").read_text()
    config = load_garment_config(_write(tmp_path, base.replace("name: tshirt_shorts",
                                                               "name: my_outfit")))
    assert config.name == "my_outfit"
    with pytest.raises(ConfigError, match="garments.schema"):
        load_garment_config(_write(tmp_path, base.replace("likely: [hips, thigh_l",
                                                          "likely: [belly, thigh_l")))
    with pytest.raises(ConfigError, match="twice"):
        load_garment_config(_write(tmp_path, base.replace("agnostic: [torso, calf_l",
                                                          "agnostic: [hips, calf_l")))
    with pytest.raises(ConfigError, match="garments.schema"):
        load_garment_config(_write(tmp_path, base.replace("    rings:\n      waist: [torso, "
                                                          "hips]\n", "    rinngs:\n      waist:"
                                                          " [torso, hips]\n", 1)))
    with pytest.raises(ConfigError, match="unknown garment configuration"):
        load_garment_config("tshirt_and_kilt")


# ----- the stage, end to end ---------------------------------------------------------------------
def test_segmentation_against_ground_truth(segmented):
    seq, out, _ = segmented
    metrics = evaluate_segmentation(out, seq)
    assert metrics["frames_evaluated"] == 4
    for frame in metrics["frames"]:
        assert frame["accuracy"] >= 0.98, frame
        assert frame["mean_iou"] >= 0.95, frame
    assert metrics["all_rings_found_every_frame"], metrics["frames"]
    assert metrics["summary"]["ring_error_mean_mm"]["max"] < 30.0


def test_evaluate_against_the_scans_label_files_matches_classes_by_name(segmented, tmp_path,
                                                                        capsys):
    """``clothcap evaluate --labels``: the scans' own label files (4D-DRESS's kind) in another
    class order and with a class the configuration lacks give the ground truth's scores on the
    points of the shared classes, and the lacking class's share."""
    seq, out, _ = segmented
    copy_seq, copy_out = tmp_path / "seq", tmp_path / "out"
    shutil.copytree(seq, copy_seq)
    shutil.copytree(out, copy_out)
    manifest = json.loads((copy_seq / "sequence.json").read_text())
    manifest["label_set"] = {"names": ["tshirt", "skin", "hair", "longpants"]}
    ours_to_file = np.array([1, 3, 0])      # skin, longpants, tshirt -> the file's ids
    hair = {}
    for item in manifest["frames"]:
        with np.load(copy_seq / "ground_truth" / "frames" / f"frame_{item['frame_id']:06d}.npz"
                     ) as gt:
            truth = gt["labels"].astype(np.int64)
        labels = np.where(truth >= 0, ours_to_file[np.maximum(truth, 0)], -1)
        hair[item["frame_id"]] = np.flatnonzero(truth >= 0)[::50]   # 2% relabelled hair
        labels[hair[item["frame_id"]]] = 2
        (copy_seq / "labels").mkdir(exist_ok=True)
        np.save(copy_seq / "labels" / f"{item['frame_id']}.npy", labels.astype(np.int32))
        item["labels"] = f"labels/{item['frame_id']}.npy"
    (copy_seq / "sequence.json").write_text(json.dumps(manifest))
    run = json.loads(stage_manifest(copy_out, "segment").read_text())
    run["input"]["manifest"] = str(copy_seq / "sequence.json")
    stage_manifest(copy_out, "segment").write_text(json.dumps(run))
    assert main(["evaluate", str(copy_out), "--labels"]) == 0
    got = json.loads((copy_out / "metrics.json").read_text())["segmentation"]
    assert got["classes_lacking"] == ["hair"] and got["frames_evaluated"] == 4
    from clothcap_torch.eval.segmentation import label_scores

    for frame in got["frames"]:
        k = frame["frame_id"]
        with np.load(copy_seq / "ground_truth" / "frames" / f"frame_{k:06d}.npz") as gt:
            truth = gt["labels"].astype(np.int64)
        truth[hair[k]] = -1
        with np.load(copy_out / "segmentation" / "frames" / f"frame_{k:06d}.npz") as seg:
            expected = label_scores(seg["point_labels"].astype(np.int64), truth,
                                    ["skin", "longpants", "tshirt"])
        for key, value in expected.items():
            assert frame[key] == pytest.approx(value), key
        assert frame["unmatched_share"] == pytest.approx(frame["unmatched_hair"])
        assert 0.015 < frame["unmatched_share"] < 0.025
    capsys.readouterr()
    manifest.pop("label_set")
    (copy_seq / "sequence.json").write_text(json.dumps(manifest))
    assert main(["evaluate", str(copy_out), "--labels"]) == 2
    assert "label_set" in capsys.readouterr().err


def test_outputs_follow_the_schema_and_the_manifest(segmented):
    _, out, _ = segmented
    run = json.loads((out / "segmentation" / "run.json").read_text())
    validate(run, "run", "segmentation/run.json")
    assert run["stages"] == ["segment"] and all(f["status"] == "done" for f in run["frames"])
    assert run["input"]["garments"]["name"] == "tshirt_longpants"
    sizes = {}
    for frame in run["frames"]:
        path = out / ARTIFACTS["segmentation"]["path"].format(frame=frame["frame_id"])
        found = check_arrays(str(path), ARTIFACTS["segmentation"]["arrays"], {"C": 3})
        sizes.setdefault("V", found["V"])
        assert found["V"] == sizes["V"]
        with np.load(path) as data:
            rings = sorted(k for k in data.files if k.startswith("ring_"))
            assert rings == sorted(f"ring_{g}__{r}" for g, r in run["input"]["garments"][
                "ring_table"])
            table = run["input"]["garments"]["ring_table"]
            for k, (g, r) in enumerate(table):   # points of a ring sit on its garment
                on_ring = data["point_ring"] == k
                assert on_ring.any()
                labels = data["point_labels"][on_ring]
                assert (labels == run["label_set"]["names"].index(g)).mean() > 0.8
            probabilities = data["vertex_probabilities"]
            assert np.allclose(probabilities.sum(1), 1, atol=1e-4)
        assert frame["metrics"]["rings_found"] == 7 and "warnings" not in frame


def test_the_minimally_clothed_scan_is_the_body_under_the_cloth(segmented):
    """The sequence has a minimally clothed scan (the generator's minimal/scan.ply): its MCS is
    fitted when the first frame is segmented, written, named in the manifest, and carried in
    the state as the inner body's shape; a later frame's inner body is that shape posed."""
    seq, out, model = segmented
    run = json.loads((out / "segmentation" / "run.json").read_text())
    scan = load_sequence(seq).minimal_scan.scan
    assert run["input"]["minimal_scan"] == str(scan)
    with np.load(out / ARTIFACTS["minimal_shape"]["path"]) as data:
        rest, betas = data["vertices"], data["betas"]
        assert str(data["source"]) == str(scan)
        assert json.loads(str(data["stats"]))["scan_to_mesh_mean_mm"] < 3.0
    assert rest.shape == (model.num_vertices, 3) and np.isfinite(rest).all()
    state = segment_stage._load_state(out / ARTIFACTS["state"]["path"])[0]
    np.testing.assert_allclose(state.inner.rest, rest, atol=1e-6)
    np.testing.assert_allclose(state.inner.betas, betas, atol=1e-6)
    with np.load(out / "alignment" / "frames" / "frame_000003.npz") as fit:
        body = BodyParameters.of(fit)
    with np.load(seq / "ground_truth" / "frames" / "frame_000003.npz") as gt:
        truth = gt["body_vertices"].astype(np.float64)
    inner = state.inner.vertices(model, body)   # frame 3's inner body, on the true body
    assert np.linalg.norm(inner - truth, axis=1).mean() < 0.012
    assert not any("minimally clothed" in w for f in run["frames"]
                   for w in f.get("warnings", []))


def test_a_minimally_clothed_shape_far_from_its_scan_flags_the_first_frame(segmented,
                                                                           monkeypatch,
                                                                           tmp_path):
    """An MCS that lies farther from its own scan than segment.minimal_max_residual (a failed
    fit, a scan that is not one clean body) is used, but the first frame says so and is
    flagged."""
    _, out, model = segmented
    with np.load(out / ARTIFACTS["minimal_shape"]["path"]) as data:
        rest, betas = (torch.as_tensor(data[k])[None] for k in ("vertices", "betas"))
    monkeypatch.setattr(segment_stage, "mcs_of_scan",
                        lambda *args, **kwargs: (rest, betas, {"scan_to_mesh_mean_mm": 9.0},
                                                 True))
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("segmentation"))
    result = segment_sequence(copy, "tshirt_longpants", model, load_config(), workers=0)
    assert result["done"] == [0, 1, 2, 3] and result["flagged"] == [0]
    run = json.loads((copy / "segmentation" / "run.json").read_text())
    warning = [w for w in run["frames"][0]["warnings"] if "minimally clothed" in w]
    assert warning and "9.0 mm" in warning[0] and "inner_from_minimal_scan=false" in warning[0]


def test_rerun_skips_and_an_interrupted_run_resumes_to_the_same_result(segmented, monkeypatch,
                                                                      tmp_path):
    _, out, model = segmented
    again = segment_sequence(out, "tshirt_longpants", model, load_config(), workers=0)
    assert again["skipped"] == [0, 1, 2, 3] and again["done"] == []
    # a run killed while writing frame 2 resumes there and ends where the full run ended
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("segmentation"))
    real = segment_stage._write_frame

    def dies_at_frame_2(out_dir, frame_id, *args, **kwargs):
        if frame_id == 2:
            raise KeyboardInterrupt
        return real(out_dir, frame_id, *args, **kwargs)

    monkeypatch.setattr(segment_stage, "_write_frame", dies_at_frame_2)
    with pytest.raises(KeyboardInterrupt):
        segment_sequence(copy, "tshirt_longpants", model, load_config(), workers=0)
    monkeypatch.setattr(segment_stage, "_write_frame", real)
    resumed = segment_sequence(copy, "tshirt_longpants", model, load_config(), workers=0)
    assert resumed["skipped"] == [0, 1] and resumed["done"] == [2, 3]
    for frame_id in range(4):
        name = f"segmentation/frames/frame_{frame_id:06d}.npz"
        with np.load(out / name) as a, np.load(copy / name) as b:
            assert a.files == b.files
            for key in a.files:
                assert np.array_equal(a[key], b[key]), (frame_id, key)


def test_another_configuration_on_the_same_output_is_refused(segmented):
    _, out, model = segmented
    with pytest.raises(ClothCapError, match="another run"):
        segment_sequence(out, "tshirt_shorts", model, load_config(), workers=0)


def test_a_configuration_with_a_garment_that_is_not_there_is_an_error(segmented, tmp_path):
    _, out, model = segmented
    base = (Path(__file__).parents[1] / "configs" / "garments" / "tshirt_longpants.yaml"
            ).read_text()
    vest = """  - name: vest
    type: tshirt
    prior:
      likely: [torso]
      agnostic: [neck, hips, upper_arm_l, upper_arm_r]
    rings:
      neck: [neck, head, torso]
      waist: [hips, thigh_l, thigh_r]
"""
    config = _write(tmp_path, base.replace("name: tshirt_longpants", "name: three_garments")
                    + vest)
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("segmentation"))
    with pytest.raises(SegmentationError, match="vest"):
        segment_sequence(copy, config, model, load_config(), workers=0)


def test_a_prior_the_scan_contradicts_is_flagged(segmented, tmp_path):
    """Trousers said to be shorts: the calves are trousers in every colour, but the prior
    says skin or nothing there. The result is flagged, not silent."""
    _, out, model = segmented
    base = (Path(__file__).parents[1] / "configs" / "garments" / "tshirt_shorts.yaml").read_text()
    config = _write(tmp_path, base.replace("name: tshirt_shorts", "name: wrong_legs")
                    .replace("agnostic: [torso, calf_l, calf_r]", "agnostic: [torso]"))
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("segmentation"))
    result = segment_sequence(copy, config, model, load_config(), workers=0)
    assert result["flagged"] == result["done"] == [0, 1, 2, 3]
    run = json.loads((copy / "segmentation" / "run.json").read_text())
    assert all(f["metrics"]["low_confidence"] == 1.0 and f["warnings"] for f in run["frames"])


def test_segment_without_alignment_or_with_another_body_model(tmp_path, segmented):
    _, out, model = segmented
    with pytest.raises(ClothCapError, match="no run.json"):
        segment_sequence(tmp_path, "tshirt_longpants", model, load_config())
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("segmentation"))
    run = json.loads(stage_manifest(copy, "align").read_text())
    run["body_model"]["fingerprint"] = "0" * 64
    stage_manifest(copy, "align").write_text(json.dumps(run))
    with pytest.raises(ClothCapError, match="another body model"):
        segment_sequence(copy, "tshirt_longpants", model, load_config())
    assert main(["segment", str(tmp_path / "nothing"), "--garments", "tshirt_longpants"]) == 2


def test_preview_by_predicted_labels_and_evaluate_cli(segmented, tmp_path):
    seq, out, _ = segmented
    png = tmp_path / "labels.png"
    assert main(["preview", str(seq), "--frame", "1", "--out", str(png), "--color", "labels",
                 "--segmentation", str(out), "--size", "128"]) == 0
    assert png.stat().st_size > 1000
    assert main(["evaluate", str(out), "--truth", str(seq)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["segmentation"]["summary"]["accuracy"]["min"] >= 0.98


def test_a_scan_without_colours_is_a_clear_error_and_keeps_earlier_outputs(segmented, open_model):
    _, out, _ = segmented
    from clothcap_torch.config import load_garment_config as garments_of
    from clothcap_torch.stages.segment.segmenter import Segmenter

    segmenter = Segmenter(open_model, garments_of("tshirt_longpants"), load_config().segment)
    with np.load(out / "alignment" / "frames" / "frame_000000.npz") as fit:
        vertices = fit["vertices"]
    before = (out / "segmentation" / "frames" / "frame_000000.npz").read_bytes()
    with pytest.raises(SegmentationError, match="no colours"):
        segmenter.segment(vertices, vertices[:100], None, None)
    assert (out / "segmentation" / "frames" / "frame_000000.npz").read_bytes() == before
