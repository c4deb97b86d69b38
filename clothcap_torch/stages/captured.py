"""The captured garments, what ``clothcap undress`` hands ``clothcap retarget`` (paper 5.4): each
garment's multi-cloth part with its association U to the minimally clothed shape and its
colours, their UV layouts and displacement maps, and what the tracking left in the output
folder."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pykdtree.kdtree import KDTree

from ..body import BodyModel
from ..errors import ClothCapError
from ..io.chunk import windowed
from ..io.layout import artifact_path, load_stage_run, stage_manifest
from ..io.sequence import load_sequence
from ..io.writer import write_npz
from .garments.template import Part, parts_from_arrays


class RetargetError(ClothCapError):
    """Undressing or retargeting cannot run on what it was given."""


# ----- the garments in the rest pose -----------------------------------------------------------
@dataclass
class CapturedGarment:
    """One captured garment (a multi-cloth part other than the skin), ready to dress bodies.

    Attributes (Vg garment vertices, V body vertices):
        part: the multi-cloth part (faces, skinning weights, source vertices, rings);
        face, bary: (Vg,), (Vg, 3) the association U: each vertex's closest point on the MCS
            (a face of the body's surface faces and its barycentrics);
        colours: (Vg, 3) uint8 from the template frame's scan.
    """

    part: Part
    face: np.ndarray
    bary: np.ndarray
    colours: np.ndarray

    @property
    def name(self) -> str:
        return self.part.name

    def attach(self, rest_body: torch.Tensor, body_faces: torch.Tensor) -> torch.Tensor:
        """``U^g N_bar`` (B, Vg, 3): the associated points on rest bodies (B, V, 3)."""
        tri = rest_body[:, body_faces[torch.as_tensor(self.face, device=rest_body.device)]]
        bary = torch.as_tensor(self.bary, dtype=rest_body.dtype, device=rest_body.device)
        return (bary[None, :, :, None] * tri).sum(2)


def vertex_colours(vertices: np.ndarray, points: np.ndarray, colours: np.ndarray | None,
                   k: int = 8) -> np.ndarray:
    """(Vg, 3) uint8: the median colour of each vertex's ``k`` nearest scan points (their own
    label's); grey where the scan had no colours."""
    if colours is None or len(points) == 0:
        return np.full((len(vertices), 3), 160, np.uint8)
    k = min(k, len(points))
    _, idx = KDTree(points.astype(np.float64)).query(vertices.astype(np.float64), k=k)
    idx = idx.reshape(len(vertices), k)
    return np.median(colours[idx].astype(np.float64), axis=1).round().astype(np.uint8)


def garment_layouts(out: Path, garments: list["CapturedGarment"], resolution: int
                    ) -> dict[str, tuple[Any, Any]]:
    """Each garment's UV layout and raster: read from ``OUT/undress/uv/`` or made (xatlas on
    its rest template) and written there with an OBJ for DCC tools."""
    from ..geometry.uv import UVLayout, obj_with_uvs, rasterize, uv_layout
    from ..io.writer import atomic_path

    layouts = {}
    for g in garments:
        path = artifact_path(out, "undress", "uv_layout", garment=g.name)
        if path.is_file():
            with np.load(path) as data:
                layout = UVLayout.from_arrays(dict(data))
        else:
            layout = uv_layout(g.part.rest, g.part.faces, resolution)
            with atomic_path(artifact_path(out, "undress", "uv_mesh", garment=g.name)) as tmp:
                tmp.write_text(obj_with_uvs(g.part.rest, layout))
            write_npz(path, **layout.to_arrays())
        layouts[g.name] = (layout, rasterize(layout))
    return layouts


def read_cloth_displacements(out: str | Path, garment: str, frame_id: int) -> np.ndarray:
    """D_cloth (Vg, 3) of ``garment`` in frame ``frame_id``, read back from its EXR map."""
    from ..geometry.uv import UVLayout, vertex_values
    from ..io.exr import read_vector_map

    out = Path(out)
    layout_path = artifact_path(out, "undress", "uv_layout", garment=garment)
    if not layout_path.is_file():
        raise RetargetError(f"no UV layout of garment {garment!r} in {out}",
                            fix="run `clothcap undress` first")
    with np.load(layout_path) as data:
        layout = UVLayout.from_arrays(dict(data))
    image, _ = read_vector_map(artifact_path(out, "undress", "displacement_map", frame_id,
                                             garment=garment))
    return vertex_values(layout, image, int(layout.vertex.max()) + 1)


def tracked_garments(out: Path, model: BodyModel
                     ) -> tuple[Any, list[Part], np.ndarray, dict[int, str]]:
    """The sequence, the multi-cloth parts, the tracking's betas and each frame's status."""
    run = load_stage_run(stage_manifest(out, "track_garments"), model,
                         f"clothcap track-garments {out}")
    with np.load(artifact_path(out, "track_garments", "template")) as data:
        arrays = dict(data)
    seq = windowed(load_sequence(run["input"]["manifest"]), out)
    status = {f["frame_id"]: f["status"] for f in run["frames"]}
    return seq, parts_from_arrays(arrays), arrays["betas"], status


def covered_vertices(parts: list[Part], model: BodyModel) -> np.ndarray:
    """(V,) bool: body vertices under cloth (not in the skin part, not interior)."""
    skin = [p for p in parts if p.label == 0]
    covered = np.ones(model.num_vertices, bool)
    if skin:
        covered[skin[0].source[skin[0].source >= 0]] = False
    if model.data.interior_mask is not None:
        covered &= ~model.data.interior_mask
    return covered


def save_captured_garments(path: Path, garments: list[CapturedGarment]) -> None:
    arrays: dict[str, np.ndarray] = {"names": np.array([g.name for g in garments])}
    for g in garments:
        arrays[f"{g.name}__rest"] = g.part.rest.astype(np.float32)
        arrays[f"{g.name}__faces"] = g.part.faces.astype(np.int32)
        arrays[f"{g.name}__weights"] = g.part.weights.astype(np.float32)
        arrays[f"{g.name}__source"] = g.part.source.astype(np.int32)
        arrays[f"{g.name}__face"] = g.face.astype(np.int32)
        arrays[f"{g.name}__bary"] = g.bary.astype(np.float32)
        arrays[f"{g.name}__colours"] = g.colours.astype(np.uint8)
    write_npz(path, **arrays)


def load_captured_garments(path: Path, parts: list[Part]) -> list[CapturedGarment]:
    by_name = {p.name: p for p in parts}
    with np.load(path) as data:
        names = [str(n) for n in data["names"]]
        missing = [n for n in names if n not in by_name]
        if missing:
            raise RetargetError(f"{path} names garments the multi-cloth template lacks",
                                got=str(missing), fix="rerun `clothcap undress --force`")
        return [CapturedGarment(by_name[n], data[f"{n}__face"].astype(np.int64),
                                data[f"{n}__bary"].astype(np.float64),
                                data[f"{n}__colours"]) for n in names]


__all__ = ["CapturedGarment", "RetargetError", "covered_vertices", "garment_layouts",
           "load_captured_garments", "read_cloth_displacements", "save_captured_garments",
           "tracked_garments", "vertex_colours"]
