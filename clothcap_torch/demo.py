"""``clothcap demo``: the main job on the embedded default, grown stage by stage.

Stages so far: the open body model. The demo poses it with a random adult shape through a short
motion that starts in the A-pose of the pose prior and writes, per frame, the posed body mesh
(binary PLY, metres) and its parameters (npz), plus the model description. Frames already on disk
are skipped, so a killed demo resumes where it stopped.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch

from . import __version__
from .body import BodyParams, load_body_model
from .body.info import body_info
from .config import Config
from .io.writer import write_json, write_ply

DEMO_SEED = 0


def demo_motion(model, frames: int, seed: int = DEMO_SEED) -> BodyParams:
    """A shape and a short motion: from the A-pose prior mean, the arms rise and the knees
    bend a little, then back (radians)."""
    gen = torch.Generator().manual_seed(seed)
    betas = 0.7 * torch.randn(1, model.num_betas, generator=gen, dtype=torch.float64)
    mean = torch.as_tensor(model.pose_prior().mean).reshape(model.num_joints, 3)
    names = model.joint_names
    poses = []
    for k in range(frames):
        phase = math.sin(math.pi * k / max(frames - 1, 1))
        pose = mean.clone()
        for side, sign in (("left", 1.0), ("right", -1.0)):
            pose[names.index(f"{side}_shoulder"), 2] += sign * 0.6 * phase
            pose[names.index(f"{side}_knee"), 0] += 0.3 * phase
            pose[names.index(f"{side}_hip"), 0] -= 0.15 * phase
        poses.append(pose.reshape(-1))
    pose = torch.stack(poses)
    transl = torch.zeros(frames, 3, dtype=torch.float64)
    return BodyParams(betas=betas.expand(frames, -1).clone(), pose=pose, transl=transl)


def run_demo(out: Path, config: Config, force: bool = False) -> dict[str, Any]:
    device = config.runtime.apply()
    model = load_body_model(config.body.model, num_betas=config.body.num_betas,
                            dtype=config.runtime.torch_dtype, device=device)
    out = Path(out)
    info = body_info(model)
    write_json(out / "body_info.json", info)
    faces = model.data.faces
    rest = model.v_template.detach().cpu().numpy()
    if force or not (out / "body" / "rest.ply").exists():
        write_ply(out / "body" / "rest.ply", rest, faces)
    params = demo_motion(model, config.demo.frames).to(device=device,
                                                        dtype=config.runtime.torch_dtype)
    written, skipped = [], []
    for k in range(config.demo.frames):
        mesh_path = out / "body" / "frames" / f"frame_{k:05d}.ply"
        param_path = out / "body" / "frames" / f"frame_{k:05d}_params.npz"
        if not force and mesh_path.exists() and param_path.exists():
            skipped.append(k)
            continue
        frame = BodyParams(params.betas[k:k + 1], params.pose[k:k + 1], params.transl[k:k + 1])
        with torch.no_grad():
            vertices = model(frame.betas, frame.pose, frame.transl).vertices[0].cpu().numpy()
        write_ply(mesh_path, vertices, faces)
        frame.save(param_path)
        written.append(k)
    summary = {
        "clothcap_torch": __version__,
        "stages": ["body_model"],
        "body_model": {"name": model.name, "fingerprint": info["fingerprint"]},
        "config": config.to_dict(),
        "frames": config.demo.frames,
        "frames_written": written,
        "frames_skipped": skipped,
    }
    write_json(out / "demo.json", summary)
    return summary


__all__ = ["run_demo", "demo_motion"]
