"""Spatiotemporal Variance-Guided Filtering (SVGF, Schied et al. 2017) as a classical baseline.

C. Schied, A. Kaplanyan, C. Wyman, A. Patney, C. R. A. Chaitanya, J. Burgess, S. Liu,
C. Dachsbacher, A. Lefohn, M. Salvi: "Spatiotemporal Variance-Guided Filtering: Real-Time
Reconstruction for Path-Traced Global Illumination", HPG 2017. No learning; per frame:

1. **Demodulation** (Sec. 4): ``c = color / d`` with the network's own factor
   ``d = albedo + 0.01`` (albedo := 1 where the ray escaped,
   :func:`fovden.model.features.demodulation_factor`; surfaces with a blank albedo are not
   demodulated, :func:`fovden.model.features.unmodulated_albedo`), so SVGF and fovden filter the same
   illumination and re-modulate with the same ``d``.
2. **Temporal accumulation** (Sec. 4.1): the previous frame's integrated illumination, luminance
   moments and history length are reprojected by the backward motion (bilinear,
   :func:`fovden.warp.reproject`) and tested for consistency (on screen, depth within 10 %,
   normals within ~37 degrees: :func:`fovden.warp.validity_mask`'s test)::

       n      = min(n_prev + 1, N_MAX) where valid, else 1        (history length)
       alpha  = max(0.2, 1 / n)                                     (colour and moments alike)
       C      = alpha * c + (1 - alpha) * C_prev                    (Sec. 4.1)
       mu     = alpha * (l, l^2) + (1 - alpha) * mu_prev            (Sec. 4.2, l = luminance(c))

3. **Variance** (Sec. 4.2): ``var = max(0, mu_2 - mu_1^2)`` where ``n >= 4``; elsewhere the
   moments are first averaged over a 7x7 neighbourhood with the depth and normal edge-stopping
   weights ``w_z``, ``w_n`` below (a bilateral box, no luminance term).
4. **Edge-avoiding a-trous wavelet filter** (Sec. 4.3, with its edge-stopping functions):
   5 iterations ``i = 0..4`` of the 5x5 B3-spline kernel ``h = (1/16, 1/4, 3/8, 1/4, 1/16)``
   (outer product) with holes, step ``2^i``, on illumination and variance::

       C_{i+1}(p)   = sum_q h(q) w_i(p, q) C_i(q) / sum_q h(q) w_i(p, q)        (a-trous update)
       Var_{i+1}(p) = sum_q h(q)^2 w_i(p, q)^2 Var_i(q) / (sum_q h(q) w_i(p, q))^2   (its variance)
       w_i(p, q)    = w_z * w_n * w_l                                            (edge stopping)
       w_z          = exp(-|z(p) - z(q)| / (sigma_z |grad z(p) . (p - q)| + eps_z))
       w_n          = max(0, n(p) . n(q))^sigma_n
       w_l          = exp(-|l_i(p) - l_i(q)| / (sigma_l sqrt(g3x3(Var_i)(p)) + eps_l))

   with ``sigma_z = 1, sigma_n = 128, sigma_l = 4``. The output of the **first** iteration is
   kept as the next frame's colour history (Sec. 4.3: the first wavelet iteration's output
   feeds the next frame's temporal accumulation); the moments history is the temporally accumulated ``mu``.
5. **Re-modulation**: ``out = C_5 * d``.

Choices where the paper is silent (each named in the code):

* depth is the G-buffer's linear view depth (the paper: clip-space depth); ``grad z`` is the
  per-axis one-sided finite difference of the smaller magnitude, so a silhouette next to the
  pixel does not count as a slope; ``eps_z = 1e-3 * z(p) + 1e-8`` (scale-free, and a flat
  plane's rounding does not stop the filter); ``eps_l = 1e-10``; the 3x3 Gaussian is the
  binomial ``(1, 2, 1) / 4`` kernel, replicate-padded;
* escaped pixels (depth 0) count as a surface of their own in the normal weight: two escaped
  pixels weigh 1 with each other, an escaped and a hit pixel 0; taps outside the frame weigh 0;
* luminance is Rec. 709 (0.2126, 0.7152, 0.0722) of the demodulated illumination; the history
  length is carried by the nearest previous pixel (it counts frames) and clamped at
  ``N_MAX = 32`` (both as in the authors' Falcor implementation; with ``alpha = max(0.2, 1/n)``
  the clamp changes nothing beyond n = 5); no variance boost on young history (Falcor's
  ``4 / n``), as the paper has none;
* the consistency test is the project's bilinear one (:mod:`fovden.warp`: depth and normal of
  the bilinearly warped previous G-buffer), not a per-tap test; there is no mesh-ID buffer.

Every tensor is float32 NCHW and stays on its input's device (CPU or CUDA); every step is a
whole-image tensor operation (shifted slices of zero-padded tensors, one pass per kernel tap, no
loop over pixels). On the CPU the spatial variance and the a-trous iterations run in bands of
rows, so a band's temporaries stay in cache.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import torch
import torch.nn.functional as F

from ..errors import FovdenError
from ..model.features import demodulation_factor, luminance, unmodulated_albedo  # noqa: F401 (luminance re-exported)
from ..warp import backward_warp, reproject

__all__ = ["SVGFDenoiser", "SVGFConfig", "luminance", "depth_gradient", "gradient_projections",
           "spatial_variance", "atrous_iteration", "B3_SPLINE"]

#: 1-D B3-spline kernel of the a-trous filter (Sec. 4.3); the 5x5 kernel is its outer product.
B3_SPLINE = (1.0 / 16.0, 1.0 / 4.0, 3.0 / 8.0, 1.0 / 4.0, 1.0 / 16.0)
#: History length clamp (Falcor's SVGF pass uses 32).
N_MAX = 32.0
#: Pixels per band of the CPU spatial passes (64 rows of a 1920-wide frame: a band's
#: temporaries stay in cache; 3.9 instead of 5.1 s a 1080p frame on one loaded core).
_CPU_BAND_PIXELS = 64 * 1920


@dataclass(frozen=True)
class SVGFConfig:
    """Parameters of :class:`SVGFDenoiser`; the defaults are the paper's (Sec. 4.1-4.3).

    Attributes:
        alpha: temporal blend floor for colour, ``alpha = max(alpha, 1/n)``.
        alpha_moments: the same for the luminance moments.
        iterations: a-trous iterations (step ``2^i`` in iteration i).
        sigma_z, sigma_n, sigma_l: edge-stopping parameters of ``w_z``, ``w_n``, ``w_l``.
        temporal_min_frames: below this history length the variance is estimated spatially.
        spatial_radius: radius of the spatial moments window (3: 7x7).
        history_tap: a-trous iteration whose output becomes the colour history (1: the first).
    """

    alpha: float = 0.2
    alpha_moments: float = 0.2
    iterations: int = 5
    sigma_z: float = 1.0
    sigma_n: float = 128.0
    sigma_l: float = 4.0
    temporal_min_frames: int = 4
    spatial_radius: int = 3
    history_tap: int = 1

    def __post_init__(self) -> None:
        if not (0 < self.alpha <= 1 and 0 < self.alpha_moments <= 1):
            raise FovdenError(f"SVGF alpha must be in (0, 1], got {self.alpha} / {self.alpha_moments}")
        if self.iterations < 1 or not 1 <= self.history_tap <= self.iterations:
            raise FovdenError(f"SVGF needs iterations >= 1 and 1 <= history_tap <= iterations, got "
                              f"{self.iterations} / {self.history_tap}")


# ------------------------------------------------------------------------------ buffers

def depth_gradient(depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Screen-space gradient of depth, ``(dz/dx, dz/dy)``, each (N, 1, H, W), per pixel.

    Per axis the one-sided difference of the smaller magnitude (backward or forward), so a
    depth discontinuity next to a pixel does not count as its slope (the paper's ``grad z``
    comes from the rasteriser's derivatives); at the frame edges the one difference there is.
    """

    def axis(z: torch.Tensor, dim: int) -> torch.Tensor:
        n = z.shape[dim]
        if n < 2:
            return torch.zeros_like(z)
        d = torch.diff(z, dim=dim)                              # d[k] = z[k+1] - z[k]
        inf_shape = list(z.shape)
        inf_shape[dim] = 1
        inf = torch.full(inf_shape, float("inf"), dtype=z.dtype, device=z.device)
        back = torch.cat([inf, d], dim)                         # z[k] - z[k-1]
        fwd = torch.cat([d, inf], dim)                          # z[k+1] - z[k]
        return torch.where(back.abs() <= fwd.abs(), back, fwd)

    return axis(depth, 3), axis(depth, 2)


def gradient_projections(depth: torch.Tensor) -> dict[tuple[int, int], torch.Tensor]:
    """``|grad z . (ox, oy)|`` (N, 1, H, W) for the 12 directions ``(ox, oy)`` of the 5x5 kernel,
    one of each +- pair (``(oy, ox) > (0, 0)``), from :func:`depth_gradient`; computed once a frame
    and scaled by the step in each a-trous iteration (``|grad z . step o| = step |grad z . o|``)."""
    gx, gy = depth_gradient(depth)
    return {(ox, oy): torch.add(gx * ox, gy, alpha=oy).abs_()
            for oy in range(-2, 3) for ox in range(-2, 3) if (oy, ox) > (0, 0)}


def _normal4(normal: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """(N, 4, H, W): ``(n, 0)`` where the ray hit, ``(0, 0, 0, 1)`` where it escaped (depth 0).

    The dot product of two such vectors is ``n . n'`` between surfaces, 1 between escaped
    pixels and 0 between a surface and the sky, and 0 against the zero padding outside the frame.
    """
    hit = depth > 0
    return torch.cat([normal * hit, (~hit).to(normal.dtype)], 1)


def _pow_sigma_n(cos: torch.Tensor, sigma_n: float) -> torch.Tensor:
    """``max(0, cos)^sigma_n`` in place (``w_n``); repeated squaring when sigma_n is a power of 2."""
    cos = cos.clamp_min_(0.0)
    k = int(sigma_n)
    if k == sigma_n and k > 0 and k & (k - 1) == 0:
        while k > 1:
            cos = cos.mul_(cos)
            k //= 2
        return cos
    return cos.pow_(sigma_n)


def _depth_eps(depth: torch.Tensor) -> torch.Tensor:
    """``eps_z`` of ``w_z``: 1e-3 of the centre depth plus 1e-8 (see the module docstring)."""
    return depth * 1e-3 + 1e-8


def _shift(padded: torch.Tensor, pad: int, dy: int, dx: int, r0: int, r1: int, w: int) -> torch.Tensor:
    """Rows ``r0:r1`` of the image shifted so that pixel p holds the value at ``p + (dx, dy)``
    (a view into ``padded``, which was zero-padded by ``pad`` on every side)."""
    return padded[:, :, pad + r0 + dy:pad + r1 + dy, pad + dx:pad + dx + w]


# ---------------------------------------------------------------------------- variance

def spatial_variance(moments: torch.Tensor, depth: torch.Tensor, normal4: torch.Tensor,
                     grad: tuple[torch.Tensor, torch.Tensor], radius: int = 3, sigma_z: float = 1.0,
                     sigma_n: float = 128.0, band_rows: int | None = None) -> torch.Tensor:
    """Luminance variance from moments averaged over a (2r+1)^2 neighbourhood (Sec. 4.2).

    ``mu_s(p) = sum_q w(p, q) mu(q) / sum_q w(p, q)`` with ``w = w_z * w_n`` (step 1,
    no kernel, no luminance term), then ``var = max(0, mu_s2 - mu_s1^2)``.

    Args:
        moments: (N, 2, H, W) first and second luminance moments.
        depth: (N, 1, H, W) view depth (0 = escaped).
        normal4: (N, 4, H, W) from :func:`_normal4`.
        grad: :func:`depth_gradient` of ``depth``.
        band_rows: compute in bands of this many rows (None: the whole frame at once).

    Returns:
        (N, 1, H, W) variance.
    """
    _, _, h, w = depth.shape
    pad = radius
    mp, zp, np_ = (F.pad(t, (pad,) * 4) for t in (moments, depth, normal4))
    eps_z = _depth_eps(depth)
    out = torch.empty_like(depth)
    band = h if band_rows is None else max(1, band_rows)
    for r0 in range(0, h, band):
        r1 = min(h, r0 + band)
        rows = slice(r0, r1)
        z, n, ez = depth[:, :, rows], normal4[:, :, rows], eps_z[:, :, rows]
        gx, gy = grad[0][:, :, rows], grad[1][:, :, rows]
        num = moments[:, :, rows].clone()              # the centre tap, weight 1
        wsum = torch.ones_like(z)
        for dy in range(-radius, radius + 1):
            for dx in range(-radius, radius + 1):
                if dx == 0 and dy == 0:
                    continue
                z_den = torch.add(ez, torch.add(gx * dx, gy, alpha=dy).abs_(), alpha=sigma_z)
                wgt = _edge_weight(_shift(zp, pad, dy, dx, r0, r1, w), z, z_den,
                                   _shift(np_, pad, dy, dx, r0, r1, w), n, sigma_n)
                wsum.add_(wgt)
                num.addcmul_(wgt, _shift(mp, pad, dy, dx, r0, r1, w))
        mu = num.div_(wsum)
        out[:, :, rows] = (mu[:, 1:2] - mu[:, 0:1].square()).clamp_min_(0.0)
    return out


def _edge_weight(zq: torch.Tensor, z: torch.Tensor, z_den: torch.Tensor, nq: torch.Tensor, n: torch.Tensor,
                 sigma_n: float, lq: torch.Tensor | None = None, l: torch.Tensor | None = None,
                 l_inv_den: torch.Tensor | None = None) -> torch.Tensor:
    """``w(p, q) = exp(-|z_p - z_q| / z_den - |l_p - l_q| * l_inv_den) * max(0, n_p . n_q)^sigma_n``
    (``w_z w_n w_l``; the luminance term only when ``lq`` is given). Every argument is (N, C, h, W)."""
    e = (zq - z).abs_().div_(z_den)
    if lq is not None:
        e.addcmul_((lq - l).abs_(), l_inv_den)
    cos = nq[:, 0:1] * n[:, 0:1]                  # n_p . n_q over the 4 channels of _normal4
    for k in range(1, nq.shape[1]):
        cos.addcmul_(nq[:, k:k + 1], n[:, k:k + 1])
    wn = _pow_sigma_n(cos, sigma_n)
    return e.neg_().exp_().mul_(wn)


# ---------------------------------------------------------------------------- a-trous

def _gaussian3x3(x: torch.Tensor) -> torch.Tensor:
    """(N, 1, H, W) blurred by the binomial 3x3 kernel (1, 2, 1)/4 x (1, 2, 1)/4, replicate-padded
    (the ``g3x3`` of ``w_l``)."""
    x = F.pad(x, (1, 1, 1, 1), mode="replicate")
    x = torch.add(x[..., :-2] + x[..., 2:], x[..., 1:-1], alpha=2.0)       # separable, shifted slices
    return torch.add(x[..., :-2, :] + x[..., 2:, :], x[..., 1:-1, :], alpha=2.0).mul_(1.0 / 16.0)


def atrous_iteration(illum: torch.Tensor, var: torch.Tensor, depth: torch.Tensor, normal4: torch.Tensor,
                     grad_dirs: Mapping[tuple[int, int], torch.Tensor], step: int, sigma_z: float = 1.0,
                     sigma_n: float = 128.0, sigma_l: float = 4.0, eps_l: float = 1e-10,
                     band_rows: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """One edge-avoiding a-trous iteration (Sec. 4.3; module docstring, step 4) with holes of ``step`` pixels.

    Args:
        illum: (N, 3, H, W) demodulated illumination ``C_i``.
        var: (N, 1, H, W) its luminance variance ``Var_i``.
        depth: (N, 1, H, W) view depth (0 = escaped); normal4: (N, 4, H, W) from :func:`_normal4`.
        grad_dirs: ``(ox, oy) -> |grad z . (ox, oy)|`` (N, 1, H, W) for the 12 kernel directions
            ``(ox, oy)`` in {-2..2}^2 up to sign (:func:`gradient_projections`).
        step: hole size 2^i; the taps are at ``p + step * (ox, oy)``.
        band_rows: compute the output in bands of this many rows (None: the whole frame at once).

    Returns:
        ``(C_{i+1}, Var_{i+1})``, shapes as ``illum`` and ``var``. Taps outside the frame weigh 0;
        the centre tap always weighs ``h(0)^2 = (3/8)^2``.
    """
    _, _, h, w = depth.shape
    pad = 2 * step
    lum = luminance(illum)
    # 1 / (sigma_l sqrt(g3x3(Var)) + eps_l), per pixel (w_l)
    l_inv_den = _gaussian3x3(var).clamp_min_(0.0).sqrt_().mul_(sigma_l).add_(eps_l).reciprocal_()
    cp, vp, lp, zp, np_ = (F.pad(t, (pad,) * 4) for t in (illum, var, lum, depth, normal4))
    eps_z = _depth_eps(depth)
    out_c = torch.empty_like(illum)
    out_v = torch.empty_like(var)
    band = h if band_rows is None else max(1, band_rows)
    hc = B3_SPLINE[2] ** 2
    for r0 in range(0, h, band):
        r1 = min(h, r0 + band)
        rows = slice(r0, r1)
        z, n, l = depth[:, :, rows], normal4[:, :, rows], lum[:, :, rows]
        lid, ez = l_inv_den[:, :, rows], eps_z[:, :, rows]
        wsum = torch.full_like(z, hc)
        num = illum[:, :, rows] * hc
        vnum = var[:, :, rows] * (hc * hc)
        for oy in range(-2, 3):
            for ox in range(-2, 3):
                if ox == 0 and oy == 0:
                    continue
                key = (ox, oy) if (oy, ox) > (0, 0) else (-ox, -oy)
                z_den = torch.add(ez, grad_dirs[key][:, :, rows], alpha=sigma_z * step)
                dy, dx = oy * step, ox * step
                wgt = _edge_weight(_shift(zp, pad, dy, dx, r0, r1, w), z, z_den, _shift(np_, pad, dy, dx, r0, r1, w),
                                   n, sigma_n, _shift(lp, pad, dy, dx, r0, r1, w), l, lid)
                wgt.mul_(B3_SPLINE[oy + 2] * B3_SPLINE[ox + 2])            # h(q) w(p, q)
                wsum.add_(wgt)
                num.addcmul_(wgt, _shift(cp, pad, dy, dx, r0, r1, w))       # a-trous update's numerator
                vnum.addcmul_(wgt.square_(), _shift(vp, pad, dy, dx, r0, r1, w))  # its variance's numerator
        out_c[:, :, rows] = num.div_(wsum)
        out_v[:, :, rows] = vnum.div_(wsum.square_())
    return out_c, out_v


# ---------------------------------------------------------------------------- denoiser

class SVGFDenoiser:
    """Stateful SVGF for a stream of frames (see the module docstring for the algorithm).

    Call it with a frame dict holding ``color`` and ``albedo`` (N, 3, H, W), ``normal``
    (N, 3, H, W) camera-space unit normals, ``depth`` (N, 1, H, W) (0 = escaped) and ``motion``
    (N, 2, H, W) backward motion in pixels (``docs/sequence-format.md``); it returns the filtered
    (N, 3, H, W) float32 radiance on the inputs' device. :meth:`reset` forgets the history
    (a camera cut); a new frame size resets it too.

    Args:
        config: the filter's parameters (the paper's by default).
        band_rows: rows per band of the spatial passes (None: about 123 k pixels a band on the
            CPU, the whole frame on a GPU).

    Attributes after a call (for inspection and tests): ``history_length`` (N, 1, H, W), the
    ``n`` of Sec. 4.1; ``variance`` (N, 1, H, W), the luminance variance before the a-trous
    filter; ``valid`` (N, 1, H, W), the reprojection validity (zeros on a first frame).
    """

    def __init__(self, config: SVGFConfig = SVGFConfig(), band_rows: int | None = None):
        self.config = config
        self.band_rows = band_rows
        self.history_length: torch.Tensor | None = None
        self.variance: torch.Tensor | None = None
        self.valid: torch.Tensor | None = None
        self._prev: torch.Tensor | None = None     # packed [C_hist (3), mu (2), depth (1), normal (3)]
        self._prev_n: torch.Tensor | None = None   # (N, 1, H, W) history length

    def reset(self) -> None:
        """Forget the temporal history (the next frame starts with n = 1 everywhere)."""
        self._prev = self._prev_n = None
        self.history_length = self.variance = self.valid = None

    @staticmethod
    def _inputs(frame: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        missing = [k for k in ("color", "albedo", "normal", "depth", "motion") if k not in frame]
        if missing:
            raise FovdenError(f"SVGFDenoiser: the frame lacks {', '.join(missing)}")
        color, albedo, normal, depth, motion = (frame[k].float() for k in ("color", "albedo", "normal", "depth",
                                                                            "motion"))
        n, _, h, w = color.shape
        for name, x, c in (("color", color, 3), ("albedo", albedo, 3), ("normal", normal, 3), ("depth", depth, 1),
                           ("motion", motion, 2)):
            if x.dim() != 4 or tuple(x.shape) != (n, c, h, w):
                raise FovdenError(f"SVGFDenoiser: {name} must be ({n}, {c}, {h}, {w}), got {tuple(x.shape)}")
        color = torch.nan_to_num(color, nan=0.0, posinf=0.0).clamp_min(0.0)
        return color, albedo, normal, depth, motion

    def __call__(self, frame: Mapping[str, torch.Tensor]) -> torch.Tensor:
        cfg = self.config
        with torch.no_grad():
            color, albedo, normal, depth, motion = self._inputs(frame)
            d = demodulation_factor(unmodulated_albedo(albedo, depth), depth)   # (N, 3, H, W), as the network's
            c = color / d                                         # demodulated illumination
            lum = luminance(c)
            moments = torch.cat([lum, lum.square()], 1)           # (l, l^2), Sec. 4.2
            illum, moments, n_hist = self._accumulate(c, moments, depth, normal, motion)
            normal4 = _normal4(normal, depth)
            band = self.band_rows
            if band is None and c.device.type == "cpu":
                band = max(8, _CPU_BAND_PIXELS // c.shape[-1])
            var = (moments[:, 1:2] - moments[:, 0:1].square()).clamp_min_(0.0)
            few = n_hist < cfg.temporal_min_frames
            if bool(few.any()):
                spatial = spatial_variance(moments, depth, normal4, depth_gradient(depth), cfg.spatial_radius,
                                           cfg.sigma_z, cfg.sigma_n, band_rows=band)
                var = torch.where(few, spatial, var)
            self.variance = var
            dirs = gradient_projections(depth)
            hist_c = illum
            for i in range(cfg.iterations):
                illum, var = atrous_iteration(illum, var, depth, normal4, dirs, 2 ** i, cfg.sigma_z, cfg.sigma_n,
                                              cfg.sigma_l, band_rows=band)
                if i + 1 == cfg.history_tap:
                    hist_c = illum                                # Sec. 4.3: feedback after iteration 1
            self._prev = torch.cat([hist_c, moments, depth, normal], 1)
            self._prev_n = n_hist
            return illum * d                                      # re-modulation

    def _accumulate(self, c: torch.Tensor, moments: torch.Tensor, depth: torch.Tensor, normal: torch.Tensor,
                    motion: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Temporal accumulation (Sec. 4.1-4.2): ``(C, mu, n)``, (N, 3 / 2 / 1, H, W)."""
        cfg = self.config
        prev = self._prev
        if prev is None or prev.shape[0] != c.shape[0] or prev.shape[-2:] != c.shape[-2:] \
                or prev.device != c.device:
            n_hist = torch.ones_like(depth)
            self.valid = torch.zeros_like(depth)
            self.history_length = n_hist
            return c, moments, n_hist
        warped, valid = reproject(prev, motion, depth, normal)   # bilinear + depth/normal test
        self.valid = valid
        ok = valid > 0
        # n counts frames, so it is carried by the nearest previous pixel (as Falcor's SVGF does)
        n_prev = backward_warp(self._prev_n, motion, mode="nearest")
        n_hist = torch.where(ok, (n_prev + 1.0).clamp_max_(N_MAX), torch.ones_like(depth))
        inv_n = n_hist.reciprocal()
        alpha = inv_n.clamp_min(cfg.alpha)              # alpha = max(0.2, 1/n); 1 where n = 1
        alpha_m = inv_n.clamp_min(cfg.alpha_moments)
        # history where invalid is irrelevant (alpha = 1) but may be anything: select, do not blend
        c_prev = torch.where(ok, warped[:, 0:3], c)
        m_prev = torch.where(ok, warped[:, 3:5], moments)
        illum = torch.lerp(c_prev, c, alpha)            # alpha c + (1 - alpha) C_prev
        moments = torch.lerp(m_prev, moments, alpha_m)
        self.history_length = n_hist
        return illum, moments, n_hist
