"""PNG previews of a scan frame: front and side views, coloured by scan colour or by label.

Points are splatted orthographically with a depth buffer (nearest point wins) and lit by their
depth, so shapes read without a mesh; views look along -Z (front) and -X (side) of the library
frame (+Y up), or along the subject's own facing when ``facing_yaw`` is given.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import ClothCapError
from ..io.layout import artifact_path
from ..io.writer import atomic_path
from ..segmentation.palette import label_colours

def render_points(points: np.ndarray, colors: np.ndarray, view_yaw: float,
                  size: int = 512, extent: float | None = None) -> np.ndarray:
    """(size, size, 3) uint8 image of points seen from the direction ``view_yaw`` (rad about
    +Y; 0 looks at the +Z side)."""
    c, s = math.cos(view_yaw), math.sin(view_yaw)
    x = c * points[:, 0] - s * points[:, 2]
    depth = -(s * points[:, 0] + c * points[:, 2])  # smaller = nearer the viewer
    y = points[:, 1]
    centre = np.array([(x.max() + x.min()) / 2, (y.max() + y.min()) / 2])
    extent = extent or 1.05 * max(np.ptp(x), np.ptp(y)) / 2
    scale = (size / 2) / extent
    u = np.round((x - centre[0]) * scale + size / 2).astype(int)
    v = np.round((centre[1] - y) * scale + size / 2).astype(int)
    ok = (u >= 0) & (u < size - 1) & (v >= 0) & (v < size - 1)
    image = np.full((size, size, 3), 255, dtype=np.uint8)
    zbuf = np.full(size * size, np.inf)
    owner = np.full(size * size, -1)
    idx = np.flatnonzero(ok)
    order = idx[np.argsort(-depth[idx])]  # far to near: nearer points overwrite
    for du in (0, 1):
        for dv in (0, 1):
            pix = (v[order] + dv) * size + u[order] + du
            owner[pix] = order
            zbuf[pix] = depth[order]
    hit = owner >= 0
    shade = np.ones(size * size)
    if hit.any():
        z = zbuf[hit]
        shade[hit] = 1.0 - 0.35 * (z - z.min()) / max(np.ptp(z), 1e-9)
    flat = image.reshape(-1, 3)
    flat[hit] = np.clip(colors[owner[hit]] * shade[hit, None], 0, 255).astype(np.uint8)
    return image


def preview_image(points: np.ndarray, colors: np.ndarray, facing_yaw: float = 0.0,
                  size: int = 512) -> np.ndarray:
    """Front and side views side by side, (size, 2 size, 3) uint8."""
    extent = 1.05 * max(np.ptp(points[:, 1]), 1e-3) / 2
    front = render_points(points, colors, facing_yaw, size, extent)
    side = render_points(points, colors, facing_yaw + math.pi / 2, size, extent)
    return np.concatenate([front, side], axis=1)


def save_png(path: str | Path, image: np.ndarray) -> None:
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(image).save(tmp, format="PNG")


def contact_sheet(out: Path, retargeting: str, names: list[str], frame_id: int,
                  garments: list[str], columns: int = 10, size: int = 160) -> np.ndarray:
    """(rows size, columns size, 3) uint8: each dressed body ``names`` of the retargeting
    ``retargeting`` in ``out`` at ``frame_id``, front view, garments in their captured colours
    over a grey body."""
    import trimesh

    tiles = []
    for name in names:
        pts, cols = [], []
        where = {"name": retargeting, "target": name}
        body = trimesh.load(artifact_path(out, "retarget", "dressed_body", frame_id, **where),
                            process=False)
        p, _ = trimesh.sample.sample_surface(body, 12000, seed=0)
        pts.append(p)
        cols.append(np.full((len(p), 3), 200.0))
        for g in garments:
            mesh = trimesh.load(artifact_path(out, "retarget", "dressed_garment", frame_id,
                                              garment=g, **where), process=False)
            p, face = trimesh.sample.sample_surface(mesh, 24000, seed=0)
            pts.append(p)
            colours = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.float64)
            cols.append(colours[mesh.faces[face]].mean(1))
        points, colours = np.concatenate(pts), np.concatenate(cols)
        tiles.append(render_points(points, colours, 0.0, size, extent=1.0))  # one scale
    rows = (len(tiles) + columns - 1) // columns
    sheet = np.full((rows * size, columns * size, 3), 255, np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        sheet[r * size:(r + 1) * size, c * size:(c + 1) * size] = tile
    return sheet


def parts_over_scan(scan_points, garments_out, frame_id: int):
    """Every tenth scan point in grey with the vertices of every tracked part (clothcap
    track-garments in ``garments_out``) in its class colour on top: ``(points, colours)``."""
    if garments_out is None:
        raise ClothCapError("--color parts needs --garments OUT",
                            fix="pass the output folder of clothcap track-garments")
    path = artifact_path(garments_out, "track_garments", "garments", frame_id)
    if not path.is_file():
        raise ClothCapError(f"no multi-cloth alignment of frame {frame_id} in {garments_out}",
                            fix="run `clothcap track-garments` first")
    with np.load(artifact_path(garments_out, "track_garments", "template")) as template:
        names = [str(n) for n in template["part_names"]]
        labels = template["part_labels"]
    with np.load(path) as data:
        parts = [data[f"{n}__vertices"] for n in names]
    scan_points = scan_points[::10]   # a sparse veil of scan points, the parts show through
    grey = np.tile(np.array([225, 225, 232], dtype=np.uint8), (len(scan_points), 1))
    colours = [grey] + [label_colours(np.full(len(v), lab)) for v, lab in zip(parts, labels)]
    return np.concatenate([scan_points] + parts), np.concatenate(colours)
