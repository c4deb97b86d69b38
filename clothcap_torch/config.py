"""Configuration: frozen dataclasses loaded from YAML, unknown keys rejected, dotted overrides.

``load_config()`` reads the packaged ``configs/default.yaml``, then an optional user file that
overrides some of its keys, then ``section.key=value`` overrides (values parsed as YAML).
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import torch
import yaml

from .errors import ConfigError


@dataclass(frozen=True)
class RuntimeConfig:
    device: str = "cpu"
    dtype: str = "float32"
    threads: int = 1
    flush_denormal: bool = True

    @property
    def torch_dtype(self) -> torch.dtype:
        return {"float32": torch.float32, "float64": torch.float64}[self.dtype]

    def validate(self) -> None:
        if self.dtype not in ("float32", "float64"):
            raise ConfigError("runtime.dtype", expected="float32 or float64", got=repr(self.dtype))
        if self.threads < 1:
            raise ConfigError("runtime.threads", expected="an integer >= 1", got=str(self.threads))
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as exc:
            raise ConfigError("runtime.device", expected="a torch device such as cpu or cuda:0",
                              got=repr(self.device)) from exc

    def apply(self) -> torch.device:
        """Set torch's thread count and denormal flushing; return the device."""
        torch.set_num_threads(self.threads)
        if self.flush_denormal:
            torch.set_flush_denormal(True)
        device = torch.device(self.device)
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError("runtime.device", expected="an available device",
                              got=f"{self.device} but torch sees no CUDA device",
                              fix="use --device cpu")
        return device


@dataclass(frozen=True)
class BodyConfig:
    model: str = "open"
    num_betas: int | None = None

    def validate(self) -> None:
        if self.num_betas is not None and self.num_betas < 1:
            raise ConfigError("body.num_betas", expected="null or an integer >= 1",
                              got=str(self.num_betas))


@dataclass(frozen=True)
class SynthConfig:
    """The synthetic sequence generator (``clothcap synth``; see clothcap_torch/synth)."""

    garments: str = "tshirt_longpants"
    frames: int = 30
    points: int = 150_000
    seed: int = 0
    fps: float = 60.0
    units: str = "mm"
    noise_sigma: float = 0.002
    outlier_fraction: float = 0.001
    skin_like_garment: str | None = None

    def validate(self) -> None:
        if self.frames < 1 or self.points < 1000:
            raise ConfigError("synth settings", expected="frames >= 1 and points >= 1000",
                              got=f"frames {self.frames}, points {self.points}")
        if self.units not in ("m", "cm", "mm"):
            raise ConfigError("synth.units", expected="m, cm or mm", got=repr(self.units))
        if not 0 <= self.outlier_fraction < 0.5 or self.noise_sigma < 0:
            raise ConfigError("synth noise", expected="noise_sigma >= 0, outlier_fraction in "
                              "[0, 0.5)", got=f"{self.noise_sigma}, {self.outlier_fraction}")


@dataclass(frozen=True)
class AlignConfig:
    """Single-mesh alignment (paper 5.1). Distances in metres; energies are means over points
    or edges, so weights do not depend on the point count (see energies/terms.py)."""

    max_points: int = 30_000          # scan points used by the optimiser (random subset)
    min_points: int = 1_000           # fewer points in the first frame is an error
    correspondence_radius: float = 0.08  # BVH search radius; points farther are ignored
    # stage 1 (A-pose frame)
    yaw_candidates: int = 4           # facings tried by the global alignment
    init_sigmas: tuple = (0.3, 0.1, 0.1, 0.05)  # rounds per facing candidate (no shape)
    model_sigmas: tuple = (0.3, 0.1, 0.03, 0.01)  # Geman-McClure bandwidths, annealed
    model_rounds: int = 15            # rounds per bandwidth, one correspondence update each
    model_iterations: int = 5         # LBFGS iterations per round
    beta_scale: float = 10.0          # shape is optimised as beta / beta_scale
    w_pose_prior: float = 0.002
    w_shape_prior: float = 0.0005
    free_sigmas: tuple = (0.01, 0.005, 0.005, 0.005, 0.003, 0.003)  # free-form rounds
    free_couplings: tuple = (3.0, 1.0, 1.0, 0.5, 0.5, 0.5)  # w_c per round: A leaves the body
    free_iterations: int = 25
    coupling_extremity_weight: float = 10.0     # coupling on hands, feet, head
    w_laplacian: float = 3.0                    # smoothness of the displacement A - M
    # stage 2 (tracking)
    track_sigmas: tuple = (0.03, 0.01, 0.005)
    track_pose_iterations: int = 20
    track_free_iterations: int = 20
    track_coupling: float = 0.5
    # sanity
    max_mean_residual: float = 0.02   # a fit whose mean scan-to-mesh distance exceeds this fails

    def validate(self) -> None:
        if len(self.free_sigmas) != len(self.free_couplings):
            raise ConfigError("align.free_sigmas / align.free_couplings",
                              expected="lists of the same length",
                              got=f"{len(self.free_sigmas)} and {len(self.free_couplings)}")
        if self.max_points < 100 or self.yaw_candidates < 1:
            raise ConfigError("align", expected="max_points >= 100, yaw_candidates >= 1",
                              got=f"{self.max_points}, {self.yaw_candidates}")


@dataclass(frozen=True)
class DemoConfig:
    """``clothcap demo``: a short synthetic sequence through every landed stage."""

    frames: int = 10
    points: int = 150_000
    garments: str = "tshirt_longpants"
    seed: int = 0

    def validate(self) -> None:
        if self.frames < 1:
            raise ConfigError("demo.frames", expected="an integer >= 1", got=str(self.frames))


@dataclass(frozen=True)
class Config:
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    body: BodyConfig = field(default_factory=BodyConfig)
    synth: SynthConfig = field(default_factory=SynthConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    demo: DemoConfig = field(default_factory=DemoConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def default_config_path() -> Path:
    return Path(str(importlib.resources.files("clothcap_torch.configs") / "default.yaml"))


def _read_yaml(path: Path) -> dict[str, Any]:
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
            if isinstance(default, tuple) and isinstance(value, list):
                values[section.name][f.name] = value = tuple(float(x) for x in value)
            wrong_type = (value is not None and default is not None
                          and not isinstance(value, type(default)))
            if wrong_type or isinstance(value, bool) != isinstance(default, bool):
                if value is None and default is None:
                    continue
                raise ConfigError(f"config key '{section.name}.{f.name}'",
                                  expected=type(default).__name__ if default is not None
                                  else "null or a value", got=repr(value))
        obj = cls(**values[section.name])
        obj.validate()
        sections[section.name] = obj
    return Config(**sections)


def load_config(path: str | os.PathLike | None = None,
                overrides: Iterable[str] = ()) -> Config:
    """Defaults, then the file at ``path`` (if any), then ``section.key=value`` overrides."""
    values = _merge(Config().to_dict(), _read_yaml(default_config_path()), "")
    if path is not None:
        values = _merge(values, _read_yaml(Path(path)), "")
    for text in overrides:
        values = _merge(values, _parse_override(text), "")
    return _build(values)


# ----- garment configurations ---------------------------------------------------------------
@dataclass(frozen=True)
class GarmentEntry:
    name: str
    type: str


@dataclass(frozen=True)
class GarmentConfig:
    """A garment configuration: garments innermost first; label 0 is skin."""

    name: str
    garments: tuple[GarmentEntry, ...]

    @property
    def label_names(self) -> tuple[str, ...]:
        return ("skin",) + tuple(g.name for g in self.garments)


def garment_config_names() -> list[str]:
    folder = importlib.resources.files("clothcap_torch.configs") / "garments"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml"))


def load_garment_config(name_or_path: str | os.PathLike) -> GarmentConfig:
    """A packaged configuration by name (``tshirt_longpants``) or a YAML file of one."""
    from .io.schema import SchemaError, validate

    text = str(name_or_path)
    if text.endswith((".yaml", ".yml")) or os.sep in text:
        path = Path(text)
    else:
        path = Path(str(importlib.resources.files("clothcap_torch.configs") / "garments"
                        / f"{text}.yaml"))
        if not path.is_file():
            raise ConfigError(f"unknown garment configuration {text!r}",
                              expected=f"one of {garment_config_names()} or a YAML file",
                              got=repr(text), fix="add configs/garments/<name>.yaml")
    data = _read_yaml(path)
    try:
        validate(data, "garments", str(path))
    except SchemaError as exc:
        raise ConfigError(exc.what, got=exc.got,
                          fix="see data_schema/garments.schema.json") from exc
    names = [g["name"] for g in data["garments"]]
    if len(set(names)) != len(names):
        raise ConfigError(f"garment configuration {path}: garment names must be unique",
                          got=str(names))
    return GarmentConfig(data["name"], tuple(GarmentEntry(g["name"], g["type"])
                                             for g in data["garments"]))
