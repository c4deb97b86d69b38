"""Loading the configuration: the packaged ``configs/default.yaml``, then an optional user file
that overrides some of its keys, then ``section.key=value`` overrides (values parsed as YAML);
unknown keys and values of the wrong type are refused with the key named."""

from __future__ import annotations

import dataclasses
import importlib.resources
import os
from pathlib import Path
from typing import Any, Iterable
import yaml
from ..errors import ConfigError
from .ranges import check_ranges
from .sections import Config


def default_config_path() -> Path:
    return Path(str(importlib.resources.files("clothcap_torch.configs") / "default.yaml"))


def read_yaml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist", fix="check the --config path")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML", got=str(exc)) from exc
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}", expected="a mapping of sections",
                          got=type(data).__name__)
    return data


def _merge(base: dict[str, Any], update: dict[str, Any], where: str) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        if key not in base:
            raise ConfigError(f"unknown config key '{where}{key}'",
                              expected=f"one of {sorted(base)}", got=repr(key),
                              fix="check the spelling against configs/default.yaml")
        if isinstance(base[key], dict):
            if not isinstance(value, dict):
                raise ConfigError(f"config section '{where}{key}'", expected="a mapping",
                                  got=repr(value))
            out[key] = _merge(base[key], value, f"{where}{key}.")
        else:
            out[key] = value
    return out


def _parse_override(text: str) -> dict[str, Any]:
    if "=" not in text:
        raise ConfigError("config override", expected="section.key=value", got=repr(text))
    dotted, raw = text.split("=", 1)
    value = yaml.safe_load(raw) if raw.strip() else None
    nested: dict[str, Any] = {}
    cursor = nested
    parts = dotted.strip().split(".")
    for part in parts[:-1]:
        cursor = cursor.setdefault(part, {})
    cursor[parts[-1]] = value
    return nested


def _build(values: dict[str, Any]) -> Config:
    sections = {}
    for section in dataclasses.fields(Config):
        cls = section.default_factory
        defaults = cls()
        for f in dataclasses.fields(cls):
            value, default = values[section.name][f.name], getattr(defaults, f.name)
            if isinstance(default, float) and isinstance(value, int) and not isinstance(
                    value, bool):
                values[section.name][f.name] = value = float(value)
            if isinstance(default, float) and isinstance(value, str):
                try:   # YAML 1.1 reads 1e5 (no dot) as a string
                    values[section.name][f.name] = value = float(value)
                except ValueError:
                    pass
            if isinstance(default, tuple) and isinstance(value, list):
                item = str if (default and isinstance(default[0], str)) or \
                    "tuple[str" in str(f.type) else float
                try:
                    values[section.name][f.name] = value = tuple(item(x) for x in value)
                except (TypeError, ValueError):
                    raise ConfigError(f"config key '{section.name}.{f.name}'",
                                      expected=f"a list of {item.__name__}s",
                                      got=repr(value)) from None
            if default is None and value is not None:   # an optional setting: its annotation
                kind = next((t for t in (int, float, str) if str(f.type).startswith(
                    t.__name__)), None)
                if kind is not None and (not isinstance(value, kind) or isinstance(value, bool)):
                    raise ConfigError(f"config key '{section.name}.{f.name}'",
                                      expected=f"null or a {kind.__name__}", got=repr(value))
            wrong_type = (value is not None and default is not None
                          and not isinstance(value, type(default)))
            if wrong_type or isinstance(value, bool) != isinstance(default, bool):
                if value is None and default is None:
                    continue
                raise ConfigError(f"config key '{section.name}.{f.name}'",
                                  expected=type(default).__name__ if default is not None
                                  else "null or a value", got=repr(value))
        obj = cls(**values[section.name])
        check_ranges(section.name, obj)
        obj.validate()
        sections[section.name] = obj
    return Config(**sections)


def load_config(path: str | os.PathLike | None = None,
                overrides: Iterable[str] = ()) -> Config:
    """Defaults, then the file at ``path`` (if any), then ``section.key=value`` overrides."""
    values = _merge(Config().to_dict(), read_yaml(default_config_path()), "")
    if path is not None:
        values = _merge(values, read_yaml(Path(path)), "")
    for text in overrides:
        values = _merge(values, _parse_override(text), "")
    return _build(values)
