"""JSON Schema validation of what the package writes and reads (schemas in data_schema/)."""

from __future__ import annotations

import importlib.resources
import json
from typing import Any

import jsonschema

from ..errors import ClothCapError


class SchemaError(ClothCapError):
    """A document does not follow its schema in data_schema/."""


def load_schema(name: str) -> dict[str, Any]:
    """The schema ``data_schema/<name>.schema.json``."""
    resource = importlib.resources.files("clothcap_torch.data_schema") / f"{name}.schema.json"
    if not resource.is_file():
        raise SchemaError(f"no schema named {name!r}", expected="a file in data_schema/")
    return json.loads(resource.read_text())


def validate(document: Any, name: str, what: str = "document") -> None:
    """Raise :class:`SchemaError` listing every violation of schema ``name``."""
    validator = jsonschema.Draft202012Validator(load_schema(name))
    problems = sorted(validator.iter_errors(document), key=lambda e: list(e.absolute_path))
    if problems:
        lines = "; ".join(f"{'/'.join(map(str, p.absolute_path)) or '<root>'}: {p.message}"
                          for p in problems)
        raise SchemaError(f"{what} does not follow data_schema/{name}.schema.json",
                          got=lines)
