"""An :class:`.export.Animation` as a USD stage (``usd-core``, Pixar's own library).

One ``UsdGeomMesh`` per exported mesh under ``/capture``: a fixed topology, its ``points``
(and ``extent``) time-sampled at every exported frame id (time code = frame id, at
``timeCodesPerSecond`` = ``framesPerSecond`` = the capture's fps), metres (``metersPerUnit``
1) and +Y up (``upAxis``), triangles without subdivision. A garment carries its UV layout as
the face-varying primvar ``st`` (indexed, the layout's atlas vertices) and a
``UsdPreviewSurface`` material whose diffuse colour reads its baked texture (``UsdUVTexture``,
sRGB, a path relative to the file); every mesh has its ``displayColor``. The scan, when
exported, is a ``UsdGeomPoints`` with time-sampled points, widths and per-point colours.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .export import Animation, AnimatedMesh, ExportError
from ..io.writer import atomic_path

ROOT = "/capture"


def _pxr():
    try:
        from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt
    except ImportError as exc:  # pragma: no cover - a dependency of the package
        raise ExportError("USD export needs usd-core", expected="the pxr module",
                          got=str(exc), fix="pip install usd-core") from exc
    return Gf, Sdf, Usd, UsdGeom, UsdShade, Vt


def _material(stage, mesh, part: AnimatedMesh, texture_path: str) -> None:
    _, Sdf, _, _, UsdShade, _ = _pxr()
    base = f"{ROOT}/Materials/{part.name}"
    material = UsdShade.Material.Define(stage, base)
    surface = UsdShade.Shader.Define(stage, f"{base}/PreviewSurface")
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.9)
    surface.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    reader = UsdShade.Shader.Define(stage, f"{base}/stReader")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
    texture = UsdShade.Shader.Define(stage, f"{base}/diffuseTexture")
    texture.CreateIdAttr("UsdUVTexture")
    texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(texture_path)
    texture.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
    texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
        reader.ConnectableAPI(), "result")
    texture.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
        texture.ConnectableAPI(), "rgb")
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


def _mesh(stage, anim: Animation, part: AnimatedMesh, texture_root: Path | None,
          file_dir: Path) -> None:
    Gf, Sdf, Usd, UsdGeom, _, Vt = _pxr()
    mesh = UsdGeom.Mesh.Define(stage, f"{ROOT}/{part.name}")
    faces = np.asarray(part.faces, np.int32)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    mesh.CreateDoubleSidedAttr(True)       # a garment is a sheet: seen from inside at hems
    points, extent = mesh.CreatePointsAttr(), mesh.CreateExtentAttr()
    for frame_id, verts in zip(anim.frame_ids, part.points):
        time = Usd.TimeCode(float(frame_id))
        verts = np.ascontiguousarray(verts, np.float32)
        points.Set(Vt.Vec3fArray.FromNumpy(verts), time)
        extent.Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, verts.min(0))),
                                  Gf.Vec3f(*map(float, verts.max(0)))]), time)
    mesh.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*part.colour)]))
    if part.uv is not None:
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                     UsdGeom.Tokens.faceVarying)
        st.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(part.uv.uv, np.float32)))
        st.SetIndices(Vt.IntArray.FromNumpy(np.asarray(part.uv.faces, np.int32).reshape(-1)))
    if part.texture_file is not None and texture_root is not None:
        relative = os.path.relpath(texture_root / part.texture_file, file_dir)
        _material(stage, mesh, part, "./" + Path(relative).as_posix())


def _points(stage, anim: Animation, cloud) -> None:
    Gf, Sdf, Usd, UsdGeom, _, Vt = _pxr()
    prim = UsdGeom.Points.Define(stage, f"{ROOT}/{cloud.name}")
    points, widths = prim.CreatePointsAttr(), prim.CreateWidthsAttr()
    colours = prim.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
    extent = prim.CreateExtentAttr()
    for frame_id, p, c in zip(anim.frame_ids, cloud.points, cloud.colours):
        time = Usd.TimeCode(float(frame_id))
        p = np.ascontiguousarray(p, np.float32)
        points.Set(Vt.Vec3fArray.FromNumpy(p), time)
        widths.Set(Vt.FloatArray.FromNumpy(np.full(len(p), 0.004, np.float32)), time)
        colours.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(
            (c.astype(np.float32) / 255.0) ** 2.2, np.float32)), time)   # linear
        extent.Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, p.min(0))),
                                  Gf.Vec3f(*map(float, p.max(0)))]), time)


def write_usd(anim: Animation, path: str | Path, texture_root: Path | None = None) -> Path:
    """Write ``anim`` as a USD file (crate binary; ``.usda`` for text) at ``path``, its
    textures referenced from ``texture_root`` (the folder their ``texture_file`` is relative
    to) by paths relative to the file. Atomic: the stage is exported to a temporary file
    that replaces ``path``."""
    _, _, Usd, UsdGeom, _, _ = _pxr()
    path = Path(path)
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(anim.fps)
    stage.SetFramesPerSecond(anim.fps)
    stage.SetStartTimeCode(float(anim.frame_ids[0]))
    stage.SetEndTimeCode(float(anim.frame_ids[-1]))
    root = UsdGeom.Xform.Define(stage, ROOT)
    stage.SetDefaultPrim(root.GetPrim())
    stage.GetRootLayer().documentation = "clothcap_torch capture: tracked garments and body"
    for part in anim.meshes:
        _mesh(stage, anim, part, texture_root, path.parent.resolve())
    for cloud in anim.clouds:
        _points(stage, anim, cloud)
    with atomic_path(path) as tmp:
        # the layer's format follows the extension; the temporary file keeps it
        target = tmp.with_name(tmp.stem + path.suffix)
        try:
            if not stage.GetRootLayer().Export(str(target)):
                raise ExportError(f"USD could not write {path}", fix="check the folder")
            os.replace(target, tmp)
        finally:
            target.unlink(missing_ok=True)
    return path


__all__ = ["ROOT", "write_usd"]
