"""The multi-scale temporal denoiser (Milef & Kalantari 2021, Sec. 2) and its checkpoints.

Per frame, from the coarsest scale N to the finest scale 1, scale i's UNet sees the
features of :mod:`fovden.model.channels` at its resolution (plus the upsampled result of
scale i+1) and predicts an intermediate log-illumination ``f`` (as a correction added to the
scale's noisy input illumination), a compositor weight ``a``
and a temporal weight ``alpha``. The scale's result is

    c = f - a * up(down(f)) + a * up(result_{i+1})        # Vogels et al. 2018, Sec. 5
    result_i = (1 - alpha * v) * c + alpha * v * history_i   # Hasselgren et al. 2020, Sec. 4

(the coarsest scale has no compositor: c = f), with ``v`` the reprojection validity
(``history.valid``), so disoccluded pixels always reject history. The final radiance is
scale 1's result decompressed and re-modulated by albedo. All blending happens in the
log-illumination domain.

Kernel prediction (``NetworkConfig.prediction = "kernel"``, issue 12; Bako et al. 2017,
Vogels et al. 2018 Sec. 4, Hasselgren et al. 2020, per scale as in Balint et al. 2023): the
UNet predicts, instead of ``f``, the logits of a k x k kernel over the scale's noisy
illumination and of a kh x kh kernel over its warped history, and everything is blended in the
**linear** demodulated domain (``L = expm1(log-illumination)``):

    F = K * L_in                                             # convex: no new light
    C = max(F - a * up(down(F)) + a * max(expm1(up(result_{i+1})), 0)     # Vogels et al. 2018, Sec. 5;
            - (1 - b) * (F - up(down(F))), 0)                # the coarse result is upsampled in the log domain;
                                                             # b = 1 unless NetworkConfig.band_gain
    H = K_h * L_hist over valid taps                         # convex, Hasselgren et al. 2020
    L_i = C + alpha * v * (H - C),   result_i = log1p(L_i)

so every value a scale outputs is a convex combination of its noisy input, history and the
coarser result, except where the compositor's ``- a * up(down(F))`` term subtracts (the
measured bounds of ``fovden eval`` are what counts). With ``NetworkConfig.domain_mask`` both
kernels only weigh taps of the centre pixel's surface domain (sky / blank albedo / surface,
``filtering.apply_domain_kernel``) and ``a`` is scaled by the share of the pixel's domain in the
coarser scale (:meth:`MultiScaleDenoiser._domain_terms`; docs/method.md). ``result`` stays in the log domain, which
is what the finer scale's UNet and the foveated compositor read.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from .. import kernels
from ..errors import CheckpointError
from ..pyramid import downsample2x, low_pass, upsample2x
from . import channels as ch
from .features import luminance
from .filtering import (BOX_CAP, BOX_DEPTH_SIGMA, JBU_FLOOR, MASKED_KERNEL_EPS, apply_domain_kernel, apply_kernel, apply_masked_kernel,
                        band_shrinkage, domain_similarity, edge_stopped_box_mean, input_variance,
                        joint_bilateral_upsample2x, renormalise_energy, support_gain)
from .unet import UNet

#: Format of checkpoint files; bump when the layout of the network changes incompatibly.
CHECKPOINT_FORMAT = "fovden-weights"
CHECKPOINT_VERSION = 2   # 2: the intermediate output is a residual on the noisy input (residual_input);
                         # later fields (prediction, scale_widths) default to the old behaviour when absent


@dataclass
class NetworkConfig:
    """Everything needed to rebuild the network; stored in every checkpoint.

    The paper gives N = 4 scales and "a small UNet" per scale, no widths. Ours are chosen
    for CPU speed at 1080p (issue #6's targets): three levels of (16, 24, 32) channels
    cost about 20 k multiply-adds per pixel, a tenth of OIDN's UNet, which is what makes a
    foveated 1080p frame cheap; measured in BENCHMARKS.md.
    """

    n_scales: int = 4                      # paper: N = 4 scales, factor 2 apart
    widths: tuple[int, ...] = (16, 24, 32)  # UNet channels per level, finest first
    convs_per_level: int = 2               # 3x3 convolutions per UNet level
    demod_eps: float = 0.01                # see fovden.model.features.DEMOD_EPS
    residual_input: bool = True            # f = illum_in + UNet: training starts from the noisy
                                           # input instead of black (whose relative-L2 loss is huge)
    unmodulated_blank_albedo: bool = True  # hits with blank albedo are not demodulated
                                           # (features.unmodulated_albedo); False: the weights before it
    demodulate_per_scale: bool = True      # scale i's illumination / history = down_i(x) / down_i(d)
                                           # (fovden.model.channels); False: down_i(x / d), the
                                           # weights before v9 (a checkpoint without the field)
    prediction: str = "kernel"             # "kernel": per-pixel convex kernels in the linear domain
                                           # (issue 12); "direct": log-illumination (before issue 12;
                                           # checkpoints without the field)
    kernel_size: int = 5                   # kernel over the noisy illumination (Bako et al. 2017: 21;
                                           # per scale of a pyramid 5 reaches 40 px at scale 4)
    history_kernel_size: int = 3           # kernel over the warped history
    scale_widths: tuple[tuple[int, ...], ...] | None = None   # per-scale UNet widths, scale 1 first;
                                           # None: ``widths`` at every scale
    scale_convs: tuple[int, ...] | None = None   # per-scale convs per level; None: convs_per_level
    history_length: bool = True            # the history.length feature (1 / frames since disocclusion,
                                           # fovden.model.channels); False: the 10 features before it
                                           # (checkpoints without the field)
    accumulate_input: bool = False         # the illumination every scale filters is the noisy input
                                           # accumulated over time (SVGF's temporal accumulation,
                                           # features.accumulate_input; needs history_length);
                                           # False: this frame's noisy input alone (the weights before it)
    accumulate_alpha_min: float = 0.2      # its blend weight max(alpha_min, 1 / n) (Schied et al. 2017: 0.2)
    input_std: bool = False                # the accum.relstd feature: the relative standard deviation of
                                           # the samples the accumulated input averages (SVGF's moments,
                                           # features.relative_std; needs accumulate_input); False: the
                                           # features before it (the weights before kernel-real-v10)
    energy_window: int = 0                 # > 0 (odd): every scale's result gets the energy_window^2
                                           # local mean of the coarser result (the coarsest: of its noisy
                                           # input), filtering.renormalise_energy; 0: off (the weights before it)
    energy_ratio_max: float = 2.0          # bound of that correction, [1 / max, max] at each scale
    energy_window_coarsest: int = 0        # the coarsest scale's window (its target is the noisy input);
                                           # 0: energy_window
    domain_mask: bool = True               # kernel prediction: kernel taps, history taps and the compositor's
                                           # coarse term stay within the pixel's surface domain (sky / blank
                                           # albedo / surface; filtering.apply_domain_kernel); False: the
                                           # weights before it (checkpoints without the field)
    exposure_key: float = 0.18             # > 0: every sequence is scaled by its input exposure k =
                                           # key / log-average luminance of its first frame's colour
                                           # (features.autoexposure, Intel Open Image Denoise's) before the
                                           # network and its output divided by k; 0: off (checkpoints
                                           # without the field)
    band_gain: bool = False                # kernel prediction: each scale with a coarser one also predicts
                                           # the gain b of its filtered result's detail band (compositor.b;
                                           # _combine_kernel); False: the weights before it
    shrink_detail: float = 0.0             # > 0 (lambda_b): the detail band's gain b times its Wiener gain
                                           # D^2 / (D^2 + lambda_b var_F) (filtering.band_shrinkage, the noise
                                           # from the accumulated moments, filtering.input_variance; needs
                                           # kernel prediction and input_std); 0: off (the weights before it)
    shrink_coarse: float = 0.0             # > 0 (lambda_a): the compositor takes the coarser result where the
                                           # difference E = low_pass(F) - coarse is within its noise:
                                           # 1 - a -> (1 - a) E^2 / (E^2 + lambda_a var_F); 0: off
    shrink_box: float = 0.0                # > 0 (lambda_t): at every scale the filtered result F becomes
                                           # T + g (F - T), T the input's edge-stopped kernel_size^2 box mean,
                                           # g = E^2 / (E^2 + lambda_t var_F) of E = lum(F - T) (the noise
                                           # estimate of shrink_detail; same needs); 0: off (the weights before it)
    coarse_geometry: bool = False          # kernel prediction: the compositor and the band shrinkage read the
                                           # coarser result upsampled with each tap weighted by its geometric
                                           # similarity to the pixel (joint bilateral,
                                           # filtering.joint_bilateral_upsample2x), capped per channel at
                                           # max(plain up, BOX_CAP x the kernel's own result); the UNet and the
                                           # box's cap still read the plain up(result_{i+1}); False: plain
                                           # bilinear everywhere (the weights before it)
    composite_geometry: int = 0            # foveated output only: how many of the composite's coarse-to-fine
                                           # steps (layer n -> n-1 -> ... -> 1) upsample the coarser composite
                                           # with joint bilateral weights on the scale's normal and depth
                                           # (fovden.infer.geometry_composite), each layer then blended in at its
                                           # own resolution; the rest bilinear at full resolution, as before;
                                           # 0 (the weights before it): every step bilinear, layer n's edges
                                           # blurred across s_n pixels in the periphery
    composite_escaped_input: bool = False  # foveated output only: where the ray escaped (depth <= 0: sky,
                                           # environment) the composite under the finer layers is the pixel's
                                           # own noisy input (the environment along the primary ray, free of
                                           # Monte Carlo noise) instead of the coarse layers' result, which at
                                           # 1/8 resolution spreads a bright sky over the black band below it and
                                           # the window frame beside it; layers 1-3 still blend in over it
    escaped_input: bool = False            # full and foveated output: every pixel whose ray escaped is its own
                                           # noisy input, after every layer (composite_escaped_input's rule
                                           # everywhere: the kernels' average over the sky's neighbours only
                                           # blurs it, and at the sky line spreads it over a black ground)
    coarse_support: float = 0.0            # > 0 (an exponent p), with coarse_geometry: the compositor's weight a on
                                           # the coarser result times 1 - surf (1 - support^p) (filtering.support_gain):
                                           # support = the share of the joint bilateral taps' bilinear weight on the
                                           # pixel's own surface, so a pixel none of whose coarse pixels lies on its
                                           # surface (a tread's edge row in front of a lit wall) keeps more of its own
                                           # kernel's result; 0: a as the network gives it (the weights before it)
    blank_input: bool = False              # full and foveated output: every hit whose albedo is blank (below
                                           # features.BLANK_ALBEDO in every channel: emitters, black BSDFs, filtered as
                                           # radiance) is its own accumulated input, after every layer (a 1-spp sample of
                                           # an emitter is its emission, exact; the kernels averaged a small lamp with the
                                           # wall around it, at half its brightness); needs accumulate_input and
                                           # unmodulated_blank_albedo; False: the network's result (the weights before it)
    feature_channels: tuple[str, ...] | None = None   # derived from ``history_length`` when None
    coarse_channels: tuple[str, ...] = ch.COARSE_CHANNELS
    output_channels: tuple[str, ...] | None = None   # derived from ``prediction`` when None

    def __post_init__(self):
        if self.prediction not in ch.PREDICTIONS:
            raise CheckpointError(f"unknown prediction {self.prediction!r}; choose from {ch.PREDICTIONS}")
        for name in ("kernel_size", "history_kernel_size"):
            k = getattr(self, name)
            if k < 1 or k % 2 == 0:
                raise CheckpointError(f"{name} must be odd and >= 1, got {k}")
        if self.accumulate_input and not self.history_length:
            raise CheckpointError("accumulate_input needs history_length (its blend weight is max(alpha_min, 1 / n))")
        if self.input_std and not self.accumulate_input:
            raise CheckpointError("input_std (the accum.relstd feature) needs accumulate_input: it is the spread of "
                                  "the samples the accumulated input averages")
        if not 0.0 < self.accumulate_alpha_min <= 1.0:
            raise CheckpointError(f"accumulate_alpha_min must be in (0, 1], got {self.accumulate_alpha_min}")
        if self.energy_window and (self.energy_window < 3 or self.energy_window % 2 == 0):
            raise CheckpointError(f"energy_window must be 0 (off) or odd and >= 3, got {self.energy_window}")
        if self.energy_window_coarsest and (not self.energy_window or self.energy_window_coarsest < 3
                                            or self.energy_window_coarsest % 2 == 0):
            raise CheckpointError("energy_window_coarsest must be 0 (energy_window's) or odd and >= 3, with "
                                  f"energy_window on; got {self.energy_window_coarsest} ({self.energy_window})")
        if not (self.exposure_key >= 0.0 and math.isfinite(self.exposure_key)):
            raise CheckpointError(f"exposure_key must be 0 (off) or a finite key > 0, got {self.exposure_key}")
        if self.energy_ratio_max < 1.0:
            raise CheckpointError(f"energy_ratio_max must be >= 1, got {self.energy_ratio_max}")
        if self.feature_channels is None:
            self.feature_channels = ch.feature_channels(self.history_length, self.input_std)
        if self.band_gain and self.prediction != "kernel":
            raise CheckpointError("band_gain (the detail band gain) needs kernel prediction")
        for name in ("shrink_detail", "shrink_coarse", "shrink_box"):
            lam = getattr(self, name)
            if not (lam >= 0.0 and math.isfinite(lam)):
                raise CheckpointError(f"{name} must be 0 (off) or a finite lambda > 0, got {lam}")
        if (self.shrinks or self.shrink_box > 0.0) and (self.prediction != "kernel" or not self.input_std):
            raise CheckpointError("shrink_detail / shrink_coarse / shrink_box (the band shrinkage) need kernel "
                                  "prediction and input_std (their noise estimate is the accumulated input's spread)")
        if self.coarse_geometry and self.prediction != "kernel":
            raise CheckpointError("coarse_geometry (the compositor's joint bilateral coarse term) needs kernel prediction")
        if not (self.coarse_support >= 0.0 and math.isfinite(self.coarse_support)):
            raise CheckpointError(f"coarse_support must be 0 (off) or a finite exponent > 0, got {self.coarse_support}")
        if self.coarse_support and not self.coarse_geometry:
            raise CheckpointError("coarse_support (the compositor's support gain) needs coarse_geometry (its support is "
                                  "the joint bilateral upsampling's)")
        if self.blank_input and not (self.accumulate_input and self.unmodulated_blank_albedo):
            raise CheckpointError("blank_input (a blank-albedo pixel is its accumulated input) needs accumulate_input "
                                  "and unmodulated_blank_albedo")
        if not 0 <= self.composite_geometry < self.n_scales:
            raise CheckpointError(f"composite_geometry must be 0 (off) .. {self.n_scales - 1} (every step), "
                                  f"got {self.composite_geometry}")
        if self.output_channels is None:
            self.output_channels = ch.output_channels(self.prediction, self.kernel_size, self.history_kernel_size,
                                                      self.band_gain)
        if self.scale_widths is not None:
            self.scale_widths = tuple(tuple(int(c) for c in w) for w in self.scale_widths)
            if len(self.scale_widths) != self.n_scales or any(not w for w in self.scale_widths):
                raise CheckpointError(f"scale_widths needs {self.n_scales} non-empty width tuples, "
                                      f"got {self.scale_widths}")
        if self.scale_convs is not None:
            self.scale_convs = tuple(int(k) for k in self.scale_convs)
            if len(self.scale_convs) != self.n_scales or min(self.scale_convs) < 1:
                raise CheckpointError(f"scale_convs needs {self.n_scales} values >= 1, got {self.scale_convs}")

    @property
    def shrinks(self) -> bool:
        """Whether the compositor's bands are shrunk by their noise (``shrink_detail`` or ``shrink_coarse``)."""
        return self.shrink_detail > 0.0 or self.shrink_coarse > 0.0

    @property
    def shrink_n_max(self) -> float:
        """The accumulated input's sample count bound, ``(2 - alpha_min) / alpha_min`` (9 at 0.2;
        :func:`~fovden.model.filtering.input_variance`)."""
        return (2.0 - self.accumulate_alpha_min) / self.accumulate_alpha_min

    @property
    def reads_domain(self) -> bool:
        """Whether the frame's surface domain is read: ``domain_mask`` with kernel prediction (a direct
        prediction has no kernels to mask)."""
        return self.domain_mask and self.prediction == "kernel"

    def widths_of(self, scale: int) -> tuple[int, ...]:
        """UNet widths of ``scale`` (1 = finest)."""
        return tuple(self.scale_widths[scale - 1]) if self.scale_widths is not None else tuple(self.widths)

    def convs_of(self, scale: int) -> int:
        """3x3 convolutions per level of ``scale``'s UNet."""
        return self.scale_convs[scale - 1] if self.scale_convs is not None else self.convs_per_level

    def to_dict(self) -> dict[str, Any]:
        def plain(v):
            return [plain(x) for x in v] if isinstance(v, (tuple, list)) else v
        return {k: plain(v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "NetworkConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise CheckpointError(f"network config has fields this fovden does not know: {', '.join(unknown)}")
        def frozen(v):
            return tuple(frozen(x) for x in v) if isinstance(v, list) else v
        kwargs = {k: frozen(v) for k, v in data.items()}
        kwargs.setdefault("demodulate_per_scale", False)   # written before the field existed
        kwargs.setdefault("prediction", "direct")          # written before kernel prediction
        kwargs.setdefault("unmodulated_blank_albedo", False)   # written before the field existed
        kwargs.setdefault("history_length", False)         # written before the history length feature
        kwargs.setdefault("domain_mask", False)            # written before the surface-domain mask
        kwargs.setdefault("exposure_key", 0.0)             # written before the input exposure
        return cls(**kwargs)


@dataclass
class ScaleOutput:
    """One scale's outputs, all (N, C, h, w) at that scale's resolution, log-illumination domain.

    Attributes:
        result: (N, 3, h, w) denoised log-illumination after compositor and temporal blend.
        intermediate: (N, 3, h, w) the UNet's own prediction ``f``.
        composited: (N, 3, h, w) after the scale compositor, before the temporal blend.
        a: (N, 1, h, w) compositor weight (zeros at the coarsest scale).
        alpha: (N, 1, h, w) effective history weight (already multiplied by validity).

    On the fused inference path (``run_scale(..., fused=True)`` with kernel prediction, see
    :meth:`MultiScaleDenoiser.run_scale`) only ``result`` is computed; the other fields are None.
    """

    result: torch.Tensor
    intermediate: torch.Tensor | None
    composited: torch.Tensor | None
    a: torch.Tensor | None
    alpha: torch.Tensor | None


class MultiScaleDenoiser(nn.Module):
    """N UNets, one per scale; index 0 of :attr:`unets` is scale 1 (full resolution)."""

    def __init__(self, config: NetworkConfig | None = None):
        super().__init__()
        self.config = config or NetworkConfig()
        c = self.config
        outputs = ch.output_channels(c.prediction, c.kernel_size, c.history_kernel_size, c.band_gain)
        inputs = ch.input_channels(True, c.history_length, c.input_std)
        if tuple(c.feature_channels) != ch.feature_channels(c.history_length, c.input_std) \
                or tuple(c.coarse_channels) != ch.COARSE_CHANNELS or tuple(c.output_channels) != outputs:
            raise CheckpointError("the checkpoint's channel layout differs from this fovden's "
                                  f"(expected inputs {inputs} with history_length={c.history_length}, "
                                  f"input_std={c.input_std}, "
                                  f"outputs {outputs[:3]}... ({len(outputs)}) for {c.prediction} prediction)")
        self.unets = nn.ModuleList(
            UNet(len(ch.input_channels(i < c.n_scales, c.history_length, c.input_std)), len(outputs), c.widths_of(i),
                 c.convs_of(i))
            for i in range(1, c.n_scales + 1)
        )

    @property
    def n_scales(self) -> int:
        return self.config.n_scales

    @property
    def alignment(self) -> int:
        """Crop offsets at every scale must be multiples of this (also even, for the compositor).

        The largest of the scales' UNet alignments, so one value serves every scale's crops.
        """
        return max(2, *(u.alignment for u in self.unets))

    @property
    def kernel_radius(self) -> int:
        """Radius of the predicted kernels (0 for direct prediction)."""
        c = self.config
        return max(c.kernel_size, c.history_kernel_size) // 2 if c.prediction == "kernel" else 0

    @property
    def halo(self) -> int:
        """Context pixels, at a scale's own resolution, needed around a crop for exact results.

        The largest UNet receptive radius over the scales, plus the predicted kernels' radius,
        2 for the compositor's ``up(down(f))``, 1 for the bilinear upsampling of the coarse
        result and the energy window's radius, rounded up to :attr:`alignment`.
        """
        energy = self.config.energy_window // 2 + 2 if self.config.energy_window else 0   # k x k of up(down(x))
        r = max(u.receptive_radius for u in self.unets) + self.kernel_radius + energy + 3
        return int(math.ceil(r / self.alignment) * self.alignment)

    def run_scale(self, scale: int, features: torch.Tensor, coarse: torch.Tensor | None,
                  fused: bool = False, unets=None, domain: torch.Tensor | None = None,
                  coarse_domain: torch.Tensor | None = None) -> ScaleOutput:
        """Denoise one scale on the whole layer or on a crop of it.

        Args:
            scale: 1 (finest) .. n_scales (coarsest).
            features: (N, C, h, w) compressed features of this scale (``config.feature_channels``:
                10, or 11 with the history length).
            coarse: (N, 3, ceil(h/2), ceil(w/2)) result of scale+1 over the matching region
                (crop offsets even), or None at the coarsest scale.
            fused: inference only: with kernel prediction, do the combine step after the UNet
                (:meth:`_combine_kernel`) in one fused C++ pass (``fovden.kernels``'
                ``kernel_combine``, the same result to float rounding) where it applies: CPU
                float32 tensors of batch 1 that need no gradient, and the kernels available
                (``FOVDEN_FUSED`` not 0). Only ``result`` is then computed; the other fields
                of the :class:`ScaleOutput` are None. Training never sets it.
            unets: inference only: what runs the UNet, ``unets(scale, x) -> raw`` on the padded
                input (:mod:`fovden.runtimes`, e.g. ONNX Runtime); None: ``self.unets[scale - 1]``.
            domain: (N, 2, h, w) the surface domain of this scale over the same region
                (:func:`fovden.model.features.surface_domain` averaged to the scale), read with
                ``config.domain_mask``; None: one domain everywhere (nothing is masked).
            coarse_domain: (N, 2, ceil(h/2), ceil(w/2)) the next coarser scale's domain under
                ``coarse`` (the same crop), for the compositor's gain; None with ``domain``: the
                2x2 means of ``domain`` (exact where the region starts on even pixels).

        Returns:
            :class:`ScaleOutput` at (h, w). Sizes that are not multiples of the UNet's
            alignment are replicate-padded at the bottom/right and cropped back.
        """
        h, w = features.shape[-2:]
        has_coarse = scale < self.n_scales
        if has_coarse != (coarse is not None):
            raise ValueError(f"scale {scale}: coarse input {'missing' if has_coarse else 'unexpected'}")
        x = features
        coarse_up = None
        if has_coarse:
            coarse_up = upsample2x(coarse, size=(h, w))          # (N, 3, h, w)
            x = torch.cat((features, coarse_up), dim=1)           # (N, C + 3, h, w)
        align = self.unets[scale - 1].alignment
        ph, pw = (-h) % align, (-w) % align
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        raw = self.unets[scale - 1](x) if unets is None else unets(scale, x)
        raw = raw[..., :h, :w]                                    # (N, C_out, h, w)
        if self.config.prediction == "kernel":
            domain, a_gain = self._domain_terms(domain, coarse_domain, has_coarse, (h, w))
            geo = has_coarse and self.config.coarse_geometry
            cdom = None if coarse_domain is None or domain is None else coarse_domain.float()
            module = self._fused_combine(raw, features, coarse_up, coarse) if fused else None
            p = self.config.coarse_support if geo else 0.0
            if module is not None:
                c = self.config
                gain = torch.empty_like(features[:, :1]) if p else None   # support_gain, in the same pass
                geo_log = (module.joint_bilateral_up(coarse, features, domain, cdom, BOX_DEPTH_SIGMA, JBU_FLOOR,
                                                     support_power=p, gain_out=gain)
                           if geo else None)                               # log1p(J), the same to float rounding
                if gain is not None:
                    a_gain = gain if a_gain is None else a_gain * gain
                result = module.kernel_combine(raw, features, coarse_up, c.kernel_size, c.history_kernel_size,
                                               c.band_gain, domain, a_gain, c.shrink_detail, c.shrink_coarse,
                                               0.25 ** (scale - 1), c.shrink_n_max, c.shrink_box, BOX_DEPTH_SIGMA,
                                               BOX_CAP, geo_log)
                out = ScaleOutput(result, None, None, None, None)
            else:
                j = (joint_bilateral_upsample2x(torch.expm1(coarse).clamp_min(0.0), features[:, ch.NORMAL],
                                                features[:, ch.DEPTH], domain, cdom, support=bool(p)) if geo else None)
                if p:
                    j, support = j
                    gain = support_gain(support, domain, p)
                    a_gain = gain if a_gain is None else a_gain * gain
                out = self._combine_kernel(raw, features, coarse_up, domain, a_gain, scale, j)
        else:
            out = self._combine_direct(raw, features, coarse_up)
        return self._renormalise(out, features, coarse, (h, w))

    def _renormalise(self, out: ScaleOutput, features: torch.Tensor, coarse: torch.Tensor | None,
                     size: tuple[int, int]) -> ScaleOutput:
        """Energy renormalisation (``config.energy_window``): the result's local mean, in the linear
        domain, is set to the coarser result's, at the coarsest scale to the scale's noisy (with
        ``accumulate_input``: accumulated) input's, which is unbiased.

        Why: a convex kernel that weighs a bright 1-spp sample less than its neighbours (rejects
        it as an outlier) loses its energy, and each finer scale of the kernel networks lost more
        (kernel-real-v6 on val-real's classroom: the layers' frame means were 0.90 / 0.86 / 0.74 /
        0.70 of the reference's, scales 4..1). At the coarsest scale a 2^(N-1) x 2^(N-1) average
        of samples has already spread them, and the window's mean holds enough samples for a
        low-noise estimate; at finer scales both images are denoised, so their ratio is smooth.
        The coarser result is upsampled in the linear domain: bilinear weights on logarithms
        (the compositor's ``up(result_{i+1})``) give a value below the linear one wherever the
        coarse result varies (Jensen's inequality), a loss of 2-3 % a scale on the classroom.
        """
        k = self.config.energy_window
        if not k:
            return out
        if coarse is None and self.config.energy_window_coarsest:
            k = self.config.energy_window_coarsest
        x = torch.expm1(out.result).clamp_min(0.0)
        if coarse is not None:     # the coarser result, and x blurred alike: up(down(x))
            t = upsample2x(torch.expm1(coarse).clamp_min(0.0), size=size)
            like = low_pass(x)
        else:                      # the scale's own (accumulated) noisy input
            t, like = torch.expm1(features[:, ch.ILLUM]).clamp_min(0.0), None
        result = torch.log1p(renormalise_energy(x, t, k, self.config.energy_ratio_max, like))
        return ScaleOutput(result, out.intermediate, out.composited, out.a, out.alpha)

    def _domain_terms(self, domain: torch.Tensor | None, coarse_domain: torch.Tensor | None, has_coarse: bool,
                      size: tuple[int, int]) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """``(domain, a_gain)`` for :meth:`_combine_kernel`: the scale's (N, 2, h, w) surface domain
        (contiguous float32) and the (N, 1, h, w) compositor gain ``s(up(domain_{i+1}), domain_i)``
        (:func:`~fovden.model.filtering.domain_similarity`), or ``(None, None)`` where the network has
        no ``domain_mask`` or no domain was given. The gain keeps the upsampled coarser result,
        which averages 2^i x 2^i pixels of every class, out of a pixel whose class it barely holds
        (a slat of a blind one pixel wide, against the sky)."""
        if not self.config.reads_domain or domain is None:
            return None, None
        domain = domain.float().contiguous()
        if domain.shape[-2:] != size or domain.shape[1] != 2:
            raise ValueError(f"domain is {tuple(domain.shape)}, expected (N, 2, {size[0]}, {size[1]})")
        if not has_coarse:
            return domain, None
        if coarse_domain is None:
            coarse_domain = downsample2x(domain)
        a_gain = domain_similarity(upsample2x(coarse_domain.float(), size=size), domain).contiguous()
        return domain, a_gain

    @staticmethod
    def _fused_combine(*tensors: torch.Tensor | None):
        """The fused kernels' module if ``kernel_combine`` applies to these tensors, else None."""
        ts = [t for t in tensors if t is not None]
        if any(t.device.type != "cpu" or t.dtype != torch.float32 or t.requires_grad or t.shape[0] != 1
               for t in ts):
            return None
        return kernels.load()

    def _combine_direct(self, raw: torch.Tensor, features: torch.Tensor, coarse_up: torch.Tensor | None
                        ) -> ScaleOutput:
        """Direct prediction: ``f`` is log-illumination; blends in the log domain (module docstring)."""
        f = raw[:, ch.OUT_RGB]
        if self.config.residual_input:
            f = f + features[:, ch.ILLUM]                         # predict a correction of the noisy input
        if coarse_up is not None:
            a = torch.sigmoid(raw[:, ch.OUT_A])
            composited = f - a * low_pass(f) + a * coarse_up      # Vogels et al. 2018, Sec. 5
        else:
            a = torch.zeros_like(raw[:, ch.OUT_A])
            composited = f
        alpha = torch.sigmoid(raw[:, ch.OUT_ALPHA]) * features[:, ch.VALID]
        history = features[:, ch.HISTORY]
        result = composited + alpha * (history - composited)      # Hasselgren et al. 2020
        return ScaleOutput(result, f, composited, a, alpha)

    def _combine_kernel(self, raw: torch.Tensor, features: torch.Tensor, coarse_up: torch.Tensor | None,
                        domain: torch.Tensor | None = None, a_gain: torch.Tensor | None = None,
                        scale: int = 1, geo: torch.Tensor | None = None) -> ScaleOutput:
        """Kernel prediction: convex kernels and blends in the linear domain (module docstring).

        ``domain`` (N, 2, h, w) and ``a_gain`` (N, 1, h, w, or None at the coarsest scale), from
        :meth:`_domain_terms`: both kernels' taps are weighted by their domain similarity to the
        centre pixel (:func:`~fovden.model.filtering.apply_domain_kernel`) and the compositor
        weight ``a`` by ``a_gain``; None: the plain kernels (one domain everywhere). ``scale``
        (1 = finest) sets the band shrinkage's noise estimate (:meth:`_noise_variance`), which
        :meth:`_shrink_box` and :meth:`_shrink_gains` use. ``geo`` (N, 3, h, w, linear): the coarser result's
        joint bilateral upsampling (``NetworkConfig.coarse_geometry``), which the compositor and the band
        shrinkage then read in place of ``coarse_up`` within :meth:`_geometry_cap`'s bound; None: ``coarse_up``."""
        c = self.config
        k, kh = c.kernel_size, c.history_kernel_size
        n1, n2 = k * k, k * k + kh * kh
        shrink = (c.shrinks and coarse_up is not None) or c.shrink_box > 0.0
        illum = torch.expm1(features[:, ch.ILLUM]).clamp_min(0.0)          # (N, 3, h, w) linear
        coarse_lin = None if coarse_up is None else torch.expm1(coarse_up).clamp_min(0.0)
        lum = luminance(illum) if shrink else None
        x = torch.cat((illum, lum), dim=1) if shrink else illum           # + l for the shrinkage
        kw = dict(energy=True, spread=3) if shrink else {}
        if domain is None:
            f_lin = apply_kernel(x, raw[:, :n1], k, **kw)                   # Bako et al. 2017
        else:
            f_lin = apply_domain_kernel(x, raw[:, :n1], domain, k, **kw)
        if shrink:
            f_lin, w_sq, l_spread = f_lin                                   # sum_j w_j (l_j - l)^2
            f_lin = f_lin[:, :3]
        f_kernel = f_lin                                                    # the kernel's own result
        if shrink:
            var = self._noise_variance(lum, features, f_lin, w_sq, l_spread, scale)   # var_F, of F itself
            if c.shrink_box > 0.0:
                f_lin = self._shrink_box(illum, features, f_lin, var, domain, coarse_lin)
        if geo is not None and coarse_lin is not None:
            coarse_lin = self._geometry_cap(geo, coarse_lin, f_kernel)
        if coarse_up is not None:
            a = torch.sigmoid(raw[:, n2:n2 + 1])
            lp = low_pass(f_lin)
            b = band_gain_of(raw[:, n2 + 2:n2 + 3]) if c.band_gain else None
            if shrink:
                g_b, g_a = self._shrink_gains(f_lin, lp, coarse_lin, var)
                b = g_b if b is None else b * g_b
                a = 1.0 - (1.0 - a) * g_a
            if a_gain is not None:
                a = a * a_gain
            c_lin = f_lin - a * lp + a * coarse_lin                         # Vogels et al. 2018
            if b is not None:               # the detail band f - up(down(f)) scaled by b in [0, 1]
                c_lin = c_lin - (1.0 - b) * (f_lin - lp)
            c_lin = c_lin.clamp_min(0.0)
        else:
            a = torch.zeros_like(raw[:, n2:n2 + 1])
            c_lin = f_lin
        valid = features[:, ch.VALID]
        hist_lin = torch.expm1(features[:, ch.HISTORY]).clamp_min(0.0)
        if domain is None:
            h_lin, _ = apply_masked_kernel(hist_lin, raw[:, n1:n2], valid, kh)  # Hasselgren et al. 2020
        else:
            h_lin = apply_domain_kernel(hist_lin, raw[:, n1:n2], domain, kh, mask=valid, eps=MASKED_KERNEL_EPS)
        alpha = torch.sigmoid(raw[:, n2 + 1:n2 + 2]) * valid
        result_lin = c_lin + alpha * (h_lin - c_lin)
        return ScaleOutput(torch.log1p(result_lin), torch.log1p(f_lin), torch.log1p(c_lin), a, alpha)

    @staticmethod
    def _geometry_cap(geo: torch.Tensor, plain: torch.Tensor, f_kernel: torch.Tensor) -> torch.Tensor:
        """The coarse term the compositor reads with ``NetworkConfig.coarse_geometry``, per channel::

            coarse = min(J, max(up, BOX_CAP * F_kernel))

        ``J`` the joint bilateral upsampling of the coarser result (:func:`~fovden.model.filtering.joint_bilateral_upsample2x`),
        ``up`` its plain bilinear upsampling (``max(expm1(coarse_up), 0)``), ``F_kernel`` the scale's kernel
        result before the box step. ``J`` may darken a pixel (the lit wall's share of a straddling coarse
        pixel kept out of a tread's edge) as far as it likes, and lift it above ``up`` (a lit wall's edge
        pixel whose own coarse pixel is half tread) only up to twice what the kernel finds at the pixel
        itself, the box's cap (``BOX_CAP``) with the roles swapped. Why: uncapped, beside surfaces of
        near-black albedo (whose demodulated illumination is 50x the scene's and noisy) ``J`` picked a bright
        coarse tap whose own result was lifted the same way one scale down; over three scales the selection
        set's 1920x1080 staircase2 reached 1.13x the peak bound in frame 0 (with ``J <= 2 up`` still 1.05).

        Args / returns: (N, 3, h, w) linear.
        """
        return torch.minimum(geo, torch.maximum(plain, BOX_CAP * f_kernel))

    def _shrink_gains(self, f_lin: torch.Tensor, lp: torch.Tensor, coarse_lin: torch.Tensor,
                      var: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The band shrinkage's gains ``(g_b, g_a)`` (``NetworkConfig.shrink_detail`` / ``shrink_coarse``).

        The filtered result's noise variance is ``var_F = var_in * sum_j w_j^2`` (the input's
        variance at the pixel, :func:`~fovden.model.filtering.input_variance`, taken as constant over
        the kernel's window; for one-sample pixels the variance of the luminance under the kernel,
        :meth:`_noise_variance`), and with the luminances of the detail band
        ``D = F - low_pass(F)`` and of the coarse difference ``E = low_pass(F) - max(expm1(coarse), 0)``::

            g_b = D^2 / (D^2 + shrink_detail * var_F)      b -> b g_b
            g_a = E^2 / (E^2 + shrink_coarse * var_F)      a -> 1 - (1 - a) g_a

        (:func:`~fovden.model.filtering.band_shrinkage`; a lambda of 0 gives the gain 1). Why: the
        mottling on diffuse walls is the finer scales' own filtered noise at their scale (BENCHMARKS.md,
        "Where the wall blotches come from"), which the network's b and a keep; a band or a
        departure from the coarser result that its noise explains is dropped, one well above it kept.

        Args: (N, 3, h, w) f_lin (after :meth:`_shrink_box` where it is on), lp = low_pass(f_lin),
        coarse_lin; var (N, 1, h, w) var_F (:meth:`_noise_variance`, of the kernel's own result).
        Returns: two (N, 1, h, w) gains in [0, 1].
        """
        c = self.config
        one = torch.ones_like(var)
        g_b = band_shrinkage(luminance(f_lin - lp), var, c.shrink_detail) if c.shrink_detail > 0 else one
        g_a = band_shrinkage(luminance(lp - coarse_lin), var, c.shrink_coarse) if c.shrink_coarse > 0 else one
        return g_b, g_a

    def _noise_variance(self, lum: torch.Tensor, features: torch.Tensor, f_lin: torch.Tensor, w_sq: torch.Tensor,
                        l_spread: torch.Tensor, scale: int) -> torch.Tensor:
        """The (N, 1, h, w) noise variance of a scale's filtered result, ``var_F = var_in * sum_j w_j^2``
        (:meth:`_shrink_gains`; :func:`~fovden.model.filtering.input_variance`, the one-sample pixels'
        the variance of the luminance under the kernel, ``sum_j w_j (l_j - l)^2 - (lum(F) - l)^2``, about
        the centre's ``l`` so that a flat window gives 0; ``l_spread`` is the first sum)."""
        window_var = (l_spread - (luminance(f_lin) - lum).square()).clamp_min(0.0)
        return input_variance(lum, features[:, ch.RELSTD], features[:, ch.LENGTH], window_var,
                              scale, self.config.shrink_n_max) * w_sq

    def _shrink_box(self, illum: torch.Tensor, features: torch.Tensor, f_lin: torch.Tensor, var: torch.Tensor,
                    domain: torch.Tensor | None, coarse_lin: torch.Tensor | None) -> torch.Tensor:
        """The shrinkage towards the input's edge-stopped box mean (``NetworkConfig.shrink_box``, lambda_t)::

            T = min(edge_stopped_box_mean(illum, normal, depth, domain, k), max(F, U))   (per channel)
            E = lum(F - T)     g = E^2 / (E^2 + lambda_t var_F)     F -> T + g (F - T)

        at every scale, before the compositor. ``T`` is the k x k (``kernel_size``) mean of the scale's
        input over the taps on the centre pixel's surface (SVGF's normal and depth weights and the
        surface domain, :func:`~fovden.model.filtering.edge_stopped_box_mean`): the lowest-variance
        average of the taps the kernel reads that does not cross a geometric edge. ``var_F`` is the
        kernel result's noise (:meth:`_noise_variance`). Why: on sparse 1-spp input (a scene lit
        through a door) the kernels, trained on denser content, stay close to the identity, and at
        the coarsest scale single coarse pixels (8 x 8 frame pixels) stand out as blotches that every
        finer scale keeps (the band shrinkage takes them to the coarser result, whose own noise is
        then the floor). Where the kernel's result departs from the box mean by what its noise
        explains, the box mean is taken; an edge or a highlight well above the noise keeps the
        kernel's result.

        The cap ``U`` is ``BOX_CAP`` (2) times the coarser scale's result, at the coarsest scale times
        the scale's own input: the box may lift a pixel above the kernel's result only up to twice
        what the coarser, already filtered scale (or the pixel's own 8 x 8 average) holds there.
        Why: the accumulated input keeps a firefly for many frames (a 1-spp sample of 6274 against a reference of 3 in the selection set's 1920 x
        1080 dining room, frame 0), the kernels learned to weigh it down, but its window's variance
        makes ``var_F`` large, so ``g`` went to 0 and the box mean brought it back (frame 2: 3.19x
        the peak bound); and at the coarsest scale the box's 5 x 5 taps (40 frame pixels) carried
        light 20 px into black escaped pixels (5.83x, foveated). With the cap 0.88 / 0.81, under
        kernel-real-v13's own 0.90 / 0.82, and the selection set's six-key mean JOD 5.943 against
        5.933 without it (BENCHMARKS.md, session 18).

        Args: illum (N, 3, h, w) the scale's linear input illumination; features (N, C, h, w); f_lin
        (N, 3, h, w) the kernel's result; var (N, 1, h, w) its var_F; domain (N, 2, h, w) or None;
        coarse_lin (N, 3, h, w) the upsampled coarser result, linear, or None at the coarsest scale.
        Returns: (N, 3, h, w), between T and F per pixel.
        """
        t = edge_stopped_box_mean(illum, features[:, ch.NORMAL], features[:, ch.DEPTH], domain,
                                  self.config.kernel_size)
        cap = BOX_CAP * (illum if coarse_lin is None else coarse_lin)                          # U
        t = torch.minimum(t, torch.maximum(f_lin, cap))
        g = band_shrinkage(luminance(f_lin - t), var, self.config.shrink_box)
        return t + g * (f_lin - t)

    def forward(self, pyramid: list[torch.Tensor], detach_coarse: bool = False,
                domains: list[torch.Tensor] | None = None) -> list[ScaleOutput]:
        """Run every scale at its full size (training, ``--full``).

        Args:
            pyramid: ``[scale1, ..., scaleN]`` compressed features from
                :func:`fovden.model.features.feature_pyramid`.
            detach_coarse: feed each finer scale its coarser result cut from the autograd
                graph, so a scale's UNet learns only from its own output's loss (training:
                ``fovden train --detach-coarse``). The values are the same either way.
            domains: ``[scale1, ..., scaleN]`` (N, 2, h_i, w_i) surface domains
                (:func:`fovden.model.features.domain_pyramid`), read with ``config.domain_mask``;
                None: one domain everywhere.

        Returns:
            ``[out_scale1, ..., out_scaleN]`` (index 0 = finest).
        """
        outs: list[ScaleOutput | None] = [None] * self.n_scales
        coarse = None
        for scale in range(self.n_scales, 0, -1):
            dom = None if domains is None else domains[scale - 1]
            cdom = None if domains is None or scale == self.n_scales else domains[scale]
            out = self.run_scale(scale, pyramid[scale - 1], coarse, domain=dom, coarse_domain=cdom)
            outs[scale - 1] = out
            coarse = out.result.detach() if detach_coarse else out.result
        return outs  # type: ignore[return-value]


#: ``b = sigmoid(BAND_GAIN_SCALE * logit + BAND_GAIN_OFFSET)`` (:func:`band_gain_of`).
BAND_GAIN_SCALE = 4.0
BAND_GAIN_OFFSET = 3.0


def band_gain_of(logit: torch.Tensor) -> torch.Tensor:
    """The detail band gain ``b = sigmoid(4 logit + 3)`` in (0, 1) (``NetworkConfig.band_gain``).

    Logit 0 (the zero-initialised head row of :func:`with_band_gain`) gives b = 0.953: the
    compositor of Vogels et al. 2018 with 5 % of the detail band taken off; b -> 0 drops the
    scale's own detail band, leaving ``a up(coarse) + (1 - a) up(down(f))``. Why this form: a
    first form, ``min(2 sigmoid(logit), 1)``, started at b = 1 exactly but has no gradient above
    it, and in training (from kernel-real-v6, lr 5e-4) scales 2 and 3 drifted there within 100
    steps and stayed at b = 1; the factor 4 lets the head row, trained at the run's learning rate
    (Adam moves a weight by about the learning rate a step), move b as far as a kernel logit moves.
    """
    return torch.sigmoid(BAND_GAIN_SCALE * logit + BAND_GAIN_OFFSET)


def with_band_gain(model: MultiScaleDenoiser) -> MultiScaleDenoiser:
    """A copy of a kernel network without the detail band gain that has it, computing nearly the same.

    Every weight is copied; each UNet's 1x1 head gets one more output row (``compositor.b``, the
    last output channel) with zero weights and bias: logit 0, so b = 0.953 (:func:`band_gain_of`)
    everywhere, and the outputs are the old network's with 5 % of each finer scale's detail band
    taken off. The warm start of ``fovden train --init W --band-gain``.
    """
    c = model.config
    if c.band_gain:
        raise CheckpointError("the network already has the detail band gain")
    new = MultiScaleDenoiser(dataclasses.replace(c, band_gain=True, output_channels=None))   # kernel only
    new = new.to(next(model.parameters()).device)
    old_state, state = model.state_dict(), new.state_dict()
    for key, value in state.items():
        src = old_state[key]
        if src.shape == value.shape:
            state[key] = src.clone()
            continue
        # unets.<i>.head.weight: (out, in, 1, 1) / head.bias: (out,), one more output row
        if not (key.endswith(("head.weight", "head.bias")) and src.shape[0] + 1 == value.shape[0]):
            raise CheckpointError(f"{key}: cannot map {tuple(src.shape)} to {tuple(value.shape)}")
        w = torch.zeros_like(value)
        w[:src.shape[0]] = src
        state[key] = w
    new.load_state_dict(state)
    return new.train(model.training)


def _with_input_column(model: MultiScaleDenoiser, config: NetworkConfig, index: int) -> MultiScaleDenoiser:
    """A network of ``config`` with ``model``'s weights and one more, zero, input column at
    ``index`` of each scale's first convolution (the channels behind it move up by one)."""
    new = MultiScaleDenoiser(config).to(next(model.parameters()).device)
    old_state, state = model.state_dict(), new.state_dict()
    for key, value in state.items():
        src = old_state[key]
        if src.shape == value.shape:
            state[key] = src.clone()
            continue
        # unets.<i>.enc.0.0.weight: (out, in, 3, 3), in = features (+ coarse)
        if not (key.endswith("enc.0.0.weight") and src.shape[1] + 1 == value.shape[1]):
            raise CheckpointError(f"{key}: cannot map {tuple(src.shape)} to {tuple(value.shape)}")
        w = torch.zeros_like(value)
        w[:, :index] = src[:, :index]                     # the features before the new one
        w[:, index + 1:] = src[:, index:]                 # the rest (coarse.R/G/B), one column later
        state[key] = w
    new.load_state_dict(state)
    return new.train(model.training)


def with_history_length(model: MultiScaleDenoiser) -> MultiScaleDenoiser:
    """A copy of a network without the ``history.length`` feature that has it, computing the same.

    Every weight is copied; each scale's first convolution gets one more input column, at the new
    channel's position (after ``history.valid``, so the coarse channels behind it move up by one),
    and that column is zero: the new input contributes nothing until training changes it, and
    the outputs equal the old network's (to float rounding of the convolutions' sums). The warm
    start of ``fovden train --init W --history-length``.
    """
    c = model.config
    if c.history_length:
        raise CheckpointError("the network already has the history length feature")
    config = dataclasses.replace(c, history_length=True, feature_channels=None)
    return _with_input_column(model, config, len(ch.FEATURE_CHANNELS_NO_LENGTH))


def with_input_std(model: MultiScaleDenoiser) -> MultiScaleDenoiser:
    """A copy of a network with the accumulated input but without ``accum.relstd`` that reads it,
    computing the same: as :func:`with_history_length`, a zero input column at the new channel's
    position (after ``history.length``). The warm start of ``fovden train --init W --input-std``.
    """
    c = model.config
    if c.input_std:
        raise CheckpointError("the network already reads accum.relstd (input_std)")
    if not c.accumulate_input:
        raise CheckpointError("accum.relstd (--input-std) needs a network that filters the accumulated input "
                              "(--accumulate-input)")
    config = dataclasses.replace(c, input_std=True, feature_channels=None)
    return _with_input_column(model, config, len(ch.FEATURE_CHANNELS))


# ----------------------------------------------------------------------------- checkpoints

def save_checkpoint(path: str | os.PathLike, model: MultiScaleDenoiser, meta: dict[str, Any] | None = None,
                    extra: dict[str, Any] | None = None) -> None:
    """Write weights + config (+ ``meta`` record, + ``extra`` e.g. optimizer state) atomically."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta": meta or {},
    }
    if extra:
        payload.update(extra)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Load and check a checkpoint's envelope (format, version); raise CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: weights file not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # corrupt / not a torch file
        raise CheckpointError(f"{path}: not a readable fovden weights file ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a fovden weights file (no '{CHECKPOINT_FORMAT}' header)")
    version = payload.get("format_version")
    if version != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: weights format version {version} is not supported "
                              f"(this fovden reads version {CHECKPOINT_VERSION})")
    return payload


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu"
                    ) -> tuple[MultiScaleDenoiser, dict[str, Any]]:
    """Rebuild the network from a checkpoint alone; returns ``(model in eval mode, payload)``."""
    payload = read_checkpoint(path)
    try:
        config = NetworkConfig.from_dict(payload["config"])
        model = MultiScaleDenoiser(config)
    except CheckpointError as exc:
        raise CheckpointError(f"{path}: {exc}") from None
    except (KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: malformed network config ({exc})") from None
    given, expected = set(payload["state_dict"]), set(model.state_dict())
    missing, unexpected = sorted(expected - given), sorted(given - expected)
    if missing or unexpected:
        raise CheckpointError(f"{path}: weights do not fit the network of its config "
                              f"(missing {len(missing)} tensors, e.g. {missing[:2]}; unexpected {unexpected[:2]})")
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[1:2]
        raise CheckpointError(f"{path}: weights do not fit the network of its config: {first}") from None
    return model.to(device).eval(), payload


def default_weights_path() -> Path:
    """The weights shipped inside the package (``fovden/weights/default.pt``)."""
    return Path(__file__).resolve().parent.parent / "weights" / "default.pt"
