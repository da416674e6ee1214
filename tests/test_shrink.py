"""The band shrinkage (NetworkConfig.shrink_detail / shrink_coarse / shrink_box): bands that their noise
explains are dropped."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fovden.infer import FoveatedDenoiser
from fovden.model import MultiScaleDenoiser, NetworkConfig
from fovden.model import network
from fovden.model.filtering import (BOX_CAP, BOX_DEPTH_SIGMA, ONE_SAMPLE_INV_N, apply_domain_kernel, apply_kernel, band_shrinkage, box_blur,
                                     edge_stopped_box_mean, input_variance)
from fovden.model.network import load_checkpoint, save_checkpoint
from fovden.pyramid import upsample2x

ROOT = Path(__file__).resolve().parents[1]


def _config(**kw):
    base = dict(accumulate_input=True, input_std=True, band_gain=True, shrink_detail=2.0, shrink_coarse=4.0,
                shrink_box=32.0, widths=(4, 4))
    return NetworkConfig(**{**base, **kw})


def test_band_shrinkage_is_the_wiener_gain():
    var = torch.full((1, 1, 1, 4), 0.25)
    band = torch.tensor([0.0, 0.5, 1.0, 100.0]).view(1, 1, 1, 4)
    g = band_shrinkage(band, var, 1.0)
    assert float(g[..., 0]) == 0.0                                    # no band: nothing kept
    assert float(g[..., 1]) == pytest.approx(0.5)                     # band^2 = lam var: half
    assert float(g[..., 2]) == pytest.approx(0.8)
    assert float(g[..., 3]) == pytest.approx(1.0, abs=1e-4)           # far above its noise: kept
    assert torch.all(band_shrinkage(band, var, 4.0) <= g)             # a larger lambda drops more
    assert float(band_shrinkage(band, torch.zeros_like(var), 1.0)[..., 2]) == pytest.approx(1.0)


def test_input_variance_from_the_moments_and_spatially_for_one_sample():
    lum = torch.full((1, 1, 6, 6), 2.0)
    relstd = torch.full_like(lum, 0.5)
    inv_n = torch.full_like(lum, 0.25)                                # 4 samples
    spatial = torch.full_like(lum, 7.0)
    var = input_variance(lum, relstd, inv_n, spatial, 1, 9.0)
    assert torch.allclose(var, torch.full_like(lum, 1.0 * 0.25))      # (0.5 * 2)^2 / 4
    assert torch.allclose(input_variance(lum, relstd, inv_n, spatial, 3, 9.0), var / 16)   # 4^-(scale - 1)
    long = input_variance(lum, relstd, torch.full_like(lum, 1 / 32), spatial, 1, 9.0)
    assert torch.allclose(long, torch.full_like(lum, 1.0 / 9.0))      # the exponential average's 9 samples
    # one sample (the moments are 0): the spatial variance the caller gives
    one = input_variance(lum, torch.zeros_like(lum), torch.ones_like(lum), spatial, 1, 9.0)
    assert torch.equal(one, spatial)
    assert ONE_SAMPLE_INV_N < 1.0


def test_one_sample_variance_is_that_under_the_kernel():
    """For one-sample pixels the shrinkage uses the variance of the luminance under the pixel's own
    kernel: uniform kernels give the window's variance, one-hot kernels 0 (nothing is shrunk)."""
    g = torch.Generator().manual_seed(0)
    h, w = 12, 14
    feats = torch.zeros(1, 12, h, w)
    feats[:, 0:3] = torch.rand(1, 1, h, w, generator=g).expand(1, 3, h, w)   # grey: lum = the value
    feats[:, 10] = 1.0                                                       # one sample everywhere
    model = MultiScaleDenoiser(_config(shrink_coarse=0.0, shrink_box=0.0))
    cfg = model.config
    illum = torch.expm1(feats[:, 0:3])
    seen = {}
    def spy(lum_, features, f_lin, w_sq, l_spread, scale):
        seen["var"] = (l_spread - (f_lin[:, :1] - lum_).square()).clamp_min(0.0)
        seen["w_sq"] = w_sq
        return type(model)._noise_variance(model, lum_, features, f_lin, w_sq, l_spread, scale)
    model._noise_variance = spy
    coarse_up = torch.zeros(1, 3, h, w)
    raw = torch.zeros(1, len(cfg.output_channels), h, w)                       # uniform 5x5 kernels
    model._combine_kernel(raw, feats, coarse_up)
    l = illum[:, :1]
    assert torch.allclose(seen["var"], (box_blur(l ** 2, 5) - box_blur(l, 5) ** 2).clamp_min(0), atol=1e-6)
    assert torch.allclose(seen["w_sq"], torch.full_like(l, 1 / 25))
    flat = feats.clone()
    flat[:, 0:3] = 0.7                                                         # a flat window: no spread at all
    model._combine_kernel(raw, flat, coarse_up)
    assert float(seen["var"].max()) == 0.0
    raw[:, 12] = 50.0                                                          # one-hot on the centre tap
    model._combine_kernel(raw, feats, coarse_up)
    assert float(seen["var"].max()) < 1e-5 and float(seen["w_sq"].min()) > 0.999


def _flat_and_edge(h=48, w=64, sigma=0.1, n=4, seed=0):
    """Features of one scale: illumination 1 (+ noise of std sigma) on the left, 4 on the right, a history
    of n samples whose moments say exactly that noise; the coarser result the noise-free image."""
    g = torch.Generator().manual_seed(seed)
    clean = torch.ones(1, 3, h, w)
    clean[..., w // 2:] = 4.0
    noise = torch.randn(1, 1, h, w, generator=g) * sigma
    noisy = (clean + noise).clamp_min(0)
    feats = torch.zeros(1, 12, h, w)
    feats[:, 0:3] = torch.log1p(noisy)
    feats[:, 10] = 1.0 / n
    feats[:, 11] = sigma * n ** 0.5 / noisy.mean(1)                   # relstd: (relstd l)^2 / n = sigma^2
    coarse_up = upsample2x(torch.log1p(torch.nn.functional.avg_pool2d(clean, 2)), size=(h, w))
    return feats, coarse_up, clean


def test_noise_is_dropped_and_an_edge_is_kept():
    """Uniform kernels, no history: with the shrinkage the flat noisy half is nearer its clean value
    and the step between the halves is unchanged."""
    feats, coarse_up, clean = _flat_and_edge()
    cfg = _config(shrink_box=0.0)
    raw = torch.zeros(1, len(cfg.output_channels), *feats.shape[-2:])
    on = MultiScaleDenoiser(cfg)._combine_kernel(raw, feats, coarse_up, scale=1).result
    off = MultiScaleDenoiser(_config(shrink_detail=0.0, shrink_coarse=0.0, shrink_box=0.0))._combine_kernel(
        raw, feats, coarse_up).result
    w = feats.shape[-1]
    flat = (slice(None), slice(None), slice(4, -4), slice(4, w // 2 - 6))
    err_on = float((torch.expm1(on) - clean)[flat].square().mean())
    err_off = float((torch.expm1(off) - clean)[flat].square().mean())
    assert err_on < 0.6 * err_off, (err_on, err_off)
    step_on = torch.expm1(on)[..., w // 2 + 3:].mean() - torch.expm1(on)[..., : w // 2 - 3].mean()
    step_off = torch.expm1(off)[..., w // 2 + 3:].mean() - torch.expm1(off)[..., : w // 2 - 3].mean()
    assert float(step_on) == pytest.approx(float(step_off), rel=0.02) and float(step_on) == pytest.approx(3.0, rel=0.05)


def test_off_by_default_and_for_checkpoints_without_the_fields(checkpoint_without):
    assert not NetworkConfig().shrinks and NetworkConfig().shrink_box == 0.0
    torch.manual_seed(1)
    path = checkpoint_without(MultiScaleDenoiser(_config(shrink_detail=0.0, shrink_coarse=0.0)), "shrink_detail")
    loaded, _ = load_checkpoint(path)
    assert loaded.config.shrink_detail == 0.0 and not loaded.config.shrinks
    path = checkpoint_without(MultiScaleDenoiser(_config(shrink_box=0.0)), "shrink_box")
    assert load_checkpoint(path)[0].config.shrink_box == 0.0
    for bad in (dict(shrink_detail=-1.0), dict(shrink_coarse=float("nan")), dict(input_std=False, accumulate_input=False),
                dict(prediction="direct", band_gain=False), dict(shrink_box=-2.0),
                dict(shrink_detail=0.0, shrink_coarse=0.0, input_std=False)):
        with pytest.raises(Exception, match="shrink"):
            _config(**bad)


@pytest.mark.parametrize("size", [(37, 53), (2, 3), (9, 150)])
@pytest.mark.parametrize("band_gain", [True, False], ids=["band-gain", "no-band-gain"])
@pytest.mark.parametrize("lams", [(2.0, 4.0), (2.0, 0.0), (0.0, 4.0)], ids=["both", "detail", "coarse"])
@pytest.mark.parametrize("domain", [False, True], ids=["plain", "domain"])
@pytest.mark.parametrize("scale", [1, 3])
def test_fused_combine_equals_the_reference(fused, size, band_gain, lams, domain, scale):
    h, w = size
    cfg = _config(band_gain=band_gain, shrink_detail=lams[0], shrink_coarse=lams[1], shrink_box=0.0)
    model = MultiScaleDenoiser(cfg)
    k, kh = cfg.kernel_size, cfg.history_kernel_size
    g = torch.Generator().manual_seed(h * w + scale)
    raw = torch.randn(1, len(cfg.output_channels), h, w, generator=g) * 3
    feats = torch.randn(1, 12, h, w, generator=g)
    feats[:, 0:3] = torch.rand(1, 3, h, w, generator=g) * 2
    feats[:, 6:9] = torch.rand(1, 3, h, w, generator=g) * 2
    feats[:, 9] = (torch.rand(1, h, w, generator=g) > 0.3).float()
    inv_n = 1.0 / torch.randint(1, 40, (1, h, w), generator=g).float().clamp_max(32)
    feats[:, 10] = inv_n
    feats[:, 11] = torch.rand(1, h, w, generator=g) * 2 * (inv_n < 1)
    coarse_up = upsample2x(torch.rand(1, 3, (h + 1) // 2, (w + 1) // 2, generator=g) * 2, size=(h, w))
    dom = a_gain = None
    if domain:
        cls = torch.randint(0, 3, (h, w), generator=g)
        dom = torch.stack([(cls == 1).float(), (cls == 2).float()])[None]
        a_gain = torch.rand(1, 1, h, w, generator=g)
    ref = model._combine_kernel(raw, feats, coarse_up, dom, a_gain, scale).result
    got = fused.kernel_combine(raw.contiguous(memory_format=torch.channels_last), feats, coarse_up, k, kh, band_gain,
                               dom, a_gain, cfg.shrink_detail, cfg.shrink_coarse, 0.25 ** (scale - 1), cfg.shrink_n_max)
    assert torch.isfinite(got).all()
    diff = (got - ref).abs()
    assert torch.allclose(got, ref, rtol=1e-5, atol=5e-5), f"max diff {diff.max()}"
    assert float(diff.mean()) < 1e-6
    off = dataclasses.replace(cfg, shrink_detail=0.0, shrink_coarse=0.0)
    plain = MultiScaleDenoiser(off)._combine_kernel(raw, feats, coarse_up, dom, a_gain, scale).result
    if h * w > 6:
        assert not torch.allclose(ref, plain, atol=1e-3)              # the shrinkage is applied
    # at the coarsest scale (no coarser result) there is no band to shrink
    assert torch.equal(fused.kernel_combine(raw, feats, None, k, kh, band_gain, dom, None, 2.0, 4.0, 1.0, 9.0),
                       fused.kernel_combine(raw, feats, None, k, kh, band_gain, dom, None))


def test_edge_stopped_box_mean_stays_on_the_surface():
    """On one plane facing the camera it is the box mean (the uniform domain kernel with a domain); a
    pixel next to a depth step or a crease only averages its own side; a pixel alone in its class
    keeps its own value."""
    g = torch.Generator().manual_seed(3)
    h, w = 11, 13
    x = torch.rand(1, 3, h, w, generator=g)
    flat_n, flat_z = torch.zeros(1, 2, h, w), torch.ones(1, 1, h, w)
    cls = torch.randint(0, 3, (h, w), generator=g)
    dom = torch.stack([(cls == 1).float(), (cls == 2).float()])[None]
    zeros = torch.zeros(1, 25, h, w)
    assert torch.allclose(edge_stopped_box_mean(x, flat_n, flat_z, dom, 5), apply_domain_kernel(x, zeros, dom, 5),
                          atol=1e-6)
    assert torch.allclose(edge_stopped_box_mean(x, flat_n, flat_z, None, 5), apply_kernel(x, zeros, 5), atol=1e-6)
    # a depth step of 2x between the column halves, and a crease (normals turned 60 degrees) between rows
    z = torch.ones(1, 1, h, w)
    z[..., w // 2:] = 2.0
    got = edge_stopped_box_mean(x, flat_n, z, None, 5)
    left = x[..., :, : w // 2]
    assert torch.allclose(got[..., 5, w // 2 - 1], left[..., 3:8, w // 2 - 3:].mean((-2, -1)),
                          atol=1e-5)
    n = torch.zeros(1, 2, h, w)
    n[:, 0, h // 2:] = 0.866
    got = edge_stopped_box_mean(x, n, flat_z, None, 5)
    top = x[..., : h // 2, :]
    assert torch.allclose(got[..., h // 2 - 1, 6], top[..., h // 2 - 3:, 4:9].mean((-2, -1)), atol=1e-5)
    dom = torch.zeros(1, 2, h, w)
    dom[:, 0, 5, 6] = 1.0
    assert torch.allclose(edge_stopped_box_mean(x, flat_n, flat_z, dom, 5)[..., 5, 6], x[..., 5, 6])


def _box_setup(sigma=0.1, n=4, seed=0):
    """The flat-and-edge scale, lambda_t 16, and one-hot kernels on the centre tap (the kernel keeps the
    noisy input: what a UNet trained on denser content does on sparse input)."""
    feats, _, clean = _flat_and_edge(sigma=sigma, n=n, seed=seed)
    cfg = _config(shrink_box=16.0)
    raw = torch.zeros(1, len(cfg.output_channels), *feats.shape[-2:])
    raw[:, cfg.kernel_size ** 2 // 2] = 50.0
    return feats, clean, cfg, raw


def _firefly_scale(h=15, w=15):
    """One plane facing the camera, illumination 1, with a 3 x 3 firefly of 100 that the accumulated input
    still holds; the kernel's result 1 (it weighed the firefly down), its var_F large (the window's spread)."""
    illum = torch.ones(1, 3, h, w)
    illum[..., 6:9, 6:9] = 100.0
    feats = torch.zeros(1, 12, h, w)
    feats[:, 0:3] = torch.log1p(illum)
    feats[:, 5] = 1.0
    return illum, feats, torch.ones(1, 3, h, w), torch.full((1, 1, h, w), 1e4)


def test_box_cap_keeps_out_a_firefly_the_kernel_rejected():
    """With g near 0 (var_F inflated by the firefly) the box mean would be taken: it is capped at
    max(F, BOX_CAP * coarse), so the firefly the kernel and the coarser scale rejected does not come back."""
    illum, feats, f_lin, var = _firefly_scale()
    model = MultiScaleDenoiser(_config())
    coarse = torch.ones_like(illum)
    capped = model._shrink_box(illum, feats, f_lin, var, None, coarse)
    uncapped = model._shrink_box(illum, feats, f_lin, var, None, torch.full_like(illum, float("inf")))
    assert float(uncapped.max()) > 30.0                                 # the box mean alone brings it back
    assert float(capped.max()) <= BOX_CAP * 1.0 + 1e-6
    assert torch.allclose(capped[..., 0, 0], torch.ones(3))          # far from it: the box mean, 1


def test_box_cap_at_the_coarsest_scale_carries_no_light_into_black_pixels():
    """At the coarsest scale the cap is BOX_CAP times the pixel's own input: a pixel whose input is 0 (the
    escaped pixels at a frame's edge) is not lifted above the kernel's result by the box's outer taps."""
    feats, clean, cfg, raw = _box_setup(sigma=0.0)
    w = feats.shape[-1]
    feats[:, 0:3, :, : w // 2] = 0.0                                   # black left half, 4 on the right
    feats[:, 10], feats[:, 11] = 1.0, 0.0                              # one sample: the window's variance
    raw[:, cfg.kernel_size ** 2 // 2] = 4.0                            # a kernel that mostly keeps the centre
    kernel_only = torch.expm1(MultiScaleDenoiser(_config(shrink_box=0.0))._combine_kernel(raw, feats, None,
                                                                                         scale=4).result)
    model = MultiScaleDenoiser(cfg)
    on = torch.expm1(model._combine_kernel(raw, feats, None, scale=4).result)
    capped = model._shrink_box                                          # without the cap the box lifts them
    model._shrink_box = lambda *a: capped(*a[:-1], torch.full_like(a[0], float("inf")))
    off = torch.expm1(model._combine_kernel(raw, feats, None, scale=4).result)
    black = (Ellipsis, slice(None), slice(w // 2 - 2, w // 2))
    assert float(kernel_only[black].min()) > 0.1                      # the kernel itself spreads a little
    assert torch.all(on[black] <= kernel_only[black] + 1e-5)
    assert float((off - kernel_only)[black].min()) > 0.3


def test_box_shrinkage_drops_noise_and_keeps_an_edge():
    """At the coarsest scale (no coarser result) the kernel's noisy result is taken to the input's box
    mean where the difference is within its noise; the step between the halves keeps its full height."""
    feats, clean, cfg, raw = _box_setup()
    # scale 1: the moments then give this buffer's own noise, sigma^2 (no 4^-(scale - 1) of averaged pixels)
    on = torch.expm1(MultiScaleDenoiser(cfg)._combine_kernel(raw, feats, None, scale=1).result)
    off = torch.expm1(MultiScaleDenoiser(_config(shrink_box=0.0))._combine_kernel(raw, feats, None, scale=1).result)
    noisy = torch.expm1(feats[:, 0:3])
    assert torch.allclose(off, noisy, atol=1e-5)                      # off: the kernel's result, untouched
    w = feats.shape[-1]
    flat = (slice(None), slice(None), slice(4, -4), slice(4, w // 2 - 6))
    err_on = float((on - clean)[flat].square().mean())
    err_off = float((off - clean)[flat].square().mean())
    assert err_on < 0.3 * err_off, (err_on, err_off)
    # the columns on either side of the step: the 5x5 box mean gives 2.2 / 2.8 there, the shrinkage
    # keeps them near 1 / 4 (the step is 1.2 / (1.2^2 + 16 sigma^2) = 0.9 of the way back)
    cols = (Ellipsis, slice(4, -4), slice(w // 2 - 1, w // 2 + 1))
    flat_n, flat_z = torch.zeros(1, 2, *clean.shape[-2:]), torch.ones(1, 1, *clean.shape[-2:])
    box = edge_stopped_box_mean(clean, flat_n, flat_z, None, 5)[cols].mean(dim=(0, 1, 2))
    edge = on[cols].mean(dim=(0, 1, 2))
    true = torch.tensor([1.0, 4.0])
    assert torch.allclose(box, torch.tensor([2.2, 2.8]), atol=1e-5)
    assert torch.all((edge - true).abs() < 0.15 * (box - true).abs()), (edge, box)
    # at a scale with a coarser one the kernel's result is shrunk the same way before the compositor
    # (a = 0 here: the coarser result is not blended in, so the output is F itself; the coarser result is
    # the input, so the box's cap BOX_CAP * coarse is the coarsest scale's BOX_CAP * input)
    coarse_up = feats[:, 0:3].clone()
    raw[:, cfg.kernel_size ** 2 + cfg.history_kernel_size ** 2] = -50.0
    raw[:, -1] = 50.0                                                  # b = 1: the detail band kept
    plain = dataclasses.replace(cfg, shrink_detail=0.0, shrink_coarse=0.0)
    fine = torch.expm1(MultiScaleDenoiser(plain)._combine_kernel(raw, feats, coarse_up, scale=1).result)
    assert torch.allclose(fine, on, atol=1e-4)


@pytest.mark.parametrize("size", [(37, 53), (2, 3), (9, 150)])
@pytest.mark.parametrize("domain", [False, True], ids=["plain", "domain"])
@pytest.mark.parametrize("lam", [32.0, 1.0])
@pytest.mark.parametrize("scale", [1, 4], ids=["fine", "coarsest"])
def test_fused_box_shrinkage_equals_the_reference(fused, size, domain, lam, scale, monkeypatch):
    h, w = size
    cfg = _config(shrink_box=lam)
    model = MultiScaleDenoiser(cfg)
    g = torch.Generator().manual_seed(h * w + int(lam) + scale)
    raw = torch.randn(1, len(cfg.output_channels), h, w, generator=g) * 3
    feats = torch.randn(1, 12, h, w, generator=g)
    # illumination with colour, but its channels varying together, as light does: random channels let the
    # luminance of F - T cancel to ~1e-3 where var_F is ~1e-7, and the gain then passes on the fused
    # exp's float rounding 100-fold (2e-4 here against a float64 rebuild, 4e-5 for the reference)
    feats[:, 0:3] = torch.rand(1, 1, h, w, generator=g) * 2 * (0.7 + 0.6 * torch.rand(1, 3, h, w, generator=g))
    feats[:, 3:5] = torch.rand(1, 2, h, w, generator=g) - 0.5             # normals within the unit disc
    feats[:, 5] = torch.rand(1, h, w, generator=g) + 0.5                   # depth
    feats[:, 6:9] = torch.rand(1, 3, h, w, generator=g) * 2
    feats[:, 9] = (torch.rand(1, h, w, generator=g) > 0.3).float()
    inv_n = 1.0 / torch.randint(1, 40, (1, h, w), generator=g).float().clamp_max(32)
    feats[:, 10] = inv_n
    feats[:, 11] = torch.rand(1, h, w, generator=g) * 2 * (inv_n < 1)
    coarse_up = None if scale == 4 else upsample2x(torch.rand(1, 3, (h + 1) // 2, (w + 1) // 2, generator=g) * 2,
                                                   size=(h, w))
    dom = a_gain = None
    if domain:
        cls = torch.randint(0, 3, (h, w), generator=g)
        dom = torch.stack([(cls == 1).float(), (cls == 2).float()])[None]
        a_gain = None if coarse_up is None else torch.rand(1, 1, h, w, generator=g)
    ref = model._combine_kernel(raw, feats, coarse_up, dom, a_gain, scale).result
    args = (cfg.kernel_size, cfg.history_kernel_size, cfg.band_gain, dom, a_gain, cfg.shrink_detail, cfg.shrink_coarse,
            0.25 ** (scale - 1), cfg.shrink_n_max)
    got = fused.kernel_combine(raw.contiguous(memory_format=torch.channels_last), feats, coarse_up, *args,
                               cfg.shrink_box, BOX_DEPTH_SIGMA, BOX_CAP)
    diff = (got - ref).abs()
    # (the one-sample variance is taken about the centre's luminance: with sum w l^2 - lum(F)^2 it cancelled
    # in float32 and the gain passed that rounding on, 9e-5 here and 0.06 against a float64 rebuild)
    assert torch.isfinite(got).all() and torch.allclose(got, ref, rtol=1e-5, atol=5e-5), f"max diff {diff.max()}"
    assert float(diff.mean()) < 1e-6
    plain = fused.kernel_combine(raw, feats, coarse_up, *args)
    if h * w > 6:
        assert not torch.allclose(got, plain, atol=1e-3)              # the shrinkage is applied
    # the box's cap (filtering.BOX_CAP) binds here, and both paths read it the same way
    monkeypatch.setattr(network, "BOX_CAP", 0.25)
    ref_low = model._combine_kernel(raw, feats, coarse_up, dom, a_gain, scale).result
    low = fused.kernel_combine(raw, feats, coarse_up, *args, cfg.shrink_box, BOX_DEPTH_SIGMA, 0.25)
    assert torch.allclose(low, ref_low, rtol=1e-5, atol=5e-5), f"max diff {(low - ref_low).abs().max()}"
    if h * w > 6:
        assert not torch.allclose(low, got, atol=1e-3)


def test_fused_combine_needs_the_moments(fused):
    feats = torch.rand(1, 11, 8, 8)
    raw = torch.randn(1, 36, 8, 8)
    with pytest.raises(RuntimeError, match="relstd"):
        fused.kernel_combine(raw, feats, torch.rand(1, 3, 8, 8), 5, 3, False, None, None, 2.0, 4.0, 1.0, 9.0)
    with pytest.raises(RuntimeError, match="relstd"):
        fused.kernel_combine(raw, feats, None, 5, 3, False, None, None, 0.0, 0.0, 1.0, 9.0, 16.0)


def _frame(h, w, seed, shift):
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(1, 3, h, w, generator=g)
    n[:, 2] = n[:, 2].abs() + 0.5
    depth = torch.rand(1, 1, h, w, generator=g) + 1.0
    depth[..., : h // 5, : w // 4] = 0.0
    motion = torch.zeros(1, 2, h, w)
    motion[:, 0] = shift
    return {"color": torch.rand(1, 3, h, w, generator=g) ** 3 * 3, "albedo": torch.rand(1, 3, h, w, generator=g),
            "normal": torch.nn.functional.normalize(n, dim=1), "depth": depth, "motion": motion}


def test_inference_paths_and_training_agree():
    """Full inference on both paths, the foveated crops and training's unroll compute the same shrinkage."""
    from fovden.train.unroll import FrameInputs, unroll

    torch.manual_seed(0)
    model = MultiScaleDenoiser(_config(widths=(8, 8))).eval()
    frames = [_frame(64, 96, seed=t, shift=1.0 if t else 0.0) for t in range(3)]
    ref = FoveatedDenoiser(model=model, full=True, channels_last=False, half_history=False, fused=False)
    fast = FoveatedDenoiser(model=model, full=True, half_history=False)
    with torch.no_grad():
        records = unroll(model, [FrameInputs.from_full_frame(**f) for f in frames])
    for t, (f, rec) in enumerate(zip(frames, records)):
        a, b = ref(f).radiance, fast(f).radiance
        assert torch.allclose(a, rec.radiance, rtol=1e-4, atol=1e-5), f"frame {t}: inference differs from training"
        assert torch.allclose(b, a, rtol=1e-4, atol=1e-4), f"frame {t}: the fused path differs"
    assert_crops_match_full(model)


def assert_crops_match_full(model):
    """A foveated layer's crop (with the network's halo) equals the full run inside it, on both paths."""
    frame = _frame(216, 384, seed=5, shift=0.0)
    for use_fused in (False, True):
        fov = FoveatedDenoiser(model=model, halo=model.halo, fused=use_fused)(frame, gaze=(150.3, 100.7))
        full = FoveatedDenoiser(model=model, full=True, fused=use_fused)(frame)
        for i in (1, 2, 3):
            x0, y0, x1, y1 = fov.layers[i].box
            assert torch.allclose(fov.layers[i].log_illum, full.layers[i].log_illum[..., y0:y1, x0:x1], atol=1e-4)


def test_configure_weights_switches_the_shrinkage_on_a_copy(tmp_path):
    torch.manual_seed(2)
    src = tmp_path / "src.pt"
    save_checkpoint(src, MultiScaleDenoiser(_config(shrink_detail=0.0, shrink_coarse=0.0, shrink_box=0.0)),
                    meta={"name": "a"})
    out = tmp_path / "out.pt"
    script = [sys.executable, str(ROOT / "scripts" / "configure_weights.py")]
    run = subprocess.run(script + [str(src), "--out", str(out), "--set", "shrink_detail=2", "--set",
                                   "shrink_coarse=4", "--name", "b"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    a, _ = load_checkpoint(src)
    b, payload = load_checkpoint(out)
    assert (b.config.shrink_detail, b.config.shrink_coarse) == (2.0, 4.0) and a.config.shrink_detail == 0.0
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert payload["meta"]["name"] == "b" and payload["meta"]["configured_from"]["changes"]["shrink_coarse"] == 4.0
    c = subprocess.run(script + [str(src), "--out", str(tmp_path / "c.pt"), "--set", "shrink_box=32"],
                       capture_output=True, text=True)
    assert c.returncode == 0, c.stderr
    assert load_checkpoint(tmp_path / "c.pt")[0].config.shrink_box == 32.0 and a.config.shrink_box == 0.0
    win = subprocess.run(script + [str(src), "--out", str(tmp_path / "e.pt"), "--set", "energy_window=5"],
                         capture_output=True, text=True)
    assert win.returncode == 0, win.stderr
    e, _ = load_checkpoint(tmp_path / "e.pt")
    assert e.config.energy_window == 5 and isinstance(e.config.energy_window, int)
    for args, msg in ((["--set", "widths=3"], "one of"), ([], "nothing to change"),
                      (["--set", "shrink_detail=-1"], "shrink_detail"), (["--set", "energy_window=4.5"], "integer"),
                      (["--set", "energy_window=4"], "energy_window")):
        bad = subprocess.run(script + [str(src), "--out", str(tmp_path / "x.pt"), *args], capture_output=True, text=True)
        assert bad.returncode == 2 and msg in bad.stderr and "Traceback" not in bad.stderr
    same = subprocess.run(script + [str(src), "--out", str(src), "--set", "shrink_detail=1"], capture_output=True,
                          text=True)
    assert same.returncode == 2 and "overwrite" in same.stderr
