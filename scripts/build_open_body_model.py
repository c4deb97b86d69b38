#!/usr/bin/env python
"""Export the licence-free default body model from anny (``pip install .[build-body]``).

anny 0.6.2 (code Apache-2.0 by NAVER; MakeHuman assets CC0) is a MakeHuman-based body model with
104 bones whose rest vertices and bone heads are linear in its blend-shape coefficients and that
has no pose correctives. This script turns it into an SMPL-format model:

1. topology ``anny-noeyes-notongue`` (one watertight 13,348-vertex mesh); the inner mouth and
   eye-socket vertices (whose faces all lie in anny's cavity segments) are marked in
   ``interior_mask``;
2. axes from anny's (+Z up, -Y forward) to the library's (+Y up, +Z forward):
   ``(x, y, z) -> (x, z, -y)``; metres throughout;
3. a 24-joint rig in SMPL order: every anny bone is merged into one SMPL joint (fingers into the
   wrist, toes into the ankle, the spine's five bones into pelvis/spine1-3), a joint sits at the
   head of its first bone and takes the summed skinning weights of its bones; the hand and foot
   joints are leaves at the knuckles / toe bases with no weight (they keep SMPL's pose layout);
4. shape: PCA over the rest vertices *and* the 24 joints of ``--samples`` adult phenotypes drawn
   from anny's own WHO-calibrated shape distribution (ages 18-70, both genders), components
   scaled to unit variance so that beta ~ N(0, I); the joints are exact at the samples up to the
   PCA truncation (``J_template``, ``J_shapedirs``);
5. a convex (non-negative, rows summing to one) vertex-to-joint regressor fitted by NNLS on the
   samples, for meshes whose betas are unknown;
6. per-vertex semantic parts from the merged weights.

Everything is seeded, so a rerun gives the same arrays. The measured reconstruction errors
(train and held-out) are printed as JSON and stored in the model's metadata.

Usage: python scripts/build_open_body_model.py [--out clothcap_torch/body/data/open_body_model.npz]
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from clothcap_torch.body.loaders import save_body_model_npz  # noqa: E402
from clothcap_torch.body.model import BodyModelData  # noqa: E402
from clothcap_torch.body.parts import (  # noqa: E402
    SMPL_JOINT_NAMES, SMPL_PARENTS, part_labels_from_weights,
)

ANNY_VERSION = "0.6.2"
TOPOLOGY = "anny-noeyes-notongue"
#: anny (+Z up, -Y forward) -> library (+Y up, +Z forward): p_lib = AXES @ p_anny
AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

#: SMPL joint -> the anny bones merged into it; the joint sits at the first bone's head.
#: Leaf joints without bones (hands, feet) are placed by LEAF_JOINTS.
JOINT_BONES: dict[str, tuple[str, ...]] = {
    "pelvis": ("root", "pelvis.L", "pelvis.R", "spine05"),
    "left_hip": ("upperleg01.L", "upperleg02.L"), "right_hip": ("upperleg01.R", "upperleg02.R"),
    "spine1": ("spine04", "spine03"),
    "left_knee": ("lowerleg01.L", "lowerleg02.L"), "right_knee": ("lowerleg01.R", "lowerleg02.R"),
    "spine2": ("spine02",),
    "left_ankle": ("foot.L",), "right_ankle": ("foot.R",),
    "spine3": ("spine01",),
    "neck": ("neck01", "neck02", "neck03"),
    "left_collar": ("clavicle.L", "shoulder01.L"), "right_collar": ("clavicle.R", "shoulder01.R"),
    "head": ("head", "eye.L", "eye.R"),
    "left_shoulder": ("upperarm01.L", "upperarm02.L"),
    "right_shoulder": ("upperarm01.R", "upperarm02.R"),
    "left_elbow": ("lowerarm01.L", "lowerarm02.L"), "right_elbow": ("lowerarm01.R", "lowerarm02.R"),
    "left_wrist": ("wrist.L",), "right_wrist": ("wrist.R",),
}
#: bones whose descendants are merged into the same joint
MERGE_DESCENDANTS = {"foot.L": "left_ankle", "foot.R": "right_ankle",
                     "wrist.L": "left_wrist", "wrist.R": "right_wrist"}
#: leaf joints: the mean of these bones' heads
LEAF_JOINTS = {
    "left_foot": tuple(f"toe{i}-1.L" for i in range(1, 6)),
    "right_foot": tuple(f"toe{i}-1.R" for i in range(1, 6)),
    "left_hand": tuple(f"finger{i}-1.L" for i in range(2, 6)),
    "right_hand": tuple(f"finger{i}-1.R" for i in range(2, 6)),
}
CAVITY_SEGMENTS = ("eye_cavity.L", "eye_cavity.R", "mouth_cavity")


@functools.lru_cache(maxsize=1)
def build_anny():
    import anny

    if anny.__version__ != ANNY_VERSION:
        raise SystemExit(f"this export is pinned to anny=={ANNY_VERSION}, found "
                         f"{anny.__version__}: pip install 'anny=={ANNY_VERSION}'")
    model = anny.Anny(topology=TOPOLOGY).to(torch.float64)
    return model


def bone_to_joint(bone_labels: list[str], bone_parents: list[int]) -> np.ndarray:
    """Index of the SMPL joint each anny bone is merged into; checks the merge is exact."""
    joint_of = {}
    for joint, bones in JOINT_BONES.items():
        for bone in bones:
            joint_of[bone] = SMPL_JOINT_NAMES.index(joint)
    result = np.full(len(bone_labels), -1, dtype=np.int64)
    for b, label in enumerate(bone_labels):
        if label in joint_of:
            result[b] = joint_of[label]
        else:
            ancestor = bone_parents[b]
            while bone_labels[ancestor] not in MERGE_DESCENDANTS:
                if ancestor <= 0:
                    raise SystemExit(f"anny bone {label!r} maps to no SMPL joint")
                ancestor = bone_parents[ancestor]
            result[b] = SMPL_JOINT_NAMES.index(MERGE_DESCENDANTS[bone_labels[ancestor]])
    # exactness: a bone's parent is in its own joint, or (for a joint's first bone) in the
    # joint's parent
    for b, label in enumerate(bone_labels):
        if b == 0:
            continue
        j, pj = result[b], result[bone_parents[b]]
        first = any(bones[0] == label for bones in JOINT_BONES.values())
        if not (pj == j and not first) and not (first and pj == SMPL_PARENTS[j]):
            raise SystemExit(f"bone {label!r} (joint {SMPL_JOINT_NAMES[j]}) hangs from "
                             f"{bone_labels[bone_parents[b]]!r} (joint {SMPL_JOINT_NAMES[pj]})")
    return result


def sample_phenotypes(model, n: int, generator_seed: int) -> dict[str, torch.Tensor]:
    from anny.shape_distribution import SimpleShapeDistribution

    torch.manual_seed(generator_seed)
    ages = torch.distributions.Uniform(torch.tensor(18.0, dtype=torch.float64),
                                       torch.tensor(70.0, dtype=torch.float64))
    dist = SimpleShapeDistribution(model, morphological_age_distribution=ages)
    _, kwargs = dist.sample(n)
    return kwargs


def rest_shapes(model, phenotypes: dict[str, torch.Tensor], chunk: int = 100
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rest vertices (N, V, 3), bone heads (N, 104, 3) in library axes, and the anny-frame rest
    bone poses (N, 104, 4, 4)."""
    n = next(iter(phenotypes.values())).shape[0]
    verts, heads, poses = [], [], []
    with torch.no_grad():
        for start in range(0, n, chunk):
            kw = {k: v[start:start + chunk] for k, v in phenotypes.items()}
            out = model(None, kw)
            verts.append(out["rest_vertices"].numpy() @ AXES.T)
            heads.append(out["rest_bone_heads"].numpy() @ AXES.T)
            poses.append(out["rest_bone_poses"].numpy())
    return np.concatenate(verts), np.concatenate(heads), np.concatenate(poses)


def smpl_joints(heads: np.ndarray, bone_labels: list[str]) -> np.ndarray:
    """(N, 24, 3) SMPL joints from anny bone heads (N, 104, 3)."""
    index = {label: i for i, label in enumerate(bone_labels)}
    joints = np.zeros(heads.shape[:1] + (24, 3))
    for j, name in enumerate(SMPL_JOINT_NAMES):
        if name in JOINT_BONES:
            joints[:, j] = heads[:, index[JOINT_BONES[name][0]]]
        else:
            joints[:, j] = heads[:, [index[b] for b in LEAF_JOINTS[name]]].mean(1)
    return joints


def pca(features: np.ndarray, n_components: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean (D,), unit-variance directions (D, C) and singular values via the Gram matrix."""
    mean = features.mean(0)
    centred = features - mean
    gram = centred @ centred.T
    evals, evecs = np.linalg.eigh(gram)
    order = np.argsort(evals)[::-1][:n_components]
    evals, evecs = np.clip(evals[order], 0, None), evecs[:, order]
    sing = np.sqrt(evals)
    directions = centred.T @ evecs / sing  # orthonormal columns (D, C)
    # deterministic sign: the largest-magnitude entry of each direction is positive
    signs = np.sign(directions[np.abs(directions).argmax(0), np.arange(n_components)])
    directions *= signs
    std = sing / np.sqrt(len(features) - 1)
    return mean, directions * std, std


def project(features: np.ndarray, mean: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Least-squares betas of features (N, D) in the (scaled, orthogonal) basis dirs (D, C)."""
    return (features - mean) @ dirs / (dirs * dirs).sum(0)


def vertex_errors(features: np.ndarray, mean: np.ndarray, dirs: np.ndarray, V: int) -> dict:
    recon = mean + project(features, mean, dirs) @ dirs.T
    err = np.linalg.norm((recon - features)[:, : 3 * V].reshape(len(features), V, 3), axis=-1)
    jerr = np.linalg.norm((recon - features)[:, 3 * V:].reshape(len(features), -1, 3), axis=-1)
    return {"vertex_mean_mm": float(err.mean() * 1e3), "vertex_max_mm": float(err.max() * 1e3),
            "joint_mean_mm": float(jerr.mean() * 1e3), "joint_max_mm": float(jerr.max() * 1e3)}


def convex_regressor(verts: np.ndarray, joints: np.ndarray, weights: np.ndarray,
                     radius: float = 0.25) -> np.ndarray:
    """(24, V) non-negative regressor with rows summing to one, fitted per joint by NNLS on
    vertices within ``radius`` of the mean joint that the joint's own or its parent's group
    skins (leaf joints: their parent's)."""
    from scipy.optimize import nnls

    n, V, _ = verts.shape
    mean_v, mean_j = verts.mean(0), joints.mean(0)
    reg = np.zeros((24, V))
    for j, name in enumerate(SMPL_JOINT_NAMES):
        owner = j if weights[:, j].any() else SMPL_PARENTS[j]
        groups = [owner] + ([SMPL_PARENTS[owner]] if SMPL_PARENTS[owner] >= 0 else [])
        skinned = weights[:, groups].sum(1) > 0.05
        near = np.linalg.norm(mean_v - mean_j[j], axis=1) < radius
        cand = np.flatnonzero(skinned & near)
        if len(cand) < 4:
            cand = np.argsort(np.linalg.norm(mean_v - mean_j[j], axis=1))[:64]
        A = verts[:, cand].transpose(0, 2, 1).reshape(n * 3, len(cand))
        b = joints[:, j].reshape(n * 3)
        lam = 1e3
        A = np.vstack([A, lam * np.ones((1, len(cand)))])
        b = np.concatenate([b, [lam]])
        w, _ = nnls(A, b, maxiter=50 * len(cand))
        reg[j, cand] = w / w.sum()
    return reg


def interior_vertices(model) -> np.ndarray:
    from anny.face_segmentation import get_face_segmentation_mask

    faces = model.faces.numpy()
    cavity = get_face_segmentation_mask(model, list(CAVITY_SEGMENTS))
    V = model.template_vertices.shape[0]
    outside = np.zeros(V, dtype=bool)
    outside[faces[~cavity].ravel()] = True
    inside = np.zeros(V, dtype=bool)
    inside[faces[cavity].ravel()] = True
    return inside & ~outside


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path,
                        default=REPO / "clothcap_torch/body/data/open_body_model.npz")
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--heldout", type=int, default=200)
    parser.add_argument("--components", type=int, default=64)
    parser.add_argument("--regressor-samples", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--report", type=Path, default=None,
                        help="also write the measured errors as JSON here")
    args = parser.parse_args(argv)
    torch.set_flush_denormal(True)
    t0 = time.time()

    model = build_anny()
    bones, bone_parents = list(model.bone_labels), [int(p) for p in model.bone_parents]
    merge = bone_to_joint(bones, bone_parents)

    train = sample_phenotypes(model, args.samples, args.seed)
    heldout = sample_phenotypes(model, args.heldout, args.seed + 1)
    verts, heads, _ = rest_shapes(model, train)
    hverts, hheads, _ = rest_shapes(model, heldout)
    joints, hjoints = smpl_joints(heads, bones), smpl_joints(hheads, bones)
    V = verts.shape[1]
    feats = np.concatenate([verts.reshape(len(verts), -1), joints.reshape(len(joints), -1)], 1)
    hfeats = np.concatenate([hverts.reshape(len(hverts), -1), hjoints.reshape(len(hjoints), -1)],
                            1)
    mean, dirs, std = pca(feats, args.components)
    errors = {}
    for c in sorted({10, 20, 32, 48, args.components} & set(range(1, args.components + 1))):
        errors[f"{c}_components"] = {
            "train": vertex_errors(feats, mean, dirs[:, :c], V),
            "heldout": vertex_errors(hfeats, mean, dirs[:, :c], V)}

    # skinning weights: anny's sparse (V, 9) bone weights summed into the 24 joints
    bone_w = model.vertex_bone_weights.numpy()
    bone_i = model.vertex_bone_indices.numpy()
    weights = np.zeros((V, 24))
    np.add.at(weights, (np.repeat(np.arange(V), bone_w.shape[1]), merge[bone_i].ravel()),
              bone_w.ravel())
    weights /= weights.sum(1, keepdims=True)

    sub = np.linspace(0, args.samples - 1, args.regressor_samples).astype(int)
    regressor = convex_regressor(verts[sub], joints[sub], weights)
    reg_err = np.linalg.norm(np.einsum("kv,nvi->nki", regressor, hverts) - hjoints, axis=-1)
    errors["convex_regressor_heldout"] = {"joint_mean_mm": float(reg_err.mean() * 1e3),
                                          "joint_max_mm": float(reg_err.max() * 1e3)}

    v_template = mean[: 3 * V].reshape(V, 3)
    J_template = mean[3 * V:].reshape(24, 3)
    shapedirs = dirs[: 3 * V].reshape(V, 3, -1)
    J_shapedirs = dirs[3 * V:].reshape(24, 3, -1)
    interior = interior_vertices(model)
    arm = J_template[SMPL_JOINT_NAMES.index("left_elbow")] - \
        J_template[SMPL_JOINT_NAMES.index("left_shoulder")]
    metadata = {
        "description": "Licence-free SMPL-format body model exported from anny",
        "attribution": "anny (c) 2025 NAVER Corp., Apache-2.0; MakeHuman assets CC0. "
                       "See clothcap_torch/body/data/NOTICE.",
        "anny_version": ANNY_VERSION, "topology": TOPOLOGY, "units": "m", "up_axis": "+Y",
        "forward_axis": "+Z", "axes_from_anny": AXES.tolist(), "samples": args.samples,
        "heldout": args.heldout, "seed": args.seed, "age_range": [18, 70],
        "components": args.components,
        "regressor_samples": args.regressor_samples, "errors": errors,
        "rest_arm_angle_deg": float(np.degrees(np.arctan2(-arm[1], arm[0]))),
        "interior_vertices": int(interior.sum()),
        "joint_bones": {k: list(v) for k, v in JOINT_BONES.items()},
        "leaf_joints": {k: list(v) for k, v in LEAF_JOINTS.items()},
    }
    data = BodyModelData(
        name="open", v_template=v_template, faces=model.faces.numpy().astype(np.int64),
        shapedirs=shapedirs, posedirs=None, J_template=J_template, J_shapedirs=J_shapedirs,
        weights=weights, parents=np.array(SMPL_PARENTS), joint_names=SMPL_JOINT_NAMES,
        part_labels=part_labels_from_weights(weights, SMPL_JOINT_NAMES),
        J_regressor=regressor, interior_mask=interior, rest_pose="A", metadata=metadata)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_body_model_npz(data, args.out)
    report = {"out": str(args.out), "seconds": round(time.time() - t0, 1),
              "fingerprint": data.fingerprint(), "errors": errors,
              "rest_arm_angle_deg": metadata["rest_arm_angle_deg"],
              "interior_vertices": metadata["interior_vertices"],
              "size_bytes": args.out.stat().st_size}
    text = json.dumps(report, indent=2)
    print(text)
    if args.report:
        args.report.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
