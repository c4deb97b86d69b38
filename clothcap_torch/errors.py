"""Typed errors of clothcap_torch.

Every error says what was expected, what arrived and how to fix it, so that a batch job's log is
enough to act on. All derive from :class:`ClothCapError`, which the CLI turns into a one-line
message and a non-zero exit code instead of a traceback.
"""

from __future__ import annotations


class ClothCapError(Exception):
    """Base class of every error this package raises on purpose."""

    def __init__(self, what: str, expected: str | None = None, got: str | None = None,
                 fix: str | None = None):
        self.what = what
        self.expected = expected
        self.got = got
        self.fix = fix
        parts = [what]
        if expected is not None:
            parts.append(f"expected {expected}")
        if got is not None:
            parts.append(f"got {got}")
        message = "; ".join(parts)
        if fix is not None:
            message += f". Fix: {fix}"
        super().__init__(message)


class BodyModelFileError(ClothCapError):
    """A body model file is missing, unreadable, or lacks keys / has wrongly shaped arrays."""


class ParameterShapeError(ClothCapError, ValueError):
    """Body parameters (betas, pose, translation) or vertices of the wrong shape or dtype."""


class ConfigError(ClothCapError):
    """A configuration file or override names an unknown key or holds an invalid value."""
