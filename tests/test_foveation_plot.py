"""Tests of the layer map (fovden.foveation_plot) and of the model's independence from drawing."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from fovden import foveation as fov
from fovden import foveation_plot, images


def test_layer_map_tints_each_region_with_its_layer_colour():
    # radii 2, 3, 4 px around (8, 8): pixel (60, 30) is 52 px away, pure layer 4 (blue)
    layout = fov.FoveationLayout(64, 36, gaze=(8.0, 8.0), radii=(2.0, 3.0, 4.0), band=0.0)
    img = foveation_plot.draw_layer_map(layout, background=None, opacity=1.0)
    assert img.shape == (36, 64, 3) and img.dtype == np.uint8
    # opacity 1: the picture is the tint alone, layer 4's colour (0.25, 0.45, 0.90) * 255
    assert np.abs(img[30, 60].astype(int) - [64, 115, 230]).max() <= 1
    # opacity 0 over a black background: the far corner stays black (only rings are drawn)
    black = np.zeros((36, 64, 3), np.float32)
    assert img.shape == foveation_plot.draw_layer_map(layout, background=black, opacity=0.0).shape
    assert foveation_plot.draw_layer_map(layout, background=black, opacity=0.0)[30, 60].max() <= 1


def test_drawing_and_image_io_are_not_in_the_model_module():
    for name in ("draw_layer_map", "LAYER_COLOURS", "read_display_image", "resize_image"):
        assert not hasattr(fov, name), name


def test_the_model_imports_no_drawing_or_image_library():
    code = ("import sys, fovden.foveation; "
            "print(sorted(m for m in ('matplotlib', 'imageio') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
