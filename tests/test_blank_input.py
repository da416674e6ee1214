"""NetworkConfig.blank_input: every hit whose own albedo is blank (an emitter, a black BSDF) is its own
accumulated input in the full and the foveated output, on both inference paths."""

import pytest
import torch

from fovden.errors import CheckpointError
from fovden.infer import FoveatedDenoiser
from fovden.model import MultiScaleDenoiser, NetworkConfig
from fovden.model.features import BLANK_ALBEDO
from fovden.model.network import load_checkpoint

from test_shrink import _frame


def _config(**kw) -> NetworkConfig:
    return NetworkConfig(accumulate_input=True, input_std=True, band_gain=True, shrink_detail=2.0,
                         shrink_coarse=4.0, shrink_box=32.0, widths=(8, 8), coarse_geometry=True,
                         coarse_support=0.25, composite_geometry=1, escaped_input=True, **kw)


def _lamp_frames(n=2, h=64, w=128):
    """A lit wall with a small emitter (a 4 x 3 blank-albedo patch of constant radiance 6) and a black
    BSDF strip (blank albedo, noisy radiance), the camera still: frames of (1, C, h, w)."""
    frames = []
    for t in range(n):
        f = _frame(h, w, seed=40 + t, shift=0.0)
        f["albedo"][..., 40:43, 60:64] = 0.0
        f["color"][..., 40:43, 60:64] = 6.0
        f["albedo"][..., 50:52, 20:100] = 0.5 * BLANK_ALBEDO
        frames.append(f)
    return frames


def test_blank_pixels_are_their_accumulated_input_on_both_paths():
    torch.manual_seed(3)
    model = MultiScaleDenoiser(_config(blank_input=True)).eval()
    off = MultiScaleDenoiser(_config()).eval()
    off.load_state_dict(model.state_dict())
    frames = _lamp_frames()
    blank = ((frames[0]["albedo"] < BLANK_ALBEDO).all(dim=1, keepdim=True) & (frames[0]["depth"] > 0)).expand(1, 3, -1, -1)
    assert int(blank[0, 0].sum()) == 12 + 160
    for kw, gaze in ((dict(full=True), None), ({}, (62.0, 41.0)), ({}, (120.0, 5.0))):   # full, lamp foveal, peripheral
        dens = [FoveatedDenoiser(model=m, fused=fu, half_history=False, channels_last=False, **kw)
                for m, fu in ((model, False), (model, True), (off, False))]
        with torch.no_grad():
            for t, f in enumerate(frames):
                a, b, c = (d(f, gaze=gaze).radiance for d in dens)
                acc = dens[0].accumulated_input                  # as kept, float16-rounded, radiance units
                assert torch.allclose(a[blank], acc[blank], rtol=1e-5, atol=1e-6), (kw, gaze, t)
                # through the history the two paths' rounding grows to 2e-4 relative here (as with the switch off)
                assert torch.allclose(b, a, rtol=1e-3, atol=1e-3), f"{kw} {gaze} frame {t}: the fused path differs"
                assert torch.allclose(a[..., 40:43, 60:64], torch.full_like(a[..., 40:43, 60:64], 6.0)), "the lamp"
                assert not torch.allclose(a[blank], c[blank], rtol=1e-3, atol=1e-3), "the switch changes nothing"
                if kw and t == 0:   # later frames read the blank pixels' new values through the history
                    assert torch.equal(a[~blank], c[~blank]), "a pixel of another class changed"


def test_config_needs_the_accumulated_input_and_the_blank_rule(checkpoint_without):
    assert NetworkConfig().blank_input is False
    path = checkpoint_without(MultiScaleDenoiser(_config(blank_input=True)), "blank_input")
    assert load_checkpoint(path)[0].config.blank_input is False
    with pytest.raises(CheckpointError, match="needs accumulate_input"):
        NetworkConfig(blank_input=True)
    with pytest.raises(CheckpointError, match="unmodulated_blank_albedo"):
        NetworkConfig(accumulate_input=True, blank_input=True, unmodulated_blank_albedo=False)
