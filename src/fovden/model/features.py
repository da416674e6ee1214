"""From a frame's buffers to the per-scale network inputs, and back to radiance.

All tensors are float32 NCHW. Radiance is linear HDR; "log" quantities are
``log1p`` of demodulated (albedo-divided) illumination, which keeps HDR values in a range
that trains stably (as in Bako et al. 2017 / Vogels et al. 2018's diffuse log transform).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..pyramid import build_pyramid
from . import channels as ch

#: Added to the albedo before dividing (demodulation) so dark albedo does not blow up
#: illumination; the same factor re-modulates the output, so the round trip is exact.
DEMOD_EPS = 0.01


#: A surface whose albedo is below this in every channel carries no reflectance information: the
#: format writes 0 where there is none (escaped rays, and in practice emitters and windows with
#: a black BSDF, whose radiance is emitted or transmitted, not albedo times irradiance).
BLANK_ALBEDO = 1e-3


def unmodulated_albedo(albedo: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """``albedo`` with 1 where a surface was hit but its albedo is blank (< BLANK_ALBEDO everywhere).

    Those pixels are then not demodulated, as escaped rays are not (``d = 1 + eps``). Dividing
    them by ``0 + eps`` made their illumination 100x their radiance: bright emitters and windows
    with a black BSDF then bled that much light into their neighbours through any spatial filter
    (measured on the selection set's dining room, issue 12: every pixel over the peak bound had
    albedo < 0.05). A genuinely black diffuse surface (albedo 0 is unphysical; real black paint is
    ~0.04) would instead be filtered as radiance. ``NetworkConfig.unmodulated_blank_albedo``.

    Args / returns: (N, 3, H, W) albedo, (N, 1, H, W) depth -> (N, 3, H, W) (a new tensor).
    """
    blank = (albedo.amax(dim=1, keepdim=True) < BLANK_ALBEDO) & (depth > 0)
    return albedo.masked_fill(blank, 1.0)


def surface_domain(albedo: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """The (N, 2, H, W) surface domain of every pixel: ``[escaped, blank]`` as 0 / 1 floats.

    ``escaped``: the ray left the scene (depth 0: sky, environment); ``blank``: a hit whose albedo
    is blank (< :data:`BLANK_ALBEDO` in every channel: emitters, black BSDFs); neither: an ordinary
    surface. The three hold different quantities in the buffer a kernel filters (radiance of the
    environment, radiance not demodulated, illumination = radiance / albedo), and their borders
    are real discontinuities, so the kernels of a network with ``NetworkConfig.domain_mask`` never
    mix them (:func:`fovden.model.filtering.apply_domain_kernel`). Read from the frame's **own**
    albedo, before :func:`unmodulated_albedo` sets blank albedo to 1.

    Args: (N, 3, H, W) albedo, (N, 1, H, W) depth.
    """
    escaped = depth <= 0
    blank = (albedo.amax(dim=1, keepdim=True) < BLANK_ALBEDO) & ~escaped
    return torch.cat((escaped, blank), dim=1).to(albedo.dtype)


def domain_pyramid(domain: torch.Tensor, n_scales: int) -> list[torch.Tensor]:
    """``[scale1, ..., scaleN]`` of a :func:`surface_domain`: 2x2 means, so scale i holds each
    class's fraction of the 2^(i-1) x 2^(i-1) pixels under it (as the features are averaged)."""
    return build_pyramid(domain, n_scales)


#: Intel Open Image Denoise's autoexposure (core/autoexposure.h): the key the log-average luminance
#: is mapped to, the bins' size (pixels) and the luminance below which a bin does not count.
EXPOSURE_KEY = 0.18
EXPOSURE_BIN = 16
EXPOSURE_EPS = 1e-8


def autoexposure(color: torch.Tensor, key: float = EXPOSURE_KEY) -> torch.Tensor:
    """The input exposure ``k`` of each frame: ``key / 2^mean(log2 L)`` over the 16 x 16-pixel
    bins whose mean luminance ``L`` (Rec. 709) exceeds 1e-8, 1 where none does (Intel Open Image
    Denoise's autoexposure, its ``inputScale`` when none is given). A frame scaled by ``k`` has the
    log-average luminance ``key`` whatever its own exposure; ``NetworkConfig.exposure_key``.

    Args: (N, 3, H, W) linear radiance (the noisy colour). Returns: (N, 1, 1, 1) float32.
    """
    lum = luminance(color.float())                                        # (N, 1, H, W)
    # ceil_mode: the partial bins at the right / bottom edge are the mean of the pixels they hold
    bins = F.avg_pool2d(lum, EXPOSURE_BIN, ceil_mode=True).flatten(1).double()
    lit = bins > EXPOSURE_EPS
    count = lit.sum(dim=1)
    mean_log2 = torch.where(lit, torch.log2(bins.clamp_min(EXPOSURE_EPS)), 0.0).sum(dim=1) / count.clamp_min(1)
    k = torch.where(count > 0, key / torch.exp2(mean_log2), torch.ones_like(mean_log2))
    return k.float().view(-1, 1, 1, 1)


def demodulation_factor(albedo: torch.Tensor, depth: torch.Tensor, eps: float = DEMOD_EPS) -> torch.Tensor:
    """Per-pixel demodulation factor d = albedo + eps, with albedo := 1 where the ray escaped.

    Args:
        albedo: (N, 3, H, W) first-hit albedo in [0, 1] (0 where the ray escaped).
        depth: (N, 1, H, W) view depth (0 where the ray escaped).

    Returns:
        (N, 3, H, W) factor; radiance = illumination * d.
    """
    # albedo + eps, then 1 + eps where the ray escaped (one fused-ish pass; the mask broadcasts over RGB)
    return albedo.add(eps).masked_fill_(depth <= 0, 1.0 + eps)


def frame_depth_scale(depth: torch.Tensor) -> torch.Tensor:
    """Depth normaliser taken from the **whole** frame: mean depth of pixels that hit.

    Args:
        depth: (N, 1, H, W) view depth of the full frame (never a crop).

    Returns:
        (N, 1, 1, 1) scale (1 where nothing was hit).
    """
    hit = (depth > 0).to(depth.dtype)
    total = (depth * hit).sum(dim=(1, 2, 3), keepdim=True)
    count = hit.sum(dim=(1, 2, 3), keepdim=True)
    return torch.where(count > 0, total / count.clamp_min(1), torch.ones_like(total))


def encode_history_length(n: torch.Tensor) -> torch.Tensor:
    """The ``history.length`` feature of a history length ``n >= 1``: ``1 / n`` (in (0, 1]).

    Why ``1 / n`` (:mod:`fovden.model.channels`): it is the weight a running mean gives the new
    frame, the quantity SVGF blends with; it is bounded, and separates n = 1, 2, 3 strongly
    while any long history maps near 0.
    """
    return torch.reciprocal(n)


#: Rec. 709 luminance weights (the luminance SVGF's moments are of, Schied et al. 2017, Sec. 4.2).
LUMINANCE = (0.2126, 0.7152, 0.0722)
#: Added to the mean luminance before dividing in :func:`relative_std` (radiance units).
RELSTD_EPS = 1e-3
#: Bound of :func:`relative_std`: with blend weights >= alpha_min it cannot exceed
#: sqrt(1 / alpha_min - 1) (2 at 0.2) except by warp interpolation and float16 rounding.
RELSTD_MAX = 4.0


def luminance(rgb: torch.Tensor) -> torch.Tensor:
    """(N, 3, H, W) -> (N, 1, H, W) Rec. 709 luminance (:data:`LUMINANCE`)."""
    r, g, b = LUMINANCE
    return rgb[:, 0:1] * r + rgb[:, 1:2] * g + rgb[:, 2:3] * b


def accumulate_input(color: torch.Tensor, warped: torch.Tensor | None, length: torch.Tensor,
                     alpha_min: float, moments: bool = False) -> torch.Tensor:
    """SVGF's temporal accumulation of the noisy input (Schied et al. 2017, Sec. 4.1).

    ``acc_t = warped + max(alpha_min, 1 / n) * (color - warped)``, ``n`` the history length
    (:func:`fovden.warp.reproject_history_length`: 1 where the history was rejected, so
    ``acc_t = color`` exactly there; ``torch.lerp`` with weight 1 returns its end). A running
    mean over the first ``1 / alpha_min`` frames since disocclusion, then an exponential moving
    average: an unbiased estimate of the pixel's radiance on a static surface with about
    ``(2 - alpha_min) / alpha_min`` (9 at 0.2) times the samples of one frame, which is what
    the network's kernels then filter (``NetworkConfig.accumulate_input``; Isik et al. 2021 feed
    their network the same kind of accumulated input). Radiance, not demodulated: the history
    (``history.R/G/B``) is kept the same way, and both are demodulated by the current albedo.

    With ``moments`` (``NetworkConfig.input_std``) a 4th channel accumulates the second moment of
    the luminance ``l`` of the samples with the same weights, SVGF's moments: it is kept as the
    root mean square ``sqrt(lerp(warped_rms^2, l^2, alpha))``, which stays below the brightest
    sample (so a float16 history does not saturate where ``l^2`` would, ``l`` > 256).

    Args:
        color: (N, 3, H, W) this frame's noisy radiance.
        warped: (N, 3, H, W) the previous frame's accumulated input warped to this frame
            (:func:`fovden.warp.reproject`), (N, 4, H, W) with ``moments``, or None on a first frame.
        length: (N, 1, H, W) this frame's history length ``n >= 1``.
        alpha_min: the smallest blend weight (SVGF: 0.2).

    Returns:
        (N, 3, H, W) the accumulated input, (N, 4, H, W) ``[RGB, rms]`` with ``moments`` (a new tensor).
    """
    if warped is None:
        return torch.cat((color, luminance(color).abs()), dim=1) if moments else color.clone()
    alpha = torch.reciprocal(length).clamp_min_(alpha_min)
    rgb = torch.lerp(warped[:, 0:3], color, alpha)
    if not moments:
        return rgb
    m2 = torch.lerp(warped[:, 3:4].square(), luminance(color).square(), alpha)
    return torch.cat((rgb, m2.sqrt()), dim=1)


def relative_std(acc: torch.Tensor) -> torch.Tensor:
    """The ``accum.relstd`` feature of a ``[RGB, rms]`` accumulated input (:func:`accumulate_input`
    with ``moments``): ``sqrt(max(rms^2 - l^2, 0)) / (l + RELSTD_EPS)``, ``l`` the luminance of the
    accumulated RGB, clamped to :data:`RELSTD_MAX`.

    SVGF's per-pixel variance from temporally accumulated moments (Schied et al. 2017, Sec. 4.2;
    KPCN, Bako et al. 2017, feeds its network the sample variance too), divided by the mean so that
    it does not depend on exposure: the spread of the samples the pixel's accumulated input is a
    weighted mean of, 0 on a first frame or disocclusion (one sample; the network also sees 1 / n).

    Args / returns: (N, 4, H, W) -> (N, 1, H, W) (a new tensor, outside the autograd graph: the
    accumulated input is made of the noisy samples alone, and sqrt has no derivative at 0).
    """
    acc = acc.detach()
    mean = luminance(acc[:, 0:3])
    var = (acc[:, 3:4].square() - mean.square()).clamp_min_(0.0)
    return var.sqrt_().div_(mean.clamp_min(0.0) + RELSTD_EPS).clamp_max_(RELSTD_MAX)


def linear_features(
    color: torch.Tensor,
    albedo: torch.Tensor,
    normal: torch.Tensor,
    depth: torch.Tensor,
    history: torch.Tensor,
    valid: torch.Tensor,
    depth_scale: torch.Tensor,
    eps: float = DEMOD_EPS,
    demodulate: bool = True,
    length: torch.Tensor | None = None,
    relstd: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack the full-resolution features in :data:`~fovden.model.channels.FEATURE_CHANNELS` order.

    Args:
        color: (N, 3, H, W) noisy radiance (linear HDR, non-negative).
        albedo: (N, 3, H, W); normal: (N, 3, H, W) camera space; depth: (N, 1, H, W).
        history: (N, 3, H, W) previous final radiance already warped to this frame
            (zeros on the first frame).
        valid: (N, 1, H, W) reprojection validity (zeros on the first frame).
        depth_scale: (N, 1, 1, 1) from :func:`frame_depth_scale` of the whole frame.
        demodulate: divide illumination and history by ``d`` here (scale-1 features, and every
            scale of a legacy network); False keeps them as radiance for :func:`feature_pyramid`'s
            per-scale demodulation.
        length: (N, 1, H, W) history length ``n`` (:func:`fovden.warp.reproject_history_length`)
            of a network with ``history_length``: appended as ``history.length`` =
            :func:`encode_history_length`; None: the 10 channels of a network without it.
        relstd: (N, 1, H, W) :func:`relative_std` of a network with ``input_std`` (which also has
            ``length``): appended as ``accum.relstd``.

    Returns:
        ``(features, d)``: (N, 10, 11 or 12, H, W) **linear** features (not yet log-compressed), and
        the (N, 3, H, W) demodulation factor.
    """
    d = demodulation_factor(albedo, depth, eps)
    inputs = (color, albedo, normal, depth, history, valid, depth_scale)
    if torch.is_grad_enabled() and any(t.requires_grad for t in inputs):
        illum, hist = (color / d, history / d) if demodulate else (color, history)
        parts = (illum, normal[:, 0:2], depth / depth_scale, hist, valid)
        if length is not None:
            parts += (encode_history_length(length),)
        if relstd is not None:
            parts += (relstd,)
        return torch.cat(parts, dim=1), d
    # inference: fill one buffer slice by slice, without temporaries or a concatenation
    n, _, h, w = color.shape
    feats = color.new_empty(n, len(ch.feature_channels(length is not None, relstd is not None)), h, w)
    if demodulate:
        torch.div(color, d, out=feats[:, ch.ILLUM])
        torch.div(history, d, out=feats[:, ch.HISTORY])
    else:
        feats[:, ch.ILLUM] = color
        feats[:, ch.HISTORY] = history
    feats[:, ch.NORMAL] = normal[:, 0:2]
    torch.div(depth, depth_scale, out=feats[:, ch.DEPTH])
    feats[:, ch.VALID] = valid
    if length is not None:
        torch.reciprocal(length, out=feats[:, ch.LENGTH])   # encode_history_length
    if relstd is not None:
        feats[:, ch.RELSTD] = relstd
    return feats, d


def demodulate(level: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Divide the illumination and history channels of linear features by ``d`` (a new tensor).

    Args:
        level: (N, 10 or 11, h, w) linear features whose illumination / history are radiance.
        d: (N, 3, h, w) the demodulation factor averaged to the same scale and crop.
    """
    return torch.cat((level[:, ch.ILLUM] / d, level[:, ch.NORMAL], level[:, ch.DEPTH],
                      level[:, ch.HISTORY] / d, level[:, ch.VALID.start:]), dim=1)


def compress(features: torch.Tensor) -> torch.Tensor:
    """log1p on the illumination-like channels of a (N, 10 or 11, h, w) linear feature tensor."""
    out = features.clone()
    for sl in ch.LOG_CHANNELS:
        out[:, sl] = torch.log1p(features[:, sl].clamp_min(0.0))
    return out


def feature_pyramid(features: torch.Tensor, n_scales: int, d: torch.Tensor | None = None) -> list[torch.Tensor]:
    """Downsample the linear features to every scale, then log-compress each.

    Args:
        features: (N, 10 or 11, H, W) from :func:`linear_features`.
        d: None when ``features`` are already demodulated (legacy networks); else the
            (N, 3, H, W) demodulation factor, and ``features`` hold radiance
            (``linear_features(..., demodulate=False)``): scale i is then demodulated by
            ``d`` averaged to scale i (per-scale demodulation, :mod:`fovden.model.channels`).

    Returns ``[scale1, ..., scaleN]``, each (N, C, ceil(H/2^(i-1)), ceil(W/2^(i-1))).
    """
    levels = build_pyramid(features, n_scales)
    if d is not None:
        levels = [demodulate(lv, dv) for lv, dv in zip(levels, build_pyramid(d, n_scales))]
    return [compress(level) for level in levels]


def to_radiance(log_illum: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Invert the compression and re-modulate: expm1(log_illum) * d, clamped at 0."""
    return torch.expm1(log_illum).clamp_min(0.0) * d
