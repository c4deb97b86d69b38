"""JSON Schema validation of what the package writes and reads (schemas in data_schema/)."""

from __future__ import annotations

import importlib.resources
import json
from typing import Any

import jsonschema

from ..errors import ClothCapError
from ..timing import timed


class SchemaError(ClothCapError):
    """A document does not follow its schema in data_schema/."""


def load_schema(name: str) -> dict[str, Any]:
    """The schema ``data_schema/<name>.schema.json``."""
    resource = importlib.resources.files("clothcap_torch.data_schema") / f"{name}.schema.json"
    if not resource.is_file():
        raise SchemaError(f"no schema named {name!r}", expected="a file in data_schema/")
    return json.loads(resource.read_text())


def _registry():
    from referencing import Registry, Resource

    folder = importlib.resources.files("clothcap_torch.data_schema")
    resources = []
    for entry in folder.iterdir():
        if entry.name.endswith(".schema.json"):
            schema = json.loads(entry.read_text())
            resources.append((schema["$id"], Resource.from_contents(schema)))
    return Registry().with_resources(resources)


def validate(document: Any, name: str, what: str = "document") -> None:
    """Raise :class:`SchemaError` listing every violation of schema ``name`` (references
    between the schemas in data_schema/ resolve)."""
    validator = jsonschema.Draft202012Validator(load_schema(name), registry=_registry())
    problems = sorted(validator.iter_errors(document), key=lambda e: list(e.absolute_path))
    if problems:
        lines = "; ".join(f"{'/'.join(map(str, p.absolute_path)) or '<root>'}: {p.message}"
                          for p in problems)
        raise SchemaError(f"{what} does not follow data_schema/{name}.schema.json",
                          got=lines)


def check_arrays(path: str, contract: dict[str, Any], sizes: dict[str, int] | None = None
                 ) -> dict[str, int]:
    """Check an npz file against an artifact's array contract (see run.schema.json).

    Symbolic dimensions (``"V"``, ``"N"``) must agree across arrays and with ``sizes`` when
    given. Returns the sizes found. Raises :class:`SchemaError` listing every mismatch.
    """
    import numpy as np

    sizes = dict(sizes or {})
    problems = []
    with np.load(path) as data:
        for key, spec in contract.items():
            if key not in data:
                problems.append(f"missing array '{key}'")
                continue
            arr = data[key]
            if str(arr.dtype) != spec["dtype"]:
                problems.append(f"'{key}' dtype {arr.dtype}, expected {spec['dtype']}")
            if arr.ndim != len(spec["shape"]):
                problems.append(f"'{key}' shape {arr.shape}, expected {spec['shape']}")
                continue
            for dim, want in zip(arr.shape, spec["shape"]):
                if isinstance(want, str):
                    if sizes.setdefault(want, dim) != dim:
                        problems.append(f"'{key}' has {want} = {dim}, elsewhere {sizes[want]}")
                elif dim != want:
                    problems.append(f"'{key}' shape {arr.shape}, expected {spec['shape']}")
    if problems:
        raise SchemaError(f"{path} does not follow its array contract", got="; ".join(problems))
    return sizes


def read_arrays(path, keys: tuple[str, ...], rerun: str) -> dict[str, Any]:
    """Arrays ``keys`` of an earlier stage's npz output, or a :class:`SchemaError` naming the
    file, what is wrong with it (missing, unreadable, lacking a key) and the command
    ``rerun`` that writes it again."""
    import zipfile

    import numpy as np

    try:
        with timed("reading"), np.load(path) as data:
            missing = [k for k in keys if k not in data.files]
            if missing:
                raise SchemaError(f"{path} lacks arrays {missing}", expected=str(list(keys)),
                                  fix=f"rerun `{rerun}`")
            return {k: data[k] for k in keys}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise SchemaError(f"{path} cannot be read", got=f"{type(exc).__name__}: {exc}",
                          fix=f"rerun `{rerun}` (with --force if the file is corrupt)") from exc
