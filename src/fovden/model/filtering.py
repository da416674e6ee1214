"""Per-pixel filter kernels predicted by the network (kernel-predicting denoising).

Bako et al. 2017 (KPCN, Sec. 4.2) and Vogels et al. 2018 (Sec. 4) let the network output, per
pixel, the logits of a k x k kernel; a softmax turns them into positive weights that sum to 1,
which are applied to the noisy input around the pixel. The output is then a convex combination
of input values: it can never be brighter than the brightest input in the window, nor darker
than the darkest, which a direct prediction (especially in a log domain) cannot promise.
Hasselgren et al. 2020 apply such a kernel to the warped history as well.

Both functions take NCHW float tensors and are differentiable; borders are replicate-padded,
so on a crop whose border is more than ``k // 2`` pixels from what is kept, they give the
crop of the whole-frame result (the network's halo includes that radius).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..pyramid import downsample2x

#: :func:`apply_domain_kernel`'s floor of the renormalising sum (only an underflowed sum reaches it).
DOMAIN_KERNEL_EPS = 1e-12
#: :func:`apply_masked_kernel`'s floor of the valid weight mass (below it the filtered history is 0).
MASKED_KERNEL_EPS = 1e-6
#: :func:`band_shrinkage`'s floor of the denominator (the values are in the input exposure's units,
#: a scene's mean near 0.18: only an exactly flat, noise-free band reaches it, and its gain is then 0).
SHRINK_EPS = 1e-12
#: :func:`edge_stopped_box_mean`'s normal weight ``max(n_j . n_p, 0)^(2^BOX_NORMAL_SQUARINGS)`` (64; SVGF's
#: a-trous filter uses 128 at full resolution) and relative depth scale per pixel of distance.
BOX_NORMAL_SQUARINGS = 6
BOX_NORMAL_POWER = 2 ** BOX_NORMAL_SQUARINGS
BOX_DEPTH_SIGMA = 0.05
#: ``MultiScaleDenoiser._shrink_box``'s cap on the box mean: ``T <= max(F, BOX_CAP * coarse)`` per channel at
#: scales with a coarser one (the coarsest: ``T <= max(F, BOX_CAP * input)``), so that the box does not bring
#: back light (a firefly held by the accumulated input) that the kernel and the coarser scales rejected.
BOX_CAP = 2.0
#: :func:`input_variance`: a 1 / n (2x2-averaged to the scale) at or above this means every pixel under
#: it has one sample (a first frame, a disocclusion), whose accumulated moments say nothing.
ONE_SAMPLE_INV_N = 0.999


def _taps(x: torch.Tensor, k: int):
    """Yield ``(index, shifted x)`` for the k*k offsets of a window, row-major, replicate-padded."""
    r = k // 2
    h, w = x.shape[-2:]
    xp = F.pad(x, (r, r, r, r), mode="replicate") if r else x
    j = 0
    for dy in range(k):
        for dx in range(k):
            yield j, xp[..., dy:dy + h, dx:dx + w]
            j += 1


def apply_kernel(x: torch.Tensor, logits: torch.Tensor, k: int, energy: bool = False, spread: int | None = None):
    """``sum_j softmax(logits)_j * x(p + offset_j)``: a per-pixel convex filter.

    Args:
        x: (N, C, h, w) values to filter (linear, non-negative illumination here).
        logits: (N, k*k, h, w) unnormalised weights, row-major over the window's offsets
            (-k//2 .. k//2 in y, then x).
        k: odd window size.
        energy: also return ``sum_j w_j^2``, the factor by which the filter scales the variance
            of independent inputs of equal variance (:func:`band_shrinkage`'s noise estimate).
        spread: with ``energy``, a channel index c: also return ``sum_j w_j (x_c(p + o_j) - x_c(p))^2``,
            the second moment of channel c under the kernel about the centre pixel's value (taken
            about the centre, not as ``sum w x^2 - (sum w x)^2``, so a flat window gives 0, not
            float32 rounding).

    Returns:
        (N, C, h, w); every output lies between the window's smallest and largest input. With
        ``energy``, ``(filtered, (N, 1, h, w) sum of squared weights)``, and with ``spread`` also
        the (N, 1, h, w) second moment about the centre.
    """
    if logits.shape[1] != k * k:
        raise ValueError(f"kernel logits have {logits.shape[1]} channels, expected {k * k}")
    wts = torch.softmax(logits, dim=1)                       # (N, k*k, h, w), >= 0, sums to 1
    out = torch.zeros_like(x)
    sp = None if spread is None else torch.zeros_like(x[:, :1])
    centre = None if spread is None else x[:, spread:spread + 1]
    for j, tap in _taps(x, k):
        out.addcmul_(wts[:, j:j + 1], tap)                   # in place: half the memory traffic
        if sp is not None:
            sp.addcmul_(wts[:, j:j + 1], (tap[:, spread:spread + 1] - centre).square())
    if energy:
        sq = wts.square().sum(dim=1, keepdim=True)
        return (out, sq) if sp is None else (out, sq, sp)
    return out


def apply_masked_kernel(x: torch.Tensor, logits: torch.Tensor, mask: torch.Tensor, k: int,
                        eps: float = MASKED_KERNEL_EPS) -> tuple[torch.Tensor, torch.Tensor]:
    """A per-pixel convex filter over the taps where ``mask`` is positive (e.g. valid history).

    Weights are ``softmax(logits)_j * mask(p + offset_j)``, renormalised; taps outside the mask
    get no weight, so invalid (disoccluded) history never leaks in through a neighbour.

    Args:
        x: (N, C, h, w) values; logits: (N, k*k, h, w); mask: (N, 1, h, w) in [0, 1].

    Returns:
        ``(filtered (N, C, h, w), coverage (N, 1, h, w))``: ``coverage`` is the weight mass on
        valid taps before renormalisation (0 where no tap is valid; ``filtered`` is then 0).
    """
    if logits.shape[1] != k * k:
        raise ValueError(f"kernel logits have {logits.shape[1]} channels, expected {k * k}")
    wts = torch.softmax(logits, dim=1)
    num = torch.zeros_like(x)
    den = torch.zeros_like(mask)
    masked = torch.cat((x * mask, mask), dim=1)              # one pass of shifts for both
    c = x.shape[1]
    for j, tap in _taps(masked, k):
        wj = wts[:, j:j + 1]
        num.addcmul_(wj, tap[:, :c])
        den.addcmul_(wj, tap[:, c:])
    return num / den.clamp_min(eps), den


def domain_similarity(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """How much two pixels' surface classes agree: 1 - the total-variation distance of their mixes.

    A pixel's *surface domain* (:func:`fovden.model.features.surface_domain`) is the fraction of
    it that is escaped rays (sky, environment), hits with a blank albedo (emitters, black BSDFs:
    filtered as radiance, not demodulated) and ordinary surfaces (filtered as illumination):
    channels ``[escaped, blank]``, the third class ``1 - escaped - blank`` implied. At scale 1
    every pixel is one class and the similarity is 1 or 0; at coarser scales (2x2 means) it is
    ``sum_c min(p_c, q_c)``, the mass the two mixes share.

    Args: p, q: (N, 2, h, w) domains (broadcastable). Returns (N, 1, h, w) in [0, 1].
    """
    de, db = p[:, 0:1] - q[:, 0:1], p[:, 1:2] - q[:, 1:2]
    return 1.0 - 0.5 * (de.abs() + db.abs() + (de + db).abs())


def apply_domain_kernel(x: torch.Tensor, logits: torch.Tensor, domain: torch.Tensor, k: int,
                        mask: torch.Tensor | None = None, eps: float = DOMAIN_KERNEL_EPS, energy: bool = False,
                        spread: int | None = None):
    """A per-pixel convex filter whose taps stay within the centre pixel's surface domain.

    Weights are ``softmax(logits)_j * s_j [* mask(p + offset_j)]``, renormalised (with a mask
    and ``s = 1`` everywhere, :func:`apply_masked_kernel`'s result), with ``s_j =``
    :func:`domain_similarity` ``(domain(p + offset_j), domain(p))``: a pixel of the sky, of an
    emitter or of a black BSDF (radiance) is never averaged with a lit surface's
    *illumination* (radiance / albedo) or with each other, which a kernel over one buffer
    otherwise does, as SVGF's a-trous filter stops at the sky (issue 12: on the selection set's
    dining room, 91 % of the kernel network's relMSE came from the 1.2 % of pixels on the black
    slats of a window blind, lit by the sky behind them). The centre tap always has ``s = 1``;
    ``eps`` only keeps a sum that underflowed (every same-domain weight ~0) finite.

    Args:
        x: (N, C, h, w) values; logits: (N, k*k, h, w); domain: (N, 2, h, w) at the same scale
            and crop; mask: (N, 1, h, w) in [0, 1] (valid history) or None.

    Returns:
        (N, C, h, w); every output lies between the smallest and largest same-domain input.
    """
    if logits.shape[1] != k * k:
        raise ValueError(f"kernel logits have {logits.shape[1]} channels, expected {k * k}")
    wts = torch.softmax(logits, dim=1)
    c, nd = x.shape[1], domain.shape[1]
    parts = (x, domain) if mask is None else (x, domain, mask)   # the mask weighs a tap once, as in
    num = torch.zeros_like(x)                                      # apply_masked_kernel
    den = torch.zeros_like(domain[:, 0:1])
    sq = torch.zeros_like(den) if energy else None
    sp = torch.zeros_like(den) if energy and spread is not None else None
    centre = None if sp is None else x[:, spread:spread + 1]
    for j, tap in _taps(torch.cat(parts, dim=1), k):
        wj = wts[:, j:j + 1] * domain_similarity(tap[:, c:c + nd], domain)
        if mask is not None:
            wj = wj * tap[:, c + nd:c + nd + 1]
        num.addcmul_(wj, tap[:, :c])
        den.add_(wj)
        if energy:
            sq.addcmul_(wj, wj)
        if sp is not None:   # about the centre pixel's value (apply_kernel's spread)
            sp.addcmul_(wj, (tap[:, spread:spread + 1] - centre).square())
    den = den.clamp_min(eps)
    if energy:
        return (num / den, sq / den.square()) if sp is None else (num / den, sq / den.square(), sp / den)
    return num / den


def _unit_normal(normal_xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(nx, ny, sqrt(max(1 - nx^2 - ny^2, 0)))`` from the features' camera-space ``normal.X/Y``."""
    nx, ny = normal_xy[:, 0:1], normal_xy[:, 1:2]
    return nx, ny, (1.0 - nx * nx - ny * ny).clamp_min(0.0).sqrt()


def edge_stopped_box_mean(x: torch.Tensor, normal_xy: torch.Tensor, depth: torch.Tensor,
                          domain: torch.Tensor | None, k: int) -> torch.Tensor:
    """The k x k mean of ``x`` over the taps on the centre pixel's surface (SVGF's edge-stopping weights).

    ``sum_j s_j x(p + o_j) / max(sum_j s_j, 1e-12)``, replicate-padded, with (Schied et al. 2017,
    Eq. 3-4, without the luminance term: the shrinkage that uses it tests the luminance itself)::

        s_j = clamp(n_j . n_p, 0, 1)^BOX_NORMAL_POWER
              * exp(-|z_j - z_p| / (BOX_DEPTH_SIGMA * max(|z_p|, 1e-4) * d_j))
              [* domain_similarity(domain_j, domain_p)]

    ``n = (nx, ny, sqrt(max(1 - nx^2 - ny^2, 0)))`` from the camera-space normal's x and y (the
    features' ``normal.X/Y``), ``z`` the features' ``depth.Z``, ``d_j`` the tap's Chebyshev distance
    in pixels (at least 1): a relative depth step per pixel, so a plane seen at an angle keeps its
    taps. The centre tap has ``s = 1``. The target of the shrinkage towards the box mean
    (``NetworkConfig.shrink_box``, ``MultiScaleDenoiser._shrink_box``).

    Args: x: (N, C, h, w); normal_xy: (N, 2, h, w); depth: (N, 1, h, w); domain: (N, 2, h, w) or
    None (no domain term); k: odd window size.
    Returns: (N, C, h, w).
    """
    nx, ny, nz = _unit_normal(normal_xy)
    inv_z = (1.0 / BOX_DEPTH_SIGMA) / depth.abs().clamp_min(1e-4)
    c = x.shape[1]
    parts = [x, nx, ny, nz, depth] + ([domain] if domain is not None else [])
    num = torch.zeros_like(x)
    den = torch.zeros_like(depth)
    r = k // 2
    for j, tap in _taps(torch.cat(parts, dim=1), k):
        dy, dx = j // k - r, j % k - r
        dot = tap[:, c + 2:c + 3] * nz + (tap[:, c + 1:c + 2] * ny + tap[:, c:c + 1] * nx)
        wn = dot.clamp(0.0, 1.0)      # unit normals give <= 1; the clamp keeps wn^64 finite for any input
        for _ in range(BOX_NORMAL_SQUARINGS):
            wn = wn * wn
        inv_d = 1.0 / max(abs(dy), abs(dx), 1)
        sj = wn * torch.exp(-((tap[:, c + 3:c + 4] - depth).abs() * inv_z) * inv_d)
        if domain is not None:
            sj = domain_similarity(tap[:, c + 4:c + 6], domain) * sj
        num.addcmul_(sj, tap[:, :c])
        den.add_(sj)
    return num / den.clamp_min(DOMAIN_KERNEL_EPS)


#: :func:`joint_bilateral_upsample2x`: each tap's weight is ``b_j (s_j + JBU_FLOOR)``, so that where no
#: coarse tap shares the pixel's surface the plain bilinear upsampling is what remains.
JBU_FLOOR = 1e-4


def _bilinear_taps(n_fine: int, n_coarse: int, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The two taps and the far tap's weight of :func:`fovden.pyramid.upsample2x` along one axis
    (``F.interpolate``, bilinear, ``align_corners=False``): ``src = max((i + 0.5) / 2 - 0.5, 0)``,
    taps ``floor(src)`` and ``min(floor(src) + 1, n_coarse - 1)``, weight ``src - floor(src)`` on the
    second. Returns (n_fine,) long, long, float32."""
    src = ((torch.arange(n_fine, device=device, dtype=torch.float32) + 0.5) * 0.5 - 0.5).clamp_min(0.0)
    i0 = src.floor()
    return i0.long(), (i0 + 1).clamp_max(n_coarse - 1).long(), src - i0


def _minmod(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per element the one of ``a``, ``b`` of smaller magnitude, 0 where their signs differ (a one-sided
    derivative that does not reach across a depth step on either side)."""
    return torch.where(a * b > 0, torch.where(a.abs() < b.abs(), a, b), torch.zeros_like(a))


def depth_gradient(depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 1, h, w) depth -> its per-pixel x and y derivatives (per pixel), each the minmod of the forward
    and backward differences (replicate-padded), so a pixel beside an occlusion edge keeps the slope of
    its own surface."""
    p = F.pad(depth, (1, 1, 1, 1), mode="replicate")
    c = p[..., 1:-1, 1:-1]
    gx = _minmod(p[..., 1:-1, 2:] - c, c - p[..., 1:-1, :-2])
    gy = _minmod(p[..., 2:, 1:-1] - c, c - p[..., :-2, 1:-1])
    return gx, gy


def joint_bilateral_upsample2x(coarse: torch.Tensor, normal_xy: torch.Tensor, depth: torch.Tensor,
                               domain: torch.Tensor | None = None, coarse_domain: torch.Tensor | None = None,
                               escaped_bilinear: bool = False, support: bool = False
                               ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Upsample a coarser scale's (linear) result 2x with bilinear weights times each tap's geometric
    similarity to the fine pixel (joint bilateral upsampling, Kopf et al. 2007, with SVGF's edge-stopping
    functions, Schied et al. 2017, Eq. 3-4)::

        up(p)  = sum_j b_j (s_j + JBU_FLOOR) c_j / sum_j b_j (s_j + JBU_FLOOR)
        s_j    = clamp(n_j . n_p, 0, 1)^BOX_NORMAL_POWER
                 * exp(-|z_j - (z_p + grad z_p . (q_j - p))| / (BOX_DEPTH_SIGMA * max(|z_p|, 1e-4)))
                 [* domain_similarity(D_j, D_p)]

    ``b_j`` the four bilinear weights of :func:`fovden.pyramid.upsample2x`, ``q_j`` tap ``j``'s centre
    in fine pixels, ``n_j``, ``z_j`` the coarse pixel's normal and depth (2x2 means of the fine
    features, which is what the coarser scale's features hold where the crop starts on an even pixel),
    ``grad z_p`` the fine depth's one-sided derivatives (:func:`depth_gradient`): a coarse tap on the
    pixel's own plane, slanted or not, predicts its depth and gets ``s = 1``; a coarse pixel that
    averages two surfaces (an occlusion edge inside its 2x2 block) has neither's depth nor normal.

    Why: at a tread's edge in front of a lit wall (the selection set's staircase2, 384x216) the compositor
    takes the coarser result (a = 0.88, learned), whose pixels straddle the edge, and the tread's bottom
    row came out at up to 5x the reference, an orange fringe under every tread (836 wood pixels above 2x
    the reference in frame 11, 329 with this). ``NetworkConfig.coarse_geometry``; the compositor reads
    it within ``MultiScaleDenoiser._geometry_cap``'s bound.

    Args:
        coarse: (N, C, ceil(h/2), ceil(w/2)) linear values.
        normal_xy: (N, 2, h, w), depth: (N, 1, h, w): the fine scale's features.
        domain: (N, 2, h, w) the fine scale's surface domain, or None (no domain term);
        coarse_domain: (N, 2, ceil(h/2), ceil(w/2)) the coarser scale's, or None: the 2x2 means of ``domain``.
        escaped_bilinear: where the fine pixel's ray escaped (depth <= 0: no surface, so no geometry to
            match) take ``s_j = 1``, the plain bilinear upsampling (the geometry-aware composite,
            ``fovden.infer.geometry_composite``: every escaped pixel, sky or a black band of the environment
            below it, would look alike and take each other's values across the frame's sky line).
        support: also return the (N, 1, h, w) support ``sum_j b_j s_j`` in [0, 1] (:func:`support_gain`):
            the share of the bilinear weight on coarse pixels of the fine pixel's own surface.
    Returns:
        (N, C, h, w), or ``(up, support)`` with ``support``.
    """
    h, w = depth.shape[-2:]
    hc, wc = coarse.shape[-2:]
    geo_c = downsample2x(torch.cat((normal_xy, depth), 1))
    if geo_c.shape[-2:] != (hc, wc):
        raise ValueError(f"joint_bilateral_upsample2x: coarse {tuple(coarse.shape)} does not cover a {h}x{w} layer")
    nx, ny, nz = _unit_normal(normal_xy)
    gx, gy = depth_gradient(depth)
    inv_z = (1.0 / BOX_DEPTH_SIGMA) / depth.abs().clamp_min(1e-4)
    y0, y1, ly = _bilinear_taps(h, hc, depth.device)
    x0, x1, lx = _bilinear_taps(w, wc, depth.device)
    ys = torch.arange(h, device=depth.device, dtype=torch.float32)
    xs = torch.arange(w, device=depth.device, dtype=torch.float32)
    parts = [coarse, geo_c]
    if domain is not None:
        parts.append(downsample2x(domain) if coarse_domain is None else coarse_domain)
    c_all = torch.cat(parts, 1)
    num = torch.zeros(coarse.shape[0], coarse.shape[1], h, w, dtype=coarse.dtype, device=coarse.device)
    den = torch.zeros_like(depth)
    sup = torch.zeros_like(depth) if support else None
    cc = coarse.shape[1]
    for iy, wy in ((y0, 1.0 - ly), (y1, ly)):
        oy = (2.0 * iy.float() + 0.5 - ys).view(1, 1, h, 1)
        rows = c_all[:, :, iy]
        for ix, wx in ((x0, 1.0 - lx), (x1, lx)):
            tap = rows[:, :, :, ix]                                        # (N, C + 3, h, w)
            ox = (2.0 * ix.float() + 0.5 - xs).view(1, 1, 1, w)
            b = (wy.view(1, 1, h, 1) * wx.view(1, 1, 1, w))
            tnx, tny, tnz = _unit_normal(tap[:, cc:cc + 2])
            wn = (tnx * nx + tny * ny + tnz * nz).clamp(0.0, 1.0)
            for _ in range(BOX_NORMAL_SQUARINGS):
                wn = wn * wn
            pred = depth + gx * ox + gy * oy
            sj = wn * torch.exp(-(tap[:, cc + 2:cc + 3] - pred).abs() * inv_z)
            if domain is not None:
                sj = sj * domain_similarity(tap[:, cc + 3:cc + 5], domain)
            if escaped_bilinear:
                sj = torch.where(depth > 0, sj, torch.ones_like(sj))
            wj = b * (sj + JBU_FLOOR)
            num.addcmul_(wj, tap[:, :cc])
            den.add_(wj)
            if sup is not None:
                sup.addcmul_(b, sj)
    return (num / den, sup) if support else num / den


def support_gain(support: torch.Tensor, domain: torch.Tensor | None, power: float) -> torch.Tensor:
    """The compositor's gain on its coarse term from the joint bilateral support (``NetworkConfig.coarse_support``)::

        g = 1 - surf * (1 - clamp(support, 0, 1)^power),   surf = clamp(1 - escaped - blank, 0, 1)

    ``support`` = ``sum_j b_j s_j`` of :func:`joint_bilateral_upsample2x`: 1 inside a surface, near 0 where
    every coarse pixel under the bilinear taps straddles an edge or lies on another surface, so that no
    upsampling of the coarser scale holds this pixel's illumination. There the compositor's ``a`` (trained to
    take the coarser result's low frequencies; 0.9 at a tread's edge row) is lowered and the pixel keeps more
    of its own kernel's result. Only on ordinary surfaces (``surf``, 1 or 0 at scale 1): on a sky pixel or a
    blank-albedo slat of a blind, whose values are radiance, the domain term already keeps the classes apart,
    and a kernel's own result over a one- or two-pixel structure is mostly noise (the selection set's dining
    room at x8: full-output relMSE 5.54 -> 7.75 without this restriction).

    Args: support (N, 1, h, w); domain (N, 2, h, w) ``[escaped, blank]`` or None (every pixel a surface);
    power > 0. Returns (N, 1, h, w) in [0, 1].
    """
    g = support.clamp(0.0, 1.0) ** power
    if domain is None:
        return g
    surf = (1.0 - domain[:, 0:1] - domain[:, 1:2]).clamp(0.0, 1.0)
    return 1.0 - surf * (1.0 - g)


def input_variance(lum: torch.Tensor, relstd: torch.Tensor, inv_n: torch.Tensor, window_var: torch.Tensor,
                   scale: int, n_max: float) -> torch.Tensor:
    """Per-pixel variance of the noisy luminance a scale's kernel filters (``NetworkConfig.shrink_detail``).

    From the accumulated moments, as SVGF estimates it (Schied et al. 2017, Sec. 4.2)::

        var = (relstd * lum)^2 * clamp(1 / n, 1 / n_max, 1) / 4^(scale - 1)

    the spread of the samples the accumulated input averages (``accum.relstd`` times the mean,
    :func:`fovden.model.features.relative_std`) over the number of samples it holds: ``n`` for
    the running mean of the first frames, ``n_max = (2 - alpha_min) / alpha_min`` for the
    exponential average after them (9 at SVGF's 0.2; :func:`fovden.model.features.accumulate_input`),
    and 4^(scale - 1) pixels, taken as independent, in each 2x2-averaged pixel of the scale.
    Where every pixel under a scale's pixel has one sample (1 / n >= :data:`ONE_SAMPLE_INV_N`: a
    first frame, a disocclusion) the moments are 0 and say nothing; there ``window_var``, a spatial
    variance, is used instead, as SVGF does while a history is short (the caller's: the variance of
    the luminance under the pixel's own kernel, ``sum_j w_j (l_j - l)^2 - (sum_j w_j l_j - l)^2`` about
    the centre's ``l`` (the same value as ``sum_j w_j l_j^2 - (sum_j w_j l_j)^2``, without its float32
    cancellation on flat windows), which,
    like SVGF's edge-stopping weights, leaves out the taps across an edge the kernel does not
    average; it still holds some of the signal's variation and so overestimates a little).

    Args:
        lum: (N, 1, h, w) linear luminance of the scale's (accumulated) input illumination.
        relstd: (N, 1, h, w) the ``accum.relstd`` feature; inv_n: (N, 1, h, w) ``history.length`` (1 / n).
        window_var: (N, 1, h, w) the spatial variance for one-sample pixels, >= 0.
        scale: 1 (finest) .. N. n_max: the accumulation's sample count bound (> 0).

    Returns:
        (N, 1, h, w) variance, >= 0.
    """
    temporal = (relstd * lum).square() * inv_n.clamp(1.0 / n_max, 1.0) * (0.25 ** (scale - 1))
    return torch.where(inv_n >= ONE_SAMPLE_INV_N, window_var, temporal)


def band_shrinkage(band: torch.Tensor, var: torch.Tensor, lam: float) -> torch.Tensor:
    """The gain ``band^2 / (band^2 + lam * var)`` in [0, 1): keep a band where it stands out of its noise.

    A Wiener filter's gain for a coefficient with noise variance ``var`` (the empirical Wiener
    shrinkage of wavelet denoising: a band that is mostly noise is dropped, one far above its
    noise is kept; here per pixel, of the luminance of one scale's band, as the a-trous filter of
    SVGF stops at luminance differences its variance estimate does not explain). ``lam`` scales
    the noise estimate (> 0; larger drops more).

    Args: band: (N, 1, h, w) the band's luminance; var: (N, 1, h, w) its noise variance, >= 0.
    Returns: (N, 1, h, w) gain.
    """
    b2 = band.square()
    return b2 / (b2 + lam * var + SHRINK_EPS)


def _window_reduce(x: torch.Tensor, k: int, op) -> torch.Tensor:
    """Reduce every k x k window (replicate-padded, stride 1) with a separable ``op``.

    ``op`` is ``torch.add`` (the window's sum) or ``torch.maximum``; each pass over one axis takes
    k - 1 element-wise ops on shifted views, which on the CPU is 5-20x faster than
    ``avg_pool2d`` / ``max_pool2d`` with stride 1 at these sizes (measured at 1920x1080, 2 threads:
    a 5x5 max 232 ms with ``max_pool2d``).
    """
    r = k // 2
    if r == 0:
        return x
    h, w = x.shape[-2:]
    xp = F.pad(x, (r, r, r, r), mode="replicate")
    rows = xp[..., 0:h, :]
    for i in range(1, k):
        rows = op(rows, xp[..., i:i + h, :])
    out = rows[..., :, 0:w]
    for i in range(1, k):
        out = op(out, rows[..., :, i:i + w])
    return out


def box_blur(x: torch.Tensor, k: int) -> torch.Tensor:
    """k x k box mean, separable, replicate-padded: (N, C, h, w) -> (N, C, h, w).

    Translation-invariant (no stride), so on a crop whose border is more than ``k // 2`` pixels
    from what is kept it gives the crop of the whole-frame result.
    """
    return x if k // 2 == 0 else _window_reduce(x, k, torch.add) * (1.0 / (k * k))


def window_max(x: torch.Tensor, k: int) -> torch.Tensor:
    """k x k maximum, separable, replicate-padded: (N, C, h, w) -> (N, C, h, w)."""
    return _window_reduce(x, k, torch.maximum)


def renormalise_energy(x: torch.Tensor, target: torch.Tensor, k: int, ratio_max: float,
                       x_like_target: torch.Tensor | None = None, eps: float = 1e-6) -> torch.Tensor:
    """Scale ``x`` so that its local k x k mean matches ``target``'s: ``x * B(t) / B(x)``, capped.

    ``B`` is the k x k box mean; the ratio is per channel and clamped to ``[1 / ratio_max,
    ratio_max]``. A multiplicative correction keeps zeros zero (no light leaks into black pixels
    beside lit ones) and leaves ``x`` unchanged where it already has the target's local mean;
    ``x`` decides where the light goes within the window, ``target`` how much there is. The
    result is then capped at ``max(x, M_k(t))``, ``M_k`` the k x k maximum: restoring light
    never lifts a pixel above both its own value and the target's brightest value nearby. Without
    the cap a firefly's residue (a bright pixel in a window the filter otherwise darkened) took
    the whole window's deficit: on a 1080p interior of the selection set one doubled at each of
    three scales, to 4.7x the peak bound; with it 2.2x (the same weights, no retraining).

    Two alternatives were measured on kernel-real-v6 without retraining and not kept (1080p
    dining room of the selection set): adding the deficit evenly, ``x + B(t) - B(x)``, leaked
    light into black pixels beside the window (600 pixels a frame over the peak bound); spreading
    it in proportion to the 3 x 3 mean of ``x`` made the worst firefly brighter still.

    Where the target is blurrier than ``x`` (the coarser result, upsampled), the ratio compares
    ``target`` with ``x`` blurred the same way (``x_like_target``: ``up(down(x))``), so that near
    a small bright feature (an emitter) the target's wider spill does not count as missing light:
    compared with ``x`` itself, every pixel within the spill but outside the feature got the
    ratio's bound, a glow 2-3 px wide around each small emitter at every scale (the 96x64 scenes of
    ``tests/test_weights_quality.py``: 0.46 of the noisy input's relMSE, 0.31 with ``up(down(x))``,
    0.26 without the correction; the procedural validation set's relMSE stays 0.028 either way,
    against 0.017 without it: BENCHMARKS.md, "Energy renormalisation (session 9)").

    Args:
        x: (N, C, h, w) the scale's filtered result (linear, non-negative).
        target: (N, C, h, w) linear, non-negative values whose local mean is kept (the coarser
            scale's result, or at the coarsest scale its unbiased noisy input).
        k: odd window size (pixels at this scale).
        ratio_max: bound of the correction (>= 1).
        x_like_target: (N, C, h, w) ``x`` filtered as ``target`` was, or None: ``x``.

    Returns:
        (N, C, h, w) corrected ``x``, non-negative.
    """
    ratio = (box_blur(target, k) + eps) / (box_blur(x if x_like_target is None else x_like_target, k) + eps)
    y = x * ratio.clamp(1.0 / ratio_max, ratio_max)
    # restoring light never lifts a pixel above both its own value and the target's brightest
    # value in the window: the deficit is put back where the target has it, not concentrated
    return torch.minimum(y, torch.maximum(x, window_max(target, k)))
