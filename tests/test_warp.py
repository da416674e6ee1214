"""Reprojection (fovden.warp) and pyramids (fovden.pyramid): hand-worked cases."""

import torch

from fovden.pyramid import build_pyramid, downsample2x, low_pass, upsample2x
from fovden.warp import backward_warp, in_bounds_mask, validity_mask


def _impulse(h=7, w=9, y=3, x=4):
    img = torch.zeros(1, 1, h, w)
    img[0, 0, y, x] = 1.0
    return img


def test_constant_motion_shifts_impulse_by_exactly_one_pixel():
    img = _impulse()
    motion = torch.zeros(1, 2, 7, 9)
    motion[:, 0] = 1.0  # the surface at x was at x + 1 in the previous frame
    out = backward_warp(img, motion)
    expected = torch.zeros_like(img)
    expected[0, 0, 3, 3] = 1.0  # content moved one pixel left
    assert torch.equal(out, expected)


def test_vertical_and_subpixel_motion_is_bilinear():
    img = _impulse()
    motion = torch.zeros(1, 2, 7, 9)
    motion[:, 1] = -0.5  # half a pixel up in the previous frame -> spread over two rows
    out = backward_warp(img, motion)
    assert torch.allclose(out[0, 0, 3, 4], torch.tensor(0.5))
    assert torch.allclose(out[0, 0, 4, 4], torch.tensor(0.5))
    assert torch.isclose(out.sum(), torch.tensor(1.0))


def test_zero_motion_is_identity_and_warp_is_differentiable():
    img = torch.rand(2, 3, 8, 8, requires_grad=True)
    motion = torch.zeros(2, 2, 8, 8, requires_grad=True)
    out = backward_warp(img, motion)
    assert torch.allclose(out, img, atol=1e-6)
    (out * torch.rand_like(out)).sum().backward()
    assert img.grad is not None and motion.grad is not None and img.grad.abs().sum() > 0


def test_off_screen_samples_are_invalid():
    motion = torch.zeros(1, 2, 4, 6)
    motion[:, 0] = -2.0  # the two leftmost columns came from outside the frame
    ok = in_bounds_mask(motion)[0, 0]
    assert ok[:, :2].sum() == 0 and ok[:, 2:].min() == 1


def test_disocclusion_is_flagged():
    h, w = 8, 8
    normal = torch.zeros(1, 3, h, w)
    normal[:, 2] = 1.0
    prev_depth = torch.full((1, 1, h, w), 10.0)
    prev_depth[..., 2:5, 2:5] = 2.0          # an object in front in the previous frame
    depth = torch.full((1, 1, h, w), 10.0)   # the object is gone: background revealed
    motion = torch.zeros(1, 2, h, w)
    valid = validity_mask(motion, depth, normal, prev_depth, normal)[0, 0]
    assert valid[2:5, 2:5].sum() == 0        # disoccluded
    assert valid[6:, 6:].min() == 1          # static background stays valid


def test_normal_change_and_sky_rules():
    h, w = 4, 4
    n_prev = torch.zeros(1, 3, h, w)
    n_prev[:, 2] = 1.0
    n_cur = n_prev.clone()
    n_cur[..., 0, 0] = torch.tensor([1.0, 0.0, 0.0])   # 90 degree normal change
    depth = torch.full((1, 1, h, w), 5.0)
    depth[..., 3, 3] = 0.0                              # escaped now, hit before
    prev_depth = torch.full((1, 1, h, w), 5.0)
    valid = validity_mask(torch.zeros(1, 2, h, w), depth, n_cur, prev_depth, n_prev)[0, 0]
    assert valid[0, 0] == 0 and valid[3, 3] == 0 and valid[1, 1] == 1
    sky = torch.zeros(1, 1, h, w)
    zeros = torch.zeros(1, 3, h, w)
    assert validity_mask(torch.zeros(1, 2, h, w), sky, zeros, sky, zeros).min() == 1


def test_pyramid_sizes_and_box_average():
    x = torch.arange(5 * 7, dtype=torch.float32).reshape(1, 1, 5, 7)
    levels = build_pyramid(x, 4)
    assert [tuple(l.shape[-2:]) for l in levels] == [(5, 7), (3, 4), (2, 2), (1, 1)]
    assert levels[1][0, 0, 0, 0] == (0 + 1 + 7 + 8) / 4
    assert levels[1][0, 0, 2, 3] == x[0, 0, 4, 6]    # replicated corner


def test_upsample_then_downsample_preserves_constant_and_lowpass_of_constant():
    c = torch.full((1, 3, 6, 10), 2.5)
    assert torch.allclose(upsample2x(downsample2x(c), (6, 10)), c)
    assert torch.allclose(low_pass(c), c)


def test_packed_reprojection_equals_warp_plus_validity():
    from fovden.warp import reproject

    g = torch.Generator().manual_seed(1)
    h, w = 12, 16
    prev_rad = torch.rand(1, 3, h, w, generator=g)
    prev_depth = torch.rand(1, 1, h, w, generator=g) + 1
    prev_depth[..., :3, :3] = 0
    normal = torch.nn.functional.normalize(torch.randn(1, 3, h, w, generator=g), dim=1)
    depth = prev_depth * (1 + 0.2 * torch.rand(1, 1, h, w, generator=g))
    motion = torch.randn(1, 2, h, w, generator=g) * 2
    hist, valid = reproject(torch.cat((prev_rad, prev_depth, normal), 1), motion, depth, normal)
    assert torch.allclose(hist, backward_warp(prev_rad, motion), atol=1e-6)
    assert torch.equal(valid, validity_mask(motion, depth, normal, prev_depth, normal))
    assert 0 < valid.mean() < 1
