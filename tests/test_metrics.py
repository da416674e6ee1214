"""Metrics and tone map on inputs whose answers can be worked out by hand."""

import math

import numpy as np
import pytest
import torch

from fovden import metrics
from fovden.errors import FovdenError
from fovden.tonemap import reinhard, save_png, srgb_oetf, to_srgb8, tonemap


def _img(seed: int, h: int = 32, w: int = 32, scale: float = 1.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, 3, h, w, generator=g) * scale


def _tm_scalar(v: float) -> float:
    """The tone map written out by hand: Reinhard then the sRGB OETF."""
    t = v / (1.0 + v)
    return 12.92 * t if t <= 0.0031308 else 1.055 * t ** (1 / 2.4) - 0.055


# --- tone map ---------------------------------------------------------------------------

def test_tonemap_monotone_bounded_and_zero():
    x = torch.cat([torch.tensor([0.0]), torch.logspace(-6, 6, 500)])
    y = tonemap(x)
    assert y[0] == 0.0
    assert torch.all(y[1:] >= y[:-1])  # monotone
    assert torch.all((y >= 0) & (y <= 1))
    assert tonemap(torch.tensor([float("inf"), -3.0, float("nan")])).tolist() == pytest.approx([1.0, 0.0, 0.0], abs=1e-6)


def test_tonemap_known_values():
    for v in (0.001, 0.5, 1.0, 7.0):
        assert tonemap(torch.tensor([v], dtype=torch.float64)).item() == pytest.approx(_tm_scalar(v), abs=1e-12)
    assert tonemap(torch.tensor([1.0]), exposure=3.0).item() == pytest.approx(_tm_scalar(3.0), abs=1e-6)
    assert reinhard(torch.tensor([1.0])).item() == 0.5
    assert srgb_oetf(torch.tensor([1.0])).item() == pytest.approx(1.0, abs=1e-6)


def test_to_srgb8_and_save_png(tmp_path):
    from PIL import Image

    x = _img(0, 8, 12, scale=4.0)
    x[0, :, 0, 0] = 0.0
    x[0, :, 0, 1] = 1e9
    a = to_srgb8(x)
    assert a.shape == (8, 12, 3) and a.dtype == np.uint8
    assert a[0, 0].tolist() == [0, 0, 0] and a[0, 1].tolist() == [255, 255, 255]
    expect = np.round(tonemap(x)[0].permute(1, 2, 0).numpy() * 255)
    assert np.abs(a.astype(np.float64) - expect).max() <= 1
    path = tmp_path / "sub" / "frame.png"
    save_png(path, x)
    assert np.array_equal(np.asarray(Image.open(path)), a)
    assert sorted(p.name for p in path.parent.iterdir()) == ["frame.png"]  # no temp file left


# --- relMSE, PSNR -----------------------------------------------------------------------

def test_relmse_identical_and_constant_offset():
    r = _img(1)
    assert metrics.relmse(r, r) == 0.0
    ref = torch.full((1, 3, 16, 16), 0.5)
    assert metrics.relmse(ref + 0.1, ref) == pytest.approx(0.1**2 / (0.5**2 + 0.01), rel=1e-5)
    assert metrics.relmse(ref + 0.1, ref, eps=1.0) == pytest.approx(0.01 / 1.25, rel=1e-5)


def test_psnr_identical_and_constant_offset():
    r = _img(2)
    assert metrics.psnr(r, r) == math.inf
    ref = torch.full((1, 3, 16, 16), 0.25)
    assert metrics.psnr(ref + 0.1, ref) == pytest.approx(20.0, abs=1e-4)  # 10 log10(1 / 0.01)
    assert metrics.psnr(ref + 0.01, ref) == pytest.approx(40.0, abs=1e-3)


def test_shape_mismatch_raises():
    with pytest.raises(ValueError):
        metrics.relmse(_img(0, 8, 8), _img(0, 8, 9))


# --- SSIM -------------------------------------------------------------------------------

C1, C2 = 0.01**2, 0.03**2


def test_ssim_identical_is_one():
    r = _img(3)
    assert metrics.ssim(r, r) == pytest.approx(1.0, abs=1e-12)


def test_ssim_constant_images():
    # constant images: sigma = cov = 0, so SSIM = (2ab + C1) / (a^2 + b^2 + C1) (Eq. 13)
    a, b = 0.2, 0.6
    x, y = torch.full((1, 3, 16, 16), a), torch.full((1, 3, 16, 16), b)
    assert metrics.ssim(x, y) == pytest.approx((2 * a * b + C1) / (a * a + b * b + C1), rel=1e-6)


def test_ssim_single_window_by_hand():
    # an 11x11 image holds exactly one window: evaluate Eq. 13 with the Gaussian weights directly
    x, y = _img(4, 11, 11), _img(5, 11, 11)
    t = np.arange(11) - 5.0
    g = np.exp(-(t**2) / (2 * 1.5**2))
    wgt = np.outer(g, g) / np.outer(g, g).sum()
    vals = []
    for c in range(3):
        xc, yc = x[0, c].double().numpy(), y[0, c].double().numpy()
        mx, my = (wgt * xc).sum(), (wgt * yc).sum()
        vx, vy = (wgt * (xc - mx) ** 2).sum(), (wgt * (yc - my) ** 2).sum()
        cxy = (wgt * (xc - mx) * (yc - my)).sum()
        vals.append((2 * mx * my + C1) * (2 * cxy + C2) / ((mx**2 + my**2 + C1) * (vx + vy + C2)))
    assert metrics.ssim(x, y) == pytest.approx(float(np.mean(vals)), abs=1e-10)


def test_ssim_decreases_with_noise_and_rejects_tiny():
    r = _img(6) * 0.5 + 0.25
    n = torch.randn(r.shape, generator=torch.Generator().manual_seed(7))
    s1, s2 = metrics.ssim(r + 0.02 * n, r), metrics.ssim(r + 0.2 * n, r)
    assert 1.0 > s1 > s2
    with pytest.raises(ValueError):
        metrics.ssim(_img(0, 10, 32), _img(0, 10, 32))


# --- FLIP -------------------------------------------------------------------------------

def test_flip_identical_zero_and_monotone_in_noise():
    r = _img(8, scale=2.0)
    assert metrics.flip(r, r) == 0.0
    n = torch.randn(r.shape, generator=torch.Generator().manual_seed(9))
    e1 = metrics.flip((r * (1 + 0.05 * n)).clamp_min(0), r)
    e2 = metrics.flip((r * (1 + 0.5 * n)).clamp_min(0), r)
    assert 0.0 < e1 < e2 < 1.0


def test_pixels_per_degree_of_the_paper_display():
    # 1920 px over 51 cm at 59 cm: 1 / (2 atan(0.5 * 0.51/1920 / 0.59)) in degrees
    expect = 1.0 / (2 * math.degrees(math.atan(0.5 * 0.51 / 1920 / 0.59)))
    assert metrics.pixels_per_degree(1920) == pytest.approx(expect)
    assert 38.0 < expect < 40.0


# --- temporal error ---------------------------------------------------------------------

def _zeros_motion(n, h=16, w=16):
    return [torch.zeros(1, 2, h, w) for _ in range(n)]


def test_temporal_error_static_identical_is_zero():
    r = _img(10, 16, 16)
    seq = [r.clone() for _ in range(4)]
    assert metrics.temporal_error(seq, seq, _zeros_motion(4)) == 0.0


def test_temporal_error_flicker_known_value():
    r0, a = 0.5, 0.2
    ref = [torch.full((1, 3, 16, 16), r0) for _ in range(5)]
    out = [torch.full((1, 3, 16, 16), r0 + (a if t % 2 else -a)) for t in range(5)]
    expect = (_tm_scalar(r0 + a) - _tm_scalar(r0 - a)) ** 2  # d_x = +-(tm(r+a) - tm(r-a)), d_r = 0
    assert metrics.temporal_error(out, ref, _zeros_motion(5)) == pytest.approx(expect, rel=1e-6)


def test_temporal_error_respects_valid_mask_and_region():
    ref = [torch.full((1, 3, 16, 16), 0.5) for _ in range(3)]
    out = [r.clone() for r in ref]
    out[1][..., :, :8] += 0.3  # flicker only in the left half
    right = torch.zeros(1, 1, 16, 16)
    right[..., 8:] = 1.0
    assert metrics.temporal_error(out, ref, _zeros_motion(3), valids=[right] * 3) == 0.0
    assert metrics.temporal_error(out, ref, _zeros_motion(3), regions=right) == 0.0
    assert metrics.temporal_error(out, ref, _zeros_motion(3), regions=1 - right) > 0.0
    assert math.isnan(metrics.temporal_error(out, ref, _zeros_motion(3), valids=[right * 0] * 3))


def test_temporal_error_follows_motion():
    # the reference pans right by one pixel per frame: with motion (-1, 0) its warped
    # differences vanish, so the error of a static output is its own warped difference
    w = 16
    base = _img(11, 8, w + 4)
    ref = [base[..., :, 4 - t : 4 - t + w] for t in range(3)]  # content moves right by 1 px
    motion = [torch.stack([torch.full((8, w), -1.0), torch.zeros(8, w)]).unsqueeze(0)] * 3
    valid = torch.ones(1, 1, 8, w)
    valid[..., 0] = 0.0  # column 0 came from off screen
    assert metrics.temporal_error(ref, ref, motion, [valid] * 3) == 0.0
    tm0 = tonemap(ref[0]).double()
    own = ((tm0[..., :, 1:] - tm0[..., :, :-1]) - 0.0) ** 2  # d_x(p) = tm(x)(p) - tm(x)(p - 1)
    tm_r = [tonemap(r).double() for r in ref]
    d_r = [tm_r[t][..., :, 1:] - tm_r[t - 1][..., :, :-1] for t in (1, 2)]
    assert all(float(d.abs().max()) < 1e-6 for d in d_r)
    static = [ref[0]] * 3
    assert metrics.temporal_error(static, ref, motion, [valid] * 3) == pytest.approx(float(own.mean()), rel=1e-5)


# --- FovVideoVDP ------------------------------------------------------------------------

def _video(seed: int, n: int = 4, h: int = 32, w: int = 64):
    return [torch.full((1, 3, h, w), 0.3) + 0.2 * _img(seed + t, h, w) for t in range(n)]


VDP = dict(display_width_cm=4.0, display_distance_cm=59.0, display_width_px=64, display_height_px=32)


def test_fovvideovdp_identical_is_ten_and_noise_lowers():
    ref = _video(20)
    same = metrics.fovvideovdp(ref, ref, 30, (32, 16), **VDP)
    assert same["jod"] == pytest.approx(10.0, abs=1e-4)
    assert same["display"] == "standard_fhd" and same["foveated"] is True
    g = torch.Generator().manual_seed(21)
    noisy = [(r * (1 + 0.5 * torch.randn(r.shape, generator=g))).clamp_min(0) for r in ref]
    assert metrics.fovvideovdp(noisy, ref, 30, [(32, 16)] * 4, **VDP)["jod"] < 9.0


def test_fovvideovdp_is_foveated():
    # the same noise costs more JOD when the gaze is on it than when it is far away
    ref = [torch.full((1, 3, 32, 64), 0.3) for _ in range(4)]
    g = torch.Generator().manual_seed(22)
    test = []
    for r in ref:
        t = r.clone()
        t[..., :, :16] += 0.3 * torch.randn(1, 3, 32, 16, generator=g)
        test.append(t.clamp_min(0))
    on = metrics.fovvideovdp(test, ref, 30, (8, 16), **VDP)["jod"]
    away = metrics.fovvideovdp(test, ref, 30, (56, 16), **VDP)["jod"]
    assert on < away - 0.2


def test_fovvideovdp_rejects_bad_gaze_and_aspect():
    ref = _video(30, n=2)
    with pytest.raises(ValueError):
        metrics.fovvideovdp(ref, ref, 30, [(1, 1)] * 3, **VDP)
    with pytest.raises(FovdenError):
        metrics.fovvideovdp(ref, ref, 30, (1, 1), display_width_px=1920, display_height_px=1920)


# --- per-layer downsampling -------------------------------------------------------------

def test_downsample_to_layer_sizes_and_values():
    x = torch.arange(15, dtype=torch.float32).view(1, 1, 3, 5)
    assert torch.equal(metrics.downsample_to_layer(x, 1), x)
    y = metrics.downsample_to_layer(x, 2)  # replicate-pad to 4x6, then 2x2 means
    expect = torch.tensor([[[[3.0, 5.0, 6.5], [10.5, 12.5, 14.0]]]])
    assert torch.allclose(y, expect)
    z = metrics.downsample_to_layer(_img(0, 37, 67), 4)
    assert z.shape[-2:] == (math.ceil(37 / 8), math.ceil(67 / 8))
    with pytest.raises(ValueError):
        metrics.downsample_to_layer(x, 0)
