"""The multi-scale network (fovden.model): shapes, crop-equivariance, gradients, checkpoints."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from fovden.errors import CheckpointError
from fovden.model import MultiScaleDenoiser, NetworkConfig, load_checkpoint, save_checkpoint
from fovden.model import channels as ch
from fovden.pyramid import low_pass
from fovden.model.features import feature_pyramid, frame_depth_scale, linear_features
from fovden.model.network import CHECKPOINT_VERSION, default_weights_path
from fovden.train.losses import LossConfig, clip_loss
from fovden.synthetic import synthetic_frame
from fovden.train.unroll import FrameInputs, unroll

#: The shipped weights before issue 12 (v10: direct prediction, no history length), kept loadable.
DIRECT_V10 = Path(__file__).resolve().parent.parent / "weights-wip" / "direct-v10.pt"

TINY = NetworkConfig(widths=(8, 12), convs_per_level=1)


def _model(config: NetworkConfig = TINY, seed: int = 0) -> MultiScaleDenoiser:
    torch.manual_seed(seed)
    return MultiScaleDenoiser(config).eval()


def _pyramid(h: int, w: int, seed: int = 0, n_scales: int = 4, history_length: bool = True) -> list[torch.Tensor]:
    """Compressed features of random but plausible buffers, with some valid history (and, for a
    network with ``history_length``, history lengths 1..32 where it is valid)."""
    g = torch.Generator().manual_seed(seed)
    color = torch.rand(1, 3, h, w, generator=g) * 4
    albedo = torch.rand(1, 3, h, w, generator=g)
    normal = torch.nn.functional.normalize(torch.rand(1, 3, h, w, generator=g) - 0.5 + torch.tensor([0, 0, 1.0]).view(1, 3, 1, 1), dim=1)
    depth = 1 + torch.rand(1, 1, h, w, generator=g)
    history = torch.rand(1, 3, h, w, generator=g)
    valid = (torch.rand(1, 1, h, w, generator=g) > 0.3).float()
    length = torch.where(valid > 0, torch.randint(2, 33, (1, 1, h, w), generator=g).float(), 1.0)
    feats, _ = linear_features(color, albedo, normal, depth, history, valid, frame_depth_scale(depth),
                               length=length if history_length else None)
    return feature_pyramid(feats, n_scales)


def test_output_shapes_at_every_scale():
    model = _model(NetworkConfig())
    h, w = 37, 50                                  # odd, not multiples of the alignment
    pyr = _pyramid(h, w)
    with torch.no_grad():
        outs = model(pyr)
    assert len(outs) == 4
    for i, out in enumerate(outs, start=1):
        size = (math.ceil(h / 2 ** (i - 1)), math.ceil(w / 2 ** (i - 1)))
        assert pyr[i - 1].shape == (1, len(ch.FEATURE_CHANNELS), *size)
        for name in ("result", "intermediate", "composited"):
            assert getattr(out, name).shape == (1, 3, *size), (i, name)
        assert out.a.shape == out.alpha.shape == (1, 1, *size)
    assert torch.all(outs[3].a == 0)                # coarsest scale: no compositor
    # history is never taken where reprojection is invalid
    invalid = pyr[0][:, ch.VALID] == 0
    assert torch.all(outs[0].alpha[invalid] == 0)
    assert model.alignment == 4 and model.halo % model.alignment == 0


@pytest.mark.parametrize("scale", [2, 4])
def test_run_scale_on_aligned_crop_equals_crop_of_full_run(scale):
    model = _model(NetworkConfig())
    feats = _pyramid(96, 104, seed=1)[0]            # used as "this scale's" features
    a, halo = model.alignment, model.halo
    coarse = torch.randn(1, 3, 48, 52) if scale < 4 else None
    with torch.no_grad():
        full = model.run_scale(scale, feats, coarse).result
        y0, x0, size = 40, 44, 16                   # target box, offsets multiples of the alignment
        cy, cx = y0 - halo, x0 - halo
        assert cy % a == 0 and cx % a == 0 and cy >= 0
        crop = feats[..., cy:y0 + size + halo, cx:x0 + size + halo]
        c = None if coarse is None else coarse[..., cy // 2:(y0 + size + halo) // 2, cx // 2:(x0 + size + halo) // 2]
        part = model.run_scale(scale, crop, c).result
    got = part[..., halo:halo + size, halo:halo + size]
    want = full[..., y0:y0 + size, x0:x0 + size]
    assert torch.allclose(got, want, atol=1e-5, rtol=1e-5), float((got - want).abs().max())
    # and the border of the crop does differ (the test would notice missing context)
    assert not torch.allclose(part[..., :4, :4], full[..., cy:cy + 4, cx:cx + 4], atol=1e-5)


def _chain_on_crop(model: MultiScaleDenoiser, pyr: list[torch.Tensor], box: tuple[int, int, int, int]) -> torch.Tensor:
    """Coarse-to-fine chain run only on windows around ``box`` = (y0, y1, x0, x1) of layer 1.

    Window of scale s: what scale s-1 needs (its window halved), grown by the halo, start
    rounded down to the alignment; clipped to the layer (image borders are exact anyway).
    """
    a, halo = model.alignment, model.halo
    windows, need = [], box
    for s in range(1, model.n_scales + 1):
        h, w = pyr[s - 1].shape[-2:]
        y0, y1, x0, x1 = need
        win = (max(0, (y0 - halo) // a * a), min(h, y1 + halo), max(0, (x0 - halo) // a * a), min(w, x1 + halo))
        windows.append(win)
        need = (win[0] // 2, math.ceil(win[1] / 2), win[2] // 2, math.ceil(win[3] / 2))
    result = None
    for s in range(model.n_scales, 0, -1):
        y0, y1, x0, x1 = windows[s - 1]
        coarse = None
        if result is not None:
            cy0, _, cx0, _ = windows[s]
            coarse = result[..., y0 // 2 - cy0:math.ceil(y1 / 2) - cy0, x0 // 2 - cx0:math.ceil(x1 / 2) - cx0]
        result = model.run_scale(s, pyr[s - 1][..., y0:y1, x0:x1], coarse).result
    y0, y1, x0, x1 = box
    return result[..., y0 - windows[0][0]:y1 - windows[0][0], x0 - windows[0][2]:x1 - windows[0][2]]


PER_SCALE = NetworkConfig(scale_widths=((8, 12, 16, 24), (8, 12), (8, 12), (8,)), scale_convs=(1, 2, 2, 1))


@pytest.mark.parametrize("config", [TINY, NetworkConfig(), PER_SCALE, dataclasses.replace(TINY, band_gain=True,
                                                                                           output_channels=None)],
                         ids=["tiny", "default", "per-scale", "band-gain"])
def test_coarse_to_fine_chain_on_crops_equals_full_run(config):
    model = _model(config)
    pyr = _pyramid(256, 240, seed=2)
    box = (120, 136, 104, 124)
    with torch.no_grad():
        full = model(pyr)[0].result[..., box[0]:box[1], box[2]:box[3]]
        part = _chain_on_crop(model, pyr, box)
    assert torch.allclose(part, full, atol=1e-5, rtol=1e-5), float((part - full).abs().max())


def test_gradient_reaches_every_parameter():
    model = MultiScaleDenoiser(NetworkConfig()).train()
    frames = [FrameInputs.from_full_frame(**{k: v for k, v in synthetic_frame(32, 32, t, scene="square").items()
                                             if k != "reference"},
                                          reference=synthetic_frame(32, 32, t, scene="square")["reference"])
              for t in range(4)]
    clip = {"reference": torch.stack([f.reference for f in frames], 1),
            "motion": torch.stack([f.motion for f in frames], 1)}
    loss = clip_loss(unroll(model, frames), clip, LossConfig()).total
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert float(p.grad.abs().sum()) > 0, f"no gradient reaches {name}"


def test_checkpoint_round_trip(tmp_path):
    model = _model(TINY, seed=3)
    path = tmp_path / "w.pt"
    save_checkpoint(path, model, meta={"step": 7})
    loaded, payload = load_checkpoint(path)
    assert loaded.config == TINY and payload["meta"]["step"] == 7
    pyr = _pyramid(24, 24)
    with torch.no_grad():
        assert torch.equal(model(pyr)[0].result, loaded(pyr)[0].result)


def test_checkpoint_errors_are_clear(tmp_path):
    model = _model(TINY)
    good = tmp_path / "good.pt"
    save_checkpoint(good, model)
    payload = torch.load(good, weights_only=False)

    wrong_config = dict(payload, config=dict(payload["config"], widths=[16, 24, 32]))
    torch.save(wrong_config, tmp_path / "config.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        load_checkpoint(tmp_path / "config.pt")

    torch.save(dict(payload, format_version=CHECKPOINT_VERSION + 1), tmp_path / "version.pt")
    with pytest.raises(CheckpointError, match="version"):
        load_checkpoint(tmp_path / "version.pt")

    torch.save({"state_dict": payload["state_dict"]}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a fovden weights file"):
        load_checkpoint(tmp_path / "foreign.pt")

    (tmp_path / "text.pt").write_text("hello")
    with pytest.raises(CheckpointError, match="text.pt"):
        load_checkpoint(tmp_path / "text.pt")

    torch.save(dict(payload, config=dict(payload["config"], colour="blue")), tmp_path / "field.pt")
    with pytest.raises(CheckpointError, match="colour"):
        load_checkpoint(tmp_path / "field.pt")

    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")


def test_shipped_weights_load_without_a_path():
    path = default_weights_path()
    assert path.is_file(), f"{path} is missing: run scripts/validate_weights.py --export-from RUN/checkpoint.pt"
    model, payload = load_checkpoint(path)
    assert isinstance(model, MultiScaleDenoiser) and payload["meta"].get("step", 0) > 0
    assert path.stat().st_size < 8e6


def test_per_scale_demodulation_divides_each_scale_by_its_own_averaged_albedo():
    g = torch.Generator().manual_seed(5)
    h = w = 16
    color = torch.rand(1, 3, h, w, generator=g) * 4
    albedo = torch.rand(1, 3, h, w, generator=g)
    normal = torch.nn.functional.normalize(torch.rand(1, 3, h, w, generator=g) + 0.1, dim=1)
    depth = 1 + torch.rand(1, 1, h, w, generator=g)
    history = torch.rand(1, 3, h, w, generator=g)
    valid = torch.ones(1, 1, h, w)
    scale = frame_depth_scale(depth)
    raw, d = linear_features(color, albedo, normal, depth, history, valid, scale, demodulate=False)
    legacy, _ = linear_features(color, albedo, normal, depth, history, valid, scale)
    per_scale, old = feature_pyramid(raw, 3, d), feature_pyramid(legacy, 3)
    assert torch.equal(per_scale[0], old[0])                     # scale 1: the same features
    box = lambda x, k: x[..., :k, :k].mean(dim=(-2, -1))        # mean over the top-left k x k block
    want_illum = torch.log1p(box(color, 4) / box(d, 4))          # scale 3 pixel (0, 0): 4x4 block
    want_hist = torch.log1p(box(history, 4) / box(d, 4))
    assert torch.allclose(per_scale[2][0, ch.ILLUM, 0, 0], want_illum[0], atol=1e-6)
    assert torch.allclose(per_scale[2][0, ch.HISTORY, 0, 0], want_hist[0], atol=1e-6)
    legacy_illum = torch.log1p(box(color / d, 4))
    assert torch.allclose(old[2][0, ch.ILLUM, 0, 0], legacy_illum[0], atol=1e-6)
    assert not torch.allclose(want_illum, legacy_illum, atol=1e-3)   # the two really differ here
    assert torch.equal(per_scale[2][:, ch.NORMAL], old[2][:, ch.NORMAL])


def test_checkpoints_without_the_demodulation_field_load_as_legacy(tmp_path):
    assert NetworkConfig().demodulate_per_scale
    data = NetworkConfig().to_dict()
    assert NetworkConfig.from_dict(data).demodulate_per_scale
    del data["demodulate_per_scale"]
    assert not NetworkConfig.from_dict(data).demodulate_per_scale


# ----------------------------------------------------------------------------- kernel prediction

def test_apply_kernel_known_answers():
    from fovden.model.filtering import apply_kernel

    x = torch.arange(36, dtype=torch.float32).view(1, 1, 6, 6)
    const = torch.full((1, 2, 6, 6), 3.0)
    assert torch.allclose(apply_kernel(const, torch.randn(1, 9, 6, 6), 3), const)      # constant stays
    uniform = apply_kernel(x, torch.zeros(1, 9, 6, 6), 3)
    assert uniform[0, 0, 2, 3] == pytest.approx(float(x[0, 0, 1:4, 2:5].mean()))       # 3x3 box mean
    one_hot = torch.full((1, 9, 6, 6), -1e4)
    one_hot[:, 5] = 0.0                                   # tap 5 = offset (dy, dx) = (0, +1)
    shifted = apply_kernel(x, one_hot, 3)
    assert torch.allclose(shifted[..., :, :5], x[..., :, 1:])                           # x(p + (0, 1))
    assert torch.allclose(shifted[..., :, 5], x[..., :, 5])                             # replicate border


def test_apply_kernel_output_stays_within_the_window():
    from fovden.model.filtering import apply_kernel

    g = torch.Generator().manual_seed(3)
    x = torch.rand(1, 3, 20, 24, generator=g) ** 4 * 50        # spiky HDR values
    out = apply_kernel(x, torch.randn(1, 25, 20, 24, generator=g) * 5, 5)
    hi = torch.nn.functional.max_pool2d(torch.nn.functional.pad(x, (2, 2, 2, 2), mode="replicate"), 5, 1)
    lo = -torch.nn.functional.max_pool2d(torch.nn.functional.pad(-x, (2, 2, 2, 2), mode="replicate"), 5, 1)
    assert torch.all(out <= hi * (1 + 1e-5)) and torch.all(out >= lo * (1 - 1e-5))


def test_masked_kernel_ignores_invalid_taps():
    from fovden.model.filtering import apply_masked_kernel

    x = torch.ones(1, 3, 5, 5)
    x[..., 2, 3] = 1e6                                  # a wild value at an invalid pixel
    mask = torch.ones(1, 1, 5, 5)
    mask[..., 2, 3] = 0.0
    out, cover = apply_masked_kernel(x, torch.zeros(1, 9, 5, 5), mask, 3)
    assert torch.allclose(out, torch.ones_like(out))
    assert cover[0, 0, 2, 2] == pytest.approx(8 / 9) and cover[0, 0, 0, 0] == pytest.approx(1.0)


def test_kernel_scale_creates_no_light_at_the_coarsest_scale():
    """No compositor at the coarsest scale: its output is a convex combination of its noisy
    input (5x5 window) and its valid history (3x3 window), whatever the weights."""
    model = _model(NetworkConfig(), seed=4)
    pyr = _pyramid(40, 48, seed=4)
    feats = pyr[3]
    with torch.no_grad():
        out = model.run_scale(4, feats, None)
    lin = lambda t: torch.expm1(t)
    pool = lambda t, k: torch.nn.functional.max_pool2d(torch.nn.functional.pad(t, (k // 2,) * 4, mode="replicate"), k, 1)
    bound = torch.maximum(pool(lin(feats[:, ch.ILLUM]), 5), pool(lin(feats[:, ch.HISTORY]), 3))
    assert torch.all(lin(out.result) <= bound * (1 + 1e-5) + 1e-6)
    assert model.config.prediction == "kernel" and model.kernel_radius == 2


def test_direct_and_kernel_configs_and_old_checkpoints():
    direct = NetworkConfig(prediction="direct")
    assert direct.output_channels == ch.OUTPUT_CHANNELS
    kernel = NetworkConfig()
    assert len(kernel.output_channels) == 25 + 9 + 2 and kernel.output_channels[0] == "kernel.-2.-2"
    data = kernel.to_dict()
    assert NetworkConfig.from_dict(data) == kernel
    del data["prediction"], data["kernel_size"], data["history_kernel_size"]
    data["output_channels"] = list(ch.OUTPUT_CHANNELS)
    assert NetworkConfig.from_dict(data).prediction == "direct"     # written before kernel prediction
    model, _ = load_checkpoint(default_weights_path())               # the shipped weights load
    assert model.config.prediction in ch.PREDICTIONS
    old, _ = load_checkpoint(DIRECT_V10)                             # and the direct-prediction v10
    assert old.config.prediction == "direct"
    with pytest.raises(CheckpointError):
        NetworkConfig(prediction="magic")
    with pytest.raises(CheckpointError):
        NetworkConfig(kernel_size=4)


def test_per_scale_widths_set_each_unet_and_the_shared_halo():
    cfg = PER_SCALE
    model = _model(cfg)
    assert [len(u.enc) for u in model.unets] == [4, 2, 2, 1]
    assert model.unets[0].enc[0][0].out_channels == 8 and model.unets[0].enc[3][0].out_channels == 24
    assert model.alignment == 8                                     # scale 1's four levels
    assert model.halo >= max(u.receptive_radius for u in model.unets) + 2 + 3
    assert model.halo % model.alignment == 0
    assert NetworkConfig.from_dict(cfg.to_dict()) == cfg    # crops: test_coarse_to_fine_chain_on_crops_...
    with pytest.raises(CheckpointError):
        NetworkConfig(scale_widths=((8, 12),))


# ----------------------------------------------------------------------------- history length

def test_history_length_channel_layout_and_old_checkpoints(tmp_path):
    new = NetworkConfig()
    assert new.history_length and new.feature_channels == ch.FEATURE_CHANNELS
    assert len(new.feature_channels) == 11 and new.feature_channels[ch.LENGTH][0] == "history.length"
    assert NetworkConfig.from_dict(new.to_dict()) == new
    model = _model(NetworkConfig(widths=(8, 12), convs_per_level=1))
    assert [u.enc[0][0].in_channels for u in model.unets] == [14, 14, 14, 11]
    without = NetworkConfig(widths=(8, 12), convs_per_level=1, history_length=False)
    assert without.feature_channels == ch.FEATURE_CHANNELS_NO_LENGTH
    # a checkpoint written before the field: 10 features, and the field absent
    path = tmp_path / "old.pt"
    save_checkpoint(path, _model(without))
    payload = torch.load(path, weights_only=False)
    del payload["config"]["history_length"]
    assert payload["config"]["feature_channels"] == list(ch.FEATURE_CHANNELS_NO_LENGTH)
    torch.save(payload, path)
    old, _ = load_checkpoint(path)
    assert not old.config.history_length and len(old.config.feature_channels) == 10
    assert [u.enc[0][0].in_channels for u in old.unets] == [13, 13, 13, 10]
    v10, _ = load_checkpoint(DIRECT_V10)                              # the shipped weights before issue 12
    assert not v10.config.history_length and len(v10.config.feature_channels) == 10
    with pytest.raises(CheckpointError, match="channel layout"):     # a layout that does not fit the flag
        MultiScaleDenoiser(NetworkConfig(feature_channels=ch.FEATURE_CHANNELS_NO_LENGTH))


def test_history_length_feature_is_one_over_n_averaged_to_coarse_scales():
    pyr = _pyramid(8, 8, seed=4)
    # scale 1 holds 1 / n; scale 2 the mean of 1 / n over each 2x2 block, like history.valid
    assert torch.all((pyr[0][:, ch.LENGTH] > 0) & (pyr[0][:, ch.LENGTH] <= 1))
    n = 1.0 / pyr[0][:, ch.LENGTH]
    assert torch.allclose(n, n.round(), atol=1e-4) and float(n.max()) <= ch.HISTORY_LENGTH_MAX
    assert torch.allclose(pyr[1][:, ch.LENGTH], torch.nn.functional.avg_pool2d(pyr[0][:, ch.LENGTH], 2), atol=1e-6)
    assert torch.all(n[pyr[0][:, ch.VALID] == 0] == 1)
    assert _pyramid(8, 8, history_length=False)[0].shape[1] == 10


def _length_frames(h=32, w=48, n=4):
    """Frames over a static scene whose depth changes in blocks from frame to frame (so the history
    length varies over the image), with a small shift (the right edge disoccluded)."""
    g = torch.Generator().manual_seed(11)
    base = 1 + torch.rand(1, 1, h, w, generator=g)
    normal = torch.nn.functional.normalize(torch.rand(1, 3, h, w, generator=g) - 0.5
                                           + torch.tensor([0, 0, 1.0]).view(1, 3, 1, 1), dim=1)
    frames = []
    for t in range(n):
        blocks = (torch.rand(1, 1, h // 8, w // 8, generator=g) > 0.7).float()
        depth = base * (1 + 0.5 * torch.nn.functional.interpolate(blocks, scale_factor=8.0))
        motion = torch.zeros(1, 2, h, w)
        motion[:, 0] = 1.0 if t else 0.0
        frames.append(FrameInputs.from_full_frame(torch.rand(1, 3, h, w, generator=g) * 3,
                                                  torch.rand(1, 3, h, w, generator=g), normal, depth, motion))
    return frames


def test_warm_start_adds_the_history_length_with_the_same_outputs():
    from fovden.model.network import with_history_length

    old = _model(NetworkConfig(widths=(8, 12), convs_per_level=1, history_length=False), seed=2)
    new = with_history_length(old)
    assert new.config.history_length and new.config.feature_channels == ch.FEATURE_CHANNELS
    assert new.config == dataclasses.replace(old.config, history_length=True, feature_channels=ch.FEATURE_CHANNELS)
    n_old = len(ch.FEATURE_CHANNELS_NO_LENGTH)
    for i, (a, b) in enumerate(zip(old.unets, new.unets), start=1):
        wa, wb = a.enc[0][0].weight, b.enc[0][0].weight
        assert wb.shape[1] == wa.shape[1] + 1
        assert torch.equal(wb[:, :n_old], wa[:, :n_old])          # the 10 features
        assert torch.all(wb[:, n_old] == 0)                        # the new channel: zero weights
        assert torch.equal(wb[:, n_old + 1:], wa[:, n_old:])      # coarse.R/G/B, one column later
        assert torch.equal(a.enc[0][0].bias, b.enc[0][0].bias) and torch.equal(a.head.weight, b.head.weight)
    frames = _length_frames()
    with torch.no_grad():
        ra, rb = unroll(old, frames), unroll(new, frames)
    assert float(rb[-1].state.length.max()) > 2 and float(rb[-1].state.length.min()) == 1   # varied n
    for t, (a, b) in enumerate(zip(ra, rb)):
        assert torch.allclose(a.radiance, b.radiance, rtol=1e-5, atol=1e-6), f"frame {t}"
    with pytest.raises(CheckpointError, match="already"):
        with_history_length(new)


def test_warm_start_adds_the_band_gain_with_the_same_outputs():
    """with_band_gain: one more head row (compositor.b, zero: b = 0.953), results within a few % of the
    old network's; with that row's bias raised until b = 1, the same results bit for bit."""
    from fovden.model.network import with_band_gain

    old = _model(NetworkConfig(widths=(8, 12), convs_per_level=1), seed=2)
    new = with_band_gain(old)
    assert new.config.band_gain and new.config.output_channels == old.config.output_channels + ("compositor.b",)
    for a, b in zip(old.unets, new.unets):
        assert torch.equal(b.head.weight[:-1], a.head.weight) and torch.all(b.head.weight[-1] == 0)
        assert torch.equal(b.head.bias[:-1], a.head.bias) and float(b.head.bias.detach()[-1]) == 0.0
    frames = _length_frames()
    with torch.no_grad():
        ra, rb = unroll(old, frames), unroll(new, frames)
        for a, b in zip(ra, rb):
            assert float((a.radiance - b.radiance).abs().mean()) < 0.05 * float(a.radiance.abs().mean())
        for unet in new.unets:
            unet.head.bias[-1] = 20.0     # sigmoid(83) = 1 in float32
        rb = unroll(new, frames)
    for t, (a, b) in enumerate(zip(ra, rb)):
        assert torch.equal(a.radiance, b.radiance), f"frame {t}"
    with pytest.raises(CheckpointError, match="already"):
        with_band_gain(new)
    with pytest.raises(CheckpointError, match="kernel"):
        with_band_gain(_model(NetworkConfig(widths=(8, 12), convs_per_level=1, prediction="direct"), seed=2))
    with pytest.raises(CheckpointError, match="kernel prediction"):
        NetworkConfig(prediction="direct", band_gain=True)


def test_band_gain_zero_takes_the_coarser_result_alone():
    """b = 0, a = 1, alpha = 0: the scale's result is the upsampled coarser result (its own detail band
    dropped); b = 1 is the plain compositor (F's detail band kept)."""
    model = MultiScaleDenoiser(NetworkConfig(widths=(4, 4), band_gain=True))
    k, kh = model.config.kernel_size, model.config.history_kernel_size
    n2 = k * k + kh * kh
    g = torch.Generator().manual_seed(1)
    feats = torch.rand(1, 11, 12, 16, generator=g) * 3
    coarse_up = torch.rand(1, 3, 12, 16, generator=g) * 2
    raw = torch.randn(1, n2 + 3, 12, 16, generator=g)
    raw[:, n2] = 30.0                     # a = 1
    raw[:, n2 + 1] = -30.0                # alpha = 0
    raw[:, n2 + 2] = -30.0                # b = 0
    out = model._combine_kernel(raw, feats, coarse_up)
    assert torch.allclose(out.result, coarse_up, atol=1e-5)
    raw[:, n2 + 2] = 30.0                 # b = 1: F - low_pass(F) + up(coarse)
    keep = model._combine_kernel(raw, feats, coarse_up)
    f = torch.expm1(keep.intermediate)
    want = (f - low_pass(f) + torch.expm1(coarse_up)).clamp_min(0.0)
    assert torch.allclose(torch.expm1(keep.result), want, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(keep.result, out.result, atol=1e-2)


def test_blank_albedo_is_not_demodulated():
    from fovden.model.features import BLANK_ALBEDO, demodulation_factor, unmodulated_albedo

    albedo = torch.full((1, 3, 4, 4), 0.5)
    albedo[..., 0, 0] = 0.0                       # a black emitter / window pixel (a hit)
    albedo[..., 0, 1] = torch.tensor([0.0, 0.0, 2 * BLANK_ALBEDO])   # dark but not blank
    albedo[..., 0, 2] = 0.0                       # an escaped ray (depth 0)
    depth = torch.ones(1, 1, 4, 4)
    depth[..., 0, 2] = 0.0
    fixed = unmodulated_albedo(albedo, depth)
    assert torch.all(fixed[..., 0, 0] == 1.0) and torch.equal(fixed[..., 0, 1], albedo[..., 0, 1])
    assert torch.equal(fixed[..., 0, 2], albedo[..., 0, 2]) and torch.equal(fixed[..., 1:, :], albedo[..., 1:, :])
    d = demodulation_factor(fixed, depth)
    assert torch.allclose(d[..., 0, 0], d[..., 0, 2])                 # like an escaped ray: 1 + eps
    assert NetworkConfig().unmodulated_blank_albedo
    data = NetworkConfig().to_dict()
    del data["unmodulated_blank_albedo"]
    assert not NetworkConfig.from_dict(data).unmodulated_blank_albedo  # older checkpoints: as before
