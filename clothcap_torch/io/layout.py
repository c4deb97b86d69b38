"""Where the stages keep their outputs in an output folder: each stage's manifest, and reading
an earlier stage's manifest (checked against the body model). The stages, the evaluators and
the report all name these files through here."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ClothCapError

if TYPE_CHECKING:
    from ..body import BodyModel


#: Where each stage keeps its manifest, relative to the output folder (``clothcap run`` writes
#: the whole pipeline's into ``OUT/run.json``).
STAGE_MANIFESTS = {"align": "alignment/run.json", "segment": "segmentation/run.json",
                   "track_garments": "garments/run.json", "undress": "undress/run.json"}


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


__all__ = ["STAGE_MANIFESTS", "load_stage_run", "stage_manifest"]
