"""The input exposure (NetworkConfig.exposure_key): every sequence is denoised at one exposure level."""

import dataclasses

import pytest
import torch

from fovden.infer import FoveatedDenoiser
from fovden.model import MultiScaleDenoiser, NetworkConfig
from fovden.model.features import EXPOSURE_KEY, autoexposure
from fovden.model.network import load_checkpoint


def _frame(h=72, w=128, seed=0, shift=0.0, gain=1.0):
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(1, 3, h, w, generator=g)
    n[:, 2] = n[:, 2].abs() + 0.5
    depth = torch.rand(1, 1, h, w, generator=g) + 1.0
    depth[..., : h // 4, : w // 3] = 0.0                         # some sky
    color = torch.rand(1, 3, h, w, generator=g) ** 4 * 3 * gain    # sparse bright samples
    motion = torch.zeros(1, 2, h, w)
    motion[:, 0] = shift
    return {"color": color, "albedo": torch.rand(1, 3, h, w, generator=g) * 0.9 + 0.05,
            "normal": torch.nn.functional.normalize(n, dim=1), "depth": depth, "motion": motion}


def _scaled(frame, s):
    return dict(frame, color=frame["color"] * s)


def _without_exposure(model):
    """The same weights with ``exposure_key = 0`` (eval mode)."""
    plain = MultiScaleDenoiser(dataclasses.replace(model.config, exposure_key=0.0))
    plain.load_state_dict(model.state_dict())
    return plain.eval()


def test_autoexposure_maps_the_log_average_luminance_to_the_key():
    flat = torch.full((1, 3, 20, 36), 0.5)                        # bins of 16 px, partial ones at the edges
    assert float(autoexposure(flat)) == pytest.approx(EXPOSURE_KEY / 0.5, rel=1e-6)
    x = _frame()["color"]
    k = autoexposure(x)
    for s in (1 / 64, 1 / 8, 8.0, 1000.0):
        assert float(autoexposure(x * s)) == pytest.approx(float(k) / s, rel=1e-5)
    assert float(autoexposure(torch.zeros(1, 3, 32, 32))) == 1.0   # nothing lit: no scaling
    batch = torch.cat([x, 4 * x])
    ks = autoexposure(batch)
    assert ks.shape == (2, 1, 1, 1) and float(ks[0] / ks[1]) == pytest.approx(4.0, rel=1e-5)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return MultiScaleDenoiser(NetworkConfig(exposure_key=EXPOSURE_KEY, accumulate_input=True, input_std=True)).eval()


@pytest.mark.parametrize("fused", [False, True], ids=["torch", "fused"])
@pytest.mark.parametrize("full", [True, False], ids=["full", "foveated"])
def test_the_denoiser_is_scale_equivariant(model, fused, full):
    """D(s x) = s D(x): the same scene with every emitter s times brighter gives s times the output,
    frame after frame (the history and the accumulated input are kept in the exposure's units)."""
    frames = [_frame(seed=t, shift=1.0 if t else 0.0) for t in range(3)]
    for s in (1 / 16, 16.0):
        a = FoveatedDenoiser(model=model, full=full, fused=fused, half_history=False)
        b = FoveatedDenoiser(model=model, full=full, fused=fused, half_history=False)
        for t, f in enumerate(frames):
            ra, rb = a(f, gaze=(40.0, 30.0)).radiance, b(_scaled(f, s), gaze=(40.0, 30.0)).radiance
            assert torch.allclose(rb, s * ra, rtol=1e-4, atol=1e-6 * s), f"x{s} frame {t}"
        assert torch.allclose(b.history_state()[:, :3], s * a.history_state()[:, :3], rtol=1e-4, atol=1e-6 * s)


def test_without_the_key_the_network_is_not_scale_equivariant(model):
    plain = _without_exposure(model)
    f = _frame()
    a = FoveatedDenoiser(model=plain, full=True)(f).radiance
    b = FoveatedDenoiser(model=plain, full=True)(_scaled(f, 16.0)).radiance
    assert not torch.allclose(b, 16.0 * a, rtol=1e-2)


@pytest.mark.parametrize("fused", [False, True], ids=["torch", "fused"])
def test_the_key_is_the_plain_network_fed_k_times_the_colour(model, fused):
    """With the key, frame t's output is the plain network's on k * colour, divided by k, with k set
    on the first frame of a history (a brighter later frame does not change it) and again after
    reset()."""
    plain = _without_exposure(model)
    frames = [_frame(seed=0), _frame(seed=1, shift=1.0, gain=3.0)]
    k = float(autoexposure(frames[0]["color"]))
    den = FoveatedDenoiser(model=model, full=True, fused=fused, half_history=False)
    ref = FoveatedDenoiser(model=plain, full=True, fused=fused, half_history=False)
    for t, f in enumerate(frames):
        got, want = den(f).radiance, ref(_scaled(f, k)).radiance / k
        assert torch.allclose(got, want, rtol=1e-4, atol=1e-6), f"frame {t}"
    assert den.exposure == pytest.approx(k)
    den.reset()
    assert den.exposure == 1.0
    den(frames[1])
    assert den.exposure == pytest.approx(float(autoexposure(frames[1]["color"])))


def test_training_unroll_uses_the_same_exposure(model):
    from fovden.train.unroll import FrameInputs, unroll

    frames = [_frame(seed=t, shift=1.0 if t else 0.0) for t in range(3)]
    with torch.no_grad():
        records = unroll(model, [FrameInputs.from_full_frame(**f) for f in frames])
        scaled = unroll(model, [FrameInputs.from_full_frame(**_scaled(f, 8.0)) for f in frames])
    den = FoveatedDenoiser(model=model, full=True, fused=False, channels_last=False, half_history=False)
    for t, (f, rec, rec8) in enumerate(zip(frames, records, scaled)):
        assert torch.allclose(den(f).radiance, rec.radiance, rtol=1e-4, atol=1e-5), f"frame {t}"
        assert torch.allclose(rec8.radiance, 8.0 * rec.radiance, rtol=1e-4, atol=1e-5), f"frame {t}"
    assert torch.allclose(records[-1].state.exposure, autoexposure(frames[0]["color"]))


def test_checkpoints_without_the_field_load_without_the_exposure(checkpoint_without):
    torch.manual_seed(1)
    loaded, _ = load_checkpoint(checkpoint_without(MultiScaleDenoiser(NetworkConfig(widths=(4, 4))), "exposure_key"))
    assert loaded.config.exposure_key == 0.0
    assert MultiScaleDenoiser().config.exposure_key == EXPOSURE_KEY   # on for new networks
    with pytest.raises(Exception, match="exposure_key"):
        NetworkConfig(exposure_key=-1.0)


def test_a_fixed_input_scale_replaces_the_autoexposure(model):
    f = _frame()
    k = 7.5
    fixed = FoveatedDenoiser(model=model, full=True, input_scale=k)
    plain = _without_exposure(model)
    ref = FoveatedDenoiser(model=plain, full=True)(_scaled(f, k)).radiance / k
    assert torch.allclose(fixed(f).radiance, ref, rtol=1e-4, atol=1e-6) and fixed._exposure == k
    with pytest.raises(Exception, match="input scale"):
        FoveatedDenoiser(model=model, input_scale=0.0)


def test_eval_records_the_input_exposure(make_sequence, random_weights):
    from fovden.evaluate import EvalConfig, evaluate_sequence, make_denoisers
    from fovden.sequence import open_sequence

    seq = make_sequence(width=48, height=32, frames=2)
    full, fov = make_denoisers(random_weights)
    r = evaluate_sequence(seq, full=full, foveated=fov, oidn=None, config=EvalConfig(fvvdp=False, svgf=False),
                          progress=False, log=lambda *a: None)
    first = open_sequence(seq).read_frame(0).layers["color"]
    first = first[None] if first.dim() == 3 else first
    assert r["input_exposure"] == pytest.approx(float(autoexposure(first)), rel=1e-5)
