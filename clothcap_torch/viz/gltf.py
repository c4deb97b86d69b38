"""An :class:`.export.Animation` as one binary glTF 2.0 file (GLB), written with ``pygltflib``.

Each mesh is one node and one primitive (triangles): the first exported frame is its base
(``POSITION``, ``NORMAL``; a garment's vertices are its UV layout's atlas vertices, so a seam
vertex appears once per chart, with ``TEXCOORD_0``), and every later frame is a morph target
(``POSITION`` and ``NORMAL`` differences from the base). One animation sets the morph weights:
at frame k's time only target k is 1 (``STEP`` interpolation), so a viewer shows each frame
exactly as the run wrote it, each for one frame's duration (a last key one frame after the
last frame holds it). Morph targets and not per-frame node visibility: a target holds
only the vertices' offsets, and a 30-frame demo's garments and body fit in a few MB (the file
grows with frames x vertices; glTF has no time-sampled vertex buffers). A garment's baked
texture is embedded as a PNG and read by its ``pbrMetallicRoughness`` material; the body has
its display colour. The scan, when exported, is one points primitive per frame (its counts
differ), each frame's node shown only at that frame (a scale animation, ``STEP``).

glTF is +Y up and in metres, as the library is; glTF's texture coordinates start at the top
left, so ``v`` is flipped.
"""

from __future__ import annotations

from io import BytesIO
from pathlib import Path

import numpy as np
import trimesh

from .export import Animation, AnimatedMesh, ExportError
from ..io.layout import frame_name
from ..io.writer import atomic_path


def _gltf():
    try:
        import pygltflib
    except ImportError as exc:  # pragma: no cover - a dependency of the package
        raise ExportError("glTF export needs pygltflib", got=str(exc),
                          fix="pip install pygltflib") from exc
    return pygltflib


class _Builder:
    """The one binary buffer of a GLB and the views and accessors into it."""

    def __init__(self, g) -> None:
        self.g, self.gltf, self.blob = g, g.GLTF2(), bytearray()
        self.gltf.asset = g.Asset(generator="clothcap_torch", version="2.0")

    def view(self, data: bytes, target: int | None = None) -> int:
        while len(self.blob) % 4:
            self.blob.append(0)
        self.gltf.bufferViews.append(self.g.BufferView(
            buffer=0, byteOffset=len(self.blob), byteLength=len(data), target=target))
        self.blob.extend(data)
        return len(self.gltf.bufferViews) - 1

    def accessor(self, array: np.ndarray, kind: str, target: int | None = None,
                 bounds: bool = False) -> int:
        g = self.g
        component = {np.dtype(np.float32): g.FLOAT, np.dtype(np.uint32): g.UNSIGNED_INT,
                     np.dtype(np.uint8): g.UNSIGNED_BYTE}[array.dtype]
        flat = array.reshape(len(array), -1)
        acc = g.Accessor(bufferView=self.view(np.ascontiguousarray(array).tobytes(), target),
                         componentType=component, count=len(array), type=kind,
                         normalized=True if component == g.UNSIGNED_BYTE else None)
        if bounds:
            acc.min = [float(x) for x in flat.min(0)]
            acc.max = [float(x) for x in flat.max(0)]
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1

    def texture(self, image: np.ndarray) -> int:
        from PIL import Image

        g = self.g
        png = BytesIO()
        Image.fromarray(image).save(png, format="png")
        self.gltf.images.append(g.Image(bufferView=self.view(png.getvalue()),
                                        mimeType="image/png"))
        if not self.gltf.samplers:
            self.gltf.samplers.append(g.Sampler(magFilter=g.LINEAR,
                                                minFilter=g.LINEAR_MIPMAP_LINEAR))
        self.gltf.textures.append(g.Texture(sampler=0, source=len(self.gltf.images) - 1))
        return len(self.gltf.textures) - 1


def _mesh_arrays(part: AnimatedMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(T, A, 3) positions of the glTF vertices, (F, 3) indices into them and (A, 2) UVs
    (None without a layout)."""
    if part.uv is None:
        return part.points, np.asarray(part.faces), None
    uv = np.asarray(part.uv.uv, np.float32).copy()
    uv[:, 1] = 1.0 - uv[:, 1]
    return part.points[:, part.uv.vertex], np.asarray(part.uv.faces), uv


def _material(b: _Builder, part: AnimatedMesh, textured: bool) -> int:
    """A material of ``part``: its baked texture, or its display colour; the index."""
    g = b.g
    if textured:
        pbr = g.PbrMetallicRoughness(
            baseColorTexture=g.TextureInfo(index=b.texture(part.texture)),
            metallicFactor=0.0, roughnessFactor=0.9)
    else:
        colour = [float(c) ** 2.2 for c in part.colour] + [1.0]      # linear
        pbr = g.PbrMetallicRoughness(baseColorFactor=colour, metallicFactor=0.0,
                                     roughnessFactor=0.9)
    b.gltf.materials.append(g.Material(name=part.name, doubleSided=True,
                                       pbrMetallicRoughness=pbr))
    return len(b.gltf.materials) - 1


def _add_mesh(b: _Builder, anim: Animation, part: AnimatedMesh, sampler_input: int,
              animation, variants: bool = False) -> None:
    g = b.g
    frames, faces, uv = _mesh_arrays(part)
    # normals of the mesh's own topology, carried to its atlas vertices
    normals = np.stack([trimesh.Trimesh(v, part.faces, process=False).vertex_normals
                        for v in part.points]).astype(np.float32)
    if part.uv is not None:
        normals = normals[:, part.uv.vertex]
    base = np.ascontiguousarray(frames[0], np.float32)
    attributes = g.Attributes(
        POSITION=b.accessor(base, g.VEC3, g.ARRAY_BUFFER, bounds=True),
        NORMAL=b.accessor(normals[0], g.VEC3, g.ARRAY_BUFFER))
    if uv is not None:
        attributes.TEXCOORD_0 = b.accessor(uv, g.VEC2, g.ARRAY_BUFFER)
    targets = []
    for k in range(1, len(frames)):
        targets.append({
            "POSITION": b.accessor((frames[k] - base).astype(np.float32), g.VEC3,
                                   g.ARRAY_BUFFER, bounds=True),
            "NORMAL": b.accessor((normals[k] - normals[0]).astype(np.float32), g.VEC3,
                                 g.ARRAY_BUFFER)})
    textured = part.texture is not None
    material = _material(b, part, textured and not variants)
    primitive = g.Primitive(
        attributes=attributes, material=material, mode=g.TRIANGLES,
        indices=b.accessor(np.asarray(faces, np.uint32).reshape(-1), g.SCALAR,
                           g.ELEMENT_ARRAY_BUFFER), targets=targets or None)
    if variants:     # the part colours by default; the baked texture as the second variant
        scan = _material(b, part, True) if textured else material
        primitive.extensions = {"KHR_materials_variants": {"mappings": [
            {"material": material, "variants": [0]}, {"material": scan, "variants": [1]}]}}
    n = len(targets)
    b.gltf.meshes.append(g.Mesh(
        name=part.name, primitives=[primitive], weights=[0.0] * n or None,
        extras={"targetNames": [frame_name(f) for f in anim.frame_ids[1:]]} if n else None))
    b.gltf.nodes.append(g.Node(name=part.name, mesh=len(b.gltf.meshes) - 1))
    node = len(b.gltf.nodes) - 1
    if n:
        weights = np.zeros((len(frames) + 1, n), np.float32)    # + the last frame's end
        weights[np.arange(1, len(frames)), np.arange(n)] = 1.0
        weights[-1] = weights[-2]
        animation.samplers.append(g.AnimationSampler(
            input=sampler_input, interpolation="STEP",
            output=b.accessor(weights.reshape(-1), g.SCALAR)))
        animation.channels.append(g.AnimationChannel(
            sampler=len(animation.samplers) - 1,
            target=g.AnimationChannelTarget(node=node, path="weights")))


def _add_cloud(b: _Builder, anim: Animation, cloud, sampler_input: int, animation) -> None:
    g = b.g
    T = len(anim.frame_ids)
    children = []
    for k, (points, colours) in enumerate(zip(cloud.points, cloud.colours)):
        attributes = g.Attributes(
            POSITION=b.accessor(np.ascontiguousarray(points, np.float32), g.VEC3,
                                g.ARRAY_BUFFER, bounds=True),
            COLOR_0=b.accessor(np.c_[colours, np.full(len(colours), 255)].astype(np.uint8),
                               g.VEC4, g.ARRAY_BUFFER))   # RGBA: 4-byte aligned elements
        name = frame_name(anim.frame_ids[k], cloud.name)
        b.gltf.meshes.append(g.Mesh(name=name, primitives=[g.Primitive(attributes=attributes,
                                                                       mode=g.POINTS)]))
        b.gltf.nodes.append(g.Node(name=name,
                                   mesh=len(b.gltf.meshes) - 1,
                                   scale=[1.0, 1.0, 1.0] if k == 0 else [0.0, 0.0, 0.0]))
        node = len(b.gltf.nodes) - 1
        children.append(node)
        if T > 1:
            scale = np.zeros((T + 1, 3), np.float32)       # + the last frame's end
            scale[k] = 1.0
            scale[-1] = scale[-2]
            animation.samplers.append(g.AnimationSampler(
                input=sampler_input, interpolation="STEP",
                output=b.accessor(scale, g.VEC3)))
            animation.channels.append(g.AnimationChannel(
                sampler=len(animation.samplers) - 1,
                target=g.AnimationChannelTarget(node=node, path="scale")))
    b.gltf.nodes.append(g.Node(name=cloud.name, children=children))


#: The material variants of :func:`gltf_bytes` (``KHR_materials_variants``), in their order.
VARIANTS = ("part colours", "scan colours")


def gltf_bytes(anim: Animation, variants: bool = False) -> bytes:
    """``anim`` as the bytes of a GLB file; ``variants``: every mesh in its display colour,
    with its baked texture (a garment's) as the second material variant (:data:`VARIANTS`,
    ``KHR_materials_variants``: a viewer switches between the two), instead of the texture
    alone."""
    g = _gltf()
    b = _Builder(g)
    animation = g.Animation(name="capture", samplers=[], channels=[])
    # each frame's key, and the last frame held until one frame later: with STEP
    # interpolation frame k shows over [t_k, t_k+1), the last one too (a clip that ended at
    # its last key would show that frame only at one instant and wrap to the first)
    times = b.accessor(np.r_[anim.times, anim.times[-1] + 1.0 / anim.fps].astype(np.float32),
                       g.SCALAR, bounds=True)
    for part in anim.meshes:
        _add_mesh(b, anim, part, times, animation, variants)
    for cloud in anim.clouds:
        _add_cloud(b, anim, cloud, times, animation)
    roots = [i for i, n in enumerate(b.gltf.nodes)
             if not any(i in (m.children or []) for m in b.gltf.nodes)]
    b.gltf.scenes = [g.Scene(name="capture", nodes=roots)]
    b.gltf.scene = 0
    if animation.channels:
        b.gltf.animations = [animation]
    b.gltf.extras = {"fps": anim.fps, "frame_ids": list(map(int, anim.frame_ids)),
                     "units": "m", "up_axis": "+y"}
    if variants:
        b.gltf.extensionsUsed = ["KHR_materials_variants"]
        b.gltf.extensions = {"KHR_materials_variants": {
            "variants": [{"name": name} for name in VARIANTS]}}
    b.gltf.buffers = [g.Buffer(byteLength=len(b.blob))]
    b.gltf.set_binary_blob(bytes(b.blob))
    return b"".join(b.gltf.save_to_bytes())


def write_gltf(anim: Animation, path: str | Path) -> Path:
    """Write ``anim`` as a GLB file at ``path`` (atomically)."""
    data = gltf_bytes(anim)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


__all__ = ["gltf_bytes", "write_gltf"]
