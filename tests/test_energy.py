"""Energy renormalisation (NetworkConfig.energy_window; fovden.model.filtering.renormalise_energy)."""

import pytest
import torch

from fovden.errors import CheckpointError
from fovden.infer import FoveatedDenoiser
from fovden.model import MultiScaleDenoiser
from fovden.model import channels as ch
from fovden.model.features import feature_pyramid
from fovden.model.filtering import box_blur, renormalise_energy
from fovden.model.network import NetworkConfig, load_checkpoint, save_checkpoint
from fovden.pyramid import upsample2x

H, W = 108, 192


def _frame(seed=0, shift=0.0, h=H, w=W):
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(1, 3, h, w, generator=g)
    n[:, 2] = n[:, 2].abs() + 0.5
    motion = torch.zeros(1, 2, h, w)
    motion[:, 0] = shift
    color = torch.rand(1, 3, h, w, generator=g) * 3
    color = color * (torch.rand(1, 1, h, w, generator=g) < 0.3)      # sparse, like a dim 1-spp frame
    return {
        "color": color,
        "albedo": torch.rand(1, 3, h, w, generator=g) * 0.9 + 0.05,
        "normal": torch.nn.functional.normalize(n, dim=1),
        "depth": torch.rand(1, 1, h, w, generator=g) + 1.0,
        "motion": motion,
    }


def _model(window=5, **kw):
    torch.manual_seed(0)
    kw.setdefault("exposure_key", 0.0)    # the tests rebuild the coarsest scale's input in the scene's units
    model = MultiScaleDenoiser(NetworkConfig(energy_window=window, accumulate_input=True, **kw)).eval()
    if model.config.band_gain:            # b = sigmoid(4 logit + 3) about 0.5, varying: the band gain matters
        with torch.no_grad():
            for unet in model.unets:
                unet.head.bias[-1] = -0.75
    return model


# ------------------------------------------------------------------------------ the operator

def test_box_blur_is_a_local_mean_and_crops_like_the_whole_frame():
    x = torch.rand(1, 3, 40, 50, generator=torch.Generator().manual_seed(1))
    b = box_blur(x, 5)
    assert torch.allclose(b[..., 10, 20], x[..., 8:13, 18:23].mean(dim=(-2, -1)), atol=1e-6)
    crop = box_blur(x[..., 5:35, 6:46], 5)
    assert torch.allclose(crop[..., 2:-2, 2:-2], b[..., 7:33, 8:44], atol=1e-6)
    assert torch.equal(box_blur(x, 1), x)


def test_renormalisation_gives_the_target_local_mean_keeps_zeros_and_structure():
    g = torch.Generator().manual_seed(2)
    target = torch.rand(1, 3, 32, 32, generator=g) + 0.5
    x = 0.7 * target                                   # a uniformly too dark result
    assert torch.allclose(renormalise_energy(x, target, 5, 2.0), target, rtol=1e-5)
    # a structured result with the right local means is left alone ...
    assert torch.allclose(renormalise_energy(target, target, 5, 2.0), target, rtol=1e-5)
    # ... zeros stay zero, and the result's local mean is the target's wherever the bound is not hit
    sparse = target * (torch.rand(1, 1, 32, 32, generator=g) < 0.5)
    y = renormalise_energy(sparse, box_blur(target, 3), 3, 10.0)
    assert torch.equal(y[sparse == 0], torch.zeros_like(y[sparse == 0]))
    ratio = box_blur(box_blur(target, 3), 3) / box_blur(sparse, 3)
    inside = (ratio < 10.0) & (ratio > 0.1)
    assert inside.float().mean() > 0.9
    # y = sparse * ratio(p): at p, the local mean of sparse times the ratio at p is the target's
    assert torch.allclose((box_blur(sparse, 3) * ratio.clamp(0.1, 10.0))[inside],
                          box_blur(box_blur(target, 3), 3)[inside], rtol=1e-4)


def test_restored_light_is_not_concentrated_on_a_bright_residue():
    """A firefly's residue in a dark window under a brighter, smooth target: a ratio alone would
    lift it to ``ratio * x``; the cap keeps it at ``max(x, max of the target nearby)``."""
    x = torch.zeros(1, 1, 15, 15)
    x[..., 7, 7] = 5.0
    target = torch.full_like(x, 2.0)
    y = renormalise_energy(x, target, 5, ratio_max=100.0)
    assert float(y[..., 7, 7]) == pytest.approx(5.0)          # not 5 * 10
    assert float(y.max()) <= 5.0 and float(y[..., 0, 0]) == 0.0
    # where the result is dim everywhere, it is lifted up to the target's level, not beyond
    dim = torch.full_like(x, 0.5)
    assert torch.allclose(renormalise_energy(dim, target, 5, ratio_max=100.0), target)


def test_renormalisation_is_bounded():
    target = torch.full((1, 3, 16, 16), 10.0)
    x = torch.full((1, 3, 16, 16), 1.0)
    assert torch.allclose(renormalise_energy(x, target, 3, 2.0), torch.full_like(x, 2.0))
    assert torch.allclose(renormalise_energy(target, x, 3, 2.0), torch.full_like(x, 5.0))


# ------------------------------------------------------------------------------ in the network

def _records(model, frames):
    from fovden.train.unroll import FrameInputs, unroll

    with torch.no_grad():
        return unroll(model, [FrameInputs.from_full_frame(**f) for f in frames])


def test_each_scale_keeps_the_coarser_results_energy_and_the_coarsest_its_inputs():
    """The property the option exists for: without it an untrained network's layers lose light
    from scale to scale; with it every scale's local means are those of the coarser result
    (upsampled in the linear domain) and the coarsest scale's those of its (accumulated) input."""
    from fovden.train.unroll import FrameInputs, scale_features, warped_history, history_length

    frames = [_frame(seed=t, shift=1.0 if t else 0.0) for t in range(3)]
    model = _model(window=5)
    recs = _records(model, frames)
    outs = recs[-1].outs
    k = model.config.energy_window
    lin = [torch.expm1(o.result).clamp_min(0) for o in outs]
    for i in range(len(outs) - 1):                     # scales 1 .. N-1
        up = upsample2x(lin[i + 1], size=tuple(lin[i].shape[-2:]))
        # x * B(t) / B(x) has the target's k x k mean only where the ratio is locally constant;
        # over blocks of 3k x 3k pixels the means agree closely, and over the frame to 2 %
        a = torch.nn.functional.avg_pool2d(lin[i], 3 * k)
        b = torch.nn.functional.avg_pool2d(up, 3 * k)
        assert abs(float(lin[i].mean() / up.mean()) - 1) < 0.02, f"scale {i + 1}"
        close = ((a / b - 1).abs() < 0.05).float().mean()
        assert close > 0.9, f"scale {i + 1}: {float(close):.2f} of the blocks keep the coarser local mean"
    # the coarsest scale: its input's local mean (the last frame's accumulated input, demodulated)
    prev = recs[-2].state
    frame = FrameInputs.from_full_frame(**frames[-1])
    history, valid, warped_acc = warped_history(frame, prev)
    from fovden.model.features import accumulate_input

    length = history_length(frame, prev, valid)
    acc = accumulate_input(frame.color, warped_acc, length, model.config.accumulate_alpha_min)
    pyramid, _ = scale_features(model, frame, history, valid, length, color=acc)
    inp = torch.expm1(pyramid[-1][:, ch.ILLUM]).clamp_min(0)
    assert abs(float(lin[-1].mean() / inp.mean()) - 1) < 0.02
    # without the option the same weights lose light from scale to scale
    off = MultiScaleDenoiser(NetworkConfig(energy_window=0, accumulate_input=True)).eval()
    off.load_state_dict(model.state_dict())
    outs_off = _records(off, frames)[-1].outs
    means_off = [float(torch.expm1(o.result).clamp_min(0).mean()) for o in outs_off]
    means_on = [float(x.mean()) for x in lin]
    assert abs(means_on[0] / means_on[-1] - 1) < abs(means_off[0] / means_off[-1] - 1)


@pytest.mark.parametrize("band_gain", [False, True], ids=["", "band-gain"])
@pytest.mark.parametrize("gaze", [(75.3, 50.7), (0.0, 0.0)])
def test_foveated_crops_equal_the_full_run_with_the_exact_halo(gaze, band_gain):
    model = _model(window=5, band_gain=band_gain)
    assert model.halo >= MultiScaleDenoiser(NetworkConfig(accumulate_input=True)).halo
    f = _frame()            # one frame: after it the foveated history is the composite, not the full output
    a = FoveatedDenoiser(model=model, halo=model.halo)(f, gaze=gaze)
    b = FoveatedDenoiser(model=model, full=True)(f)
    for i in (1, 2, 3):
        layer = a.layers.get(i)
        if layer is None:
            continue
        x0, y0, x1, y1 = layer.box
        assert torch.allclose(layer.log_illum, b.layers[i].log_illum[..., y0:y1, x0:x1], atol=1e-5), f"layer {i}"


@pytest.mark.parametrize("band_gain", [False, True], ids=["", "band-gain"])
@pytest.mark.parametrize("full", [False, True], ids=["foveated", "full"])
def test_both_inference_paths_and_training_agree(full, band_gain):
    """The fused CPU path, the PyTorch path and the training unroll (NetworkConfig.band_gain too)."""
    model = _model(window=5, band_gain=band_gain)
    frames = [_frame(seed=t, shift=1.0 if t else 0.0) for t in range(3)]
    fused = FoveatedDenoiser(model=model, full=full, half_history=False)
    ref = FoveatedDenoiser(model=model, full=full, fused=False, half_history=False)
    train_path = FoveatedDenoiser(model=model, full=True, fused=False, channels_last=False, half_history=False)
    recs = _records(model, frames)
    for t, f in enumerate(frames):
        a, b = fused(f, gaze=(60.3, 40.7)), ref(f, gaze=(60.3, 40.7))
        assert torch.allclose(a.radiance, b.radiance, rtol=1e-4, atol=1e-5), f"frame {t}"
        if full:
            c = train_path(f)
            assert torch.allclose(c.radiance, recs[t].radiance, rtol=1e-4, atol=1e-5), f"frame {t}: training"


def test_checkpoints_keep_the_setting_and_older_ones_load_without_it(tmp_path):
    model = _model(window=7)
    save_checkpoint(tmp_path / "e.pt", model)
    back, _ = load_checkpoint(tmp_path / "e.pt")
    assert back.config.energy_window == 7 and back.config.energy_ratio_max == 2.0
    d = model.config.to_dict()
    del d["energy_window"], d["energy_ratio_max"]
    assert NetworkConfig.from_dict(d).energy_window == 0
    for bad in (dict(energy_window=4), dict(energy_window=-1), dict(energy_window=1), dict(energy_ratio_max=0.5),
                dict(energy_window_coarsest=5), dict(energy_window=5, energy_window_coarsest=4)):
        with pytest.raises(CheckpointError, match="energy"):
            NetworkConfig(**bad)


def test_layer_energy_script_prints_every_layer_and_says_what_is_wrong(tmp_path):
    """scripts/layer_energy.py: frame means of noisy input and each layer against the reference."""
    import subprocess
    import sys
    from pathlib import Path

    from fovden.synthetic import write_synthetic_sequence

    root = Path(__file__).resolve().parents[1]
    write_synthetic_sequence(tmp_path / "seq", 64, 48, frames=2, seed=0)
    save_checkpoint(tmp_path / "w.pt", _model(window=5))
    script = [sys.executable, str(root / "scripts" / "layer_energy.py"), "--weights", str(tmp_path / "w.pt")]
    run = subprocess.run(script + [str(tmp_path / "seq")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    head, frames = run.stdout.strip().splitlines()
    ratios = [float(v) for v in head.split("layers 1..4:")[1].split(" / ")]
    assert len(ratios) == 4 and all(0.0 < r < 10.0 for r in ratios)
    assert len(frames.split(":")[1].split()) == 2
    bad = subprocess.run(script + [str(tmp_path / "nothing")], capture_output=True, text=True)
    assert bad.returncode == 2 and "nothing" in bad.stderr and "Traceback" not in bad.stderr
