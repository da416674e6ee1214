"""The fused CPU kernels (fovden.kernels) against the PyTorch reference path they replace."""

import pytest
import torch

from fovden import kernels
from fovden.infer import FoveatedDenoiser, crop
from fovden.model import MultiScaleDenoiser, NetworkConfig
from fovden.model.channels import HISTORY_LENGTH_MAX
from fovden.model.features import (BLANK_ALBEDO, compress, demodulate, domain_pyramid, frame_depth_scale,
                                   linear_features, surface_domain, unmodulated_albedo)
from fovden.pyramid import build_pyramid, upsample2x
from fovden.warp import DEPTH_REL_TOL, NORMAL_COS_TOL, reproject, reproject_history_length


def _frame(h, w, seed=0, shift=(0.0, 0.0)):
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(1, 3, h, w, generator=g)
    n[:, 2] = n[:, 2].abs() + 0.5
    depth = torch.rand(1, 1, h, w, generator=g) + 1.0
    depth[..., : h // 5, : w // 4] = 0.0                      # escaped rays (sky)
    motion = torch.randn(1, 2, h, w, generator=g) * 0.3
    motion[:, 0] += shift[0]
    motion[:, 1] += shift[1]
    return {
        "color": torch.rand(1, 3, h, w, generator=g) * 3,
        "albedo": torch.rand(1, 3, h, w, generator=g),
        "normal": torch.nn.functional.normalize(n, dim=1),
        "depth": depth,
        "motion": motion,
    }


def test_log1p_and_expm1_match_torch_to_float_rounding(fused):
    x = torch.cat([torch.rand(20000) * 1e-6, torch.rand(20000) * 1e-2, torch.rand(20000) * 10,
                   torch.rand(20000) * 1e4, torch.tensor([0.0, 1e-30, 3e38, -1.0])])
    ref = torch.log1p(x.double().clamp_min(0))
    rel = (fused.log1p_pos(x).double() - ref).abs() / ref.clamp_min(1e-38)
    assert rel.max() < 5e-7
    y = torch.cat([torch.randn(20000) * 0.3, torch.randn(20000) * 5, torch.linspace(-100, 88, 2001),
                   torch.tensor([0.0, 1e-30, -1e-30, 0.5, -0.5, 88.7])])
    ref = torch.expm1(y.double())
    rel = (fused.expm1(y).double() - ref).abs() / ref.abs().clamp_min(1e-38)
    assert rel.max() < 5e-7
    assert torch.isinf(fused.expm1(torch.tensor([100.0])))[0]


def test_depth_scale_equals_the_reference(fused):
    depth = torch.rand(1, 1, 37, 53) * 5 + 0.1
    depth[..., :10, :] = 0.0                       # escaped rays do not count
    ref = float(frame_depth_scale(depth))
    assert abs(fused.depth_scale(depth) - ref) <= 1e-6 * ref
    assert fused.depth_scale(torch.zeros(1, 1, 8, 8)) == 1.0   # nothing hit


def _blank_albedo(h, w, seed=7):
    """An albedo with blank pixels (every channel below BLANK_ALBEDO) and one-channel-dark pixels that
    are not blank."""
    g = torch.Generator().manual_seed(seed)
    albedo = torch.rand(1, 3, h, w, generator=g)
    albedo[..., h // 4:h // 4 + 9, :] *= 1e-4                 # blank ...
    albedo[..., h // 2:h // 2 + 3, :w // 2] = 0.0
    albedo[0, 1, h - 5:h - 3, :] = 5e-4                       # one channel blank only: kept
    return albedo


@pytest.mark.parametrize("size", [(37, 53), (64, 96)])        # odd (replicated edges), even
@pytest.mark.parametrize("rule,domain", [(True, True), (True, False), (False, True)],
                         ids=["rule+domain", "rule", "domain"])
def test_prepare_applies_the_blank_albedo_rule_and_averages_the_domain(fused, size, rule, domain):
    """prepare's blank-albedo rule (d made of features.unmodulated_albedo's albedo) and the
    surface domain of every level's box (features.domain_pyramid of features.surface_domain of the
    frame's own albedo), in the same pass; the input albedo untouched."""
    h, w = size
    f = _frame(h, w, seed=4)
    albedo = _blank_albedo(h, w)
    f["depth"][..., h // 4:h // 4 + 2, :] = 0.0                # escaped rays keep their albedo
    before = albedo.clone()
    ruled = unmodulated_albedo(albedo, f["depth"]) if rule else albedo
    scale = frame_depth_scale(f["depth"])
    lin, d = linear_features(f["color"], ruled, f["normal"], f["depth"], torch.zeros_like(f["color"]),
                             torch.zeros_like(f["depth"]), scale, demodulate=False, length=None)
    pyr, d_pyr = build_pyramid(lin, 4), build_pyramid(d, 4)
    dom = domain_pyramid(surface_domain(albedo, f["depth"]), 4)
    sizes = [tuple(p.shape[-2:]) for p in pyr]
    boxes = [[3, 5, w - 7, h - 2], [0, 0, 0, 0], [1, 0, sizes[2][1], sizes[2][0] - 1], [0, 0, sizes[3][1], sizes[3][0]]]
    outs = fused.prepare(f["color"], albedo, f["normal"], f["depth"], f["motion"], None, 1.0, float(scale), 0.01,
                         DEPTH_REL_TOL, NORMAL_COS_TOL, boxes, True, 0, True, None, None, 0.0, False,
                         BLANK_ALBEDO, rule, domain)
    assert torch.equal(albedo, before)
    if rule:
        assert int((ruled == 1.0).all(dim=1).sum()) > 100       # the test exercises the rule
    assert len(outs) == (9 if domain else 5)
    for k in (0, 2, 3):
        box = tuple(boxes[k])
        ref = compress(demodulate(crop(pyr[k], box), crop(d_pyr[k], box)))
        got = outs[k].permute(0, 3, 1, 2)
        assert torch.allclose(got, ref, rtol=1e-4, atol=1e-5), f"level {k + 1}: max diff {(got - ref).abs().max()}"
        if domain:
            assert torch.equal(outs[5 + k], crop(dom[k], box)), f"level {k + 1}: domain differs"
    if domain:
        assert outs[6].shape == (1, 2, 0, 0)                    # the empty box
        assert float(outs[5][:, 1].sum()) > 50 and float(outs[5][:, 0].sum()) > 50   # both classes present


def test_prepare_rejects_a_domain_without_the_blank_threshold(fused):
    f = _frame(16, 16)
    with pytest.raises(RuntimeError, match="blank_thresh"):
        fused.prepare(f["color"], f["albedo"], f["normal"], f["depth"], f["motion"], None, 1.0, 1.0, 0.01,
                      DEPTH_REL_TOL, NORMAL_COS_TOL, [[0, 0, 16, 16]], True, 0, True, None, None, 0.0, False,
                      0.0, False, True)


@pytest.mark.parametrize("size", [(64, 96), (77, 101)])        # even, and odd (replicated edges)
@pytest.mark.parametrize("history", [None, torch.float32, torch.float16])   # none, float32 or float16 state
@pytest.mark.parametrize("per_scale", [True, False], ids=["per-scale-demod", "legacy-demod"])
@pytest.mark.parametrize("with_length", [True, False], ids=["history-length", "no-history-length"])
def test_prepare_equals_reference_features_pyramid_and_crops(fused, size, history, per_scale, with_length):
    h, w = size
    f = _frame(h, w, seed=1, shift=(2.3, -1.1))
    prev = prev8 = None
    prev_scale = 1.7                       # the state keeps depth / its frame's depth scale
    if history is not None:
        n_prev = torch.randint(1, HISTORY_LENGTH_MAX + 1, (1, 1, h, w), generator=torch.Generator().manual_seed(3))
        # seeded: drawn from the global generator, a rare draw put a rounding difference just past atol (1 run in 300)
        radiance = torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(4)) * 2
        prev = torch.cat([radiance, _frame(h, w, seed=2)["depth"] * (1.02 / prev_scale),
                          _frame(h, w, seed=1)["normal"], n_prev.float()], dim=1).to(history)
        prev8 = prev.permute(0, 2, 3, 1).contiguous()   # (1, H, W, 8), n in the 8th slot
    scale = frame_depth_scale(f["depth"])
    if prev is None:
        hist, valid = torch.zeros_like(f["color"]), torch.zeros_like(f["depth"])
    else:
        hist, valid = reproject(prev[:, :7].float(), f["motion"], f["depth"], f["normal"], prev_depth_scale=prev_scale)
        assert 0 < valid.mean() < 1   # both valid and rejected pixels are exercised
    length = None
    if with_length:
        length = reproject_history_length(None if prev is None else prev[:, 7:8], f["motion"], valid,
                                          HISTORY_LENGTH_MAX)
    lin, d = linear_features(f["color"], f["albedo"], f["normal"], f["depth"], hist, valid, scale,
                             demodulate=not per_scale, length=length)
    pyr = build_pyramid(lin, 4)
    d_pyr = build_pyramid(d, 4)
    sizes = [tuple(p.shape[-2:]) for p in pyr]
    boxes = [[3, 5, w - 7, h - 2], [0, 0, 0, 0], [1, 0, sizes[2][1], sizes[2][0] - 1], [0, 0, sizes[3][1], sizes[3][0]]]
    outs = fused.prepare(f["color"], f["albedo"], f["normal"], f["depth"], f["motion"], prev8, prev_scale,
                         float(scale), 0.01, DEPTH_REL_TOL, NORMAL_COS_TOL, boxes, True,
                         HISTORY_LENGTH_MAX if with_length else 0, per_scale)
    assert len(outs) == 5 and outs[1].numel() == 0              # empty box: nothing written
    if with_length:   # n itself, for the next state: the same integers (nearest tap, +1, clamp)
        assert torch.equal(outs[4], length)
        if prev is not None:
            assert float(length.max()) == HISTORY_LENGTH_MAX and 1 < float(length.mean()) < HISTORY_LENGTH_MAX
    else:
        assert outs[4].numel() == 0
    for k in (0, 2, 3):
        box = tuple(boxes[k])
        lin_k = demodulate(crop(pyr[k], box), crop(d_pyr[k], box)) if per_scale else crop(pyr[k], box)
        ref = compress(lin_k)
        got = outs[k].permute(0, 3, 1, 2)
        assert got.shape == ref.shape
        # validity decisions must agree exactly; values to float rounding (the reference's own
        # grid_sample round trip through normalised coordinates moves taps by ~W * 1e-7 px)
        assert torch.equal(got[:, 9], ref[:, 9]), f"level {k + 1}: validity differs"
        assert torch.allclose(got, ref, rtol=1e-4, atol=1e-5), f"level {k + 1}: max diff {(got - ref).abs().max()}"


def _combine_inputs(h, w, k, kh, coarse, extreme, seed=0, band_gain=False):
    """Random UNet logits and features for the kernel-prediction combine (log domain)."""
    g = torch.Generator().manual_seed(seed)
    raw = torch.randn(1, k * k + kh * kh + 2 + int(band_gain), h, w, generator=g) * 3
    if extreme:   # one-hot kernels, saturated sigmoids, logits far below the maximum
        raw = raw * 40
        raw[:, :, ::3] = raw[:, :, ::3].sign() * 1e4
    feats = torch.randn(1, 10, h, w, generator=g)
    feats[:, 0:3] = torch.rand(1, 3, h, w, generator=g) * 4          # log1p of the illumination
    feats[:, 0:3, :, ::7] = 0.0                                       # black pixels
    feats[:, 6:9] = torch.rand(1, 3, h, w, generator=g) * 4
    valid = (torch.rand(1, h, w, generator=g) > 0.35).float()         # partially invalid history
    valid[:, : h // 3, : w // 3] = 0.0                                # where no tap is valid
    feats[:, 9] = valid
    coarse_up = None
    if coarse:
        coarse_up = upsample2x(torch.rand(1, 3, (h + 1) // 2, (w + 1) // 2, generator=g) * 4, size=(h, w))
    return raw, feats, coarse_up


def _assert_combine_close(got, ref):
    """Float rounding in log-illumination (absolute = relative). Where the compositor's
    ``f - a low_pass(f) + a coarse`` cancels (f ~ 20 to a result ~ 0.06), a few float steps of f
    remain in the result: measured up to 1.3e-5 against float64 for the fused kernel, 4e-6 for the
    float32 reference; the mean stays at ~1e-7 for both."""
    diff = (got - ref).abs()
    assert torch.allclose(got, ref, rtol=1e-5, atol=3e-5), f"max diff {diff.max()}"
    assert float(diff.mean()) < 1e-6, f"mean diff {diff.mean()}"


@pytest.mark.parametrize("size", [(37, 53), (64, 96), (1, 1), (2, 3), (9, 150)])   # odd, even, tiny, > a tile
@pytest.mark.parametrize("coarse", [True, False], ids=["compositor", "coarsest"])
@pytest.mark.parametrize("layout", ["nchw", "channels_last", "crop"])
@pytest.mark.parametrize("extreme", [False, True], ids=["logits", "extreme-logits"])
def test_kernel_combine_equals_the_reference(fused, size, coarse, layout, extreme):
    """fused.kernel_combine is MultiScaleDenoiser._combine_kernel(...).result to float rounding."""
    h, w = size
    model = MultiScaleDenoiser(NetworkConfig())
    k, kh = model.config.kernel_size, model.config.history_kernel_size
    raw, feats, coarse_up = _combine_inputs(h, w, k, kh, coarse, extreme)
    ref = model._combine_kernel(raw, feats, coarse_up).result
    if layout == "channels_last":       # the UNet's output and the fused features at inference
        raw = raw.contiguous(memory_format=torch.channels_last)
        feats = feats.contiguous(memory_format=torch.channels_last)
    elif layout == "crop":              # views into larger tensors, as run_scale's [..., :h, :w]
        big = torch.zeros(1, raw.shape[1], h + 3, w + 5).contiguous(memory_format=torch.channels_last)
        big[..., :h, :w] = raw
        raw = big[..., :h, :w]
        big = torch.zeros(1, 10, h + 2, w + 1)
        big[..., 1:h + 1, 1:] = feats
        feats = big[..., 1:h + 1, 1:]
        if coarse_up is not None:
            big = torch.zeros(1, 3, h + 1, w + 1)
            big[..., :h, :w] = coarse_up
            coarse_up = big[..., :h, :w]
    got = fused.kernel_combine(raw, feats, coarse_up, k, kh)
    assert got.shape == (1, 3, h, w) and got.is_contiguous()
    assert torch.isfinite(got).all()
    _assert_combine_close(got, ref)


@pytest.mark.parametrize("size", [(37, 53), (2, 3), (9, 150)])
@pytest.mark.parametrize("coarse", [True, False], ids=["compositor", "coarsest"])
@pytest.mark.parametrize("extreme", [False, True], ids=["logits", "extreme-logits"])
def test_kernel_combine_with_the_band_gain_equals_the_reference(fused, size, coarse, extreme):
    """NetworkConfig.band_gain: the fused combine reads compositor.b (the last logit) as the reference does,
    channels-last as at inference; and without the flag the same logits give another result (b is read)."""
    h, w = size
    model = MultiScaleDenoiser(NetworkConfig(band_gain=True, widths=(4, 4)))
    k, kh = model.config.kernel_size, model.config.history_kernel_size
    raw, feats, coarse_up = _combine_inputs(h, w, k, kh, coarse, extreme, seed=7, band_gain=True)
    ref = model._combine_kernel(raw, feats, coarse_up).result
    got = fused.kernel_combine(raw.contiguous(memory_format=torch.channels_last), feats, coarse_up, k, kh, True)
    assert torch.isfinite(got).all()
    _assert_combine_close(got, ref)
    plain = MultiScaleDenoiser(NetworkConfig(widths=(4, 4)))._combine_kernel(raw[:, :-1], feats, coarse_up).result
    if coarse and h * w > 6:
        assert not torch.allclose(ref, plain, atol=1e-3)
    elif not coarse:                      # no compositor at the coarsest scale: b is not read
        assert torch.equal(ref, plain)


@pytest.mark.parametrize("layout", ["nchw", "channels_last"])
def test_kernel_combine_reads_the_same_channels_of_11_features(fused, layout):
    """With the history length the features have an 11th channel, which the combine does not read."""
    model = MultiScaleDenoiser(NetworkConfig())
    k, kh = model.config.kernel_size, model.config.history_kernel_size
    raw, feats, coarse_up = _combine_inputs(29, 43, k, kh, True, extreme=False, seed=4)
    feats11 = torch.cat((feats, torch.rand(1, 1, 29, 43)), 1)
    if layout == "channels_last":
        raw, feats, feats11 = (t.contiguous(memory_format=torch.channels_last) for t in (raw, feats, feats11))
    assert torch.equal(fused.kernel_combine(raw, feats11, coarse_up, k, kh),
                       fused.kernel_combine(raw, feats, coarse_up, k, kh))
    _assert_combine_close(fused.kernel_combine(raw, feats11, coarse_up, k, kh),
                          model._combine_kernel(raw, feats11, coarse_up).result)


@pytest.mark.parametrize("k,kh", [(3, 5), (7, 1), (1, 3)])
def test_kernel_combine_other_kernel_sizes(fused, k, kh):
    model = MultiScaleDenoiser(NetworkConfig(kernel_size=k, history_kernel_size=kh, widths=(4, 4)))
    for coarse in (True, False):
        raw, feats, coarse_up = _combine_inputs(23, 41, k, kh, coarse, extreme=False, seed=3)
        ref = model._combine_kernel(raw, feats, coarse_up).result
        got = fused.kernel_combine(raw.contiguous(memory_format=torch.channels_last), feats, coarse_up, k, kh)
        _assert_combine_close(got, ref)


def test_run_scale_fused_combine_only_computes_the_result(fused):
    torch.manual_seed(0)
    model = MultiScaleDenoiser(NetworkConfig()).eval().to(memory_format=torch.channels_last)
    g = torch.Generator().manual_seed(5)
    feats = torch.rand(1, len(model.config.feature_channels), 30, 44, generator=g)
    feats = feats.contiguous(memory_format=torch.channels_last)
    coarse = torch.rand(1, 3, 15, 22, generator=g)
    with torch.inference_mode():
        ref = model.run_scale(1, feats, coarse)
        out = model.run_scale(1, feats, coarse, fused=True)
    assert out.intermediate is None and out.composited is None and out.a is None and out.alpha is None
    _assert_combine_close(out.result, ref.result)
    # with gradients (training) the PyTorch path runs, whatever `fused` says
    out = model.run_scale(1, feats, coarse, fused=True)
    assert out.alpha is not None and out.result.requires_grad


@pytest.mark.parametrize("half_history", [False, True])
@pytest.mark.parametrize("full,gaze,per_scale,with_length", [
    (False, (150.3, 100.7), True, True), (False, (0.0, 0.0), True, True), (True, None, True, True),
    (False, (150.3, 100.7), False, True), (False, (150.3, 100.7), True, False)])
def test_denoiser_fused_equals_reference_over_frames(fused, full, gaze, half_history, per_scale, with_length):
    torch.manual_seed(0)
    model = MultiScaleDenoiser(NetworkConfig(demodulate_per_scale=per_scale, history_length=with_length)).eval()
    a = FoveatedDenoiser(model=model, full=full, half_history=half_history)
    b = FoveatedDenoiser(model=model, full=full, fused=False, half_history=half_history)
    assert a.fused and not b.fused
    # float16 states round the same way, but a value on a rounding boundary can land one float16
    # step (2^-11 relative) apart from float rounding differences upstream
    tol = dict(rtol=2e-3, atol=1e-4) if half_history else dict(rtol=1e-4, atol=1e-5)
    # log-illumination: absolute = relative. A few isolated pixels at scale 1 differ by up to
    # ~1e-4 in float32: the reference's grid_sample round trip moves a history tap by ~W * 1e-7
    # px, which at a sharp edge of the (random network's) history moves the value that much; the
    # mean difference stays at float rounding (checked below).
    log_atol = 1e-3 if half_history else 2e-4
    for t in range(3):
        f = _frame(216, 384, seed=t, shift=(1.3, 0.4) if t else (0.0, 0.0))
        ra, rb = a(f, gaze=gaze), b(f, gaze=gaze)
        assert set(ra.layers) == set(rb.layers)
        for i in ra.layers:
            assert torch.allclose(ra.layers[i].log_illum, rb.layers[i].log_illum, atol=log_atol), f"frame {t} layer {i}"
            mean_diff = float((ra.layers[i].log_illum - rb.layers[i].log_illum).abs().mean())
            assert mean_diff < (1e-5 if half_history else 1e-6), f"frame {t} layer {i}: mean diff {mean_diff}"
            assert torch.allclose(ra.layers[i].radiance, rb.layers[i].radiance, **tol)
        assert torch.allclose(ra.radiance, rb.radiance, **tol), f"frame {t}"
        assert torch.allclose(a.history_state(), b.history_state(), **tol)   # same history
        assert a._state.dtype == b._state.dtype == (torch.float16 if half_history else torch.float32)
        n = a.history_state()[:, 7]
        if with_length:   # the history length: the same integers on both paths (nearest tap, exact)
            assert torch.equal(n, b.history_state()[:, 7]) and float(n.max()) == t + 1
            assert torch.equal(n, n.round()) and float(n.min()) == 1
        else:
            assert torch.all(n == 0) and torch.all(b.history_state()[:, 7] == 0)


def test_fovden_fused_0_selects_the_reference_path(monkeypatch):
    monkeypatch.setenv("FOVDEN_FUSED", "0")
    assert kernels.load() is None
    assert kernels.status().startswith("off")
    assert not FoveatedDenoiser(model=MultiScaleDenoiser()).fused


@pytest.mark.parametrize("half_history", [False, True])
def test_history_survives_a_switch_between_fused_and_reference_paths(fused, half_history):
    """Both paths keep the history in one layout (pixel-interleaved); either reads the other's."""
    torch.manual_seed(0)
    model = MultiScaleDenoiser().eval()
    frames = [_frame(72, 128, seed=t, shift=(1.0, 0.5) if t else (0.0, 0.0)) for t in range(3)]
    ref = FoveatedDenoiser(model=model, fused=False, half_history=half_history)
    expected = [ref(f, gaze=(40.0, 30.0)).radiance for f in frames]
    tol = dict(rtol=2e-3, atol=1e-4) if half_history else dict(rtol=1e-4, atol=1e-5)
    for switch_to_reference in (True, False):
        den = FoveatedDenoiser(model=model, fused=switch_to_reference, half_history=half_history)
        saved = den._fused
        den._fused = saved if switch_to_reference else None
        out = [den(frames[0], gaze=(40.0, 30.0)).radiance]
        den._fused = None if switch_to_reference else fused   # switch paths mid-sequence
        out += [den(f, gaze=(40.0, 30.0)).radiance for f in frames[1:]]
        for t, (a, b) in enumerate(zip(out, expected)):
            assert torch.allclose(a, b, **tol), f"frame {t} after switch={switch_to_reference}"


@pytest.mark.parametrize("use_fused", [True, False])
def test_float16_history_is_close_to_float32_and_is_used(fused, use_fused):
    """A float16 history changes the output by rounding only; it is still read (not rejected)."""
    torch.manual_seed(0)
    model = MultiScaleDenoiser().eval()
    frames = [_frame(96, 160, seed=t, shift=(1.0, 0.5) if t else (0.0, 0.0)) for t in range(4)]
    dens = {k: FoveatedDenoiser(model=model, fused=use_fused, half_history=k == "half") for k in ("half", "fp32", "cut")}
    for f in frames:
        out = {k: d(f, gaze=(50.0, 40.0)).radiance for k, d in dens.items()}
        dens["cut"].reset()                                   # no history at all, for contrast
    rel = lambda a, b: float(((a - b).abs() / (b.abs() + 1e-2)).mean())
    assert rel(out["half"], out["fp32"]) < 2e-3
    assert rel(out["cut"], out["fp32"]) > 10 * rel(out["half"], out["fp32"])
    state = dens["half"].history_state()                      # depth back in the frame's units
    assert torch.allclose(state[:, 3:4], frames[-1]["depth"], rtol=1e-3, atol=0)


def test_float16_history_saturates_instead_of_overflowing(fused):
    model = MultiScaleDenoiser(NetworkConfig(exposure_key=0.0)).eval()   # no input exposure
    f = _frame(40, 64, seed=3)
    f["color"] = f["color"] * 1e6                              # radiance far above float16's 65504
    for use_fused in (True, False):
        den = FoveatedDenoiser(model=model, fused=use_fused, full=True)
        den(f)
        state = den.history_state()
        assert torch.isfinite(state).all() and float(state[:, :3].max()) == 65504.0
    # with the input exposure (NetworkConfig.exposure_key) the history is kept near the key's level,
    # so the same frame is kept in float16 without saturating
    exposed = MultiScaleDenoiser(NetworkConfig(exposure_key=0.18)).eval()
    for use_fused in (True, False):
        den = FoveatedDenoiser(model=exposed, fused=use_fused, full=True)
        out = den(f).radiance
        state = den.history_state()
        assert torch.isfinite(state).all() and float(state[:, :3].max()) > 65504.0
        assert torch.allclose(state[:, :3], out, rtol=2e-3)     # float16 rounding of the kept radiance


def test_a_failed_build_falls_back_to_the_reference_path(monkeypatch, tmp_path, capfd):
    """No working compiler: one line on stderr, and inference still runs (on PyTorch ops)."""
    monkeypatch.setattr(kernels, "_module", None)
    monkeypatch.setattr(kernels, "_error", None)
    monkeypatch.setattr(kernels, "_build_name", lambda: "fovden_fused_test_broken")
    monkeypatch.setenv("CXX", "/bin/false")
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    assert kernels.load() is None
    assert kernels.status().startswith("unavailable")
    assert "fused CPU kernels unavailable" in capfd.readouterr().err
    den = FoveatedDenoiser(model=MultiScaleDenoiser().eval())
    assert not den.fused
    out = den(_frame(32, 48), gaze=(10.0, 10.0))
    assert out.radiance.shape == (1, 3, 32, 48) and torch.isfinite(out.radiance).all()


@pytest.mark.parametrize("blank", [True, False])
def test_blank_albedo_pixels_agree_on_both_paths(blank):
    """A bright patch with a black albedo (an emitter) is demodulated (or not) alike on both paths."""
    torch.manual_seed(3)
    model = MultiScaleDenoiser(NetworkConfig(unmodulated_blank_albedo=blank)).eval()
    a = FoveatedDenoiser(model=model, full=True, half_history=False)
    b = FoveatedDenoiser(model=model, full=True, fused=False, half_history=False)
    for t in range(2):
        f = _frame(64, 96, seed=t, shift=(1.0, 0.0) if t else (0.0, 0.0))
        f["albedo"][..., 20:30, 40:60] = 0.0
        f["color"][..., 20:30, 40:60] = 50.0
        ra, rb = a(f), b(f)
        assert torch.allclose(ra.radiance, rb.radiance, rtol=1e-4, atol=1e-4), float((ra.radiance - rb.radiance).abs().max())


# ------------------------------------------------------------------ accumulated input (SVGF-style)

def _accumulating_model(exposure_key=0.0):
    """Without the input exposure by default: the tests below compare the kept accumulation with
    the colour bit for bit (with it, the kept values are k * colour rounded, then divided by k)."""
    torch.manual_seed(0)
    return MultiScaleDenoiser(NetworkConfig(accumulate_input=True, exposure_key=exposure_key)).eval()


@pytest.mark.parametrize("half_history", [False, True])
@pytest.mark.parametrize("full", [False, True], ids=["foveated", "full"])
def test_accumulated_input_is_the_same_on_both_paths_and_accumulates(fused, half_history, full):
    """NetworkConfig.accumulate_input: the fused prepare accumulates the noisy input as the
    reference does (features.accumulate_input), keeps it the same way, and filters it."""
    model = _accumulating_model()
    a = FoveatedDenoiser(model=model, full=full, half_history=half_history)
    b = FoveatedDenoiser(model=model, full=full, fused=False, half_history=half_history)
    assert a.fused and not b.fused
    tol = dict(rtol=2e-3, atol=1e-4) if half_history else dict(rtol=1e-4, atol=1e-5)
    colors = []
    for t in range(4):
        f = _frame(108, 192, seed=t, shift=(1.3, 0.4) if t else (0.0, 0.0))
        colors.append(f["color"])
        ra, rb = a(f, gaze=(60.3, 40.7)), b(f, gaze=(60.3, 40.7))
        assert torch.allclose(ra.radiance, rb.radiance, **tol), f"frame {t}"
        acc_a, acc_b = a.accumulated_input, b.accumulated_input
        assert acc_a.shape == f["color"].shape and a._acc.dtype == b._acc.dtype == a.history_dtype
        assert torch.allclose(acc_a, acc_b, **tol), f"frame {t}: accumulated input"
        n = a.history_state()[:, 7:8]
        restart = (n == 1).expand_as(f["color"])             # disoccluded / first frame: this frame's input
        want = f["color"].half().float() if half_history else f["color"]
        assert torch.equal(acc_a[restart], want[restart]) and torch.equal(acc_b[restart], want[restart])
        if t == 0:
            assert bool(restart.all())
        else:                                               # elsewhere a blend of several frames
            assert float(n.max()) == t + 1 and not torch.allclose(acc_a[~restart], want[~restart], atol=1e-3)
    # a static pixel accumulates as a running mean over its first 5 frames: with zero motion the
    # accumulated value of a pixel valid in every frame is the mean of its inputs
    still = FoveatedDenoiser(model=model, full=True, half_history=False)
    base = _frame(40, 64, seed=7)
    base["motion"] = torch.zeros_like(base["motion"])
    inputs = []
    for t in range(4):
        f = dict(base, color=torch.rand(1, 3, 40, 64, generator=torch.Generator().manual_seed(t)) * 2)
        inputs.append(f["color"])
        still(f)
    assert torch.allclose(still.accumulated_input, torch.stack(inputs).mean(0), rtol=1e-5, atol=1e-6)


def test_accumulated_input_survives_a_switch_of_paths_and_drops_non_finite_values(fused):
    model = _accumulating_model()
    frames = [_frame(72, 128, seed=t, shift=(1.0, 0.5) if t else (0.0, 0.0)) for t in range(3)]
    ref = FoveatedDenoiser(model=model, fused=False, half_history=False)
    expected = [ref(f, gaze=(40.0, 30.0)).radiance for f in frames]
    den = FoveatedDenoiser(model=model, half_history=False)
    out = [den(frames[0], gaze=(40.0, 30.0)).radiance]
    den._fused = None                                        # fused -> reference mid-sequence
    out.append(den(frames[1], gaze=(40.0, 30.0)).radiance)
    den._fused = fused                                       # and back
    out.append(den(frames[2], gaze=(40.0, 30.0)).radiance)
    for t, (x, y) in enumerate(zip(out, expected)):
        assert torch.allclose(x, y, rtol=1e-4, atol=1e-5), f"frame {t}"
    for use_fused in (True, False):                          # a NaN input never reaches a later frame
        d = FoveatedDenoiser(model=model, fused=use_fused, sanitize=False, full=True)
        bad = dict(frames[0], color=frames[0]["color"].clone())
        bad["color"][..., 10:20, 10:20] = float("nan")
        d(bad)
        assert torch.isfinite(d.accumulated_input).all()
        assert torch.isfinite(d(frames[1]).radiance).all()
