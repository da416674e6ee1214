"""Axis-aligned pixel boxes, the regions foveated inference computes.

Convention: a box is ``(x0, y0, x1, y1)``, half-open (``x0 <= x < x1``, ``y0 <= y < y1``), in
whole pixels of the image or layer it belongs to; x right, y down, origin at the top-left. A
size is ``(width, height)``. ``None`` stands for the empty box where a function allows it.
"""

from __future__ import annotations

Box = tuple[int, int, int, int]


def box_area(box: Box | None) -> int:
    """Pixel count of a half-open ``(x0, y0, x1, y1)`` box (0 for None)."""
    return 0 if box is None else (box[2] - box[0]) * (box[3] - box[1])


def expand_box(box: Box, margin: int, size: tuple[int, int], align: int = 1) -> Box:
    """Grow ``box`` by ``margin`` on every side, snap outward to multiples of ``align``, clip to ``size=(w, h)``.

    Snapping happens before clipping, so an edge clipped at the far side of the image is the
    only one that may be off the ``align`` grid.
    """
    x0, y0, x1, y1 = box[0] - margin, box[1] - margin, box[2] + margin, box[3] + margin
    x0, y0 = (x0 // align) * align, (y0 // align) * align
    x1, y1 = -(-x1 // align) * align, -(-y1 // align) * align
    return (max(0, x0), max(0, y0), min(size[0], x1), min(size[1], y1))


__all__ = ["Box", "box_area", "expand_box"]
