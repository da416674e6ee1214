"""The compositor's support gain (NetworkConfig.coarse_support): where none of the coarse pixels under a
pixel's bilinear taps lies on its own surface, the compositor's weight on the coarser result is lowered
(filtering.support_gain of joint_bilateral_upsample2x's support)."""

import pytest
import torch

from fovden.model import MultiScaleDenoiser, NetworkConfig
from fovden.model.filtering import BOX_DEPTH_SIGMA, JBU_FLOOR, joint_bilateral_upsample2x, support_gain

from test_coarse_geometry import _plane, assert_switch_agrees_everywhere, jbu_features


def _edge(h=16, w=8):
    """A near surface (rows 0-4, depth 1) in front of a wall (rows 5-, depth 1.6, turned 37 degrees):
    (1, 2, h, w) normals, (1, 1, h, w) depth."""
    normal = torch.zeros(1, 2, h, w)
    normal[:, 0, 5:] = 0.6
    depth = torch.ones(1, 1, h, w)
    depth[..., 5:, :] = 1.6
    return normal, depth


def test_the_support_is_one_on_a_plane_and_falls_where_no_tap_shares_the_surface():
    torch.manual_seed(0)
    normal, depth = _plane(16, 24, slope_x=0.05)
    coarse = torch.rand(1, 3, 8, 12)
    _, sup = joint_bilateral_upsample2x(coarse, normal, depth, support=True)
    inner = sup[..., 1:22]   # column 0's minmod slope is 0 (replicated border), the odd-width edge as in test_coarse_geometry
    assert torch.allclose(inner, torch.ones_like(inner), atol=1e-3)
    normal, depth = _edge()
    _, sup = joint_bilateral_upsample2x(torch.rand(1, 3, 8, 4), normal, depth, support=True)
    col = sup[0, 0, :, 4]
    assert float(col[1]) > 0.99 and float(col[8]) > 0.99          # inside either surface
    assert float(col[4]) < 0.3                                   # row 4: its own coarse row 2 straddles the edge
    assert float(col[5]) < 0.3                                   # and the wall's first row, likewise
    assert 0.6 < float(col[3]) < 0.8                             # row 3: 3/4 of its bilinear weight on its surface


def test_the_gain_acts_on_ordinary_surfaces_only():
    sup = torch.tensor([1.0, 0.0, 0.0625, 0.0625, 0.0625, 1.3, -0.1]).view(1, 1, 1, -1)
    dom = torch.zeros(1, 2, 1, 7)
    dom[:, 0, :, 3] = 1.0                                        # an escaped pixel
    dom[:, 1, :, 4] = 1.0                                        # a blank-albedo pixel
    g = support_gain(sup, dom, 0.25)
    assert torch.allclose(g[0, 0, 0], torch.tensor([1.0, 0.0, 0.5, 1.0, 1.0, 1.0, 0.0]))
    assert torch.allclose(support_gain(sup, None, 1.0)[0, 0, 0], sup.clamp(0, 1)[0, 0, 0])
    half = dom.clone()
    half[:, 0, :, 2] = 0.5                                       # a coarse pixel half sky: half the lowering
    assert abs(float(support_gain(sup, half, 0.25)[0, 0, 0, 2]) - 0.75) < 1e-6


def test_the_fused_gain_equals_the_reference():
    """kernels.joint_bilateral_up(..., gain_out) = support_gain(support) to float rounding, with and
    without the domain, for the square-root exponents and another."""
    from fovden import kernels

    module = kernels.load()
    if module is None:
        pytest.skip("fused kernels unavailable")
    g = torch.Generator().manual_seed(5)
    for h, w in ((17, 23), (16, 24)):
        feats = jbu_features(h, w)
        coarse = torch.log1p(torch.rand(1, 3, (h + 1) // 2, (w + 1) // 2, generator=g) * 5.0)
        u = torch.rand(1, 1, h, w, generator=g)
        domain = torch.cat(((u < 0.2).float(), ((u >= 0.2) & (u < 0.4)).float()), dim=1)
        for dom in (None, domain):
            _, sup = joint_bilateral_upsample2x(torch.expm1(coarse), feats[:, 3:5], feats[:, 5:6], dom, support=True)
            for p in (0.25, 0.5, 1.0, 0.7):
                gain = torch.empty(1, 1, h, w)
                module.joint_bilateral_up(coarse, feats, dom, None, BOX_DEPTH_SIGMA, JBU_FLOOR,
                                          support_power=p, gain_out=gain)
                assert torch.allclose(gain, support_gain(sup, dom, p), rtol=1e-5, atol=1e-5), (h, w, dom is None, p)
            assert float(sup.min()) < 0.5                        # the near block's edges are in the test


def test_off_by_default_and_needs_the_geometry_term(checkpoint_without):
    from fovden.errors import CheckpointError
    from fovden.model.network import load_checkpoint

    assert NetworkConfig().coarse_support == 0.0
    path = checkpoint_without(MultiScaleDenoiser(NetworkConfig(widths=(4, 4))), "coarse_support")
    assert load_checkpoint(path)[0].config.coarse_support == 0.0
    with pytest.raises(CheckpointError, match="needs coarse_geometry"):
        NetworkConfig(coarse_support=0.25)
    with pytest.raises(CheckpointError, match="finite exponent"):
        NetworkConfig(coarse_geometry=True, coarse_support=-1.0)


def test_inference_paths_training_and_the_foveated_crops_agree():
    torch.manual_seed(0)
    assert_switch_agrees_everywhere(NetworkConfig(accumulate_input=True, input_std=True, band_gain=True,
                                                  shrink_detail=2.0, shrink_coarse=4.0, shrink_box=32.0,
                                                  widths=(8, 8), coarse_geometry=True, coarse_support=0.25),
                                    "coarse_support", 0.0)
