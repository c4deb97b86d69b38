"""Metrics against ground truth (synthetic sequences)."""
