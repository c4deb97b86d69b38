"""Every package directory is installed, and the installed package carries its data."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_directory_is_listed_in_pyproject():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts)
             for p in (ROOT / "clothcap_torch").rglob("__init__.py")}
    assert found <= listed, f"add to pyproject packages: {sorted(found - listed)}"


def test_resources_are_importable():
    import importlib.resources

    assert (importlib.resources.files("clothcap_torch.configs") / "default.yaml").is_file()
    assert (importlib.resources.files("clothcap_torch.data_schema")
            / "body_info.schema.json").is_file()
    assert (importlib.resources.files("clothcap_torch.body") / "data" / "NOTICE").is_file()


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    blocks = [b.split("```")[0].strip() for b in readme.split("```bash")[1:]]
    assert len(blocks) == 2, "the README gives exactly two set-up commands"
    assert blocks[1] in ci, "the README's test command must be what .ci/run runs"


def _readme_example(name: str) -> str:
    """The README's Python block under ``<!-- tested: NAME (...) -->``."""
    found = re.search(rf"<!-- tested: {name} \(tests/test_packaging.py\) -->\s*```python\n"
                      r"(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert found, f"the README's tested example '{name}' is missing"
    return found.group(1)


def test_readme_python_example_runs():
    code = _readme_example("body model")
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    out, rest = namespace["out"], namespace["rest"]
    assert out.vertices.shape == (1, 13348, 3)
    assert (rest - out.v_shaped).abs().max() < 1e-4


def test_readme_pipeline_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(_readme_example("pipeline"), "README.md", "exec"), namespace)
    assert namespace["result"].ok and namespace["shirt"].shape[1] == 3
    assert (tmp_path / "demo_run" / "run.json").is_file()
