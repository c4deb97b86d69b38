"""Multi-cloth alignment (paper 5.3): energy terms against analytic answers and gradcheck, the
template cut, the scan's hem points, posing of parts, and the stage end to end against the
synthetic ground truth."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch

from clothcap_torch.cli import main
from clothcap_torch.config import load_config, load_garment_config
from clothcap_torch.energies.cloth import (boundary_term, closest_on_segments, edge_difference,
                                           flip_barrier, flip_reference,
                                           garment_laplacian, ring_smoothness, ring_triples)
from clothcap_torch.errors import ClothCapError
from clothcap_torch.eval.garments import evaluate_garments
from clothcap_torch.geometry.linear_maps import LinearMap
from clothcap_torch.geometry.tube import sheet_points, tube_mesh, zip_loops
from clothcap_torch.io.schema import validate
from clothcap_torch.io.layout import STAGES
from clothcap_torch.stages.garments.driver import check_template_labels, track_garments_sequence
from clothcap_torch.stages.garments.hems import (cloth_labels, colour_sure, ring_openings,
                                                scan_boundary_points, within_reach)
from clothcap_torch.stages.garments.template import (face_labels, hem_heights,
                                                    parts_from_arrays, skirt_template,
                                                    template_arrays)

ARTIFACTS = STAGES["track_garments"].artifacts

f64 = torch.float64


# ----- energy terms ------------------------------------------------------------------------
def test_ring_smoothness_of_a_regular_polygon_and_its_gradient():
    n, r = 12, 0.1
    phi = torch.arange(n, dtype=f64) * 2 * math.pi / n
    ring = torch.stack([r * torch.cos(phi), torch.zeros(n, dtype=f64), r * torch.sin(phi)], 1)
    ids = [torch.arange(n)]
    prev, centre, nxt = ring_triples(ids)
    # each second difference points to the centre with length 2 r (1 - cos(2 pi / n))
    expected = n * (2 * r * (1 - math.cos(2 * math.pi / n))) ** 2
    assert float(ring_smoothness(ring, prev, centre, nxt)) == pytest.approx(expected, rel=1e-12)
    x = (ring + 0.01 * torch.randn(n, 3, dtype=f64)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: ring_smoothness(v, prev, centre, nxt), (x,))
    grad, = torch.autograd.grad(ring_smoothness(x, prev, centre, nxt), x)
    assert grad.abs().max() > 0


def test_flip_barrier_is_zero_for_the_target_and_pushes_a_turned_face_back():
    gen = torch.Generator().manual_seed(3)
    target = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=f64)
    faces = torch.tensor([[0, 1, 2], [1, 3, 2]])
    assert float(flip_barrier(target, target, faces)) == 0.0
    assert float(flip_barrier(target * 1.5, target, faces)) == 0.0     # larger: fine
    turned = target.clone()
    turned[3, 2] = 0.0
    turned[3, :2] = torch.tensor([0.2, 0.2], dtype=f64)               # folded over edge 1-2
    # face 1 now has normal (0, 0, -0.6): c = -0.6 against its target's +1
    assert float(flip_barrier(turned, target, faces)) == pytest.approx((0.2 + 0.6) ** 2)
    x = (turned + 0.01 * torch.randn(4, 3, dtype=f64, generator=gen)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: flip_barrier(v, target, faces), (x,))
    grad, = torch.autograd.grad(flip_barrier(x, target, faces), x)
    assert grad[3].norm() > 0 and grad[0].norm() == 0   # only the turned face pushes
    # the target's side made once for a round's evaluations: the same value and gradient
    reference = flip_reference(target, faces)
    again, = torch.autograd.grad(flip_barrier(x, None, faces, reference=reference), x)
    assert torch.allclose(again, grad, rtol=1e-12, atol=0)
    assert float(flip_barrier(turned, None, faces, reference=reference)) == pytest.approx(
        (0.2 + 0.6) ** 2)


def test_boundary_term_distance_gradient_and_closest_segment_parameter():
    gen = torch.Generator().manual_seed(0)
    verts = torch.randn(6, 3, dtype=f64, generator=gen)
    points = torch.randn(40, 3, dtype=f64, generator=gen)
    a_ids = torch.randint(0, 6, (40,), generator=gen)
    b_ids = (a_ids + 1) % 6
    t, sq = closest_on_segments(points, verts[a_ids], verts[b_ids])
    # brute force along each segment
    grid = torch.linspace(0, 1, 2001, dtype=f64)
    seg = verts[a_ids][:, None] + grid[None, :, None] * (verts[b_ids] - verts[a_ids])[:, None]
    brute = ((seg - points[:, None]) ** 2).sum(-1).min(1).values
    assert torch.allclose(sq, brute, atol=1e-6)
    value = boundary_term(points, verts, a_ids, b_ids, t)
    assert float(value) == pytest.approx(float(sq.sum()), rel=1e-10)
    x = verts.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: boundary_term(points, v, a_ids, b_ids, t), (x,))
    grad, = torch.autograd.grad(boundary_term(points, x, a_ids, b_ids, t), x)
    assert (grad.norm(dim=1) > 0).sum() >= 4


def test_coupling_and_laplacian_vanish_for_a_translated_copy_and_pass_gradcheck():
    vertices, faces, _, _ = tube_mesh(np.zeros(2), np.linspace(0.5, 0.0, 6),
                                      np.full((6, 10), 0.2))
    from clothcap_torch.geometry.topology import unique_edges

    edges = torch.as_tensor(unique_edges(faces))
    degree = torch.bincount(edges.reshape(-1), minlength=len(vertices)).to(f64)
    target = torch.as_tensor(vertices)
    moved = target + torch.tensor([0.1, -0.2, 0.05], dtype=f64)
    differences = LinearMap.edge_differences(edges, len(vertices), f64)
    laplacian = LinearMap.uniform_laplacian(edges, degree)
    assert float(edge_difference(moved, target, differences)) == pytest.approx(0.0, abs=1e-20)
    assert float(garment_laplacian(moved, target, laplacian)) == pytest.approx(0, abs=1e-20)
    x = (target + 0.01 * torch.randn(len(vertices), 3, dtype=f64)).requires_grad_(True)
    weights = torch.rand(len(edges), dtype=f64)
    assert torch.autograd.gradcheck(lambda v: edge_difference(v, target, differences, weights),
                                    (x,))
    assert torch.autograd.gradcheck(lambda v: garment_laplacian(v, target, laplacian), (x,))


# ----- the template -------------------------------------------------------------------------
def test_face_labels_merge_islands_and_keep_the_pieces_of_each_garment():
    vertices, faces, _, _ = tube_mesh(np.zeros(2), np.linspace(1.0, 0.0, 21),
                                      np.full((21, 16), 0.2))
    rows = np.repeat(np.arange(21), 16)
    labels = np.where(rows < 10, 1, 0)          # garment on top, skin below
    labels[rows == 15] = 1                      # a stray garment band inside the skin
    labels[(rows == 4) & (np.arange(len(rows)) % 16 < 3)] = 0   # a skin hole in the garment
    out = face_labels(faces, labels, 2, min_island_faces=40)
    face_row = rows[faces].min(1)
    assert (out[face_row < 9] == 1).all()       # the hole is filled
    assert (out[face_row > 11] == 0).all()      # the stray band is gone
    # a garment of two pieces (shoes) keeps its two largest: a second band, two rows wide
    labels[rows == 16] = 1
    band = (labels[faces].sum(1) >= 2) & (face_row > 11)
    assert (face_labels(faces, labels, 2, min_island_faces=40)[face_row > 11] == 0).all()
    two = face_labels(faces, labels, 2, min_island_faces=40, pieces=(2,))
    assert (two[face_row < 9] == 1).all() and band.sum() >= 32
    assert np.array_equal(two[face_row > 11] == 1, band[face_row > 11])


def test_opening_removes_a_garment_tongue_and_keeps_the_garment():
    vertices, faces, _, _ = tube_mesh(np.zeros(2), np.linspace(1.0, 0.0, 21),
                                      np.full((21, 16), 0.2))
    rows, cols = np.repeat(np.arange(21), 16), np.tile(np.arange(16), 21)
    labels = np.where(rows < 10, 1, 0)                  # garment on top, skin below
    labels[(rows >= 10) & (rows < 17) & (cols < 2)] = 1  # a tongue two vertices wide
    face_row = rows[faces].min(1)
    tongue = (face_row >= 10) & (labels[faces] == 1).all(1)
    assert tongue.sum() >= 10
    plain = face_labels(faces, labels, 2, min_island_faces=40)
    assert (plain[tongue] == 1).all()                  # connected: no island merge removes it
    opened = face_labels(faces, labels, 2, min_island_faces=40, opening_rings=2)
    assert (opened[tongue & (face_row >= 11)] == 0).all()   # all but its root
    assert (opened[face_row < 8] == 1).all() and (opened[face_row > 10] == 0).all()
    assert np.array_equal(face_labels(faces, np.where(rows < 10, 1, 0), 2, 40, opening_rings=2),
                          face_labels(faces, np.where(rows < 10, 1, 0), 2, 40))  # straight hem


def test_skirt_template_is_an_open_tube_on_the_root_joint():
    rng = np.random.default_rng(0)
    n = 4000
    phi = rng.uniform(-np.pi, np.pi, n)
    y = rng.uniform(0.5, 0.9, n)
    radius = 0.15 + 0.1 * (0.9 - y)
    pts = np.stack([radius * np.cos(phi), y, radius * np.sin(phi)], 1)
    part = skirt_template(pts, 1, 24)
    assert part.attach == "root" and (part.source == -1).all()
    assert np.allclose(part.weights[:, 0], 1) and np.allclose(part.weights[:, 1:], 0)
    assert set(part.rings) == {"waist", "hem"}
    assert part.rest[part.rings["waist"], 1].mean() > part.rest[part.rings["hem"], 1].mean()
    r_hem = np.linalg.norm(part.rest[part.rings["hem"]][:, [0, 2]], axis=1)
    assert np.allclose(r_hem, 0.15 + 0.1 * (0.9 - part.rest[part.rings["hem"], 1]), atol=0.01)
    again = parts_from_arrays(template_arrays([part], np.zeros(3), 0))[0]
    assert np.array_equal(again.faces, part.faces) and again.attach == "root"


def test_a_skirt_templates_hem_follows_a_tilted_hem():
    """A skirt whose points came into the rest pose with the pelvis tilted: its hem is a tilted
    plane, and the template's hem ring lies on it (a level tube's would be 14 mm off at the
    front and back); a level hem keeps the level tube's height, the 1% quantile of the
    points."""
    rng = np.random.default_rng(1)
    n = 6000
    phi = rng.uniform(-np.pi, np.pi, n)
    t = rng.uniform(0.0, 1.0, n)
    tilt = 0.07 * 0.2 * np.cos(phi)              # 0.07 rad about z: +-14 mm at 0.2 m
    y = 0.9 - t * (0.9 - (0.55 + tilt))
    pts = np.stack([0.2 * np.cos(phi), y, 0.2 * np.sin(phi)], 1)
    part = skirt_template(pts, 1, 24)
    hem = part.rest[part.rings["hem"]]
    residual = hem[:, 1] - (0.55 + 0.07 * hem[:, 0])   # above the plane at each hem vertex:
    assert np.ptp(residual) < 0.004                     # parallel to it, and by the 1% of
    assert 0.0 < residual.mean() < 0.005                # the points below (3.5 mm here)
    assert np.ptp(hem[:, 1]) > 0.02
    level = np.stack([0.2 * np.cos(phi), 0.9 - t * 0.35, 0.2 * np.sin(phi)], 1)
    heights = hem_heights(level, np.zeros(2), 64)
    assert np.abs(heights - np.quantile(level[:, 1], 0.01)).max() < 0.002


def test_a_skirt_templates_hem_is_not_pulled_down_to_leg_points_labelled_as_it():
    """A few points of the legs below the hem labelled as the skirt (8% of the back's points,
    as the segmentation's strays on a printed dress, docs/decisions.md): they are not part of
    the skirt's sheet, and the hem stays at the sheet's bottom; unfiltered, the back's lowest
    1% reach 2 cm or more down the legs. A sheet in two large pieces keeps both."""
    rng = np.random.default_rng(2)
    n, strays = 6000, 60
    phi = rng.uniform(-np.pi, np.pi, n)
    y = rng.uniform(0.55, 0.9, n)
    sheet = np.stack([0.2 * np.cos(phi), y, 0.2 * np.sin(phi)], 1)
    side = rng.choice([-0.08, 0.08], strays)     # on the backs of two legs (-z)
    around = rng.uniform(-0.5 * np.pi, 0.5 * np.pi, strays) - 0.5 * np.pi
    legs = np.stack([side + 0.06 * np.cos(around), rng.uniform(0.1, 0.54, strays),
                     0.06 * np.sin(around)], 1)
    points = np.concatenate([sheet, legs])
    kept = sheet_points(points)
    assert kept[:n].mean() > 0.999 and kept[n:].mean() < 0.1
    part = skirt_template(points, 1, 24)
    assert np.abs(part.rest[part.rings["hem"], 1] - 0.55).max() < 0.006
    assert hem_heights(points, np.zeros(2), 64).min() < 0.53      # unfiltered
    halves = sheet[np.abs(sheet[:, 0]) > 0.03]   # a strip missed at the front and the back:
    kept = sheet_points(np.concatenate([halves, legs]))      # two pieces, both kept
    assert kept[:len(halves)].mean() > 0.999 and kept[len(halves):].mean() < 0.1


def test_only_the_skin_is_held_firmly_on_hands_feet_and_head():
    """The coupling and Laplacian hold the skin's hand, foot and head vertices 50x more firmly
    (their small triangles would follow the noise); a garment cut from the same vertices (a
    shoe, hair) is cloth standing off them by a sole or a volume, and is held as any garment;
    a template vertex of no body vertex (-1) never is."""
    from clothcap_torch.stages.garments.aligner import _Packed
    from clothcap_torch.stages.garments.template import Part

    extremity = np.array([True, True, True, False])
    faces = np.array([[0, 1, 2]])

    def part(label, source):
        return Part("p", label, np.array(source), faces, {}, [np.arange(3)], np.zeros((3, 2)),
                    np.zeros((3, 3)))

    packed = _Packed.of([part(0, [0, 1, 2]), part(1, [0, 1, 2]), part(2, [-1, -1, 3])],
                        extremity, 50.0, f64, torch.device("cpu"))
    assert packed.vertex_weights.tolist() == [50.0] * 3 + [1.0] * 6
    assert packed.edge_weights.tolist() == [50.0] * 3 + [1.0] * 6


def _directed_edges(faces):
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


@pytest.mark.parametrize("flip_lower", [False, True])
def test_zip_loops_joins_two_loops_in_one_consistent_outward_band(flip_lower):
    """Loops of 40 and 23 vertices, started anywhere and walked either way, with a dent that
    is not star-shaped in azimuth order: one triangle per loop edge, every inner edge shared by
    two faces walking it opposite ways, the loops' edges used once, all facing outward."""
    def loop(n, radius, height, start):
        phi = start + np.arange(n) / n * 2 * np.pi
        r = radius * (1 + 0.15 * np.sin(5 * phi))
        return np.stack([r * np.cos(phi) + 0.3, np.full(n, height), r * np.sin(phi) - 0.1], 1)

    upper, lower = loop(40, 0.15, 0.5, 1.0), loop(23, 0.2, 0.45, -2.0)
    if flip_lower:
        lower = lower[::-1].copy()
    faces = zip_loops(upper, lower, np.array([0.3, -0.1]))
    assert faces.shape == (63, 3)
    directed = _directed_edges(faces)
    assert len(np.unique(directed, axis=0)) == len(directed)      # consistently wound
    undirected, counts = np.unique(np.sort(directed, 1), axis=0, return_counts=True)
    assert sorted(counts.tolist()) == [1] * 63 + [2] * ((len(directed) - 63) // 2)
    ring_edges = {tuple(sorted((i, (i + 1) % 40))) for i in range(40)} | \
        {tuple(sorted((40 + j, 40 + (j + 1) % 23))) for j in range(23)}
    assert {tuple(e) for e in undirected[counts == 1]} == ring_edges
    vertices = np.concatenate([upper, lower])
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    radial = tri.mean(1) - np.array([0.3, 0.0, -0.1])
    assert ((normal[:, [0, 2]] * radial[:, [0, 2]]).sum(1) > 0).mean() > 0.95


def test_a_dress_template_is_the_body_top_joined_to_a_skirt(open_model, tmp_path):
    """A dress labelled on the torso, hips and thighs of the body model, with scan points round
    the legs: the part keeps the body's top above the hips (source >= 0, the body's weights)
    and hangs a tube on the root joint below (source -1), joined in one consistently wound
    piece whose only boundaries are the named neck, armholes and hem."""
    from clothcap_torch.body.parts import PART_NAMES
    from clothcap_torch.config import load_garment_config
    from clothcap_torch.stages.garments.template import cut_template, dress_seam

    yaml = tmp_path / "dress.yaml"
    yaml.write_text("""name: dress_only
skin: {prior: {likely: [head, hand_l, hand_r], agnostic: [neck]}}
garments:
  - name: dress
    type: dress
    prior: {likely: [torso, hips, thigh_l, thigh_r]}
    rings:
      neck: [neck, head, torso]
      sleeve_l: [upper_arm_l, torso]
      sleeve_r: [upper_arm_r, torso]
      hem: [thigh_l, thigh_r]
""")
    garments = load_garment_config(yaml)
    data = open_model.data
    rest = data.v_template.astype(np.float64)
    worn = [PART_NAMES.index(p) for p in ("torso", "hips", "thigh_l", "thigh_r")]
    # cap sleeves 10 cm round the shoulder joints: a strap over each shoulder
    joints = open_model.shape(torch.zeros(1, open_model.num_betas))[1][0].double().numpy()
    shoulders = [joints[open_model.joint_names.index(f"{s}_shoulder")] for s in ("left", "right")]
    cap = np.isin(data.part_labels, [PART_NAMES.index("upper_arm_l"),
                                     PART_NAMES.index("upper_arm_r")]) & \
        (np.linalg.norm(rest[:, None] - np.stack(shoulders)[None], axis=-1).min(1) < 0.1)
    labels = (np.isin(data.part_labels, worn) | cap).astype(np.int64)
    seam = dress_seam(rest, data.part_labels)
    rng = np.random.default_rng(0)
    legs = rest[np.isin(data.part_labels, worn[1:]) & (rest[:, 1] < seam)]
    centre = np.median(legs[:, [0, 2]], axis=0)
    phi = rng.uniform(-np.pi, np.pi, 6000)
    y = rng.uniform(legs[:, 1].min(), seam + 0.02, 6000)
    radius = np.abs(legs[:, [0, 2]] - centre).max() + 0.02
    points = np.stack([centre[0] + radius * np.cos(phi), y, centre[1] + radius * np.sin(phi)], 1)
    config = load_config()
    parts = cut_template(open_model, rest, labels, garments, config.multi_cloth, config.segment,
                         {1: points})
    dress = parts[1]
    assert set(dress.rings) == {"neck", "sleeve_l", "sleeve_r", "hem"}
    from_body = dress.source >= 0
    assert from_body.any() and (~from_body).any()
    assert (rest[dress.source[from_body], 1] >= seam).all()
    assert np.allclose(dress.weights[~from_body, 0], 1.0)
    assert np.allclose(dress.weights[from_body], data.weights[dress.source[from_body]])
    directed = _directed_edges(dress.faces)
    assert len(np.unique(directed, axis=0)) == len(directed)
    _, counts = np.unique(np.sort(directed, 1), axis=0, return_counts=True)
    ring_edges = sum(len(r) for r in dress.rings.values()) + sum(len(lp) for lp in dress.loops)
    assert (counts == 1).sum() == ring_edges and counts.max() == 2
    assert dress.rest[dress.rings["hem"], 1].max() < seam - 0.1
    again = parts_from_arrays(template_arrays(parts, np.zeros(3), 0))[1]
    assert np.array_equal(again.source, dress.source) and set(again.rings) == set(dress.rings)


def test_boundary_pulls_every_ring_vertex_near_a_hem_point_only_both_ways(open_model):
    """E_bound one way (hem point -> nearest ring segment) leaves a stretch of the ring that
    no hem point is nearest to where the cut put it; both ways every ring vertex within the
    radius is pulled to its nearest hem point (weight 1 / boundary_scale)."""
    import dataclasses

    from clothcap_torch.stages.garments.aligner import MultiClothAligner

    rng = np.random.default_rng(3)
    phi = rng.uniform(-np.pi, np.pi, 4000)
    y = rng.uniform(0.5, 0.9, 4000)
    part = skirt_template(np.stack([0.2 * np.cos(phi), y, 0.2 * np.sin(phi)], 1), 1, 24)
    ring = part.rings["hem"]
    verts = torch.as_tensor(part.rest, dtype=torch.float32)
    # hem points 1 cm below a quarter of the ring only
    angle = np.arctan2(part.rest[ring, 2], part.rest[ring, 0])
    quarter = ring[np.abs(angle) < np.pi / 4]
    hems = verts[quarter] - torch.tensor([0.0, 0.01, 0.0])
    result = {}
    for both in (False, True):
        config = dataclasses.replace(load_config().multi_cloth, boundary_both_ways=both)
        aligner = MultiClothAligner(open_model, [part], torch.zeros(1, open_model.num_betas),
                                    config)
        match = aligner._boundary_match(verts, hems, 0, radius=0.05, scale=2.0)
        pts, a, b, t, weights = match
        x = verts.clone().requires_grad_(True)
        grad, = torch.autograd.grad(boundary_term(pts, x, a, b, t, weights), x)
        moved = grad[ring].norm(dim=1) > 0
        result[both] = moved, weights
    one_way, _ = result[False]
    both_ways, weights = result[True]
    near = (torch.cdist(verts[ring], hems).min(1).values < 0.05).numpy()
    assert np.array_equal(both_ways.numpy(), near)       # every ring vertex within the radius
    assert one_way.sum() < both_ways.sum()               # one way: only the hem's segments
    assert torch.allclose(weights[len(hems):], torch.tensor(0.5))
    assert torch.all(weights[:len(hems)] == 1.0)


def test_scan_hem_points_lie_on_the_garment_edge_and_not_where_it_is_hidden():
    rng = np.random.default_rng(1)
    # a flat sheet: garment (1) for x < 0, skin (0) for x > 0.01, an outer garment (2) for
    # y > 0.3 on top of the garment: its edge there is hidden, not a hem
    pts = rng.uniform([-0.3, 0, 0], [0.3, 0.5, 0], (40000, 3))
    labels = np.where(pts[:, 0] < 0, 1, 0)
    labels[(pts[:, 0] > 0) & (pts[:, 0] < 0.01)] = -1
    labels[pts[:, 1] > 0.3] = 2
    cfg = load_config().multi_cloth
    hem = scan_boundary_points(pts, labels, 1, cfg)
    assert len(hem) > 50
    x, y = pts[hem, 0], pts[hem, 1]
    inner = (y > 0.05) & (y < 0.25)             # away from the sheet's own borders
    assert np.abs(x[inner]).max() < 0.02        # on the hem at x = 0, all along it
    assert np.histogram(y[inner], bins=10, range=(0.05, 0.25))[0].min() > 0
    assert not ((x < -0.05) & (y > 0.27)).any()  # not where the outer garment hides it
    # the same edge where the colour is unsure of the skin past it (a patch of the garment
    # given to the class beneath): no hem there, the rest of the hem unchanged
    probabilities = np.zeros((len(pts), 3))
    probabilities[np.arange(len(pts)), np.maximum(labels, 0)] = 1.0
    doubtful = (labels == 0) & (pts[:, 1] < 0.15)
    probabilities[doubtful] = [0.7, 0.3, 0.0]
    sure = colour_sure(labels, probabilities, cfg)
    assert sure.sum() == (labels >= 0).sum() - doubtful.sum()
    kept = scan_boundary_points(pts, labels, 1, cfg, sure=sure)
    assert not (pts[kept, 1] < 0.12).any()
    assert set(hem[pts[hem, 1] > 0.18]) <= set(kept)
    # a hem faces out of its garment through the ring: the sheet's ring runs along x = 0 and
    # the garment lies at x < 0, so it opens towards +x; the same edge facing back in (the
    # inner sheet seen through a sleeve's opening) is no hem
    ring = np.c_[np.zeros(20), np.linspace(0, 0.3, 20), np.zeros(20)]
    facing = scan_boundary_points(pts, labels, 1, cfg, openings=[(ring, np.array([1., 0, 0]))])
    along = hem[(pts[hem, 1] > 0.05) & (pts[hem, 1] < 0.25)]   # away from the sheet's corners
    assert set(along) <= set(facing) <= set(hem)
    back = scan_boundary_points(pts, labels, 1, cfg, openings=[(ring, np.array([-1., 0, 0]))])
    assert not np.isin(along, back).any() and len(back) < 0.05 * len(hem)
    # the opening of a ring: from the garment beside it out through its centre
    theta = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    tube = np.concatenate([np.c_[0.05 * np.cos(theta), np.full(24, y), 0.05 * np.sin(theta)]
                           for y in np.linspace(0, 0.2, 11)])      # a sleeve along +y
    (_, out), = ring_openings(tube, {"hem": np.arange(24)})        # its ring at y = 0
    assert np.allclose(out, [0, -1, 0], atol=1e-9)


def test_cloth_labels_follow_a_confident_colour_and_drop_a_doubtful_one():
    cfg = load_config().multi_cloth
    labels = np.array([0, 1, 1, -1, -1, 2])
    probabilities = np.array([[0.9, 0.1, 0.0],    # agrees: kept
                              [0.95, 0.05, 0.0],  # skin labelled 1, colour sure: skin
                              [0.6, 0.3, 0.1],    # disagrees, colour unsure: dropped
                              [0.0, 0.97, 0.03],  # unlabelled, colour sure: 1
                              [0.4, 0.4, 0.2],    # unlabelled, unsure: stays -1
                              [0.1, 0.3, 0.6]])   # agrees (0.6 >= 0.5): kept
    out = cloth_labels(labels, probabilities, cfg)
    assert out.tolist() == [0, 0, -1, 1, -1, 2]
    assert cloth_labels(labels, None, cfg) is labels


def test_a_colour_relabel_holds_only_within_reach_of_its_part():
    """A point its colour moved to another class keeps it only where a vertex of that class's
    part lies within the radius (a shirt seen inside a jacket's cuff, the shirt tracked only
    down the front, is dropped); a point its segmentation labelled is never dropped."""
    points = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.3, 0.0, 0.0], [0.01, 0.0, 0.0]])
    segmented = np.array([2, 2, 1, 1])
    relabelled = np.array([1, 1, 1, -1])       # 0 and 1 moved to class 1, 3 dropped by colour
    parts = {0: np.array([[0.3, 0.03, 0.0]]), 1: np.array([[0.0, 0.02, 0.0]]),
             2: np.zeros((0, 3))}
    out = within_reach(points, segmented, relabelled, parts, radius=0.05)
    assert out.tolist() == [1, -1, 1, -1]
    assert within_reach(points, segmented, relabelled, parts, radius=0.5).tolist() == [1, 1, 1, -1]
    assert within_reach(points, segmented, np.array([0, 0, 1, -1]), parts, 0.05).tolist() == [
        -1, 0, 1, -1]                          # 0 lies 0.3 m from the skin's vertex: dropped


def test_posing_parts_matches_the_body_model_and_unposes_back(open_model):
    model = open_model
    gen = torch.Generator().manual_seed(3)
    betas = 0.5 * torch.randn(1, model.num_betas, generator=gen)
    pose = 0.2 * torch.randn(1, 3 * model.num_joints, generator=gen)
    transl = torch.tensor([[0.1, 0.0, -0.2]])
    ids = torch.arange(0, model.num_vertices, 7)
    shaped, _ = model.shape(betas)
    weights = model.weights[ids]
    posed = model.pose_points(shaped[:, ids], weights, ids, betas, pose, transl)
    full = model(betas, pose, transl).vertices[:, ids]
    assert torch.allclose(posed, full, atol=1e-5)
    back = model.unpose_points(posed, weights, ids, betas, pose, transl)
    assert torch.allclose(back, shaped[:, ids], atol=1e-4)


# ----- the stage, end to end ------------------------------------------------------------------
@pytest.fixture(scope="module")
def tracked_100k(open_model, tmp_path_factory):
    """A 4-frame tshirt_longpants sequence of 100k points, aligned, segmented and tracked:
    ``(sequence, output folder, model)``. 100k points per frame is the low end of real 4D
    scans; on the 30k-point sequence of the other tests the hem test finds ~5 hem points along
    an ankle, too few to place a ring within 8 mm (measured 8.8-10.8 mm there)."""
    from clothcap_torch.config import SynthConfig
    from clothcap_torch.stages.align.driver import align_sequence
    from clothcap_torch.synth import synthesize

    root = tmp_path_factory.mktemp("dense")
    seq, out = root / "seq", root / "out"
    synthesize(seq, SynthConfig(garments="tshirt_longpants", frames=4, points=100_000, seed=2))
    align_sequence(seq, out, open_model, load_config(), workers=0)
    assert main(["segment", str(out), "--garments", "tshirt_longpants"]) == 0
    assert main(["track-garments", str(out)]) == 0
    return seq, out, open_model


def test_multi_cloth_against_ground_truth(tracked_100k):
    """The issue's bounds per frame: scan-to-mesh, visible rings, flips, penetration, drift."""
    seq, out, model = tracked_100k
    metrics = evaluate_garments(out, seq, model)
    assert metrics["frames_evaluated"] == 4
    assert metrics["hidden_rings"] == ["longpants__waist"]
    for frame in metrics["frames"]:
        for part in ("skin", "tshirt", "longpants"):
            assert frame[f"scan_to_mesh_mm_{part}"] <= 2.5, frame
        for key, value in frame.items():
            if key.startswith("ring_error_mm_") and key != "ring_error_mm_longpants__waist":
                assert value <= 8.0, (key, frame)
        for garment in ("tshirt", "longpants"):
            assert frame[f"flipped_faces_{garment}"] == 0
            assert frame[f"penetration_ok_{garment}"] >= 0.99
            assert frame[f"drift_mm_{garment}"] <= 10.0


def test_a_dress_and_shoes_end_to_end(open_model, tmp_path):
    """A dress over shoes, 2 frames of 30k points, through alignment, segmentation and
    multi-cloth: the dress is one part, its top cut from the body and its skirt a template of
    its own, fitted within 2.5 mm with its hem within 8 mm; the shoes reach their soles."""
    from clothcap_torch.config import SynthConfig
    from clothcap_torch.synth import synthesize

    seq, out = tmp_path / "seq", tmp_path / "out"
    synthesize(seq, SynthConfig(garments="dress_shoes", frames=2, points=30_000, seed=0))
    assert main(["run", str(seq), "--garments", "dress_shoes", "--out", str(out)]) in (0, 1)
    with np.load(out / ARTIFACTS["template"]["path"]) as data:
        dress = {p.name: p for p in parts_from_arrays(dict(data))}["upper"]
    assert (dress.source >= 0).any() and (dress.source < 0).any()
    assert set(dress.rings) == {"neck", "sleeve_l", "sleeve_r", "hem"}
    metrics = evaluate_garments(out, seq, open_model)
    assert metrics["frames_evaluated"] == 2
    for frame in metrics["frames"]:
        assert frame["scan_to_mesh_mm_upper"] <= 2.5, frame
        assert frame["scan_to_mesh_mm_shoe"] <= 4.0, frame     # 8.5 held like the feet
        assert frame["ring_error_mm_upper__hem"] <= 8.0, frame
        assert frame["flipped_faces_upper"] == 0


def test_outputs_follow_the_schema_resume_and_round_trip(tracked):
    seq, out, model = tracked
    run = json.loads((out / "garments" / "run.json").read_text())
    validate(run, "run", "garments/run.json")
    assert run["stages"] == ["track_garments"]
    with np.load(out / ARTIFACTS["template"]["path"]) as data:
        parts = parts_from_arrays(dict(data))
    assert [p.name for p in parts] == ["skin", "longpants", "tshirt"]
    assert set(parts[2].rings) == {"neck", "waist", "sleeve_l", "sleeve_r"}
    for frame in run["frames"]:
        with np.load(out / ARTIFACTS["garments"]["path"].format(frame=frame["frame_id"])) as d:
            for p in parts:
                assert d[f"{p.name}__vertices"].shape == p.rest.shape
        for p in parts:   # one PLY per part, in template vertex order
            path = out / ARTIFACTS["part_mesh"]["path"].format(frame=frame["frame_id"],
                                                              part=p.name)
            assert path.is_file()
    before = (out / "garments" / "frames" / "frame_000003.npz").read_bytes()
    again = track_garments_sequence(out, model, load_config(), workers=0)
    assert again["done"] == [] and again["skipped"] == [0, 1, 2, 3]
    assert (out / "garments" / "frames" / "frame_000003.npz").read_bytes() == before


def test_tracking_starts_from_the_single_mesh_pose_unless_it_lost_the_body(tracked, tmp_path):
    _, out, model = tracked
    run = json.loads((out / "garments" / "run.json").read_text())
    for frame in run["frames"][1:]:      # a slow sequence: the single mesh's pose is as good
        assert frame["metrics"]["pose_start_single_mesh"] == 1.0
        assert 0.8 < frame["metrics"]["pose_start_cost_ratio"] <= 1.08
    # the single mesh "loses" the body in frame 2: its root turned by 0.6 rad
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("garments"))
    fit = copy / "alignment" / "frames" / "frame_000002.npz"
    with np.load(fit) as data:
        arrays = dict(data)
    arrays["pose"] = arrays["pose"].copy()
    arrays["pose"][1] += 0.6
    np.savez(fit, **arrays)
    assert main(["track-garments", str(copy)]) == 0
    frames = json.loads((copy / "garments" / "run.json").read_text())["frames"]
    assert frames[2]["metrics"]["pose_start_single_mesh"] == 0.0
    assert frames[2]["metrics"]["pose_start_cost_ratio"] > 1.08
    assert frames[3]["metrics"]["pose_start_single_mesh"] == 1.0
    for part in ("tshirt", "longpants"):
        assert frames[2]["metrics"][f"{part}__scan_to_mesh_mean_mm"] < 2.5


def test_the_spine_evenness_removes_a_twist_the_parts_data_leave_free(tracked):
    """Stage 2's pose rounds see the longpants only and start from a pose whose upper two
    spine joints turn against each other by 0.1 rad about the vertical, and whose knees are
    bent 0.05 rad off: nothing in the data moves the spine. Without the evenness term the
    twist is kept; with it the two turn alike again, and the knees, which the data determine,
    come back alike either way."""
    from dataclasses import replace

    from clothcap_torch.stages.garments.aligner import ClothState, FrameData, MultiClothAligner
    from clothcap_torch.stages.garments.driver import _load_state

    _, out, model = tracked
    with np.load(out / ARTIFACTS["template"]["path"]) as data:
        arrays = dict(data)
    joint = {name: i for i, name in enumerate(model.joint_names)}
    upper, legs = [joint["spine2"], joint["spine3"]], [
        joint[n] for n in ("left_hip", "right_hip", "left_knee", "right_knee")]
    found, knees = {}, {}
    for weight in (0.0, 1.0):
        config = replace(load_config().multi_cloth, w_spine_evenness=weight, track_sigmas=(),
                         track_boundary_radii=())
        aligner = MultiClothAligner(model, parts_from_arrays(arrays),
                                    torch.as_tensor(arrays["betas"])[None], config)
        aligner.templated = True
        previous = _load_state(out, 1, aligner)
        truth = previous.pose.reshape(-1, 3)
        with torch.no_grad():
            posed = aligner.packed.split(aligner.pose(aligner.rest, previous.pose,
                                                      previous.transl)[0])
        points = [v if part.name == "longpants" else v[:0]
                  for part, v in zip(aligner.parts, posed)]
        frame = FrameData(points, 1.0, 1.0, [None] * len(points), points)
        twisted = previous.pose.clone().reshape(1, -1, 3)
        twisted[0, upper[0], 1] += 0.05
        twisted[0, upper[1], 1] -= 0.05
        twisted[0, legs[2:], 0] += 0.05
        start = ClothState(twisted.reshape(1, -1), previous.transl, previous.vertices)
        pose = aligner.track_frame(frame, start).pose.reshape(-1, 3).detach()
        knees[weight] = pose[legs[2:], 0] - truth[legs[2:], 0]
        assert knees[weight].abs().max() < 0.03, weight    # from 0.05
        found[weight] = float(pose[upper[0], 1] - pose[upper[1], 1])
    initial = float(truth[upper[0], 1] - truth[upper[1], 1]) + 0.1
    assert found[0.0] == pytest.approx(initial, abs=1e-4)
    assert abs(found[1.0]) < 0.1 * abs(initial)
    assert torch.allclose(knees[0.0], knees[1.0], atol=2e-3)


def test_spine_joints_the_model_lacks_stop_the_run_before_it_writes(tracked, tmp_path, capsys):
    _, out, _ = tracked
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    before = {p: p.read_bytes() for p in (copy / "garments").rglob("*") if p.is_file()}
    assert main(["track-garments", str(copy), "--force",
                 "--set", "multi_cloth.spine_joints=[spine1, chest]"]) == 2
    err = capsys.readouterr().err
    assert "no spine joints ['chest']" in err and "Fix:" in err
    after = {p: p.read_bytes() for p in (copy / "garments").rglob("*") if p.is_file()}
    assert after == before


def test_spine_joints_the_model_lacks_are_an_error(open_model):
    from dataclasses import replace

    from clothcap_torch.stages.garments.aligner import spine_chain
    from clothcap_torch.stages.garments.template import MultiClothError

    config = load_config().multi_cloth
    chain = spine_chain(open_model, config)
    assert [open_model.joint_names[i] for i in chain] == ["spine1", "spine2", "spine3"]
    with pytest.raises(MultiClothError, match="no spine joints"):
        spine_chain(open_model, replace(config, spine_joints=("spine1", "chest")))
    assert len(spine_chain(open_model, replace(config, spine_joints=("chest",),
                                               w_spine_evenness=0.0))) == 0


def test_an_interrupted_run_resumes_to_the_same_result(tracked, tmp_path):
    _, out, model = tracked
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    frames = copy / "garments" / "frames"
    before = {k: (frames / f"frame_{k:06d}.npz").read_bytes() for k in (2, 3)}
    for k in (2, 3):   # as if killed during frame 2
        for path in frames.glob(f"frame_{k:06d}*"):
            path.unlink()
    run_path = copy / "garments" / "run.json"
    run = json.loads(run_path.read_text())
    run["frames"][2:] = [{"frame_id": k, "status": "pending"} for k in (2, 3)]
    run_path.write_text(json.dumps(run))
    result = track_garments_sequence(copy, model, load_config(), workers=0)
    assert result["skipped"] == [0, 1] and result["done"] == [2, 3]
    for k in (2, 3):   # the warm start (pose and its change) comes back from disk exactly
        assert (frames / f"frame_{k:06d}.npz").read_bytes() == before[k]


def test_a_run_killed_before_its_template_frame_was_recorded_starts_over(tracked, tmp_path):
    """Killed after writing the template and frame 0's files but before run.json said so (the
    kill test of tests/test_batch.py found this once): the resume makes the template again."""
    _, out, model = tracked
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    frames = copy / "garments" / "frames"
    before = (frames / "frame_000001.npz").read_bytes()
    for k in (1, 2, 3):
        for path in frames.glob(f"frame_{k:06d}*"):
            path.unlink()
    run_path = copy / "garments" / "run.json"
    run = json.loads(run_path.read_text())
    run["frames"] = [{"frame_id": k, "status": "pending"} for k in range(4)]
    run_path.write_text(json.dumps(run))
    result = track_garments_sequence(copy, model, load_config(), workers=0)
    assert result["skipped"] == [] and result["done"] == [0, 1, 2, 3]
    assert (frames / "frame_000001.npz").read_bytes() == before


def test_a_corrupt_segmentation_fails_its_frame_only(segmented, tmp_path):
    _, out, model = segmented
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("garments"))
    broken = copy / "segmentation" / "frames" / "frame_000002.npz"
    broken.write_bytes(broken.read_bytes()[:100])
    result = track_garments_sequence(copy, model, load_config(), workers=0)
    assert result["failed"] == [2] and result["done"] == [0, 1, 3]
    run = json.loads((copy / "garments" / "run.json").read_text())
    assert "cannot be read" in run["frames"][2]["error"]
    assert "clothcap segment" in run["frames"][2]["error"]
    assert not (copy / "garments" / "frames" / "frame_000002.npz").exists()
    assert (copy / "garments" / "frames" / "frame_000003.npz").is_file()


def test_a_template_frame_whose_labels_rest_on_the_prior_alone_is_refused(segmented, tmp_path,
                                                                          capsys):
    """The template frame's segmentation records that colour and offset tell the t-shirt from
    skin no better than 0.1 (as for a beige top segmented without geometry, measured in
    tests/test_segmentation_geometry.py): the stage stops with an error naming the t-shirt,
    writes no template, and goes on only when told to accept the labels."""
    _, out, model = segmented
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("garments"))
    run_path = copy / "segmentation" / "run.json"
    run = json.loads(run_path.read_text())
    metrics = run["frames"][0]["metrics"]
    assert metrics["label_evidence_tshirt"] > 0.9 and metrics["label_evidence_longpants"] > 0.9
    metrics.update(label_evidence_tshirt=0.1, colour_confusion_tshirt=0.45)
    run_path.write_text(json.dumps(run))
    assert main(["track-garments", str(copy)]) == 2
    err = capsys.readouterr().err
    assert "labels in doubt: tshirt;" in err and "longpants" not in err.split("Fix:")[0]
    assert "accept_labels_in_doubt=true" in err
    assert not (copy / "garments" / "template.npz").exists()
    assert not list((copy / "garments").glob("frames/*.npz"))
    del metrics["label_evidence_tshirt"]         # a segmentation of an earlier release
    run_path.write_text(json.dumps(run))
    with pytest.raises(ClothCapError, match="records no label evidence"):
        track_garments_sequence(copy, model, load_config(), workers=0)
    garments = load_garment_config("tshirt_longpants")
    accept = load_config(overrides=["multi_cloth.accept_labels_in_doubt=true"])
    assert check_template_labels(copy, run["frames"][0], garments, accept) is None


def test_track_garments_needs_a_segmentation(aligned, tmp_path):
    _, out, model, _ = aligned
    with pytest.raises(ClothCapError, match="no run.json"):
        track_garments_sequence(tmp_path, model, load_config())
    assert main(["track-garments", str(tmp_path / "nothing")]) == 2


def test_the_generator_makes_a_skirt_on_the_root_joint(tmp_path):
    from clothcap_torch.config import SynthConfig
    from clothcap_torch.synth import synthesize

    synthesize(tmp_path / "s", SynthConfig(garments="tshirt_skirt", frames=1, points=20000))
    gt = json.loads((tmp_path / "s" / "ground_truth" / "gt.json").read_text())
    skirt = next(g for g in gt["garments"] if g["name"] == "skirt")
    assert skirt["type"] == "skirt" and skirt["rings"] == ["hem", "waist"]
    with np.load(tmp_path / "s" / "ground_truth" / "frames" / "frame_000000.npz") as frame:
        labels = frame["labels"]
        assert (labels == load_garment_config("tshirt_skirt").label_names.index("skirt")
                ).mean() > 0.1
