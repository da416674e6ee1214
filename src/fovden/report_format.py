"""How reports average and print their numbers: ``fovden eval``, the training record, the training log.

One rule for every report: a missing value (``None``) or a NaN is left out of a mean, an
infinite value (the PSNR of a frame identical to its reference) makes the mean infinite, and
numbers print with a fixed number of digits after the point (or significant digits).
"""

from __future__ import annotations

import math
import statistics
from typing import Iterable


def finite_mean(values: Iterable[float | None], empty: float | None = None) -> float | None:
    """Mean of the values that are numbers; ``math.inf`` if any is infinite; ``empty`` if none is left.

    ``None`` and NaN (a metric that was not measured) are skipped. An infinite value wins (the
    PSNR of identical images is ``inf``, and so is any mean that includes it).
    """
    vals = [v for v in values if v is not None and not math.isnan(v)]
    if not vals:
        return empty
    return math.inf if any(math.isinf(v) for v in vals) else float(statistics.fmean(vals))


def format_number(v, digits: int = 4, notation: str = "f") -> str:
    """A number as report text.

    Args:
        v: a float, an int (or any other value, printed with ``str``), or None.
        digits: digits after the point (``notation="f"``) or significant digits (``"g"``).
        notation: ``"f"`` fixed point, with non-zero magnitudes below 1e-3 in ``.3e`` so that
            small errors keep their digits; ``"g"`` Python's general format.

    Returns:
        ``"-"`` for None; ``"nan"``, ``"inf"``, ``"-inf"`` for non-finite floats; else the number.
    """
    if notation not in ("f", "g"):
        raise ValueError(f"notation must be 'f' or 'g', got {notation!r}")
    if v is None:
        return "-"
    if not isinstance(v, float):
        return str(v)
    if not math.isfinite(v):
        return str(v)           # 'nan', 'inf', '-inf'
    if notation == "f" and v != 0 and abs(v) < 1e-3:
        return f"{v:.3e}"
    return f"{v:.{digits}{notation}}"


__all__ = ["finite_mean", "format_number"]
