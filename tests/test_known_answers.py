"""Known answers for the scale compositor and the temporal blend (Vogels et al. 2018, Sec. 5;
Hasselgren et al. 2020), on small tensors whose results are computed by hand: a sign or weight
error in either formula fails here (the crop and fused-vs-reference tests compare the code with
itself)."""

from __future__ import annotations

import math

import pytest
import torch

from fovden import kernels
from fovden.model import MultiScaleDenoiser
from fovden.model import channels as ch
from fovden.model.network import NetworkConfig

H, W = 4, 6


def _checker(lo: float, hi: float) -> torch.Tensor:
    """(1, 3, H, W) with ``lo`` where x + y is even, ``hi`` elsewhere: its 2x2 means are all
    (lo + hi) / 2, so ``low_pass`` (down then bilinear up) is that constant exactly."""
    y, x = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    img = torch.where((x + y) % 2 == 0, torch.tensor(lo), torch.tensor(hi))
    return img.expand(1, 3, H, W).clone()


def _features(illum: torch.Tensor, history: torch.Tensor, valid: float) -> torch.Tensor:
    """(1, 11, H, W) features with the given illumination / history channels (log domain)."""
    f = torch.zeros(1, len(ch.FEATURE_CHANNELS), H, W)
    f[:, ch.ILLUM] = illum
    f[:, ch.HISTORY] = history
    f[:, ch.VALID] = valid
    f[:, ch.LENGTH] = 1.0
    f[:, ch.DEPTH] = 1.0
    return f


def _logit(p: float) -> float:
    return math.log(p / (1 - p))


def test_direct_compositor_and_temporal_blend():
    """Direct prediction, log domain: f = illum + out; c = f - a low_pass(f) + a coarse;
    result = c + alpha v (history - c).

    f = checker(0.5, 2.5) + 0.5 = checker(1, 3), low_pass(f) = 2, a = 0.75, coarse = 3.5:
    c = f - 1.5 + 2.625 = checker(2.125, 4.125); alpha = 0.5, history = 1, v = 1:
    result = c + 0.5 (1 - c) = checker(1.5625, 2.5625).
    """
    model = MultiScaleDenoiser(NetworkConfig(prediction="direct"))
    raw = torch.zeros(1, len(ch.OUTPUT_CHANNELS), H, W)
    raw[:, ch.OUT_RGB] = 0.5
    raw[:, ch.OUT_A] = _logit(0.75)
    raw[:, ch.OUT_ALPHA] = 0.0
    feats = _features(_checker(0.5, 2.5), torch.ones(1, 3, H, W), valid=1.0)
    coarse = torch.full((1, 3, H, W), 3.5)
    out = model._combine_direct(raw, feats, coarse)
    torch.testing.assert_close(out.composited, _checker(2.125, 4.125))
    torch.testing.assert_close(out.result, _checker(1.5625, 2.5625))
    # where the reprojection is invalid the history is rejected: result = c
    out = model._combine_direct(raw, _features(_checker(0.5, 2.5), torch.ones(1, 3, H, W), valid=0.0), coarse)
    torch.testing.assert_close(out.result, _checker(2.125, 4.125))
    # the coarsest scale has no compositor: c = f
    out = model._combine_direct(raw, feats, None)
    torch.testing.assert_close(out.composited, _checker(1.0, 3.0))


def _kernel_model() -> MultiScaleDenoiser:
    """A kernel network with 1x1 kernels: each kernel is the identity (softmax of one logit)."""
    return MultiScaleDenoiser(NetworkConfig(kernel_size=1, history_kernel_size=1))


def _kernel_raw(a: float, alpha: float) -> torch.Tensor:
    raw = torch.zeros(1, 4, H, W)       # kernel logit, history kernel logit, a, alpha
    raw[:, 2] = _logit(a)
    raw[:, 3] = _logit(alpha)
    return raw


KERNEL_CASES = [
    # (illum lin checker lo/hi, coarse lin, history lin, valid, a, alpha, expected composited lin, result lin)
    # F = checker(1, 3), low_pass(F) = 2, a = 0.75, coarse = 5: C = F - 1.5 + 3.75 = checker(3.25, 5.25);
    # alpha = 0.25, H = 1: L = C + 0.25 (1 - C) = checker(2.6875, 4.1875)
    ((1.0, 3.0), 5.0, 1.0, 1.0, 0.75, 0.25, (3.25, 5.25), (2.6875, 4.1875)),
    # invalid history: L = C
    ((1.0, 3.0), 5.0, 1.0, 0.0, 0.75, 0.25, (3.25, 5.25), (3.25, 5.25)),
    # a negative compositor result is clamped at 0: F = checker(0, 8), low_pass = 4, a = 0.5,
    # coarse = 0: C = max(F - 2, 0) = checker(0, 6); alpha = 0.5, H = 2: checker(1, 4)
    ((0.0, 8.0), 0.0, 2.0, 1.0, 0.5, 0.5, (0.0, 6.0), (1.0, 4.0)),
]


@pytest.mark.parametrize("case", KERNEL_CASES)
def test_kernel_compositor_and_temporal_blend_linear_domain(case):
    """Kernel prediction blends in the linear domain: C = max(F - a low_pass(F) + a coarse, 0),
    L = C + alpha v (H - C), result = log1p(L); features and coarse come in log1p form."""
    (lo, hi), coarse, hist, valid, a, alpha, (c_lo, c_hi), (r_lo, r_hi) = case
    model = _kernel_model()
    feats = _features(torch.log1p(_checker(lo, hi)), torch.full((1, 3, H, W), math.log1p(hist)), valid)
    coarse_up = torch.full((1, 3, H, W), math.log1p(coarse))
    out = model._combine_kernel(_kernel_raw(a, alpha), feats, coarse_up)
    torch.testing.assert_close(torch.expm1(out.composited), _checker(c_lo, c_hi), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(torch.expm1(out.result), _checker(r_lo, r_hi), rtol=1e-5, atol=1e-5)
    module = kernels.load()
    if module is not None:     # the fused combine gives the same known answer
        fused = module.kernel_combine(_kernel_raw(a, alpha), feats, coarse_up, 1, 1)
        torch.testing.assert_close(torch.expm1(fused), _checker(r_lo, r_hi), rtol=1e-5, atol=1e-5)


def test_kernel_weights_are_a_softmax_over_the_window():
    """A 3x3 kernel whose logit for the right neighbour is log(6), all others 0: the weights are
    6/14 for that tap and 1/14 for each of the 8 others. On a ramp in x (value v at column v) an
    interior pixel then gets (3 (v - 1) + 3 v + 2 (v + 1) + 6 (v + 1)) / 14 = v + 5/14."""
    from fovden.model.filtering import apply_kernel

    x = torch.arange(7, dtype=torch.float32).expand(1, 1, 5, 7).clone()
    logits = torch.zeros(1, 9, 5, 7)
    logits[:, 5] = math.log(6.0)      # tap (dy=0, dx=+1): row-major index 1 * 3 + 2
    out = apply_kernel(x, logits, 3)
    assert out[0, 0, 2, 3].item() == pytest.approx(3.0 + 5.0 / 14.0, abs=1e-6)
