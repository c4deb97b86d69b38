"""What a 4D scanner records of a scene of layered surfaces.

A ring of virtual cameras (8 azimuths x 3 heights, looking at the subject) sees a surface point
when it faces the camera (within 78 deg of the view ray) and nothing lies in front of it. The
test uses per-camera depth buffers splatted from dense samples of every surface, one buffer per
layer (body, then each garment's inner and outer sheet, inner to outer): a point must be within
a slope-dependent tolerance of the nearest depth (self-occlusion, the arm in front of the torso)
and strictly in front of every layer outside its own (sampling holes filled), so cloth hides the
body under it except where a camera looks in through a sleeve or a hem. Body points deeper than
6 cm under a garment, and inner-sheet points deeper than 10 cm into their garment, cannot be
seen through any opening and are skipped. Soles, armpits and the crotch come out as holes.

Visible points get depth noise along the view ray of the camera that sees them best, a few
outliers float around the subject, and colour is albedo (skin tone, garment patterns) under a
moving light, plus camera noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.ndimage import convolve, minimum_filter

COS_MAX_VIEW_ANGLE = math.cos(math.radians(78.0))


@dataclass
class Surface:
    """One posed surface of the scene.

    Attributes:
        vertices (n, 3) posed, metres; faces (f, 3);
        label: class of its points (0 skin, 1.. garments);
        layer: occlusion layer, 0 body, increasing outwards;
        surface_id: index written to the ground truth;
        two_sided: (f,) bool, faces seen from both sides (the rim of a hem);
        depth_under: (n,) how deep each vertex lies under an outer garment or inside its own
            garment (m, > 0 deeper); points deeper than ``max_depth`` are never seen;
        max_depth: see above (inf: no limit);
        albedo_coords: (n, 3) rest-pose coordinates that the colour pattern is a function of.
    """

    vertices: np.ndarray
    faces: np.ndarray
    label: int
    layer: int
    surface_id: int
    two_sided: np.ndarray
    depth_under: np.ndarray
    max_depth: float
    albedo_coords: np.ndarray


@dataclass
class Samples:
    points: np.ndarray        # (n, 3)
    normals: np.ndarray       # (n, 3) unit face normals
    surface: np.ndarray       # (n,) index into the surface list
    face: np.ndarray          # (n,) face of that surface
    bary: np.ndarray          # (n, 3)
    two_sided: np.ndarray     # (n,) bool


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    return cross / np.maximum(2 * area, 1e-15)[:, None], area


def sample_surfaces(surfaces: list[Surface], count: int, rng: np.random.Generator) -> Samples:
    """``count`` points uniform by area over the faces each surface can show."""
    parts = []
    for s_index, surf in enumerate(surfaces):
        normals, area = _face_normals(surf.vertices, surf.faces)
        usable = surf.depth_under[surf.faces].min(1) <= surf.max_depth
        parts.append((s_index, normals, np.where(usable, area, 0.0)))
    total = sum(p[2].sum() for p in parts)
    pts, nrm, sid, fid, bar, two = [], [], [], [], [], []
    for s_index, normals, area in parts:
        surf = surfaces[s_index]
        n = int(round(count * area.sum() / total))
        if n == 0:
            continue
        faces = rng.choice(len(area), size=n, p=area / area.sum())
        r1, r2 = rng.random(n), rng.random(n)
        s1 = np.sqrt(r1)
        bary = np.stack([1 - s1, s1 * (1 - r2), s1 * r2], 1)
        tri = surf.vertices[surf.faces[faces]]
        pts.append(np.einsum("nk,nkj->nj", bary, tri))
        nrm.append(normals[faces])
        sid.append(np.full(n, s_index))
        fid.append(faces)
        bar.append(bary)
        two.append(surf.two_sided[faces])
    return Samples(np.concatenate(pts), np.concatenate(nrm), np.concatenate(sid),
                   np.concatenate(fid), np.concatenate(bar), np.concatenate(two))


@dataclass
class Camera:
    position: np.ndarray      # (3,)
    rotation: np.ndarray      # (3, 3) rows: right, up, forward (world -> camera)
    focal: float              # pixels
    size: int                 # square image, pixels


def camera_ring(target: np.ndarray, floor_y: float, pixel_size: float,
                radius: float = 2.2, azimuths: int = 8, rotation: float = 0.0,
                heights: tuple[float, ...] = (0.35, 1.05, 1.8),
                half_extent: float = 1.3) -> list[Camera]:
    """Cameras on a ring around ``target`` at ``heights`` above the floor, looking at it; the
    image covers +-``half_extent`` m at the target with pixels of ``pixel_size`` m there."""
    cams = []
    for h in heights:
        for k in range(azimuths):
            angle = rotation + (k + 0.5 * (h > 1.0)) * 2 * math.pi / azimuths
            pos = target + np.array([radius * math.sin(angle), 0.0, radius * math.cos(angle)])
            pos[1] = floor_y + h
            forward = target - pos
            distance = float(np.linalg.norm(forward))
            forward /= distance
            right = np.cross(forward, [0.0, 1.0, 0.0])
            right /= np.linalg.norm(right)
            up = np.cross(right, forward)
            size = int(math.ceil(2 * half_extent / pixel_size))
            cams.append(Camera(pos, np.stack([right, up, forward]), distance / pixel_size, size))
    return cams


def _project(cam: Camera, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    local = (points - torch.as_tensor(cam.position, dtype=points.dtype)) @ torch.as_tensor(
        cam.rotation.T, dtype=points.dtype)
    depth = local[:, 2]
    u = torch.round(cam.focal * local[:, 0] / depth + cam.size / 2).long()
    v = torch.round(-cam.focal * local[:, 1] / depth + cam.size / 2).long()
    inside = (u >= 0) & (u < cam.size) & (v >= 0) & (v < cam.size) & (depth > 0.1)
    pixel = torch.where(inside, v * cam.size + u, torch.full_like(u, -1))
    return pixel, depth


def fill_sampling_holes(depth: np.ndarray) -> np.ndarray:
    """Fill empty pixels (inf) that at least 6 of their 8 neighbours cover with the nearest
    neighbouring depth: holes left by random sampling close, real openings (wider than a pixel)
    and silhouettes stay."""
    covered = np.isfinite(depth)
    neighbours = convolve(covered.astype(np.int32), np.ones((3, 3), np.int32),
                          mode="constant") - covered
    fill = ~covered & (neighbours >= 6)
    out = depth.copy()
    out[fill] = minimum_filter(depth, size=3, mode="nearest")[fill]
    return out


def visibility(cameras: list[Camera], occluders: Samples, occluder_layer: np.ndarray,
               candidates: Samples, candidate_layer: np.ndarray, num_layers: int,
               pixel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Which candidates some camera sees, and the index of the camera that sees each best
    (-1 where none does)."""
    occ = torch.as_tensor(occluders.points, dtype=torch.float32)
    occ_layer = torch.as_tensor(occluder_layer)
    cand = torch.as_tensor(candidates.points, dtype=torch.float32)
    cand_layer = torch.as_tensor(candidate_layer)
    normals = torch.as_tensor(candidates.normals, dtype=torch.float32)
    two_sided = torch.as_tensor(candidates.two_sided)
    best_cos = torch.full((len(cand),), -1.0)
    best_cam = torch.full((len(cand),), -1, dtype=torch.long)
    for c_index, cam in enumerate(cameras):
        n_pix = cam.size * cam.size
        pix, depth = _project(cam, occ)
        ok = pix >= 0
        buffers = torch.full((num_layers * n_pix,), float("inf"))
        buffers.scatter_reduce_(0, (occ_layer[ok] * n_pix + pix[ok]), depth[ok], "amin")
        buffers = buffers.reshape(num_layers, cam.size, cam.size).numpy()
        nearest = buffers.min(0).reshape(-1)
        # min over the layers strictly outside each layer, sampling holes filled
        outside = np.full_like(buffers, np.inf)
        for layer in range(num_layers - 2, -1, -1):
            outside[layer] = np.minimum(outside[layer + 1], buffers[layer + 1])
        outside = np.stack([fill_sampling_holes(o) for o in outside])
        outside = torch.as_tensor(outside.reshape(num_layers, -1))
        nearest = torch.as_tensor(nearest)

        cpix, cdepth = _project(cam, cand)
        to_cam = torch.as_tensor(cam.position, dtype=torch.float32) - cand
        cos = (normals * to_cam).sum(1) / to_cam.norm(dim=1)
        cos = torch.where(two_sided, cos.abs(), cos)
        valid = (cpix >= 0) & (cos > COS_MAX_VIEW_ANGLE)
        safe_pix = cpix.clamp(min=0)
        tan = torch.sqrt(1 - cos.clamp(max=1) ** 2) / cos.clamp(min=COS_MAX_VIEW_ANGLE)
        tol = 0.002 + pixel_size * (0.75 + tan)
        seen = valid & (cdepth <= nearest[safe_pix] + tol) & (
            cdepth < outside[cand_layer, safe_pix])
        better = seen & (cos > best_cos)
        best_cos = torch.where(better, cos, best_cos)
        best_cam = torch.where(better, torch.full_like(best_cam, c_index), best_cam)
    return (best_cam >= 0).numpy(), best_cam.numpy()


def shade(albedo: np.ndarray, normals: np.ndarray, light: np.ndarray,
          rng: np.random.Generator, ambient: float = 0.45, noise: float = 2.5) -> np.ndarray:
    """uint8 sRGB colours: albedo (n, 3) in [0, 1] under a directional light plus ambient,
    with Gaussian camera noise of ``noise`` grey levels."""
    lambert = np.clip(normals @ light, 0.0, 1.0)
    lit = albedo * (ambient + (1 - ambient) * lambert)[:, None]
    rgb = 255.0 * lit + rng.normal(scale=noise, size=lit.shape)
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8)
