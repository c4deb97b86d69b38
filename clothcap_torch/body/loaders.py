"""Body model files in, :class:`BodyModelData` out.

Three kinds of file are read:

* ``"open"``: the licence-free default model shipped in this package (exported from anny by
  ``scripts/build_open_body_model.py``; see ``clothcap_torch/body/data/NOTICE``).
* SMPL-family ``.pkl`` files as distributed (``basicmodel_*_lbs_10_207_0_v1.*.pkl``,
  ``SMPL_NEUTRAL.pkl``, SMPL+H / SMPL-X pkls). They are chumpy pickles; they are read by the
  restricted unpickler of :mod:`clothcap_torch.io.pickles` (plain data and chumpy stubs only,
  so a file cannot run code, and chumpy need not be installed).
* SMPL-family ``.npz`` files (``SMPL_NEUTRAL.npz``, ``SMPLX_NEUTRAL.npz``) with the same keys,
  and npz files in this package's own format (key ``clothcap_format``).
"""

from __future__ import annotations

import functools
import importlib.resources
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse
import torch

from ..errors import BodyModelFileError
from ..io.pickles import ChumpyStub, load_npz, load_pickle
from .model import BodyModel, BodyModelData
from .parts import JOINT_NAMES_BY_COUNT, part_labels_from_weights
from .priors import GaussianPrior, a_pose_prior

#: Value of the ``clothcap_format`` key of this package's body model npz files.
BODY_MODEL_FORMAT = "clothcap_body_model/1"
OPEN_MODEL_FILE = "open_body_model.npz"
_SMPL_REQUIRED = ("v_template", "f", "shapedirs", "J_regressor", "weights", "kintree_table")
#: Shape components of SMPL-X files, whose shapedirs also hold the expression components.
_SMPLX_SHAPE_COMPONENTS = {400: 300, 20: 10}


def open_model_path() -> Path:
    """Path of the shipped open body model npz."""
    return Path(str(importlib.resources.files("clothcap_torch.body") / "data" / OPEN_MODEL_FILE))


def load_body_model(spec: str | os.PathLike = "open", num_betas: int | None = None,
                    dtype: torch.dtype = torch.float32,
                    device: torch.device | str = "cpu") -> BodyModel:
    """Load a body model as a torch module.

    Args:
        spec: ``"open"`` for the shipped licence-free model, or the path of an SMPL-family
            ``.pkl``/``.npz`` file or of a clothcap body model npz.
        num_betas: keep only the first ``num_betas`` shape components (default: all).
        dtype, device: of the model's buffers.
    """
    data = read_body_model(spec, num_betas=num_betas)
    return BodyModel(data, dtype=dtype).to(device)


def read_body_model(spec: str | os.PathLike = "open", num_betas: int | None = None
                    ) -> BodyModelData:
    """Read and validate a body model file (see :func:`load_body_model`)."""
    if str(spec) == "open":
        data = _read_cached(str(open_model_path()))
    else:
        path = Path(spec)
        if not path.is_file():
            raise BodyModelFileError(
                f"body model file {path} does not exist",
                expected="'open' or the path of an SMPL .pkl/.npz or clothcap body model npz",
                got=str(spec), fix="pass --model open, or download SMPL from its website and "
                                   "pass the path of e.g. SMPL_NEUTRAL.pkl")
        data = _read_cached(str(path.resolve()))
    if num_betas is not None:
        data = _truncate_betas(data, num_betas)
    return data


@functools.lru_cache(maxsize=8)
def _read_cached(path_str: str) -> BodyModelData:
    path = Path(path_str)
    suffix = path.suffix.lower()
    if suffix == ".pkl":
        return smpl_arrays_to_data(read_smpl_pkl(path), name=path.stem, source=str(path))
    if suffix == ".npz":
        arrays = _read_npz(path)
        if "clothcap_format" in arrays:
            return _clothcap_npz_to_data(arrays, source=str(path))
        return smpl_arrays_to_data(arrays, name=path.stem, source=str(path))
    raise BodyModelFileError(f"body model file {path}: unknown file type",
                             expected="a .pkl or .npz file", got=repr(path.suffix))


def _truncate_betas(data: BodyModelData, num_betas: int) -> BodyModelData:
    if not 1 <= num_betas <= data.num_betas:
        raise BodyModelFileError(f"num_betas for body model '{data.name}'",
                                 expected=f"1..{data.num_betas}", got=str(num_betas))
    return BodyModelData(**{**data.__dict__, "shapedirs": data.shapedirs[..., :num_betas],
                            "J_shapedirs": data.J_shapedirs[..., :num_betas]})


# ----- chumpy-free pickles ---------------------------------------------------------------
def _plain(value: Any, key: str, path: Path) -> Any:
    if isinstance(value, ChumpyStub):
        if "x" not in value.__dict__:
            raise BodyModelFileError(
                f"{path}: chumpy object '{key}' holds no array",
                expected="a chumpy Ch with its value in 'x'",
                got=f"attributes {sorted(value.__dict__)}",
                fix="convert the file to npz with plain arrays")
        value = value.__dict__["x"]
    if scipy.sparse.issparse(value):
        value = value.toarray()
    return value


def read_smpl_pkl(path: str | os.PathLike) -> dict[str, Any]:
    """The arrays of an SMPL-family pickle, chumpy objects and sparse matrices made plain."""
    path = Path(path)
    raw = load_pickle(path, "SMPL body model", BodyModelFileError, allow_chumpy=True)
    if not isinstance(raw, dict):
        raise BodyModelFileError(f"{path}: SMPL pickle", expected="a dict of arrays",
                                 got=type(raw).__name__)
    return {key: _plain(value, key, path) for key, value in raw.items()}


def _read_npz(path: Path) -> dict[str, Any]:
    arrays = load_npz(path, "body model", BodyModelFileError)
    for key, value in arrays.items():
        if value.dtype == object and value.shape == () and scipy.sparse.issparse(value.item()):
            arrays[key] = value.item().toarray()
    return arrays


# ----- SMPL layout -> BodyModelData ------------------------------------------------------
def _posedirs(posedirs: np.ndarray, V: int, P: int, path: str) -> np.ndarray:
    if posedirs.shape == (V, 3, P):
        return posedirs
    if posedirs.shape == (P, V * 3):
        return posedirs.reshape(P, V, 3).transpose(1, 2, 0)
    if posedirs.shape == (V * 3, P):
        return posedirs.reshape(V, 3, P)
    raise BodyModelFileError(f"body model {path}: 'posedirs' has the wrong shape",
                             expected=f"({V}, 3, {P}) or ({P}, {V * 3})",
                             got=str(posedirs.shape))


def smpl_arrays_to_data(arrays: dict[str, Any], name: str, source: str) -> BodyModelData:
    """Build a :class:`BodyModelData` from arrays in SMPL's key layout.

    Keys: ``v_template (V,3), f (F,3), shapedirs (V,3,S), posedirs (V,3,9(K-1)) [optional],
    J_regressor (K,V) dense or sparse, weights (V,K), kintree_table (2,K)``; optional
    ``part_labels (V,)``, ``pose_prior_mean (3K,)``, ``pose_prior_cov (3K,3K)``.
    """
    missing = [key for key in _SMPL_REQUIRED if key not in arrays]
    if missing:
        raise BodyModelFileError(
            f"body model {source} lacks required keys {missing}",
            expected=f"SMPL-format keys {list(_SMPL_REQUIRED)}", got=f"keys {sorted(arrays)}",
            fix="pass an official SMPL/SMPL+H/SMPL-X model file, or the open model ('open')")
    def f64(key: str) -> np.ndarray:
        value = arrays[key]
        if scipy.sparse.issparse(value):
            value = value.toarray()
        try:
            return np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise BodyModelFileError(f"body model {source}: '{key}' is not a numeric array",
                                     got=type(value).__name__) from exc

    v_template = f64("v_template")
    shapedirs = f64("shapedirs")
    J_regressor = f64("J_regressor")
    weights = f64("weights")
    kintree = np.asarray(arrays["kintree_table"]).astype(np.int64)
    if kintree.ndim != 2 or kintree.shape[0] != 2:
        raise BodyModelFileError(f"body model {source}: 'kintree_table'",
                                 expected="(2, K)", got=str(kintree.shape))
    parents = kintree[0].copy()
    parents[0] = -1  # stored as uint32 4294967295 in the official files
    K, V = parents.shape[0], v_template.shape[0]
    if shapedirs.ndim != 3:
        raise BodyModelFileError(f"body model {source}: 'shapedirs'", expected="(V, 3, S)",
                                 got=str(shapedirs.shape))
    if K == 55 and shapedirs.shape[-1] in _SMPLX_SHAPE_COMPONENTS:
        shapedirs = shapedirs[..., :_SMPLX_SHAPE_COMPONENTS[shapedirs.shape[-1]]]
    if J_regressor.shape != (K, V) or shapedirs.shape[0] != V:
        raise BodyModelFileError(
            f"body model {source}: arrays disagree in size",
            expected=f"J_regressor ({K}, {V}) and shapedirs ({V}, 3, S)",
            got=f"J_regressor {J_regressor.shape}, shapedirs {shapedirs.shape}")
    posedirs = None
    if "posedirs" in arrays and arrays["posedirs"] is not None:
        posedirs = _posedirs(f64("posedirs"), V, 9 * (K - 1), source)
    joint_names = JOINT_NAMES_BY_COUNT.get(K, tuple(f"joint_{k}" for k in range(K)))
    if "part_labels" in arrays:
        part_labels = np.asarray(arrays["part_labels"], dtype=np.int64)
    elif K in JOINT_NAMES_BY_COUNT:
        part_labels = part_labels_from_weights(weights, joint_names)
    else:
        raise BodyModelFileError(
            f"body model {source} has {K} joints of unknown names",
            expected="24 (SMPL), 52 (SMPL+H) or 55 (SMPL-X) joints, or a 'part_labels' array",
            got=f"{K} joints", fix="add part_labels (V,) to the npz")
    J_template = J_regressor @ v_template
    J_shapedirs = np.einsum("kv,vis->kis", J_regressor, shapedirs)
    if "pose_prior_mean" in arrays:
        prior = GaussianPrior(f64("pose_prior_mean"), f64("pose_prior_cov"))
    elif K in JOINT_NAMES_BY_COUNT:
        prior = a_pose_prior(joint_names, J_template)
    else:
        prior = None
    faces = np.asarray(arrays["f"]).astype(np.int64)
    return BodyModelData(
        name=name, v_template=v_template, faces=faces, shapedirs=shapedirs, posedirs=posedirs,
        J_template=J_template, J_shapedirs=J_shapedirs, weights=weights, parents=parents,
        joint_names=joint_names, part_labels=part_labels, J_regressor=J_regressor,
        pose_prior=prior, rest_pose="T", metadata={"source": source, "format": "smpl"})


# ----- this package's own npz ------------------------------------------------------------
_CLOTHCAP_REQUIRED = ("clothcap_format", "name", "v_template", "faces", "shapedirs",
                      "J_template", "J_shapedirs", "weights", "parents", "joint_names",
                      "part_labels", "rest_pose", "metadata_json")


def _clothcap_npz_to_data(arrays: dict[str, Any], source: str) -> BodyModelData:
    fmt = str(arrays["clothcap_format"])
    if fmt != BODY_MODEL_FORMAT:
        raise BodyModelFileError(f"body model {source}: unsupported format version",
                                 expected=BODY_MODEL_FORMAT, got=fmt,
                                 fix="rebuild it with scripts/build_open_body_model.py")
    missing = [key for key in _CLOTHCAP_REQUIRED if key not in arrays]
    if missing:
        raise BodyModelFileError(f"body model {source} lacks keys {missing}",
                                 expected=f"keys {list(_CLOTHCAP_REQUIRED)}",
                                 got=f"keys {sorted(arrays)}")
    f64 = lambda key: np.asarray(arrays[key], dtype=np.float64)  # noqa: E731
    optional = lambda key, conv: conv(key) if key in arrays else None  # noqa: E731
    metadata = json.loads(str(arrays["metadata_json"]))
    metadata["source"] = source
    joint_names = tuple(str(n) for n in arrays["joint_names"])
    weights = f64("weights")
    weights /= weights.sum(1, keepdims=True)  # stored in float32: exact partition of unity again
    prior = None
    if "pose_prior_mean" in arrays:
        prior = GaussianPrior(f64("pose_prior_mean"), f64("pose_prior_cov"))
    elif len(joint_names) in JOINT_NAMES_BY_COUNT:
        prior = a_pose_prior(joint_names, f64("J_template"))
    return BodyModelData(
        name=str(arrays["name"]), v_template=f64("v_template"),
        faces=np.asarray(arrays["faces"]).astype(np.int64), shapedirs=f64("shapedirs"),
        posedirs=optional("posedirs", f64), J_template=f64("J_template"),
        J_shapedirs=f64("J_shapedirs"), weights=weights,
        parents=np.asarray(arrays["parents"]).astype(np.int64), joint_names=joint_names,
        part_labels=np.asarray(arrays["part_labels"]).astype(np.int64),
        J_regressor=optional("J_regressor", f64),
        interior_mask=optional("interior_mask", lambda k: np.asarray(arrays[k], dtype=bool)),
        pose_prior=prior, rest_pose=str(arrays["rest_pose"]), metadata=metadata)


def save_body_model_npz(data: BodyModelData, path: str | os.PathLike,
                        dtype: type = np.float32) -> None:
    """Write ``data`` in this package's npz format (compressed, atomic).

    Geometry is stored as ``dtype`` (float32 keeps the open model small: its rounding is
    ~1e-8 m); integer and boolean arrays keep their type.
    """
    path = Path(path)
    arrays: dict[str, Any] = {
        "clothcap_format": np.array(BODY_MODEL_FORMAT), "name": np.array(data.name),
        "v_template": data.v_template.astype(dtype), "faces": data.faces.astype(np.int32),
        "shapedirs": data.shapedirs.astype(dtype), "J_template": data.J_template.astype(dtype),
        "J_shapedirs": data.J_shapedirs.astype(dtype), "weights": data.weights.astype(dtype),
        "parents": data.parents.astype(np.int32), "joint_names": np.array(data.joint_names),
        "part_labels": data.part_labels.astype(np.int8), "rest_pose": np.array(data.rest_pose),
        "metadata_json": np.array(json.dumps(
            {k: v for k, v in data.metadata.items() if k != "source"}, sort_keys=True)),
    }
    if data.posedirs is not None:
        arrays["posedirs"] = data.posedirs.astype(dtype)
    if data.J_regressor is not None:
        arrays["J_regressor"] = data.J_regressor.astype(dtype)
    if data.interior_mask is not None:
        arrays["interior_mask"] = data.interior_mask.astype(bool)
    from ..io.writer import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.savez_compressed(handle, **arrays)
