"""Image and video quality metrics used by ``fovden eval`` and the training record.

Every image is a float32 NCHW tensor ``(1, 3, H, W)`` (a batch ``N > 1`` is averaged over).
Arguments named ``*_tm`` are display-encoded sRGB in [0, 1] produced by
:func:`fovden.tonemap.tonemap`; the others are linear scene-referred HDR radiance.

* :func:`relmse` - linear HDR: ``mean((x - r)^2 / (r^2 + eps))``, eps = 0.01, per channel.
* :func:`psnr` - tone-mapped: ``10 log10(1 / MSE)``, ``inf`` for identical images.
* :func:`ssim` - tone-mapped: Wang et al. 2004, Gaussian window 11x11, sigma 1.5.
* :func:`flip` - linear HDR, tone-mapped inside: LDR-FLIP (Andersson et al. 2020),
  pixels per degree from the display.
* :func:`temporal_error` - linear HDR, tone-mapped inside: warped frame-to-frame
  differences against the reference's, on valid pixels.
* :func:`fovvideovdp` - linear HDR, tone-mapped inside: FovVideoVDP (Mantiuk et al. 2021),
  foveated at the gaze, standard SDR display photometry.
* :func:`downsample_to_layer` - the paper's Fig. 3 per-layer downsampling (:mod:`fovden.pyramid`'s).
* :func:`peak_ratio`, :func:`energy_excess`, :func:`light_bounds` - linear HDR: issue 12's bounds
  on output that creates light (peak against the noisy input nearby; frame and sequence means).

FLIP, the temporal error and FovVideoVDP all judge what a viewer would see: the tone-mapped
sRGB frame on a standard SDR monitor. Our radiance has no absolute unit (cd/m^2), so an HDR
display model would need an invented peak luminance; the tone-mapped route needs none.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .errors import FovdenError
from .pyramid import downsample_to_layer
from .tonemap import tonemap

__all__ = [
    "relmse",
    "psnr",
    "ssim",
    "flip",
    "temporal_error",
    "fovvideovdp",
    "downsample_to_layer",
    "noisy_window_max",
    "peak_ratio",
    "frame_mean",
    "energy_excess",
    "light_bounds",
    "LightBoundsAccumulator",
    "pixels_per_degree",
    "DEFAULT_DISPLAY",
    "ViewingConditions",
]


@dataclass(frozen=True)
class ViewingConditions:
    """Physical display the frames are shown on, full screen.

    The defaults are the display of Guenther et al. 2012 used by the paper (Sec. 2.1): a
    51 cm wide 1920x1080 monitor seen from 59 cm.
    """

    width_cm: float = 51.0  # physical width of the image on screen
    distance_cm: float = 59.0  # eye-to-screen distance


DEFAULT_DISPLAY = ViewingConditions()


def _check_pair(x: torch.Tensor, ref: torch.Tensor, name: str) -> None:
    if x.shape != ref.shape or x.dim() != 4:
        raise ValueError(f"{name}: expected two (N, C, H, W) tensors of equal shape, got "
                         f"{tuple(x.shape)} and {tuple(ref.shape)}")


def relmse(x: torch.Tensor, ref: torch.Tensor, eps: float = 0.01) -> float:
    """Relative MSE on linear HDR radiance, per channel, averaged over pixels and channels.

    ``mean((x - r)^2 / (r^2 + eps))`` (Rousselle et al. 2011, Sec. 5; eps = 0.01 as in the
    paper's Fig. 3 and Vogels et al. 2018).

    Args:
        x, ref: (N, 3, H, W) linear radiance, float32.
    """
    _check_pair(x, ref, "relmse")
    x, ref = x.double(), ref.double()
    return float(((x - ref) ** 2 / (ref**2 + eps)).mean())


def psnr(x_tm: torch.Tensor, ref_tm: torch.Tensor) -> float:
    """PSNR in dB of tone-mapped images with peak 1: ``10 log10(1 / MSE)``.

    Returns ``math.inf`` for identical images (MSE 0); callers writing JSON must handle it.

    Args:
        x_tm, ref_tm: (N, 3, H, W) tone-mapped sRGB in [0, 1].
    """
    _check_pair(x_tm, ref_tm, "psnr")
    mse = float(((x_tm.double() - ref_tm.double()) ** 2).mean())
    return math.inf if mse == 0.0 else 10.0 * math.log10(1.0 / mse)


def _gaussian_window(size: int = 11, sigma: float = 1.5, dtype=torch.float64) -> torch.Tensor:
    """Normalised 1-D Gaussian of ``size`` taps (Wang et al. 2004, Sec. III-C)."""
    t = torch.arange(size, dtype=dtype) - (size - 1) / 2.0
    g = torch.exp(-(t**2) / (2.0 * sigma**2))
    return g / g.sum()


def ssim(x_tm: torch.Tensor, ref_tm: torch.Tensor, data_range: float = 1.0) -> float:
    """Mean SSIM (Wang, Bovik, Sheikh, Simoncelli 2004, Eq. 13 with the Gaussian window).

    Local statistics use an 11x11 Gaussian window with sigma 1.5 (Sec. III-C), evaluated
    only where the window fits inside the image ('valid', as the authors' reference
    implementation ``ssim_index.m`` and scikit-image's ``structural_similarity(...,
    gaussian_weights=True, use_sample_covariance=False)`` do); ``K1 = 0.01``, ``K2 = 0.03``,
    ``L = data_range``. SSIM is computed per channel and averaged over channels and pixels.

    Args:
        x_tm, ref_tm: (N, C, H, W) tone-mapped images in [0, data_range], H, W >= 11.
    """
    _check_pair(x_tm, ref_tm, "ssim")
    n, c, h, w = x_tm.shape
    if h < 11 or w < 11:
        raise ValueError(f"ssim: images must be at least 11x11 pixels, got {h}x{w}")
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2  # Wang et al. 2004, Eq. 7, 9
    x = x_tm.double().reshape(n * c, 1, h, w)
    y = ref_tm.double().reshape(n * c, 1, h, w)
    g = _gaussian_window(dtype=torch.float64).to(x.device)
    # the five local moments of every channel in one grouped separable convolution ('valid')
    z = torch.cat([x, y, x * x, y * y, x * y], 1).reshape(1, 5 * n * c, h, w)
    k = z.shape[1]
    z = F.conv2d(z, g.view(1, 1, 1, -1).expand(k, 1, 1, -1), groups=k)
    z = F.conv2d(z, g.view(1, 1, -1, 1).expand(k, 1, -1, 1), groups=k)
    mu_x, mu_y, e_xx, e_yy, e_xy = z.reshape(n * c, 5, h - 10, w - 10).unbind(1)
    var_x = e_xx - mu_x**2  # Eq. 14-16 with weights w_i
    var_y = e_yy - mu_y**2
    cov = e_xy - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * cov + c2)  # Eq. 13
    den = (mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2)
    return float((num / den).mean())


def pixels_per_degree(width_px: int, display: ViewingConditions = DEFAULT_DISPLAY) -> float:
    """Pixels per visual degree at the screen centre for an image ``width_px`` wide shown
    full-width on ``display`` (the same formula as pyfvvdp's ``fvvdp_display_geometry``)."""
    pixel_m = display.width_cm / 100.0 / width_px
    return 1.0 / (2.0 * math.degrees(math.atan(0.5 * pixel_m / (display.distance_cm / 100.0))))


def _hwc(x: torch.Tensor) -> np.ndarray:
    """(1, 3, H, W) tensor -> contiguous (H, W, 3) float32 numpy array."""
    if x.dim() != 4 or x.shape[0] != 1 or x.shape[1] != 3:
        raise ValueError(f"expected one RGB frame (1, 3, H, W), got {tuple(x.shape)}")
    return np.ascontiguousarray(x[0].detach().float().cpu().permute(1, 2, 0).numpy())


def flip(x: torch.Tensor, ref: torch.Tensor, display: ViewingConditions = DEFAULT_DISPLAY) -> float:
    """Mean LDR-FLIP error (Andersson et al. 2020, ``flip-evaluator``) of the tone-mapped images.

    Choice: LDR-FLIP on :func:`fovden.tonemap.tonemap` output (sRGB), i.e. the error of the
    frames as a viewer sees them with fovden's tone map, rather than HDR-FLIP (which sweeps
    exposures with its own tone mapper). Pixels per degree come from ``display`` with the
    image shown full width (the paper's display: 1920 px -> about 38.8 ppd).

    Args:
        x, ref: (1, 3, H, W) linear HDR radiance.

    Returns:
        Mean FLIP error in [0, 1]; 0 for identical images.
    """
    _check_pair(x, ref, "flip")
    import flip_evaluator

    ppd = pixels_per_degree(x.shape[-1], display)
    _, mean_err, _ = flip_evaluator.evaluate(
        _hwc(tonemap(ref)), _hwc(tonemap(x)), "LDR", inputsRGB=True, applyMagma=False,
        computeMeanError=True, parameters={"ppd": ppd},
    )
    return float(mean_err)


def _as_list(v, n: int, name: str) -> list:
    if v is None or isinstance(v, torch.Tensor):
        return [v] * n
    if len(v) != n:
        raise ValueError(f"temporal_error: {name} has {len(v)} entries for {n} frames")
    return list(v)


def temporal_error(
    outs: Sequence[torch.Tensor],
    refs: Sequence[torch.Tensor],
    motions: Sequence[torch.Tensor],
    valids: Sequence[torch.Tensor] | None = None,
    regions: Sequence[torch.Tensor] | torch.Tensor | None = None,
) -> float:
    """Temporal error: how much more (or less) a video flickers than its reference.

    For every frame t >= 1, with ``tm`` = :func:`fovden.tonemap.tonemap` and ``warp`` =
    :func:`fovden.warp.backward_warp` by frame t's backward motion::

        d_x(t) = tm(x_t) - warp(tm(x_{t-1}), motion_t)
        d_r(t) = tm(r_t) - warp(tm(r_{t-1}), motion_t)
        error  = sum_{t, p valid, c} (d_x - d_r)^2 / (3 * number of valid (t, p))

    i.e. the MSE, on tone-mapped sRGB values in [0, 1], between the output's and the
    reference's warped frame-to-frame differences (the temporal loss term of Hasselgren et
    al. 2020 / Vogels et al. 2018 used as a metric), pooled over all valid pixels of all frame
    pairs. Tone-mapped values keep the bright pixels from dominating. Subtracting ``d_r``
    removes genuine change (lighting, shading under motion) so only added flicker counts.

    Args:
        outs, refs: T >= 2 frames, each (1, 3, H, W) linear HDR radiance.
        motions: T motions (1, 2, H, W), backward, in pixels (``motions[0]`` is unused).
        valids: optional T masks (1, 1, H, W) in {0, 1}: frame t's history is valid
            (e.g. :func:`fovden.warp.validity_mask`); ``None`` = all pixels valid.
        regions: optional mask (1, 1, H, W) or T masks restricting the pixels further
            (e.g. the blend bands of a moving gaze); multiplied with ``valids``.

    Returns:
        The error (0 when the output changes exactly like the reference); ``nan`` if no
        pixel is valid.
    """
    from .warp import backward_warp

    t_count = len(outs)
    if t_count < 2 or len(refs) != t_count or len(motions) != t_count:
        raise ValueError(f"temporal_error: need T >= 2 outputs, references and motions, got "
                         f"{len(outs)}, {len(refs)}, {len(motions)}")
    valids = _as_list(valids, t_count, "valids")
    regions = _as_list(regions, t_count, "regions")
    total, count = 0.0, 0.0
    prev_x, prev_r = tonemap(outs[0].double()), tonemap(refs[0].double())
    for t in range(1, t_count):
        cur_x, cur_r = tonemap(outs[t].double()), tonemap(refs[t].double())
        motion = motions[t].double()
        d_x = cur_x - backward_warp(prev_x, motion)
        d_r = cur_r - backward_warp(prev_r, motion)
        mask = torch.ones_like(cur_x[:, :1])
        for m in (valids[t], regions[t]):
            if m is not None:
                mask = mask * m.double()
        total += float((((d_x - d_r) ** 2) * mask).sum())
        count += float(mask.sum()) * cur_x.shape[1]
        prev_x, prev_r = cur_x, cur_r
    return total / count if count > 0 else math.nan


#: pyfvvdp photometric display model used by :func:`fovvideovdp` (``display_models.json``):
#: "24-inch FullHD monitor, peak luminance 200 cd/m^2, viewed under office light levels
#: (250 lux)" - the standard SDR display closest to the paper's 51 cm 1920x1080 monitor.
DEFAULT_PHOTOMETRY = "standard_fhd"


def _fixations(gaze_xy, n_frames: int) -> torch.Tensor:
    """Gaze in continuous pixel coordinates -> pyfvvdp fixation indices ((F, 2) or (2,)).

    pyfvvdp adds 0.5 to the fixation point (it indexes pixels from 0 at their centre), so
    the continuous coordinate ``g`` becomes ``g - 0.5``.
    """
    g = torch.as_tensor(np.asarray(gaze_xy, dtype=np.float32))
    if g.shape == (2,):
        return g - 0.5
    if g.shape != (n_frames, 2):
        raise ValueError(f"fovvideovdp: gaze must be (x, y) or {n_frames} (x, y) pairs, got shape {tuple(g.shape)}")
    return g - 0.5


def fovvideovdp(
    test_frames: Sequence[torch.Tensor],
    ref_frames: Sequence[torch.Tensor],
    fps: float,
    gaze_xy,
    display_width_cm: float = DEFAULT_DISPLAY.width_cm,
    display_distance_cm: float = DEFAULT_DISPLAY.distance_cm,
    display_width_px: int = 1920,
    display_height_px: int = 1080,
    photometry: str = DEFAULT_PHOTOMETRY,
    device: torch.device | str | None = None,
) -> dict:
    """FovVideoVDP (Mantiuk et al. 2021, ``pyfvvdp``), foveated, of a test video vs. its reference.

    Choices:

    * Photometry: the frames are tone-mapped with :func:`fovden.tonemap.tonemap` to sRGB and
      shown on pyfvvdp's standard SDR display ``photometry`` (default ``standard_fhd``:
      200 cd/m^2, 1000:1, 250 lux), because our radiance has no absolute luminance unit.
    * Geometry: the frames fill the display's width ``display_width_cm`` at
      ``display_distance_cm`` (the foveation config's display). Frames with fewer pixels than
      ``display_width_px`` x ``display_height_px`` are assumed upscaled to full screen, so
      pixels per degree are computed for the frames' own width.
    * Foveation: ``foveated=True`` with ``gaze_xy`` as the fixation point, per frame or fixed.

    Args:
        test_frames, ref_frames: F frames, each (1, 3, H, W) linear HDR radiance.
        fps: frames per second (> 0 for F > 1; videos shorter than 250 ms are padded by
            pyfvvdp by replicating the first frame).
        gaze_xy: ``(x, y)`` or F pairs, continuous pixel coordinates of the frames (pixel
            (i, j)'s centre is (i + 0.5, j + 0.5)).
        device: torch device for the metric (default: the frames' device).

    Returns:
        ``{"jod": float (10 = identical, lower is worse), "display": photometry name,
        "display_description": str, "ppd": float, "fps": float, "frames": int,
        "width_cm", "distance_cm", "foveated": True}``.
    """
    import pyfvvdp
    from pyfvvdp.fvvdp_display_model import fvvdp_display_geometry, fvvdp_display_photometry

    n = len(test_frames)
    if n == 0 or len(ref_frames) != n:
        raise ValueError(f"fovvideovdp: need the same non-zero number of test and reference frames, got {n} and {len(ref_frames)}")
    h, w = test_frames[0].shape[-2:]
    if (w * display_height_px - h * display_width_px) ** 2 > (0.02 * w * display_height_px) ** 2:
        raise FovdenError(f"FovVideoVDP: frames {w}x{h} do not have the aspect ratio of the display "
                         f"{display_width_px}x{display_height_px}; give the display size that the frames fill")
    dev = torch.device(device) if device is not None else test_frames[0].device
    width_m, dist_m = display_width_cm / 100.0, display_distance_cm / 100.0
    diag_in = width_m * math.hypot(1.0, h / w) / 0.0254
    geometry = fvvdp_display_geometry((w, h), distance_m=dist_m, diagonal_size_inches=diag_in)
    photo = fvvdp_display_photometry.load(photometry)
    metric = pyfvvdp.fvvdp(display_name=photometry, display_photometry=photo, display_geometry=geometry,
                           foveated=True, heatmap=None, quiet=True, device=dev)

    def stack(frames: Sequence[torch.Tensor]) -> torch.Tensor:  # -> (F, 3, H, W) sRGB float32
        return torch.cat([tonemap(f.detach().float()) for f in frames], 0).to(dev).contiguous()

    with torch.no_grad():
        jod, _ = metric.predict(stack(test_frames), stack(ref_frames), dim_order="FCHW",
                                frames_per_second=fps if n > 1 else 0, fixation_point=_fixations(gaze_xy, n))
    return {
        "jod": float(jod), "display": photometry, "display_description": photo.full_name,
        "ppd": float(geometry.get_ppd()), "fps": float(fps), "frames": n,
        "width_cm": display_width_cm, "distance_cm": display_distance_cm, "foveated": True,
    }


# ------------------------------------------------------------------ output that creates no light
# Issue 12, section 3: a denoiser may redistribute the noisy input's energy, but not invent
# light. Two measured bounds, on every frame (frame 0 included):

#: peak: out <= PEAK_MARGIN * (m + PEAK_REF_FRACTION * mean_ref), m = the largest noisy value
#: within PEAK_RADIUS px (a (2 r + 1)^2 window) in the pixel's frame or the previous one.
PEAK_RADIUS = 16
PEAK_MARGIN = 1.25
PEAK_REF_FRACTION = 0.05
#: energy: per sequence mean(out) / mean(ref) within ENERGY_RATIO_RANGE; per frame
#: |mean_out / mean_ref - 1| - |mean_noisy / mean_ref - 1| <= ENERGY_EXCESS_MAX.
ENERGY_RATIO_RANGE = (0.97, 1.03)
ENERGY_EXCESS_MAX = 0.05


def noisy_window_max(noisy: torch.Tensor, prev_noisy: torch.Tensor | None = None,
                     radius: int = PEAK_RADIUS) -> torch.Tensor:
    """``m`` of the peak bound: the largest noisy value (any channel) within ``radius`` px.

    The channel maximum of ``noisy`` max-pooled over a (2 radius + 1)^2 window (stride 1,
    padding ``radius``: the window is clipped at the frame edges), computed separably (a row
    pass then a column pass; the maximum over a square is the maximum of the row maxima), and,
    with ``prev_noisy``, the elementwise maximum with the same window of the previous frame
    (same screen position, no motion compensation).

    Args:
        noisy, prev_noisy: (N, C, H, W) noisy input radiance of the frame and of the previous one.

    Returns:
        (N, 1, H, W) window maximum.
    """
    def window(x: torch.Tensor) -> torch.Tensor:
        x = x.float().amax(dim=1, keepdim=True)
        k = 2 * radius + 1
        x = F.max_pool2d(x, (1, k), stride=1, padding=(0, radius))
        return F.max_pool2d(x, (k, 1), stride=1, padding=(radius, 0))

    m = window(noisy)
    if prev_noisy is not None:
        if prev_noisy.shape != noisy.shape:
            raise ValueError(f"noisy_window_max: frames {tuple(noisy.shape)} and {tuple(prev_noisy.shape)} differ")
        m = torch.maximum(m, window(prev_noisy))
    return m


def frame_mean(x: torch.Tensor) -> float:
    """Mean of ``x`` over every pixel and channel, in float64."""
    return float(x.double().mean())


def peak_ratio(out: torch.Tensor, window_max: torch.Tensor, mean_ref: float,
               margin: float = PEAK_MARGIN, ref_fraction: float = PEAK_REF_FRACTION) -> float:
    """``max over pixels and channels of out / (margin * (m + ref_fraction * mean_ref))`` (issue 12).

    ``<= 1`` passes: no output value exceeds 1.25x the brightest noisy sample near it (plus 5 %
    of the frame's mean reference radiance, so dark areas whose 1-spp samples are all 0 do not
    count). Where the denominator is 0 (a black frame) the ratio is 0 for an output of 0, else inf.

    Args:
        out: (N, 3, H, W) denoised radiance.
        window_max: (N, 1, H, W) ``m`` from :func:`noisy_window_max`.
        mean_ref: the frame's mean reference radiance (:func:`frame_mean` of the reference).
    """
    if window_max.shape[-2:] != out.shape[-2:] or window_max.shape[1] != 1:
        raise ValueError(f"peak_ratio: window max {tuple(window_max.shape)} does not fit output {tuple(out.shape)}")
    den = margin * (window_max.double() + ref_fraction * mean_ref)
    x = out.double()
    ratio = torch.where(den > 0, x / den.clamp_min(1e-300),
                        torch.where(x > 0, math.inf, 0.0).to(x.dtype))
    return float(ratio.max())


def energy_excess(mean_out: float, mean_noisy: float, mean_ref: float) -> float:
    """Per-frame energy excess ``|mean_out / mean_ref - 1| - |mean_noisy / mean_ref - 1|``.

    How much further from the reference's mean the output's frame mean is than the noisy
    input's own (which wanders by several percent in scenes lit by small emitters); <= 0.05
    passes. ``mean_ref = 0``: 0 when the output's mean is 0 too, else inf.
    """
    if mean_ref == 0:
        return 0.0 if mean_out == 0 else math.inf
    return abs(mean_out / mean_ref - 1.0) - abs(mean_noisy / mean_ref - 1.0)


class LightBoundsAccumulator:
    """The two light bounds of one method over a sequence, fed frame by frame.

    :meth:`add` takes the frame's output with the frame's ``m`` (:func:`noisy_window_max`) and
    means of the noisy input and the reference, so that the window maximum is computed once a
    frame for every method; :meth:`result` summarises (see :func:`light_bounds`).
    """

    def __init__(self) -> None:
        self.peaks: list[float] = []
        self.excess: list[float] = []
        self._sum_out = 0.0
        self._sum_ref = 0.0

    def add(self, out: torch.Tensor, window_max: torch.Tensor, mean_noisy: float, mean_ref: float) -> None:
        mean_out = frame_mean(out)
        self.peaks.append(peak_ratio(out, window_max, mean_ref))
        self.excess.append(energy_excess(mean_out, mean_noisy, mean_ref))
        self._sum_out += mean_out    # every frame has the same size: the mean of frame means is
        self._sum_ref += mean_ref    # the mean over all frames' pixels

    def result(self) -> dict:
        if not self.peaks:
            raise ValueError("LightBoundsAccumulator: no frames added")
        if self._sum_ref > 0:
            ratio = self._sum_out / self._sum_ref
        else:
            ratio = 1.0 if self._sum_out == 0 else math.inf
        peak, excess = max(self.peaks), max(self.excess)
        lo, hi = ENERGY_RATIO_RANGE
        return {"peak_ratio": peak, "peak_pass": bool(peak <= 1.0),
                "energy_ratio": ratio, "energy_pass": bool(lo <= ratio <= hi),
                "energy_excess_max": excess, "energy_excess_pass": bool(excess <= ENERGY_EXCESS_MAX),
                "frames": len(self.peaks)}


def light_bounds(outs: Sequence[torch.Tensor], noisy: Sequence[torch.Tensor],
                 refs: Sequence[torch.Tensor]) -> dict:
    """Issue 12's bounds on output that creates light, over a sequence (every frame, frame 0 too).

    * peak ratio: the maximum over frames of :func:`peak_ratio`, with ``m`` the window maximum
      of the frame's and the previous frame's noisy input (frame 0: its own only);
    * energy ratio: ``mean(out) / mean(ref)`` over all frames' pixels and channels (target
      0.97-1.03);
    * energy excess: the maximum over frames of :func:`energy_excess` (target <= 0.05).

    Args:
        outs, noisy, refs: T frames each, (N, 3, H, W) linear radiance of equal size.

    Returns:
        ``{"peak_ratio", "peak_pass", "energy_ratio", "energy_pass", "energy_excess_max",
        "energy_excess_pass", "frames"}``.
    """
    if not len(outs) == len(noisy) == len(refs) or not outs:
        raise ValueError(f"light_bounds: need the same non-zero number of outputs, noisy frames and references, "
                         f"got {len(outs)}, {len(noisy)}, {len(refs)}")
    acc = LightBoundsAccumulator()
    for t, (x, n, r) in enumerate(zip(outs, noisy, refs)):
        _check_pair(x, r, "light_bounds")
        acc.add(x, noisy_window_max(n, noisy[t - 1] if t > 0 else None), frame_mean(n), frame_mean(r))
    return acc.result()
