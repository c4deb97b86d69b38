"""A JSON-ready description of a body model (``clothcap body info``)."""

from __future__ import annotations

from typing import Any

import numpy as np
import trimesh

from .model import BodyModel
from .parts import PART_NAMES


def body_info(model: BodyModel) -> dict[str, Any]:
    """Sizes, parts, watertightness and stature of ``model`` (schema:
    ``data_schema/body_info.schema.json``)."""
    data = model.data
    mesh = trimesh.Trimesh(data.v_template, data.faces, process=False)
    counts = np.bincount(data.part_labels, minlength=len(PART_NAMES))
    return {
        "model": data.name,
        "source": str(data.metadata.get("source", data.name)),
        "fingerprint": data.fingerprint(),
        "vertices": data.num_vertices,
        "faces": int(len(data.faces)),
        "joints": data.num_joints,
        "joint_names": list(data.joint_names),
        "shape_components": data.num_betas,
        "pose_blendshapes": data.posedirs is not None,
        "joint_regressor": data.J_regressor is not None,
        "rest_pose": data.rest_pose,
        "parts": {name: int(c) for name, c in zip(PART_NAMES, counts)},
        "interior_vertices": int(data.interior_mask.sum()) if data.interior_mask is not None
        else 0,
        "watertight": bool(mesh.is_watertight),
        "stature_m": round(float(model.stature().max()), 4),
        "units": "m",
        "up_axis": "+Y",
    }
