"""Foveated inference (fovden.infer): equality with the full run, computed regions, moving gaze."""

import pytest
import torch

from fovden.foveation import layer_size
from fovden.infer import FoveatedDenoiser, box_area, expand_box
from fovden.model import MultiScaleDenoiser

H, W = 216, 384   # 1080p layout scaled by 0.2


def _frame(seed=0, shift=0.0):
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(1, 3, H, W, generator=g)
    n[:, 2] = n[:, 2].abs() + 0.5
    motion = torch.zeros(1, 2, H, W)
    motion[:, 0] = shift
    return {
        "color": torch.rand(1, 3, H, W, generator=g) * 3,
        "albedo": torch.rand(1, 3, H, W, generator=g),
        "normal": torch.nn.functional.normalize(n, dim=1),
        "depth": torch.rand(1, 1, H, W, generator=g) + 1.0,
        "motion": motion,
    }


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return MultiScaleDenoiser().eval()


@pytest.mark.parametrize("gaze", [(150.3, 100.7), (W / 2, H / 2), (0.0, 0.0), (370.0, 10.0)])
def test_foveated_equals_full_inside_layer_regions(model, gaze):
    frame = _frame()
    fov = FoveatedDenoiser(model=model, halo=model.halo)(frame, gaze=gaze)   # the exact halo
    full = FoveatedDenoiser(model=model, full=True)(frame)
    for i in (1, 2, 3):
        layer = fov.layers.get(i)
        if layer is None:
            continue
        x0, y0, x1, y1 = layer.box
        ref = full.layers[i].log_illum[..., y0:y1, x0:x1]
        assert torch.allclose(layer.log_illum, ref, atol=1e-5), f"layer {i} differs from the full run"
    inner = fov.layout.weight(1)[0, 0] >= 1.0     # pure layer-1 area
    if inner.any():
        diff = (fov.radiance - full.radiance).abs()[0][:, inner]
        assert diff.max() < 1e-4


@pytest.mark.parametrize("halo", [None, 12, 32])
def test_computed_regions_are_core_box_plus_halo_and_nothing_else(model, halo):
    den = FoveatedDenoiser(model=model, halo=halo)
    assert den.halo == (0 if halo is None else halo)
    seen = []
    hooks = [u.register_forward_pre_hook(lambda mod, args, i=i: seen.append((i, tuple(args[0].shape[-2:]))))
             for i, u in enumerate(model.unets, start=1)]
    try:
        out = den(_frame(), gaze=(200.0, 90.0))
    finally:
        for h in hooks:
            h.remove()
    lay = out.layout
    for i, layer in out.layers.items():
        size = layer_size(W, H, i)
        if i == 4:
            assert layer.computed == (0, 0) + size
            continue
        core = lay.core_box(i, align=model.alignment, margin=1)
        assert layer.box == core, f"layer {i}: exact region should be the foveation core box"
        assert layer.computed == expand_box(core, den.halo, size, model.alignment)
    # every UNet call ran on exactly the computed region (padded to the UNet alignment at most)
    for i, (h, w) in seen:
        c = out.layers[i].computed
        align = model.unets[i - 1].alignment
        assert (h, w) == (-(-(c[3] - c[1]) // align) * align, -(-(c[2] - c[0]) // align) * align)
    fov_px = sum(box_area(l.computed) for l in out.layers.values())
    full_px = sum(layer_size(W, H, i)[0] * layer_size(W, H, i)[1] for i in range(1, 5))
    assert fov_px < full_px


def test_moving_gaze_over_several_frames_uses_history(model):
    den = FoveatedDenoiser(model=model)
    gazes = [(60.0 + 60 * t, 60.0 + 20 * t) for t in range(5)]
    prev = None
    for t, g in enumerate(gazes):
        out = den(_frame(seed=t, shift=1.0 if t else 0.0), gaze=g)
        assert out.radiance.shape == (1, 3, H, W)
        assert torch.isfinite(out.radiance).all() and (out.radiance >= 0).all()
        assert out.layout.gaze == g
        if prev is not None:
            assert den._state is not None
        prev = out
    # the history changes the result: same frame, with and without history
    with_hist = den(_frame(seed=9, shift=1.0), gaze=gazes[-1]).radiance
    den.reset()
    without = den(_frame(seed=9, shift=1.0), gaze=gazes[-1]).radiance
    assert not torch.allclose(with_hist, without)


def test_missing_buffer_is_a_clear_error(model):
    from fovden.errors import FovdenError

    frame = _frame()
    del frame["motion"]
    with pytest.raises(FovdenError, match="motion"):
        FoveatedDenoiser(model=model)(frame)


def test_full_inference_feeds_the_network_exactly_like_training(model):
    """The CLI/engine path (FoveatedDenoiser, full) and training's unroll agree frame by frame."""
    from fovden.train.unroll import FrameInputs, unroll

    frames = [_frame(seed=t, shift=1.0 if t else 0.0) for t in range(3)]
    den = FoveatedDenoiser(model=model, full=True, channels_last=False, half_history=False)   # training's precision
    ours = [den(f).radiance for f in frames]
    with torch.no_grad():
        records = unroll(model, [FrameInputs.from_full_frame(**f) for f in frames])
    for t, (a, rec) in enumerate(zip(ours, records)):
        assert torch.allclose(a, rec.radiance, rtol=1e-4, atol=1e-5), f"frame {t} differs from training's unroll"


def test_default_halo_stays_close_to_the_exact_result(model):
    """Without a halo the UNets zero-pad at the box edges; the composite barely moves."""
    frames = [_frame(seed=t, shift=1.0 if t else 0.0) for t in range(2)]
    exact = FoveatedDenoiser(model=model, halo=model.halo)
    fast = FoveatedDenoiser(model=model)
    for f in frames:
        a, b = exact(f, gaze=(150.3, 100.7)), fast(f, gaze=(150.3, 100.7))
        assert sum(box_area(l.computed) for l in b.layers.values()) < sum(box_area(l.computed) for l in a.layers.values())
        rel = ((b.radiance - a.radiance) ** 2 / (a.radiance ** 2 + 0.01)).mean()
        assert 0 < rel < 1e-6   # measured ~1e-10 (random network, 216x384)
