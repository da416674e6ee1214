"""The accum.relstd feature (NetworkConfig.input_std; features.accumulate_input's moments, relative_std)."""

import dataclasses

import pytest
import torch

from fovden.errors import CheckpointError
from fovden.infer import FoveatedDenoiser
from fovden.model import MultiScaleDenoiser
from fovden.model import channels as ch
from fovden.model.features import RELSTD_EPS, accumulate_input, luminance, relative_std
from fovden.model.network import NetworkConfig, load_checkpoint, save_checkpoint, with_input_std
from fovden.train.unroll import FrameInputs, unroll
from fovden.model.features import frame_depth_scale
from fovden import kernels


def _needs_fused(fused):
    if fused and kernels.load() is None:
        pytest.skip("no C++ compiler: inference uses the PyTorch path")

H, W = 72, 128


def _frame(seed=0, shift=0.0, h=H, w=W):
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(1, 3, h, w, generator=g)
    n[:, 2] = n[:, 2].abs() + 0.5
    motion = torch.zeros(1, 2, h, w)
    motion[:, 0] = shift
    color = torch.rand(1, 3, h, w, generator=g) * 3
    color = color * (torch.rand(1, 1, h, w, generator=g) < 0.3)      # sparse, like a dim 1-spp frame
    depth = torch.ones(1, 1, h, w) + 0.01 * torch.rand(1, 1, h, w, generator=g)
    return {"color": color, "albedo": torch.rand(1, 3, h, w, generator=g) * 0.9 + 0.05,
            "normal": torch.nn.functional.normalize(torch.tensor([0.1, 0.2, 1.0]).view(1, 3, 1, 1).expand(1, 3, h, w)
                                                    + 0.0 * n, dim=1).contiguous(),
            "depth": depth, "motion": motion}


def _inputs(f):
    return FrameInputs(f["color"], f["albedo"], f["normal"], f["depth"], f["motion"], frame_depth_scale(f["depth"]))


def _model(input_std=True, seed=0, **kw):
    torch.manual_seed(seed)
    cfg = NetworkConfig(widths=(8, 12), convs_per_level=1, accumulate_input=True, input_std=input_std, **kw)
    model = MultiScaleDenoiser(cfg).eval()
    if input_std:   # the relstd input column is not zero, so the tests see it used
        with torch.no_grad():
            for unet in model.unets:
                unet.enc[0][0].weight[:, ch.RELSTD] = 0.5
    return model


# ------------------------------------------------------------------------ the moments, known answers

def test_relative_std_of_constant_samples_is_zero_and_of_two_values_is_known():
    color = torch.full((1, 3, 4, 5), 0.7)
    length = torch.ones(1, 1, 4, 5)
    acc = accumulate_input(color, None, length, 0.2, moments=True)
    assert acc.shape == (1, 4, 4, 5)
    assert torch.allclose(acc[:, 3:4], luminance(color)) and torch.all(relative_std(acc) == 0)
    for t in range(2, 6):                                   # a static pixel: the same sample every frame
        acc = accumulate_input(color, acc, torch.full_like(length, t), 0.2, moments=True)
    assert torch.allclose(relative_std(acc), torch.zeros(1, 1, 4, 5), atol=1e-3)
    # samples 0 and 2 (grey), a running mean over 2 frames: mean 1, std 1
    a = accumulate_input(torch.zeros(1, 3, 1, 1), None, torch.ones(1, 1, 1, 1), 0.2, moments=True)
    b = accumulate_input(torch.full((1, 3, 1, 1), 2.0), a, torch.full((1, 1, 1, 1), 2.0), 0.2, moments=True)
    assert torch.allclose(b[:, 0:3], torch.ones(1, 3, 1, 1))
    assert torch.allclose(relative_std(b), torch.tensor(1.0 / (1.0 + RELSTD_EPS)).view(1, 1, 1, 1))


def test_the_rms_is_the_running_rms_of_the_luminance_and_never_saturates_float16():
    g = torch.Generator().manual_seed(3)
    samples = [torch.rand(1, 3, 6, 7, generator=g) * 1000.0 for _ in range(5)]   # l^2 > 65504
    acc = None
    for t, s in enumerate(samples, start=1):
        acc = accumulate_input(s, acc, torch.full((1, 1, 6, 7), float(t)), 0.2, moments=True)
    lum = torch.stack([luminance(s) for s in samples])
    assert torch.allclose(acc[:, 3:4], lum.square().mean(0).sqrt(), rtol=1e-5)    # n <= 1 / alpha_min
    assert float(acc[:, 3].max()) <= float(lum.max()) + 1e-3
    std = (lum.square().mean(0) - lum.mean(0).square()).clamp_min(0).sqrt()
    assert torch.allclose(relative_std(acc), std / (lum.mean(0) + RELSTD_EPS), rtol=1e-3, atol=1e-4)


# ------------------------------------------------------------------------ the network and checkpoints

def test_layout_config_guards_and_checkpoints(tmp_path):
    model = _model()
    assert model.config.feature_channels == ch.FEATURE_CHANNELS + ("accum.relstd",)
    assert model.unets[0].enc[0][0].weight.shape[1] == len(ch.FEATURE_CHANNELS) + 1 + len(ch.COARSE_CHANNELS)
    save_checkpoint(tmp_path / "s.pt", model)
    back, _ = load_checkpoint(tmp_path / "s.pt")
    assert back.config.input_std and back.config == model.config
    d = _model(input_std=False).config.to_dict()
    del d["input_std"]                                       # a checkpoint written before the field
    assert not NetworkConfig.from_dict(d).input_std
    with pytest.raises(CheckpointError, match="accumulate_input"):
        NetworkConfig(input_std=True)
    with pytest.raises(CheckpointError, match="already"):
        with_input_std(model)
    with pytest.raises(CheckpointError, match="accumulate"):
        with_input_std(MultiScaleDenoiser(NetworkConfig(widths=(8, 12), convs_per_level=1)))


def test_warm_start_adds_the_feature_with_the_same_outputs():
    old = _model(input_std=False, seed=2)
    new = with_input_std(old)
    assert new.config == dataclasses.replace(old.config, input_std=True, feature_channels=ch.FEATURE_CHANNELS_STD)
    k = len(ch.FEATURE_CHANNELS)
    for a, b in zip(old.unets, new.unets):
        wa, wb = a.enc[0][0].weight, b.enc[0][0].weight
        assert torch.equal(wb[:, :k], wa[:, :k]) and torch.all(wb[:, k] == 0) and torch.equal(wb[:, k + 1:], wa[:, k:])
    frames = [_inputs(_frame(seed=t, shift=1.0 if t else 0.0)) for t in range(4)]
    with torch.no_grad():
        ra, rb = unroll(old, frames), unroll(new, frames)
    assert float(relative_std(rb[-1].state.acc).max()) > 0.5          # the feature varies
    for t, (a, b) in enumerate(zip(ra, rb)):
        assert torch.allclose(a.radiance, b.radiance, rtol=1e-5, atol=1e-6), f"frame {t}"


def test_the_feature_changes_the_output():
    frames = [_inputs(_frame(seed=t)) for t in range(3)]
    model = _model()
    other = _model()
    with torch.no_grad():
        for unet in other.unets:
            unet.enc[0][0].weight[:, ch.RELSTD] = 0.0
        a, b = unroll(model, frames), unroll(other, frames)
    assert not torch.allclose(a[-1].radiance, b[-1].radiance, atol=1e-4)


# ------------------------------------------------------------------------ inference paths

@pytest.mark.parametrize("half_history", [False, True], ids=["float32", "float16"])
@pytest.mark.parametrize("fused", [False, True], ids=["torch", "fused"])
def test_inference_equals_the_training_unroll(fused, half_history):
    model = _model()
    raw = [_frame(seed=t, shift=1.0 if t else 0.0) for t in range(4)]
    with torch.no_grad():
        recs = unroll(model, [_inputs(f) for f in raw])
    _needs_fused(fused)
    den = FoveatedDenoiser(model=model, full=True, fused=fused, channels_last=False, half_history=half_history)
    assert (den._backend(raw[0]) is den._fused_backend) == fused
    tol = dict(rtol=2e-2, atol=2e-3) if half_history else dict(rtol=1e-4, atol=1e-5)
    for t, f in enumerate(raw):
        out = den(f)
        assert torch.allclose(out.radiance, recs[t].radiance, **tol), f"frame {t}"
    kept = den.accumulated_input
    assert kept.shape == (1, 3, H, W)


@pytest.mark.parametrize("fused", [False, True], ids=["torch", "fused"])
@pytest.mark.parametrize("gaze", [(75.3, 50.7), (0.0, 0.0)])
def test_foveated_crops_equal_the_full_run_with_the_exact_halo(gaze, fused):
    """With the same state (history and accumulated moments, relstd varied), every layer's crop
    equals the full run inside its box."""
    _needs_fused(fused)
    model = _model()
    frames = [_frame(seed=t, shift=1.0 if t else 0.0) for t in range(3)]
    full = FoveatedDenoiser(model=model, full=True, fused=fused, half_history=False)
    assert (full._backend(frames[0]) is full._fused_backend) == fused
    for f in frames[:2]:
        full(f)
    fov = FoveatedDenoiser(model=model, halo=model.halo, fused=fused, half_history=False)
    fov._state, fov._state_scale, fov._acc = full._state.clone(), full._state_scale, full._acc.clone()
    fov._exposure = full._exposure                           # the history's units (NetworkConfig.exposure_key)
    assert float(full._acc[..., 3].max()) > 0
    out_fov, out_full = fov(frames[2], gaze=gaze), full(frames[2])
    checked = 0
    for i in (1, 2, 3):
        layer = out_fov.layers.get(i)
        if layer is None:
            continue
        x0, y0, x1, y1 = layer.box
        ref = out_full.layers[i].log_illum[..., y0:y1, x0:x1]
        assert torch.allclose(layer.log_illum, ref, atol=1e-5), f"layer {i}"
        checked += 1
    assert checked >= 2
    assert torch.equal(fov._acc, full._acc)                 # the moments are kept at full resolution


@pytest.mark.parametrize("half_history", [False, True], ids=["float32", "float16"])
def test_fused_prepare_writes_the_moments_and_relstd_of_the_reference(half_history):
    """The fused features at every scale (accum.relstd included) and the kept [RGB, rms] equal the
    PyTorch stages', over three frames with motion (warped moments)."""
    _needs_fused(True)
    model = _model()
    raw = [_frame(seed=t, shift=1.5 if t else 0.0) for t in range(3)]
    fused = FoveatedDenoiser(model=model, full=True, half_history=half_history)
    ref = FoveatedDenoiser(model=model, full=True, fused=False, half_history=half_history)
    for t, f in enumerate(raw):
        for den in (fused, ref):
            den(f)
        tol = 2e-3 if half_history else 1e-5
        assert torch.allclose(fused._acc.float(), ref._acc.float(), rtol=tol, atol=tol), f"frame {t}: kept acc"
    # the features of a 4th frame, from the same state, on both backends
    f = fused._frame_to_device(_frame(seed=7, shift=-1.0))
    _, _, h, w = f["color"].shape
    regions = fused._whole_regions(w, h)
    prev = fused._history(f)
    args = (f, prev, fused._state_scale, regions, fused._acc, fused.history_dtype)
    a, b = fused._fused_backend.features(*args), fused._torch.features(*args)
    for i in range(1, 5):
        fa, fb = a.per_scale[i], b.per_scale[i]
        assert fa.shape[1] == fb.shape[1] == len(ch.FEATURE_CHANNELS_STD)
        assert torch.allclose(fa[:, :ch.RELSTD.start], fb[:, :ch.RELSTD.start], rtol=1e-4, atol=1e-5), f"scale {i}"
        # sqrt(rms^2 - mean^2) of a low-variance pixel amplifies float32 rounding: rms^2 carries
        # ~2.4e-7 rms^2 of it, so relstd ~ sqrt(2.4e-7) = 5e-4 absolute at worst
        assert torch.allclose(fa[:, ch.RELSTD], fb[:, ch.RELSTD], rtol=1e-4, atol=1e-3), f"scale {i}: relstd"
        assert float(fb[:, ch.RELSTD].max()) > 0.1, f"scale {i}: relstd varies"
    assert torch.allclose(a.acc.float(), b.acc.float(), rtol=tol, atol=tol)
