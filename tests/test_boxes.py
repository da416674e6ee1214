"""Tests of the pixel boxes (fovden.boxes) that foveation and inference share."""

from __future__ import annotations

from fovden import boxes, foveation, infer
from fovden.boxes import box_area, expand_box


def test_box_area():
    assert box_area((2, 3, 7, 5)) == 10 and box_area(None) == 0 and box_area((4, 4, 4, 9)) == 0


def test_expand_box_grows_snaps_outward_then_clips():
    size = (50, 30)
    assert expand_box((10, 10, 20, 20), 0, size) == (10, 10, 20, 20)
    assert expand_box((10, 10, 20, 20), 3, size) == (7, 7, 23, 23)
    assert expand_box((10, 10, 20, 20), 0, size, align=8) == (8, 8, 24, 24)
    assert expand_box((10, 10, 20, 20), 3, size, align=8) == (0, 0, 24, 24)      # 7 -> 0, 23 -> 24
    assert expand_box((1, 2, 45, 29), 2, size, align=4) == (0, 0, 48, 30)        # 47 -> 48; 31 -> 32 -> 30
    assert expand_box((41, 0, 49, 30), 0, size, align=16) == (32, 0, 50, 30)     # far edge off the grid


def test_one_box_type_and_one_snapping():
    assert foveation.Box is boxes.Box and infer.Box is boxes.Box
    assert infer.expand_box is expand_box and infer.box_area is box_area and foveation.box_area is box_area
