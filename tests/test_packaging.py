"""Every package directory is installed, and the installed package carries its data."""

from __future__ import annotations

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


def test_readme_python_example_runs():
    readme = (ROOT / "README.md").read_text()
    code = readme.split("```python")[1].split("```")[0]
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    out, rest = namespace["out"], namespace["rest"]
    assert out.vertices.shape == (1, 13348, 3)
    assert (rest - out.v_shaped).abs().max() < 1e-4
