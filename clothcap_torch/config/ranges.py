"""The range of every numeric setting: each section's ``RANGES`` names a kind per numeric field,
and :func:`check_ranges` refuses NaN, infinities and values outside the kind (a list is checked
item by item), naming the field."""

from __future__ import annotations

import dataclasses
import math
from typing import Any
from ..errors import ConfigError


#: the kinds of range a numeric setting has (each section's ``RANGES`` names one per numeric
#: field; a list is checked item by item). Every number must also be finite.
RANGE_KINDS: dict[str, tuple[Any, str]] = {
    "positive": (lambda v: v > 0, "a finite number > 0"),
    "non_negative": (lambda v: v >= 0, "a finite number >= 0"),
    "count": (lambda v: v >= 1, "an integer >= 1"),
    "count_or_zero": (lambda v: v >= 0, "an integer >= 0"),
    "share": (lambda v: 0 <= v <= 1, "a share in [0, 1]"),
    "open_share": (lambda v: 0 < v < 1, "a number in (0, 1)"),
    "cosine": (lambda v: -1 <= v <= 1, "a cosine in [-1, 1]"),
}


def check_ranges(section: str, obj: Any) -> None:
    """Raise :class:`ConfigError` for a numeric setting of ``obj`` (a section's dataclass)
    that is NaN, infinite or outside the range its ``RANGES`` entry names, or a list of
    numbers (bandwidths, couplings) left empty."""
    defaults = type(obj)()
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, tuple) and not value and getattr(defaults, f.name) and \
                f.name in obj.RANGES:
            raise ConfigError(f"config key '{section}.{f.name}'", expected="at least one value",
                              got="[]", fix="see configs/default.yaml")
        items = value if isinstance(value, tuple) else (value,)
        numbers = [v for v in items if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if not numbers:
            continue
        kind = obj.RANGES.get(f.name)
        if kind is None:   # a programming error: every numeric setting has a range
            raise ConfigError(f"config key '{section}.{f.name}' has no range",
                              fix=f"add it to {type(obj).__name__}.RANGES")
        ok, text = RANGE_KINDS[kind]
        bad = [v for v in numbers if not (math.isfinite(v) and ok(v))]
        if bad:
            raise ConfigError(f"config key '{section}.{f.name}'", expected=text,
                              got=repr(value), fix="see configs/default.yaml for its meaning "
                              "and default")


def check_same_lengths(section: str, obj: Any, *pairs: tuple[str, str]) -> None:
    """Each pair of list fields of ``obj`` (a ``section``) has the same length: one value per
    round of a schedule."""
    for a, b in pairs:
        if len(getattr(obj, a)) != len(getattr(obj, b)):
            raise ConfigError(f"{section}.{a} / {section}.{b}",
                              expected="lists of the same length",
                              got=f"{len(getattr(obj, a))} and {len(getattr(obj, b))}")


def check_at_least(section: str, obj: Any, name: str, minimum: float) -> None:
    """A bound tighter than the field's range kind."""
    value = getattr(obj, name)
    if value < minimum:
        raise ConfigError(f"{section}.{name}", expected=f"at least {minimum}", got=str(value))
