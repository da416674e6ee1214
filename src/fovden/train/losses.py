"""Training losses: a relative L2 that stays unbiased with noisy references, spatial and temporal.

Our references have only 64-256 spp, so the loss must not learn their noise. An L2 loss whose
per-pixel weight does not depend on the target has the same minimiser for a noisy target
as for its expectation, ``E[(x - r)^2] = (x - E[r])^2 + Var[r]`` (Lehtinen et al. 2018,
"Noise2Noise", Sec. 2). For HDR radiance Noise2Noise (Sec. 3.4, Monte-Carlo rendering)
normalises by the *network output* with the gradient stopped; per channel::

    L_rel(x, r) = mean( (x - r)^2 / (sg(x)^2 + eps) ),   eps = 0.01       (1)

(the same form as the relMSE metric, ``fovden.metrics.relmse``, but with the denominator
taken from the detached output instead of the unknown clean reference). L1 or SMAPE on a
compressed range would converge to a median / a biased value of the noisy target instead.

Temporal term (Vogels et al. 2018, Sec. 6.2; Hasselgren et al. 2020, Sec. 5), for frame t
with ``warp`` = backward warp by frame t's motion and ``v_t`` the reprojection validity::

    d_x = x_t - warp(x_{t-1}),   d_r = r_t - warp(r_{t-1})
    L_temp = sum( v_t * (d_x - d_r)^2 / (sg(x_t)^2 + eps) ) / (3 sum(v_t))          (2)

again unbiased with independent reference noise in r_t and r_{t-1}; the denominator is the
output's brightness, not the (near-zero) difference. Both terms are applied to the final
output (layer 1) and, with weight ``coarse_weight``, to every coarser layer's re-modulated
radiance against the 2x2-averaged reference (motion averaged and divided by 2^(i-1), validity
averaged to a fraction used as the weight)::

    L = sum_t [ w_s (L_rel(x_t, r_t) + L_low(x_t, r_t)) ] / T + sum_{t >= t0} [ w_t L_temp(t) ] / (T - t0)   (layer 1)
        + coarse_weight * (the same for every layer i = 2..N)

Fireflies (``reference_floor = k > 0``, issue 12): with references of few samples (16 spp for
the real-scene sets), a dark pixel's target sometimes holds a firefly r >> x, and Eq. 1's
``(x - r)^2 / (x^2 + eps)`` is then up to ``r^2 / eps`` (single clips reached 250x the usual
loss): the gradient pulls dark, sparsely lit regions bright, and a bright output is penalised
only by a bounded ``(x - r)^2 / x^2``. With the floor the brightness in the denominator is
``max(sg(x), sg(box_k(r)))``, the k x k box mean of the reference around the pixel: a firefly
then weighs as much as its neighbourhood's light, not 1 / eps. It depends on the target, so it
is biased: a pixel whose own sample is bright raises its own denominator and is weighed less,
which pulls the output dark (kernel-real-v3, trained so, is 5-35 % too dark on val-real).

Leave-one-out floor (``floor_exclude_centre``, issue 12): the box mean without the pixel itself,
``(k^2 box_k(r) - r) / (k^2 - 1)``. Reference samples are independent from pixel to pixel, so
this weight is independent of the pixel's own target ``r`` and Eq. 1's minimiser is again
``E[r]`` (the Noise2Noise argument above: the weight may depend on anything but the target's
noise); the firefly's neighbours still bound its weight.

Reference-only denominator (``floor_only``, issue 12): the brightness in the denominator is the
floor alone, ``sg(box_k(r))`` (leave-one-out with ``floor_exclude_centre``), not
``max(sg(x), ...)``. With the output in the denominator an over-estimate costs
``(x - r)^2 / x^2 <= 1`` however bright ``x`` is, an under-estimate up to ``r^2 / eps``: where a
network has too little capacity or training to fix every error it leaves the bright ones, which is
what the kernel networks' full output shows on 1-spp interiors (bright speckles and blotches over
a smooth base, kernel-real-v4, BENCHMARKS.md "Issue 12"). A weight taken from the reference's
neighbourhood alone penalises a speckle and a hole of the same size alike, relative to the local
light level. With the leave-one-out mean it is independent of the pixel's own target, so the
minimiser is still ``E[r]`` (the Noise2Noise argument above).

Low-pass term (``lowpass_weight > 0``, issue 12): Eq. 1 on each layer's output and target
both reduced by ``lowpass_levels`` more 2x2-mean steps, factors ``f = 2^k``::

    L_low = sum_k lowpass_weight * L_rel(down_f(x), down_f(r))                          (3)

with the denominator of Eq. 1 (or its floor) taken from the reduced images. A per-pixel L2 spends
little on an error that is small at each pixel but shared by many, a blotch, or a whole region a
few percent too dark, yet those are what a viewer and FovVideoVDP see first and the per-pixel
noise is not (Mantiuk et al. 2021: contrast sensitivity peaks at low spatial frequencies, far
below the 1-spp grain's). At ``f = 8`` the box holds 64 pixels, so the reference's noise is
averaged down and the term measures the local mean the output keeps, which is its energy. The
weight depends on the output (or the reduced reference's leave-one-out neighbourhood), not on the
reduced target itself, so the Noise2Noise argument above still holds. It is added to the spatial
part of the logged loss.

The spatial term covers every frame, the first one too (inference starts without history);
the temporal term starts at frame ``t0 = temporal_start`` (default 2): frame 0 has no history
and the pair (0, 1) compares against a history-less frame, a transient that every sequence
has once and that should not dominate the flicker penalty.

Warm-up (optional): a network that starts from black (``residual_input=False``) outputs
x ~ 0, where Eq. 1 is ``r^2 / eps``, up to 1e6 on bright pixels, so the first steps are
dominated by a few pixels. For the first
``symmetric_steps`` optimizer steps the denominator is ``sg((x + r) / 2)^2 + eps`` instead
(bounded by 4 at x = 0, SMAPE-like; slightly biased by the reference's noise), which brings
the output into range; Eq. 1 - 2 as written hold afterwards and for every validation loss.
"""

from __future__ import annotations

from dataclasses import dataclass, asdict
from typing import Mapping, Sequence

import torch
import torch.nn.functional as F

from ..pyramid import downsample_to_layer
from ..warp import backward_warp
from .unroll import StepRecord, layer_radiances


@dataclass
class LossConfig:
    """Weights of the loss terms (module docstring, Eq. 1-2)."""

    spatial_weight: float = 1.0    # Eq. 1 on every frame
    temporal_weight: float = 1.0   # Eq. 2; flicker matters as much as per-frame error
    coarse_weight: float = 0.25    # every coarser layer, each term (issue #4: "weighted lower")
    eps: float = 0.01              # Noise2Noise's HDR epsilon (Lehtinen et al. 2018, Sec. 3.4)
    temporal_start: int = 2        # first frame index of the temporal term (see module docstring)
    symmetric_steps: int = 0       # warm-up steps with the bounded denominator (module docstring);
                                   # 0: NetworkConfig.residual_input already starts near the input
    reference_floor: int = 0       # k > 0: the denominator's brightness is max(sg(x), box_k(r)),
                                   # the k x k mean of the reference (module docstring, "Fireflies")
    floor_exclude_centre: bool = False  # the floor's box mean leaves the pixel itself out (unbiased;
                                        # module docstring, "Leave-one-out floor")
    floor_only: bool = False       # the denominator's brightness is the floor alone, not max(sg(x), floor)
                                   # (module docstring, "Reference-only denominator"); needs reference_floor
    lowpass_weight: float = 0.0    # Eq. 3 weight of each low-pass level (module docstring, "Low-pass term")
    lowpass_levels: tuple[int, ...] = (2, 3, 4)  # k of the reduction factors 2^k of Eq. 3

    def __post_init__(self):
        if self.floor_only and self.reference_floor < 1:
            raise ValueError("LossConfig.floor_only needs reference_floor >= 1 (the box the denominator comes from)")
        self.lowpass_levels = tuple(int(k) for k in self.lowpass_levels)
        if self.lowpass_weight < 0 or any(k < 1 for k in self.lowpass_levels):
            raise ValueError("LossConfig: lowpass_weight must be >= 0 and every lowpass level >= 1 "
                             f"(got {self.lowpass_weight}, {self.lowpass_levels})")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class LossTerms:
    """Scalar loss tensors of one clip batch: ``total`` (with graph), and its two parts."""

    total: torch.Tensor
    spatial: torch.Tensor
    temporal: torch.Tensor


def relative_l2(x: torch.Tensor, r: torch.Tensor, scale: torch.Tensor | None = None,
                weight: torch.Tensor | None = None, eps: float = 0.01) -> torch.Tensor:
    """Eq. 1 (Lehtinen et al. 2018, Sec. 3.4): ``(x - r)^2 / (sg(scale)^2 + eps)``, mean.

    Args:
        x: (N, C, H, W) prediction, linear HDR; r: (N, C, H, W) (noisy) target.
        scale: brightness for the denominator (default ``x``); always detached.
        weight: optional (N, 1, H, W) per-pixel weight; the mean is then weighted.

    Returns:
        Scalar float32 tensor (0 when ``weight`` is all zero).
    """
    x, r = x.float(), r.float()
    scale = (x if scale is None else scale.float()).detach()
    err = (x - r) ** 2 / (scale**2 + eps)                   # Lehtinen et al. 2018, Sec. 3.4
    if weight is None:
        return err.mean()
    weight = weight.float()
    return (err * weight).sum() / (weight.sum() * x.shape[1]).clamp_min(1.0)


def box_mean(x: torch.Tensor, k: int) -> torch.Tensor:
    """k x k box mean of (N, C, H, W) ``x`` at every pixel (stride 1, replicate-padded borders;
    an even k reaches one pixel further right / down)."""
    if k <= 1:
        return x
    lo = (k - 1) // 2
    xp = F.pad(x, (lo, k - 1 - lo, lo, k - 1 - lo), mode="replicate")
    return F.avg_pool2d(xp, k, stride=1)


def leave_one_out_mean(x: torch.Tensor, k: int) -> torch.Tensor:
    """The k x k box mean of (N, C, H, W) ``x`` without the pixel itself: ``(k^2 box - x) / (k^2 - 1)``
    (clamped at 0 against float rounding; k >= 2)."""
    n = k * k
    return ((box_mean(x, k) * n - x) / (n - 1)).clamp_min(0.0)


def reference_floor(r: torch.Tensor, config: "LossConfig") -> torch.Tensor:
    """The denominator's floor brightness of module docstring "Fireflies": box or leave-one-out mean."""
    k = config.reference_floor
    return leave_one_out_mean(r, k) if config.floor_exclude_centre and k >= 2 else box_mean(r, k)


def denominator_scale(x: torch.Tensor, r: torch.Tensor, config: "LossConfig", symmetric: bool = False
                      ) -> torch.Tensor | None:
    """The brightness in Eq. 1 - 2's denominator for output ``x`` against target ``r`` (both
    (N, C, h, w)): None (= ``sg(x)``, Eq. 1), the warm-up's ``(x + r) / 2``, ``max(that, floor)``
    with ``reference_floor``, or the floor alone with ``floor_only`` (module docstring)."""
    scale = 0.5 * (x + r) if symmetric else None
    if config.reference_floor > 0:
        floor = reference_floor(r, config)
        scale = floor if config.floor_only else torch.maximum(x if scale is None else scale, floor)
    return scale


def lowpass_l2(x: torch.Tensor, r: torch.Tensor, config: "LossConfig", symmetric: bool = False
               ) -> torch.Tensor:
    """Eq. 3: Eq. 1 on ``x`` and ``r`` (N, C, h, w) reduced by 2^k for each k of
    ``config.lowpass_levels``, each weighted by ``config.lowpass_weight``; levels that would leave
    less than 2 x 2 pixels are skipped. Scalar float32 tensor (0 when the weight is 0)."""
    total = x.new_zeros((), dtype=torch.float32)
    if config.lowpass_weight <= 0:
        return total
    xd, rd, done = x, r, 0
    for k in sorted(config.lowpass_levels):
        if min(x.shape[-2:]) < 2 ** (k + 1):
            continue
        xd, rd = downsample_to_layer(xd, k - done + 1), downsample_to_layer(rd, k - done + 1)   # one 2x2 pass a level
        done = k
        scale = denominator_scale(xd, rd, config, symmetric)
        total = total + config.lowpass_weight * relative_l2(xd, rd, scale=scale, eps=config.eps)
    return total


def layer_motion(motion: torch.Tensor, layer: int) -> torch.Tensor:
    """Backward motion (N, 2, H, W) in layer-1 pixels -> layer ``layer``'s pixels (2x2 means / 2^(i-1))."""
    return downsample_to_layer(motion, layer) / 2 ** (layer - 1)


def temporal_l2(x_t: torch.Tensor, x_prev: torch.Tensor, r_t: torch.Tensor, r_prev: torch.Tensor,
                motion: torch.Tensor, valid: torch.Tensor, eps: float = 0.01,
                scale: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 2: relative L2 of warped frame-to-frame differences, weighted by validity.

    Args:
        x_t, x_prev: (N, 3, h, w) output radiance of frames t and t-1 (linear HDR).
        r_t, r_prev: the references of the same frames.
        motion: (N, 2, h, w) frame t's backward motion in pixels of this resolution.
        valid: (N, 1, h, w) frame t's reprojection validity in [0, 1].
        scale: brightness for the denominator (default ``x_t``).
    """
    d_x = x_t - backward_warp(x_prev, motion)
    d_r = r_t - backward_warp(r_prev, motion)
    return relative_l2(d_x, d_r, scale=x_t if scale is None else scale, weight=valid, eps=eps)


def clip_loss(records: Sequence[StepRecord], clip: Mapping[str, torch.Tensor], config: LossConfig,
              step: int | None = None) -> LossTerms:
    """The loss of one unrolled clip batch (module docstring), every layer.

    Args:
        records: :func:`fovden.train.unroll.unroll` output for the T frames of ``clip``.
        clip: the batch, ``reference`` (N, T, 3, H, W) and ``motion`` (N, T, 2, H, W).
        step: the optimizer step (0-based) during training, for the warm-up denominator;
            None (validation) always uses Eq. 1 - 2.
    """
    symmetric = step is not None and step < config.symmetric_steps
    t_count = len(records)
    n_layers = len(records[0].outs)
    spatial = records[0].radiance.new_zeros(())
    temporal = records[0].radiance.new_zeros(())
    prev = None
    for t, rec in enumerate(records):
        xs = layer_radiances(rec.outs, rec.state.d)
        xs[0] = rec.radiance
        cur = []
        for layer in range(1, n_layers + 1):
            w = 1.0 if layer == 1 else config.coarse_weight
            r = downsample_to_layer(clip["reference"][:, t], layer)
            cur.append((xs[layer - 1], r))
            scale = denominator_scale(xs[layer - 1], r, config, symmetric)
            spatial = spatial + w * relative_l2(xs[layer - 1], r, scale=scale, eps=config.eps) / t_count
            spatial = spatial + w * lowpass_l2(xs[layer - 1], r, config, symmetric) / t_count
            if prev is not None and t >= max(config.temporal_start, 1):
                motion = layer_motion(clip["motion"][:, t], layer)
                valid = downsample_to_layer(rec.state.valid, layer)
                term = temporal_l2(xs[layer - 1], prev[layer - 1][0], r, prev[layer - 1][1],
                                   motion, valid, config.eps, scale=scale)
                temporal = temporal + w * term / (t_count - max(config.temporal_start, 1))
        prev = cur
    total = config.spatial_weight * spatial + config.temporal_weight * temporal
    return LossTerms(total, spatial.detach(), temporal.detach())
