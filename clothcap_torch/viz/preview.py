"""PNG previews of a scan frame (front and side views, coloured by scan colour or by label) and
of meshes (the contact sheet of dressed bodies).

Points are splatted orthographically with a depth buffer (each pixel shows the nearest point
that covers it) and lit by their depth, so shapes read without a mesh; meshes are sampled
densely on their faces and lit by their face normals (:func:`render_meshes`). Views look along
-Z (front) and -X (side) of the library frame (+Y up), or along the subject's own facing when
``facing_yaw`` is given.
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
                  size: int = 512, extent: float | None = None,
                  centre_of: np.ndarray | None = None, depth_shading: bool = True
                  ) -> np.ndarray:
    """(size, size, 3) uint8 image of points seen from the direction ``view_yaw`` (rad about
    +Y; 0 looks at the +Z side), centred on ``centre_of`` (default: the points), darker with
    depth unless ``depth_shading`` is off (colours already shaded)."""
    c, s = math.cos(view_yaw), math.sin(view_yaw)
    x = c * points[:, 0] - s * points[:, 2]
    depth = -(s * points[:, 0] + c * points[:, 2])  # smaller = nearer the viewer
    y = points[:, 1]
    frame = points if centre_of is None else centre_of
    fx = c * frame[:, 0] - s * frame[:, 2]
    centre = np.array([(fx.max() + fx.min()) / 2, (frame[:, 1].max() + frame[:, 1].min()) / 2])
    extent = extent or 1.05 * max(np.ptp(x), np.ptp(y)) / 2
    scale = (size / 2) / extent
    u = np.round((x - centre[0]) * scale + size / 2).astype(int)
    v = np.round((centre[1] - y) * scale + size / 2).astype(int)
    ok = (u >= 0) & (u < size - 1) & (v >= 0) & (v < size - 1)
    image = np.full((size, size, 3), 255, dtype=np.uint8)
    zbuf = np.full(size * size, np.inf)
    owner = np.full(size * size, -1)
    idx = np.flatnonzero(ok)
    # each point covers its pixel and the three right of and below it; each pixel shows the
    # nearest point that covers it (one depth test over all four offsets)
    pix = np.concatenate([(v[idx] + dv) * size + u[idx] + du for du in (0, 1) for dv in (0, 1)])
    who = np.tile(idx, 4)
    order = np.lexsort((depth[who], pix))       # by pixel, nearest first
    first = np.ones(len(order), dtype=bool)
    first[1:] = pix[order][1:] != pix[order][:-1]
    win = order[first]
    owner[pix[win]] = who[win]
    zbuf[pix[win]] = depth[who[win]]
    hit = owner >= 0
    shade = np.ones(size * size)
    if hit.any() and depth_shading:
        z = zbuf[hit]
        shade[hit] = 1.0 - 0.35 * (z - z.min()) / max(np.ptp(z), 1e-9)
    flat = image.reshape(-1, 3)
    flat[hit] = np.clip(colors[owner[hit]] * shade[hit, None], 0, 255).astype(np.uint8)
    return image


def mesh_samples(vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray,
                 spacing: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points on the mesh, area-weighted, about one per ``spacing`` (m) squared of area
    (trimesh's sampler), with their face's colour (the mean of its vertices' ``colours``
    (V, 3)) and unit normal: ``(points (M, 3), colours (M, 3), normals (M, 3))``."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    count = max(1, int(np.ceil(mesh.area / spacing ** 2)))
    points, face = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(points), colours[faces[face]].mean(1), mesh.face_normals[face]


def render_meshes(meshes: list[tuple[np.ndarray, np.ndarray, np.ndarray]], view_yaw: float,
                  size: int = 512, extent: float | None = None,
                  points: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(size, size, 3) uint8 image of the meshes ``(vertices (V, 3), faces (F, 3), colours
    (V, 3) 0-255)`` seen from ``view_yaw`` (as :func:`render_points`), shaded: each face lit by
    a light from the viewer's upper left (Lambert on the face normal, either side facing),
    nearest surface wins. The faces are sampled three times per pixel area, so no background
    shows through a closed surface. ``points`` (P, 3) with colours (P, 3), unshaded, are drawn
    under the meshes (a scan under its fitted mesh: the scan shows where no mesh covers it)."""
    every = np.concatenate([v for v, _, _ in meshes])
    c, s = math.cos(view_yaw), math.sin(view_yaw)
    x = c * every[:, 0] - s * every[:, 2]
    extent = extent or 1.05 * max(np.ptp(x), np.ptp(every[:, 1])) / 2
    pixel = 2 * extent / size
    towards = np.array([s, 0.0, c])          # from the subject to the viewer
    samples = [mesh_samples(v, f, col, pixel / math.sqrt(3)) for v, f, col in meshes]
    surface = np.concatenate([p for p, _, _ in samples])
    normals = np.concatenate([n for _, _, n in samples])
    light = towards + np.array([-c, 0.8, s]) * 0.6   # from the viewer's upper left
    light /= np.linalg.norm(light)
    lit = 0.35 + 0.65 * np.abs(normals @ light)
    colours = np.concatenate([col for _, col, _ in samples]) * lit[:, None]
    if points is not None:   # moved far away along the view: the same pixels, behind
        under = points[0] - (np.ptp(every, axis=0).max() + 10.0) * towards
        surface, colours = np.concatenate([surface, under]), np.concatenate(
            [colours, np.asarray(points[1], dtype=np.float64)])
    return render_points(surface, colours, view_yaw, size, extent, centre_of=every,
                         depth_shading=False)


def _front_and_side(draw, heights: np.ndarray, facing_yaw: float) -> np.ndarray:
    """``draw(view_yaw, extent)`` from the front and from the side, side by side, at one scale
    (the height range ``heights`` fills the image)."""
    extent = 1.05 * max(np.ptp(heights), 1e-3) / 2
    return np.concatenate([draw(facing_yaw + turn, extent) for turn in (0.0, math.pi / 2)],
                          axis=1)


def preview_meshes(meshes: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                   points: tuple[np.ndarray, np.ndarray] | None = None,
                   facing_yaw: float = 0.0, size: int = 512) -> np.ndarray:
    """Front and side views of ``meshes`` (and ``points``) as :func:`render_meshes` draws them,
    side by side, (size, 2 size, 3) uint8."""
    heights = np.concatenate([v[:, 1] for v, _, _ in meshes])
    return _front_and_side(lambda yaw, extent: render_meshes(meshes, yaw, size, extent, points),
                           heights, facing_yaw)


def preview_image(points: np.ndarray, colors: np.ndarray, facing_yaw: float = 0.0,
                  size: int = 512) -> np.ndarray:
    """Front and side views side by side, (size, 2 size, 3) uint8."""
    return _front_and_side(lambda yaw, extent: render_points(points, colors, yaw, size, extent),
                           points[:, 1], facing_yaw)


def save_png(path: str | Path, image: np.ndarray) -> None:
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(image).save(tmp, format="PNG")


def contact_sheet(out: Path, retargeting: str, names: list[str], frame_id: int,
                  garments: list[str], columns: int = 6, size: int = 320) -> np.ndarray:
    """(rows size, min(columns, len(names)) size, 3) uint8: each dressed body ``names`` of the
    retargeting ``retargeting`` in ``out`` at ``frame_id``, front view, rendered from the meshes
    (shaded, :func:`render_meshes`): the garments in their captured colours over a grey body,
    all at one scale (six bodies: 1920 px wide)."""
    import trimesh

    tiles = []
    for name in names:
        where = {"name": retargeting, "target": name}
        body = trimesh.load(artifact_path(out, "retarget", "dressed_body", frame_id, **where),
                            process=False)
        meshes = [(np.asarray(body.vertices), np.asarray(body.faces),
                   np.full((len(body.vertices), 3), 200.0))]
        for g in garments:
            mesh = trimesh.load(artifact_path(out, "retarget", "dressed_garment", frame_id,
                                              garment=g, **where), process=False)
            meshes.append((np.asarray(mesh.vertices), np.asarray(mesh.faces),
                           np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.float64)))
        tiles.append(render_meshes(meshes, 0.0, size, extent=1.0))  # one scale
    columns = max(1, min(columns, len(tiles)))
    rows = (len(tiles) + columns - 1) // columns
    sheet = np.full((rows * size, columns * size, 3), 255, np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        sheet[r * size:(r + 1) * size, c * size:(c + 1) * size] = tile
    return sheet


def parts_over_scan(scan_points, garments_out, frame_id: int):
    """The tracked parts of a frame (clothcap track-garments in ``garments_out``) as meshes in
    their class colours, and every tenth scan point in grey under them:
    ``(meshes [(vertices, faces, colours)], (points, colours))`` for :func:`preview_meshes`."""
    if garments_out is None:
        raise ClothCapError("--color parts needs --garments OUT",
                            fix="pass the output folder of clothcap track-garments")
    path = artifact_path(garments_out, "track_garments", "garments", frame_id)
    if not path.is_file():
        raise ClothCapError(f"no multi-cloth alignment of frame {frame_id} in {garments_out}",
                            fix="run `clothcap track-garments` first")
    with np.load(artifact_path(garments_out, "track_garments", "template")) as template, \
            np.load(path) as data:
        names = [str(n) for n in template["part_names"]]
        meshes = [(data[f"{n}__vertices"].astype(np.float64), template[f"{n}__faces"],
                   label_colours(np.full(len(data[f"{n}__vertices"]), lab)).astype(np.float64))
                  for n, lab in zip(names, template["part_labels"])]
    veil = scan_points[::10]
    return meshes, (veil, np.tile([225.0, 225.0, 232.0], (len(veil), 1)))
