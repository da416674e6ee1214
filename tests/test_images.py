"""Tests of the picture files module (fovden.images): read, resize, write."""

from __future__ import annotations

import numpy as np
import pytest

from fovden.errors import FovdenError
from fovden.images import read_display_image, resize_image, write_png


def test_png_round_trip_scales_uint8_to_unit_floats(tmp_path):
    img = np.zeros((4, 6, 3), np.uint8)
    img[1, 2] = (255, 51, 0)
    path = tmp_path / "sub" / "a.png"
    write_png(path, img)                      # creates the folder, leaves no temporary file
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.png"]
    back = read_display_image(str(path))
    assert back.shape == (4, 6, 3) and back.dtype == np.float32
    assert back[1, 2].tolist() == pytest.approx([1.0, 0.2, 0.0])
    assert back[0, 0].tolist() == [0.0, 0.0, 0.0]


def test_resize_keeps_a_constant_image_and_its_size():
    img = np.full((10, 20, 3), 0.25, np.float32)
    assert resize_image(img, 20, 10) is img
    small = resize_image(img, 5, 3)
    assert small.shape == (3, 5, 3) and np.allclose(small, 0.25)


def test_unreadable_background_is_a_user_error(tmp_path):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(FovdenError, match="bad.png"):
        read_display_image(str(bad))
