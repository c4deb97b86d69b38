"""The output folder's layout: which stage writes which file where.

Every file a stage writes is one of its declared artifacts (the tables below, also written into
each stage's ``run.json``), and every module names an output file through
:func:`artifact_path`; per-frame files are named by :func:`frame_name`. Nothing else formats a
frame's file name. Reading an earlier stage's manifest (checked against the body model) is here
too, so that the stages, the evaluators and the report share one definition.

======================  ==================  ==============  ===================================
stage (run.json key)    command             folder          reads
======================  ==================  ==============  ===================================
``align``               ``align``           ``alignment/``  the scan sequence
``segment``             ``segment``         ``segmentation/``  align
``track_garments``      ``track-garments``  ``garments/``   align, segment
``undress``             ``undress``         ``undress/``    align, segment, track_garments
``retarget``            ``retarget``        ``retarget/``   undress (no run.json: its own
                                                            ``retarget.json`` per name)
======================  ==================  ==============  ===================================
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ClothCapError

if TYPE_CHECKING:
    from ..body import BodyModel


#: The pattern of a frame's files (``str.format`` with ``frame=<id>``).
FRAME = "frame_{frame:06d}"


def frame_name(frame_id: int, prefix: str = "frame") -> str:
    """``frame_000012`` for frame 12 (``prefix`` replaces ``frame``: ``preview_000012``)."""
    return FRAME.replace("frame_", f"{prefix}_", 1).format(frame=frame_id)


@dataclass(frozen=True)
class StageLayout:
    """Where one stage keeps its outputs: its ``run.json`` key ``name``, the CLI ``command``,
    the ``folder`` under OUT, the stages it reads (``upstream``), the configuration sections
    its outputs depend on (a resume with other values is refused), its ``artifacts`` (name ->
    ``path`` pattern relative to OUT with ``{frame}`` and other fields, ``format``,
    ``description``, optional ``arrays``), the ``marker``, the per-frame artifact written
    last, whose presence marks a frame finished, and the command line that makes them
    (``usage``, for error messages)."""

    name: str
    command: str
    folder: str
    upstream: tuple[str, ...]
    config_sections: tuple[str, ...]
    artifacts: dict[str, dict[str, Any]]
    marker: str | None = None
    usage: str = ""

    @property
    def manifest(self) -> str | None:
        """The manifest's path relative to OUT (``None``: the stage keeps none)."""
        return f"{self.folder}/run.json" if self.marker is not None else None


_ALIGN = {
    "template": {"path": "alignment/template.npz", "format": "npz",
                 "description": "cloth template A_bar in the rest pose (Eq. 8)",
                 "arrays": {"vertices": {"dtype": "float32", "shape": ["V", 3]},
                            "faces": {"dtype": "int32", "shape": ["F", 3]},
                            "betas": {"dtype": "float32", "shape": ["S"]},
                            "frame_id": {"dtype": "int64", "shape": []}}},
    "aligned_mesh": {"path": f"alignment/frames/{FRAME}.ply", "format": "ply",
                     "description": "the free-form mesh A_k"},
    "alignment": {"path": f"alignment/frames/{FRAME}.npz", "format": "npz",
                  "description": "body parameters, A_k and fit statistics (mm)",
                  "arrays": {"betas": {"dtype": "float32", "shape": ["S"]},
                             "pose": {"dtype": "float32", "shape": ["P"]},
                             "transl": {"dtype": "float32", "shape": [3]},
                             "vertices": {"dtype": "float32", "shape": ["V", 3]},
                             "scan_to_mesh_mean_mm": {"dtype": "float64", "shape": []},
                             "scan_to_mesh_p95_mm": {"dtype": "float64", "shape": []},
                             "flipped_faces": {"dtype": "int64", "shape": []}}},
    "template_mesh": {"path": "alignment/template.ply", "format": "ply",
                      "description": "the cloth template A_bar (rest pose) as a mesh"},
    "energies": {"path": f"alignment/frames/{FRAME}_energies.json", "format": "json",
                 "description": "per-round energies of the fit"},
    "body_mesh": {"path": f"body/frames/{FRAME}.ply", "format": "ply",
                  "description": "the posed body model M(beta, theta_k)"},
}

_SEGMENT = {
    "garments": {"path": "segmentation/garments.json", "format": "json",
                 "description": "the garment configuration used: label names, ring table "
                                "(ring id -> garment, ring), priors"},
    "segmentation": {
        "path": f"segmentation/frames/{FRAME}.npz", "format": "npz",
        "description": "labels (0 skin, i garment i; -1 unlabelled), per-class probabilities, "
                       "ring ids of the scan points and ring_<garment>__<ring> ordered vertex "
                       "ids of every ring found",
        "arrays": {"vertex_labels": {"dtype": "int16", "shape": ["V"]},
                   "point_labels": {"dtype": "int16", "shape": ["N"]},
                   "vertex_probabilities": {"dtype": "float32", "shape": ["V", "C"]},
                   "point_probabilities": {"dtype": "float16", "shape": ["N", "C"]},
                   "point_ring": {"dtype": "int16", "shape": ["N"]}}},
    "segmented_mesh": {"path": f"segmentation/frames/{FRAME}.ply", "format": "ply",
                       "description": "the alignment A_k coloured by vertex label"},
    "minimal_shape": {"path": "segmentation/minimal_shape.npz", "format": "npz",
                      "description": "the inner body's shape where a minimally clothed scan "
                                     "was given: its MCS in the rest pose, vertices (V, 3), "
                                     "betas, source (the scan), stats, key (what the fit "
                                     "depends on; the undressing takes it where it matches)"},
    "state": {"path": "segmentation/state.npz", "format": "npz",
              "description": "the appearance state and the inner body's shape after the "
                             "last finished frame (resume)"},
}

_GARMENTS = {
    "template": {"path": "garments/template.npz", "format": "npz",
                 "description": "the multi-cloth template L_bar in the rest pose: per part "
                                "<part>__rest, __faces, __source (body vertex it was cut from, "
                                "-1 none), __weights (skinning), __ring__<ring> ordered vertex "
                                "ids; part_names, part_labels, betas, frame_id",
                 "arrays": {"part_labels": {"dtype": "int64", "shape": ["P"]},
                            "betas": {"dtype": "float32", "shape": ["S"]}}},
    "template_mesh": {"path": "garments/template_{part}.ply", "format": "ply",
                      "description": "one part of the multi-cloth template (rest pose)"},
    "part_mesh": {"path": f"garments/frames/{FRAME}" + "_{part}.ply", "format": "ply",
                  "description": "one tracked part; vertex i is vertex i of its template"},
    "garments": {"path": f"garments/frames/{FRAME}.npz", "format": "npz",
                 "description": "pose, transl, <part>__vertices of every part and "
                                "<part>__ring__<ring> ordered vertex ids (template order)",
                 "arrays": {"pose": {"dtype": "float32", "shape": ["P"]},
                            "transl": {"dtype": "float32", "shape": [3]}}},
    "energies": {"path": f"garments/frames/{FRAME}_energies.json", "format": "json",
                 "description": "per-round energies (paper scale) of the frame's fit"},
}

_UNDRESS = {
    "mcs": {"path": "undress/mcs.npz", "format": "npz",
            "description": "the minimally clothed shape in the rest pose: vertices (V, 3), "
                           "faces, betas, source (scan or sequence)"},
    "mcs_mesh": {"path": "undress/mcs.ply", "format": "ply",
                 "description": "the minimally clothed shape (rest pose)"},
    "garments": {"path": "undress/garments.npz", "format": "npz",
                 "description": "per garment <g>__rest (template), __faces, __weights, "
                                "__source, __face and __bary (association U to the MCS), "
                                "__colours; names"},
    "undressed": {"path": f"undress/frames/{FRAME}.npz", "format": "npz",
                  "description": "pose, transl, undressed (N_bar_k), d_dyna (Eq. 22), "
                                 "<g>__d_cloth (Eq. 23), <g>__rest (G_bar_k)"},
    "body_mesh": {"path": f"undress/frames/{FRAME}_body.ply", "format": "ply",
                  "description": "the posed undressed shape N_k"},
    "uv_layout": {"path": "undress/uv/{garment}.npz", "format": "npz",
                  "description": "a garment's UV layout: uv (A, 2) at texel centres, vertex "
                                 "(A,) its mesh vertex, faces (F, 3) into uv, resolution"},
    "uv_mesh": {"path": "undress/uv/{garment}.obj", "format": "obj",
                "description": "the garment's rest template with its UV layout (vt)"},
    "displacement_map": {"path": f"undress/frames/{FRAME}" + "_{garment}_d_cloth.exr",
                         "format": "exr",
                         "description": "D_cloth of one garment and frame in its UV layout: "
                                        "float32 channels X, Y, Z in metres (rest pose)"},
}

_RETARGET = {
    "summary": {"path": "retarget/{name}/retarget.json", "format": "json",
                "description": "target, poses, seed, garments and per target and frame the "
                               "dressing metrics"},
    "dressed": {"path": f"retarget/{{name}}/{{target}}/{FRAME}.npz", "format": "npz",
                "description": "body and <garment>__vertices of one dressed frame (and the "
                               "pose, from a pose file)"},
    "dressed_body": {"path": f"retarget/{{name}}/{{target}}/{FRAME}_body.ply",
                     "format": "ply", "description": "the dressed body"},
    "dressed_garment": {"path": f"retarget/{{name}}/{{target}}/{FRAME}_{{garment}}.ply",
                        "format": "ply", "description": "one dressed garment (vertex colours)"},
    "contact_sheet": {"path": "retarget/{name}/contact_sheet.png", "format": "png",
                      "description": "a dressed population, front view (dress-population)"},
}

#: The stages in pipeline order (``clothcap run`` chains the first four).
STAGES: dict[str, StageLayout] = {s.name: s for s in (
    StageLayout("align", "align", "alignment", (), ("body", "align"), _ALIGN, "alignment",
                "clothcap align SCAN_DIR --out OUT"),
    StageLayout("segment", "segment", "segmentation", ("align",), ("segment",), _SEGMENT,
                "segmentation", "clothcap segment OUT --garments CONFIG"),
    StageLayout("track_garments", "track-garments", "garments", ("align", "segment"),
                ("multi_cloth",), _GARMENTS, "garments", "clothcap track-garments OUT"),
    StageLayout("undress", "undress", "undress", ("align", "segment", "track_garments"),
                ("align", "retarget"), _UNDRESS, "undressed", "clothcap undress OUT"),
    StageLayout("retarget", "retarget", "retarget", ("undress",), ("retarget",), _RETARGET,
                usage="clothcap retarget OUT --target TARGET"),
)}

#: Where each stage with a manifest keeps it, relative to the output folder (``clothcap run``
#: writes the whole pipeline's into ``OUT/run.json``).
STAGE_MANIFESTS = {name: s.manifest for name, s in STAGES.items() if s.manifest is not None}


def artifact_path(out: str | Path, stage: str, artifact: str, frame: int | None = None,
                  **fields: str) -> Path:
    """The file of ``stage``'s ``artifact`` under ``out``: the pattern of its table filled with
    ``frame`` and ``fields`` (``part``, ``garment``, ``name``, ``target``). The one way any
    module names an output file."""
    pattern = STAGES[stage].artifacts[artifact]["path"]
    return Path(out) / pattern.format(frame=frame, **fields)


#: The ground truth a synthetic sequence carries (``<sequence>/ground_truth/``), relative to
#: that folder: the subject, and per frame the true body, garments and labels.
GROUND_TRUTH = {"subject": "subject.npz", "frames": f"frames/{FRAME}.npz"}


def ground_truth_dir(truth: str | Path) -> Path:
    """The ground-truth folder of ``truth``: a synthetic sequence folder, or that folder
    itself."""
    truth = Path(truth)
    return truth if (truth / GROUND_TRUTH["subject"]).is_file() else truth / "ground_truth"


def ground_truth_path(root: str | Path, frame_id: int) -> Path:
    """The ground truth of ``frame_id`` in the ground-truth folder ``root``."""
    return Path(root) / GROUND_TRUTH["frames"].format(frame=frame_id)


def frame_finished(out: str | Path, stage: str, frame_id: int) -> bool:
    """Whether ``stage``'s marker artifact of ``frame_id`` is on disk (it is written last)."""
    return artifact_path(out, stage, STAGES[stage].marker, frame_id).is_file()


def stage_manifest(out: str | Path, stage: str) -> Path:
    """The ``run.json`` of ``stage`` (a key of :data:`STAGE_MANIFESTS`) under ``out``."""
    return Path(out) / STAGE_MANIFESTS[stage]


def load_stage_run(path: Path, model: BodyModel, command: str) -> dict[str, Any]:
    """The ``run.json`` of an earlier stage, checked: it exists and was made with ``model``."""
    if not path.is_file():
        raise ClothCapError(f"no {path.name} in {path.parent}",
                            expected=f"the output of `{command}`", fix=f"run `{command}` first")
    doc = json.loads(path.read_text())
    fingerprint = model.data.fingerprint()
    if doc["body_model"]["fingerprint"] != fingerprint:
        raise ClothCapError(f"{path} was made with another body model",
                            expected=f"fingerprint {doc['body_model']['fingerprint'][:12]}"
                            f"... ({doc['body_model']['name']})",
                            got=f"{fingerprint[:12]}... ({model.name})",
                            fix="use the body model of that run (--set body.model=...)")
    return doc


__all__ = ["FRAME", "GROUND_TRUTH", "STAGES", "STAGE_MANIFESTS", "StageLayout", "artifact_path",
           "frame_finished", "frame_name", "ground_truth_dir", "ground_truth_path",
           "load_stage_run", "stage_manifest"]
