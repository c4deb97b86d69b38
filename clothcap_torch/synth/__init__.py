"""Synthetic clothed 4D sequences with ground truth: the embedded default and the test data."""

from .generator import Generator, synthesize

__all__ = ["Generator", "synthesize"]
