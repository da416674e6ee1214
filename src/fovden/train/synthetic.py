"""The synthetic sequences of tests and smoke runs: :mod:`fovden.synthetic` (kept importable here)."""

from ..synthetic import synthetic_frame, write_synthetic_sequence

__all__ = ["synthetic_frame", "write_synthetic_sequence"]
