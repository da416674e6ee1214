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
    for t, g in enumerate(gazes):
        out = den(_frame(seed=t, shift=1.0 if t else 0.0), gaze=g)
        assert out.radiance.shape == (1, 3, H, W)
        assert torch.isfinite(out.radiance).all() and (out.radiance >= 0).all()
        assert out.layout.gaze == g
        # the history the next frame reads is this output, as stored (float16, saturating at 65504),
        # kept in the input exposure's units (history_state() gives it back in the scene's)
        k = den._exposure
        stored = den._state[..., :3].permute(0, 3, 1, 2).float()
        assert torch.allclose(stored, (out.radiance * k).clamp_max(65504.0).half().float(), rtol=1e-3, atol=1e-7)
        assert torch.allclose(den.history_state()[:, :3], stored / k)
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


# ----------------------------------------------------------------------------- history length

def _plane_frames(n, h=24, w=40, shift=0.0, disocclude=None):
    """A static plane (constant depth and normal) seen over n frames, moving ``shift`` px a frame to
    the left (backward motion +shift); ``disocclude=(t, box)``: from frame t on, the box is at
    another depth (a new surface there at frame t)."""
    g = torch.Generator().manual_seed(5)
    frames = []
    for t in range(n):
        depth = torch.full((1, 1, h, w), 2.0)
        if disocclude is not None and t >= disocclude[0]:
            x0, y0, x1, y1 = disocclude[1]
            depth[..., y0:y1, x0:x1] = 3.0
        motion = torch.zeros(1, 2, h, w)
        motion[:, 0] = shift if t else 0.0
        frames.append({"color": torch.rand(1, 3, h, w, generator=g), "albedo": torch.full((1, 3, h, w), 0.5),
                       "normal": torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1).expand(1, 3, h, w).contiguous(),
                       "depth": depth, "motion": motion})
    return frames


def _lengths(frames, **kw):
    """The history length n per frame: training's unroll, then FoveatedDenoiser's fused and reference
    paths with a float16 and a float32 history (each must give the same)."""
    from fovden.model import NetworkConfig
    from fovden.model import channels as ch
    from fovden.train.unroll import FrameInputs, unroll

    torch.manual_seed(0)
    tiny = MultiScaleDenoiser(NetworkConfig(widths=(4, 4), convs_per_level=1)).eval()
    with torch.no_grad():
        runs = {"unroll": [r.state.length for r in unroll(tiny, [FrameInputs.from_full_frame(**f) for f in frames])]}
    for fused in (True, False):
        for half in (True, False):
            den = FoveatedDenoiser(model=tiny, fused=fused, half_history=half, **kw)
            seen = []
            hook = tiny.unets[0].register_forward_pre_hook(
                lambda m, args: seen.append(args[0][:, ch.LENGTH].clone()))   # what layer 1 reads: 1 / n
            try:
                runs[f"fused={den.fused} half={half}"] = [(den(f), den.history_state()[:, 7:8])[1] for f in frames]
            finally:
                hook.remove()
            if kw.get("full"):
                for n, feat in zip(runs[f"fused={den.fused} half={half}"], seen):
                    assert torch.equal(feat, 1 / n)
    return runs


def test_history_length_known_answers_on_every_path():
    from fovden.model.channels import HISTORY_LENGTH_MAX

    # static camera: 1, 2, 3, ... clamped at N_MAX
    frames = _plane_frames(HISTORY_LENGTH_MAX + 3)
    for name, ns in _lengths(frames, full=True).items():
        for t, n in enumerate(ns):
            assert torch.all(n == min(t + 1, HISTORY_LENGTH_MAX)), (name, t)
    # a region disoccluded at frame 3 starts again at 1, the rest goes on
    box = (8, 4, 20, 12)
    for name, ns in _lengths(_plane_frames(6, disocclude=(3, box)), full=True).items():
        inside = torch.zeros_like(ns[0], dtype=torch.bool)
        inside[..., box[1]:box[3], box[0]:box[2]] = True
        for t, n in enumerate(ns):
            assert torch.all(n[~inside] == t + 1), (name, t)
            assert torch.all(n[inside] == (t + 1 if t < 3 else t - 2)), (name, t)
    # camera moving by 2 px a frame: the last 2 columns come from off-screen (n = 1), and column x
    # has been on screen for (W - 1 - x) // 2 frames: n = min(t, (W - 1 - x) // 2) + 1
    w = 40
    want_cols = lambda t: torch.tensor([min(t, (w - 1 - x) // 2) + 1 for x in range(w)], dtype=torch.float32)
    for name, ns in _lengths(_plane_frames(6, w=w, shift=2.0), full=True).items():
        for t, n in enumerate(ns):
            assert torch.equal(n[0, 0], want_cols(t).expand_as(n[0, 0])), (name, t)


def test_foveated_crops_read_the_history_length_like_the_full_run(model):
    """With the same full-resolution state (n varied over the image), every layer's crop, with the
    exact halo, equals the full run inside its box, on both paths."""
    assert model.config.history_length
    g = torch.Generator().manual_seed(8)
    frames = []
    for t in range(3):
        f = _frame(seed=0 if t < 2 else 3)
        blocks = (torch.rand(1, 1, H // 8, W // 8, generator=g) > 0.6).float()
        f["depth"] = f["depth"] * (1 + 0.5 * torch.nn.functional.interpolate(blocks, scale_factor=8.0))
        f["color"] = torch.rand(1, 3, H, W, generator=g) * 3
        frames.append(f)
    for fused in (True, False):
        full = FoveatedDenoiser(model=model, full=True, fused=fused)
        for f in frames[:2]:
            full(f)
        n = full.history_state()[:, 7]
        assert float(n.min()) == 1 and float(n.max()) == 2 and 0.2 < float((n == 1).float().mean()) < 0.8
        fov = FoveatedDenoiser(model=model, halo=model.halo, fused=fused)
        fov._state, fov._state_scale = full._state.clone(), full._state_scale   # one layout on both paths
        fov._exposure = full._exposure                         # the history's units (NetworkConfig.exposure_key)
        gaze = (150.3, 100.7)
        out_fov, out_full = fov(frames[2], gaze=gaze), full(frames[2])
        for i in (1, 2, 3):
            x0, y0, x1, y1 = out_fov.layers[i].box
            ref = out_full.layers[i].log_illum[..., y0:y1, x0:x1]
            assert torch.allclose(out_fov.layers[i].log_illum, ref, atol=1e-5), f"fused={fused} layer {i}"
        assert torch.equal(fov.history_state()[:, 7], full.history_state()[:, 7])   # n kept at full resolution
        assert float(full.history_state()[:, 7].max()) == 3
