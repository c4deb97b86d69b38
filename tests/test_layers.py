"""The house rules of issue 19, checked on the package's source: what each subpackage may
import, no import cycle between subpackages, no module over 600 lines, no function over 80
lines (the CLI's argument parser excepted), and per-frame file names formatted in one place."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import clothcap_torch

ROOT = Path(clothcap_torch.__file__).parent
ENTRY = {"pipeline", "batch", "chunks", "commands", "cli", "demo"}      # the entry points
LOWER = {"stages", "viz", "eval"} | ENTRY
FORBIDDEN = {"body": LOWER, "geometry": LOWER, "io": LOWER, "energies": LOWER,
             "segmentation": LOWER, "synth": LOWER, "optim": LOWER, "config": LOWER,
             "timing": LOWER | {"body", "geometry", "io", "energies", "segmentation", "synth",
                                "optim", "config"},
             "eval": {"stages", "viz"} | ENTRY, "viz": {"stages", "eval"} | ENTRY,
             "stages": {"viz", "eval"} | ENTRY}


def _modules() -> list[Path]:
    return sorted(p for p in ROOT.rglob("*.py") if "vendor" not in p.parts)


def _subpackage(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return parts[0]


def _imported(path: Path) -> set[str]:
    """The top-level clothcap_torch modules or subpackages a module imports (relative imports
    resolved against its own package)."""
    here = list(path.relative_to(ROOT).with_suffix("").parts[:-1])
    tree = ast.parse(path.read_text())
    typing_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If)
                   and ast.unparse(block.test) == "TYPE_CHECKING"
                   for n in ast.walk(block)}      # annotations only: no runtime import
    found = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[:len(here) - (node.level - 1)] if node.level > 1 else here
                parts = base + (node.module.split(".") if node.module else [])
                if not parts:      # ``from .. import x``: x names modules of the package
                    parts = [alias.name for alias in node.names][:1]
            elif node.module and node.module.startswith("clothcap_torch."):
                parts = node.module.split(".")[1:]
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
    for path in _modules():
        forbidden = FORBIDDEN.get(_subpackage(path), set())
        hits = _imported(path) & forbidden
        if hits:
            wrong.append(f"{path.relative_to(ROOT)} imports {sorted(hits)}")
    assert not wrong


def test_the_subpackages_import_one_another_without_a_cycle():
    graph: dict[str, set[str]] = {}
    for path in _modules():
        own = _subpackage(path)
        graph.setdefault(own, set()).update(_imported(path) - {own, "__init__", "__version__"})
    order, state = [], {}

    def visit(node: str, trail: list[str]) -> None:
        if state.get(node) == "done":
            return
        assert state.get(node) != "open", f"import cycle: {' -> '.join(trail + [node])}"
        state[node] = "open"
        for other in sorted(graph.get(node, ())):
            visit(other, trail + [node])
        state[node] = "done"
        order.append(node)

    for node in sorted(graph):
        visit(node, [])
    assert "stages" in order and order.index("io") < order.index("stages")


def test_no_module_is_over_600_lines_and_no_function_over_80():
    long_modules, long_functions = [], []
    for path in _modules():
        source = path.read_text()
        if len(source.splitlines()) > 600:
            long_modules.append(f"{path.relative_to(ROOT)} {len(source.splitlines())}")
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > 80 and (path.name, node.name) != ("cli.py", "build_parser"):
                    long_functions.append(f"{path.relative_to(ROOT)}:{node.name} {length}")
    assert not long_modules and not long_functions, (long_modules, long_functions)


def _zero_padded_formats(tree: ast.AST) -> list[int]:
    """Lines of code (not docstrings) that format a frame number the way frame files are
    named: an f-string field ``{x:06d}``, or a ``"{frame:06d}"`` / ``"%06d"`` pattern."""
    docstrings = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Expr)}
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.FormattedValue) and node.format_spec is not None and \
                ast.unparse(node.format_spec)[2:-1] == "06d":
            lines.append(node.lineno)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and \
                id(node) not in docstrings and re.search(r":06d\}|%06d", node.value):
            lines.append(node.lineno)
    return lines


def test_frame_file_names_are_formatted_in_one_place():
    """``frame_000012``-style names come from io/layout.py alone (its FRAME pattern and
    frame_name); every other module names output files through artifact_path."""
    elsewhere = [f"{path.relative_to(ROOT)}:{line}" for path in _modules()
                 if path.relative_to(ROOT) != Path("io/layout.py")
                 for line in _zero_padded_formats(ast.parse(path.read_text()))]
    assert not elsewhere
    assert _zero_padded_formats(ast.parse((ROOT / "io/layout.py").read_text()))
