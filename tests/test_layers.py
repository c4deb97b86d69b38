"""The package's layers: what each subpackage may import (issue 19). The lower layers (body,
geometry, io, energies, segmentation, synth) and the consumers of outputs (eval, viz) import
no stage; the stages import no viz."""

from __future__ import annotations

import ast
from pathlib import Path

import clothcap_torch

ROOT = Path(clothcap_torch.__file__).parent
FORBIDDEN = {"body": {"stages", "viz", "eval"}, "geometry": {"stages", "viz", "eval"},
             "io": {"stages", "viz", "eval"}, "energies": {"stages", "viz", "eval"},
             "segmentation": {"stages", "viz", "eval"}, "synth": {"stages", "viz", "eval"},
             "eval": {"stages", "viz"}, "viz": {"stages", "eval"}, "stages": {"viz", "eval"}}


def _imported_subpackages(path: Path) -> set[str]:
    """The clothcap_torch subpackages a module imports (relative or absolute imports)."""
    package = path.relative_to(ROOT).parts[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module is not None or \
                isinstance(node, ast.ImportFrom) and node.level:
            module = node.module or ""
            if node.level == 1:
                parts = [package] + module.split(".") if module else [package]
            elif node.level >= 2:
                parts = module.split(".")
            elif module.startswith("clothcap_torch."):
                parts = module.split(".")[1:]
            else:
                continue
            found.add(parts[0])
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("clothcap_torch."):
                    found.add(alias.name.split(".")[1])
    return found


def test_no_layer_imports_the_layers_above_it():
    wrong = []
    for package, forbidden in FORBIDDEN.items():
        for path in sorted((ROOT / package).rglob("*.py")):
            hits = _imported_subpackages(path) & forbidden
            if hits:
                wrong.append(f"{path.relative_to(ROOT)} imports {sorted(hits)}")
    assert not wrong
