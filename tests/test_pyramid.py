"""Tests of the factor-2 pyramid (fovden.pyramid) on hand-computed values."""

from __future__ import annotations

import pytest
import torch

from fovden import metrics, pyramid


def test_downsample_to_layer_hand_computed():
    x = torch.arange(15, dtype=torch.float32).view(1, 1, 3, 5)
    assert torch.equal(pyramid.downsample_to_layer(x, 1), x)
    # layer 2: replicate-pad to 4x6, then 2x2 means
    assert torch.allclose(pyramid.downsample_to_layer(x, 2), torch.tensor([[[[3.0, 5.0, 6.5], [10.5, 12.5, 14.0]]]]))
    # layer 3: that 2x3 padded to 2x4: (3 + 5 + 10.5 + 12.5) / 4 and (6.5 + 6.5 + 14 + 14) / 4
    assert torch.allclose(pyramid.downsample_to_layer(x, 3), torch.tensor([[[[7.75, 10.25]]]]))


def test_layers_are_numbered_from_one():
    with pytest.raises(ValueError, match="numbered from 1"):
        pyramid.downsample_to_layer(torch.zeros(1, 1, 4, 4), 0)


def test_metrics_uses_the_pyramid_downsampling():
    assert metrics.downsample_to_layer is pyramid.downsample_to_layer
