"""The subject's minimally clothed scan (paper 5.4, the optional input): where it comes from,
its minimally clothed shape (MCS), fitted once per output folder, and the checks on it.

Two stages use the MCS of the scan: segmentation (the inner body of the geometric evidence,
``segment.inner_from_minimal_scan``) and undressing (``N_bar_mcs``). The first that needs it
fits it (:func:`mcs_from_scan`) and writes it; the undressing takes the segmentation's
``minimal_shape.npz`` where it was fitted to the same scan (the same bytes) with the same
body model and settings (:func:`fit_key`), so one sequence fits it once.

Checks (:func:`scan_doubts`): the MCS lying far from its own scan (a failed fit, or a scan that
is not one clean body) and a skeleton unlike the clothed frames' (the scan of another
subject). Either is a warning that flags the frame it is found on; neither stops a run.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..body import BodyModel
from ..config import Config
from ..io.layout import artifact_path
from .captured import RetargetError
from .runner import file_sha256


def minimal_scan_source(seq: Any, mcs_scan: str | Path | None) -> str | None:
    """The minimally clothed scan of the subject: ``mcs_scan``'s resolved path, else the
    sequence manifest's ``minimal_scan``, else None."""
    if mcs_scan is not None:
        if not Path(mcs_scan).is_file():
            raise RetargetError(f"minimally clothed scan {mcs_scan} does not exist",
                                expected="a PLY, OBJ or NPZ scan of the subject",
                                fix="check the --mcs-scan path")
        return str(Path(mcs_scan).resolve())
    if seq.minimal_scan is not None:
        return str(seq.minimal_scan.scan)
    return None


def read_minimal_scan(seq: Any, mcs_scan: str | Path | None) -> np.ndarray:
    """The points (N, 3), metres, of ``mcs_scan`` (in the sequence's units and up axis) or of
    the manifest's minimally clothed scan."""
    from ..io.scans import read_scan

    scan = (read_scan(mcs_scan, units=seq.units, up_axis=seq.up_axis)
            if mcs_scan is not None else seq.read_minimal_scan())
    return scan.points


def mcs_from_scan(points: np.ndarray, model: BodyModel, config: Config
                  ) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """The MCS of a minimally clothed scan (N, 3), metres: the single-mesh stage's model-only
    fit (global alignment, then pose and shape, paper 5.1) starts ``T(beta) + D`` on every
    scan point (:meth:`Undresser.mcs_from_frames` with one frame, no cloth; every vertex is
    skin, since nothing covers the scan). Returns the rest vertices (1, V, 3), betas (1, S)
    and statistics (``scan_to_mesh_mean_mm``: the posed MCS from the scan's points)."""
    from ..geometry.metrics import scan_to_mesh
    from .align.single_mesh import SingleMeshAligner
    from .undress import FrameCloth, Undresser   # which imports this module

    undresser = Undresser(model, config.retarget, np.zeros(model.num_vertices, bool))
    ref = model.v_template
    pts = torch.as_tensor(points, dtype=ref.dtype, device=ref.device)
    aligner = SingleMeshAligner(model, config.align)
    state = aligner.fit_model(aligner.subset(pts))
    frame = FrameCloth(-1, state.pose.detach(), state.transl.detach(), [], points,
                       state.betas.detach())
    rest, betas, history = undresser.mcs_from_frames([frame], state.betas.detach())
    with torch.no_grad():
        posed = model.pose_vertices(rest, betas, state.pose,
                                    undresser.transl_for(frame, betas))[0]
    residual = scan_to_mesh(pts, posed, aligner.topology.surface_faces)
    stats = {"scan_to_mesh_mean_mm": float(residual.mean() * 1e3),
             "energies": [r.energies for r in history]}
    return rest, betas, stats


def fit_key(source: str, model: BodyModel, config: Config) -> str:
    """What the MCS of the scan at ``source`` depends on, as JSON: the scan's SHA-256, the body
    model, the single-mesh and retargeting sections (the fit's settings) and the dtype."""
    cfg = config.to_dict()
    return json.dumps({"scan": source, "sha256": file_sha256(Path(source)),
                       "body_model": model.data.fingerprint(), "align": cfg["align"],
                       "retarget": cfg["retarget"], "dtype": cfg["runtime"]["dtype"]},
                      sort_keys=True)


def write_minimal_shape(out: Path, rest: torch.Tensor, betas: torch.Tensor,
                        stats: dict[str, Any], source: str, key: str) -> None:
    """``OUT/segmentation/minimal_shape.npz``: the MCS ``rest`` (1, V, 3), ``betas`` (1, S),
    its scan ``source``, statistics and :func:`fit_key`."""
    from ..io.writer import write_npz

    write_npz(artifact_path(out, "segment", "minimal_shape"),
              vertices=rest[0].cpu().numpy().astype(np.float32),
              betas=betas[0].cpu().numpy().astype(np.float32), source=np.array(source),
              stats=np.array(json.dumps(stats)), key=np.array(key))


def fitted_minimal_shape(out: Path, key: str, model: BodyModel
                         ) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]] | None:
    """The MCS (1, V, 3), betas (1, S) and statistics the segmentation wrote to ``out`` for
    the fit :func:`fit_key` ``key`` names, or None (none written, or another scan, body
    model or settings)."""
    path = artifact_path(out, "segment", "minimal_shape")
    if not path.is_file():
        return None
    with np.load(path) as data:
        if "key" not in data.files or str(data["key"]) != key:
            return None
        ref = model.v_template
        t = lambda a: torch.as_tensor(a, dtype=ref.dtype, device=ref.device)[None]  # noqa: E731
        return t(data["vertices"]), t(data["betas"]), json.loads(str(data["stats"]))


def mcs_of_scan(out: Path, seq: Any, mcs_scan: str | Path | None, source: str,
                model: BodyModel, config: Config, keep: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any], bool]:
    """The MCS of the scan at ``source`` (``mcs_scan``, else the manifest's): rest vertices
    (1, V, 3), betas (1, S), statistics, and whether it was fitted now (False: taken from the
    segmentation's ``minimal_shape.npz``, :func:`fitted_minimal_shape`). With ``keep`` (the
    segmentation, which owns that file), a fit made now is written there with its key."""
    key = fit_key(source, model, config)
    found = fitted_minimal_shape(out, key, model)
    if found is not None:
        return (*found, False)
    rest, betas, stats = mcs_from_scan(read_minimal_scan(seq, mcs_scan), model, config)
    if keep:
        write_minimal_shape(out, rest, betas, stats, source, key)
    return rest, betas, stats, True


def skeleton_gap(model: BodyModel, betas: np.ndarray, clothed_betas: np.ndarray) -> float:
    """Mean distance (m) between the rest joints ``J(beta)`` of the MCS's ``betas`` (S,) and of
    the clothed frames' fit ``clothed_betas`` (S,), each set centred on its mean: the cloth
    thickens a fit but hardly moves its joints; another subject's skeleton differs."""
    ref = model.v_template
    with torch.no_grad():
        joints = model.joints(torch.as_tensor(np.stack([betas, clothed_betas]),
                                              dtype=ref.dtype, device=ref.device))
    joints = joints - joints.mean(1, keepdim=True)
    return float((joints[0] - joints[1]).norm(dim=1).mean())


def scan_doubts(model: BodyModel, config: Config, source: str, stats: dict[str, Any],
                betas: np.ndarray, clothed_betas: np.ndarray) -> list[str]:
    """Warnings on the MCS of ``source``: farther than ``segment.minimal_max_residual`` (mean)
    from its own scan's points, or a skeleton more than ``retarget.mcs_max_skeleton_gap``
    (:func:`skeleton_gap`) from the clothed frames' fit ``clothed_betas``."""
    doubts = []
    residual = float(stats["scan_to_mesh_mean_mm"])
    limit = 1e3 * config.segment.minimal_max_residual
    if residual > limit:
        doubts.append(f"the minimally clothed scan's shape lies {residual:.1f} mm (mean) from "
                      f"{source}, over {limit:.1f} mm: its fit failed or the scan is not one "
                      "clean body (units, clutter?), and the body under the cloth may be off; "
                      "check the scan, or --set segment.inner_from_minimal_scan=false")
    gap, most = 1e3 * skeleton_gap(model, betas, clothed_betas), \
        1e3 * config.retarget.mcs_max_skeleton_gap
    if gap > most:
        doubts.append(f"the minimally clothed scan {source} has another skeleton than the "
                      f"clothed frames: its joints lie {gap:.1f} mm (mean) from theirs, over "
                      f"{most:.1f} mm; is it a scan of this subject? Pass the subject's own "
                      "scan (--mcs-scan), or estimate the shape from the sequence "
                      "(clothcap undress --mcs-from-sequence)")
    return doubts


__all__ = ["fit_key", "fitted_minimal_shape", "mcs_from_scan", "mcs_of_scan",
           "minimal_scan_source", "read_minimal_scan", "scan_doubts", "skeleton_gap",
           "write_minimal_shape"]
