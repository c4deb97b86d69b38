"""Garment configurations (``configs/garments/*.yaml``): the classes a subject wears (skin plus
one garment per entry), each garment's rings and its coarse per-body-part prior (paper 5.2,
Eq. 13)."""

from __future__ import annotations

import importlib.resources
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from ..errors import ConfigError
from .loading import read_yaml


# ----- garment configurations ---------------------------------------------------------------
PRIOR_LEVELS = ("likely", "agnostic", "unlikely")


@dataclass(frozen=True)
class ClassPrior:
    """A class's garment prior (paper 5.2, Eq. 13): the level of every semantic body part."""

    levels: tuple[tuple[str, str], ...]      # (part, level) for every part in PART_NAMES

    def level(self, part: str) -> str:
        return dict(self.levels)[part]


#: garment types made of separate pieces (a shoe per foot); every other type is one piece
TYPE_PIECES = {"shoes": 2}
#: the rings a garment type's skirt template makes itself, by these names
#: (stages/garments/template.py): a skirt's waist and hem, a dress's hem
SKIRT_RINGS = {"skirt": ("waist", "hem"), "dress": ("hem",)}


@dataclass(frozen=True)
class GarmentEntry:
    name: str
    type: str
    prior: ClassPrior | None = None
    rings: tuple[tuple[str, tuple[str, ...]], ...] = ()   # (ring name, parts it crosses)
    shared_parts: bool = False    # likely only where another class is: colours learnt there

    @property
    def ring_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.rings)

    @property
    def pieces(self) -> int:
        """How many separate pieces the garment is made of (:data:`TYPE_PIECES`)."""
        return TYPE_PIECES.get(self.type, 1)


@dataclass(frozen=True)
class GarmentConfig:
    """A garment configuration: garments innermost first; label 0 is skin."""

    name: str
    garments: tuple[GarmentEntry, ...]
    skin_prior: ClassPrior | None = None

    @property
    def label_names(self) -> tuple[str, ...]:
        return ("skin",) + tuple(g.name for g in self.garments)

    @property
    def priors(self) -> tuple[ClassPrior, ...]:
        """One prior per label (skin first)."""
        return (self.skin_prior,) + tuple(g.prior for g in self.garments)

    def coverable_rings(self, index: int) -> tuple[str, ...]:
        """The rings of garment ``index`` (0 innermost) that a garment worn over it may hide: an
        outer garment is likely on one of the parts the ring crosses and not unlikely on any
        (a shirt's cuffs and hem under an open jacket, trousers' waist under a shirt)."""
        outer = self.garments[index + 1:]
        return tuple(ring for ring, parts in self.garments[index].rings if any(
            any(g.prior.level(p) == "likely" for p in parts)
            and all(g.prior.level(p) != "unlikely" for p in parts) for g in outer))

    @property
    def ring_table(self) -> tuple[tuple[str, str], ...]:
        """Every (garment, ring) pair in configuration order; its index is the ring id."""
        return tuple((g.name, ring) for g in self.garments for ring in g.ring_names)


def garment_config_names() -> list[str]:
    folder = importlib.resources.files("clothcap_torch.configs") / "garments"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml"))


def _class_prior(spec: dict[str, Any], who: str, path: Path) -> ClassPrior:
    from ..body.parts import PART_NAMES

    level: dict[str, str] = {}
    for name in PRIOR_LEVELS:
        for part in spec.get(name, []):
            if part in level:
                raise ConfigError(f"garment configuration {path}: the prior of {who} gives "
                                  f"part {part!r} twice", got=f"{level[part]} and {name}",
                                  fix="list every body part at most once per class")
            level[part] = name
    return ClassPrior(tuple((part, level.get(part, "unlikely")) for part in PART_NAMES))


def load_garment_config(name_or_path: str | os.PathLike) -> GarmentConfig:
    """A packaged configuration by name (``tshirt_longpants``) or a YAML file of one."""
    from ..io.schema import SchemaError, validate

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
    data = read_yaml(path)
    try:
        validate(data, "garments", str(path))
    except SchemaError as exc:
        raise ConfigError(exc.what, got=exc.got,
                          fix="see data_schema/garments.schema.json") from exc
    names = [g["name"] for g in data["garments"]]
    if len(set(names)) != len(names):
        raise ConfigError(f"garment configuration {path}: garment names must be unique",
                          got=str(names))
    garments = tuple(GarmentEntry(g["name"], g["type"], _class_prior(g["prior"], g["name"], path),
                                  tuple((ring, tuple(parts)) for ring, parts in g["rings"].items()),
                                  bool(g.get("shared_parts", False)))
                     for g in data["garments"])
    for g in garments:
        missing = [r for r in SKIRT_RINGS.get(g.type, ()) if r not in g.ring_names]
        if missing:
            raise ConfigError(f"garment configuration {path}: garment {g.name!r} of type "
                              f"{g.type} lacks the rings {missing}",
                              expected=f"rings {list(SKIRT_RINGS[g.type])} (its template makes "
                              "them by these names)", got=str(list(g.ring_names)),
                              fix="name the rings so in the YAML")
    return GarmentConfig(data["name"], garments, _class_prior(data["skin"]["prior"], "skin", path))
