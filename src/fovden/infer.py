"""Foveated inference: the stateful per-frame denoiser an engine or script calls.

Per frame (Milef & Kalantari 2021, Sec. 2.1 and 3):

1. reproject the previous *final* output by the motion vectors and test its validity
   (:mod:`fovden.warp`), and for a network with ``history_length`` carry the per-pixel history
   length n (nearest previous pixel, +1, 1 where invalid; kept at full resolution in the state);
   build the features and their pyramid (:mod:`fovden.model.features`) of the whole frame, so
   every layer's crop reads the same history channels as the full run;
2. compute layer 4 (coarsest) over the whole frame; then layers 3, 2, 1 only over their
   *computed region*: the core box of the foveation model (:meth:`FoveationLayout.core_box`,
   widened by one pixel for the bilinear upsampling footprint, and by whatever the next
   finer layer needs from it) plus the network's context halo
   (:attr:`MultiScaleDenoiser.halo`), each scale fed the next coarser result over the matching
   region. Nothing outside that region is computed at a layer;
3. composite coarse to fine with the smoothstep weights, in the log-illumination domain,
   upsampling each layer bilinearly, then re-modulate with the full-resolution albedo (so
   the periphery keeps the noise-free texture detail of the G-buffer).

Within the part of layer i's core box that the halo covers, every value equals the
non-foveated run of the same network (up to float rounding): tests/test_infer.py proves it.

Steps 1, 2 (each scale's UNet and combine) and 3 are the stages of a :class:`Backend`:
:class:`TorchBackend` (PyTorch ops, any device and batch) or :class:`FusedBackend` (the fused
CPU kernels of :mod:`fovden.kernels`, batch 1), the same values to float rounding
(tests/test_fused.py). :meth:`FoveatedDenoiser._backend` picks one per frame; the denoiser keeps
the history between frames in one layout for both (the pixel-interleaved history state, see
:class:`Backend`).

Boxes are ``(x0, y0, x1, y1)``, half-open, in the pixels of the layer they belong to.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import torch
import torch.nn.functional as F

from .errors import FovdenError
from .boxes import Box, box_area, expand_box  # noqa: F401 (box_area re-exported)
from .foveation import Display, FoveationLayout, layer_scale, layer_size, make_layout, parse_display
from . import kernels
from .model.channels import HISTORY_LENGTH_MAX
from .model.features import (BLANK_ALBEDO, accumulate_input, autoexposure, domain_pyramid, surface_domain, relative_std, compress, demodulate, demodulation_factor, unmodulated_albedo, frame_depth_scale, linear_features,
                             to_radiance)
from .model.filtering import BOX_DEPTH_SIGMA, JBU_FLOOR, joint_bilateral_upsample2x
from .model.network import MultiScaleDenoiser, default_weights_path, load_checkpoint
from .pyramid import build_pyramid, downsample_to_layer
from .runtimes import make_runtime
from .sequence import LAYERS, sanitize_layer
from .warp import DEPTH_REL_TOL, NORMAL_COS_TOL, reproject, reproject_history_length

FRAME_LAYERS = ("color", "albedo", "normal", "depth", "motion")   # channels: fovden.sequence.LAYERS

#: Default context (pixels at each layer's resolution) computed around layers 1..N-1's exact
#: boxes: none, as in the paper (finer layers are computed "only within" their eccentricities).
#: The network's receptive radius (``MultiScaleDenoiser.halo``, 32 px; ``halo=model.halo`` or
#: ``--halo 32``) makes every exact box equal the full run; with 0 the UNets zero-pad at the box
#: edges instead. Measured (BENCHMARKS.md, "Halo"): on the 4 validation scenes relMSE 0.05300 vs
#: 0.05309 and FovVideoVDP 7.120 vs 7.120; at 1080p relMSE 2e-10 against the exact result (largest
#: pixel deviation 0.7 %), for 8.38x instead of 6.33x fewer pixels at the centre.
DEFAULT_HALO = 0

#: Largest finite float16. What a float16 history changes (``half_history=True``, the default;
#: ``--fp32-history`` keeps float32): radiance and depth / the frame's mean depth are rounded to
#: 11 significant bits (relative error <= 2^-11 = 0.05 %) and saturate at this value; normals
#: keep ~3 decimals. Measured in BENCHMARKS.md ("History precision").
HALF_MAX = 65504.0


class Demodulation:
    """A frame's (N, 3, H, W) demodulation factor ``d`` (:func:`fovden.model.features.demodulation_factor`:
    albedo + eps, 1 + eps where the ray escaped), computed on first use of :attr:`tensor`.

    The PyTorch backend has ``d`` from its features already (:meth:`of`); the fused kernels never
    write it, so there it is computed only if a layer's own radiance is asked for
    (:attr:`LayerResult.radiance`), from the frame's own albedo with the blank-albedo rule
    (:func:`fovden.model.features.unmodulated_albedo`) applied first where ``blank_rule``.
    """

    __slots__ = ("_albedo", "_depth", "_eps", "_value", "_blank_rule")

    def __init__(self, albedo: torch.Tensor | None, depth: torch.Tensor | None, eps: float,
                 value: torch.Tensor | None = None, blank_rule: bool = False):
        self._albedo, self._depth, self._eps, self._value = albedo, depth, eps, value
        self._blank_rule = blank_rule

    @classmethod
    def of(cls, value: torch.Tensor) -> "Demodulation":
        """An already computed (N, 3, H, W) factor."""
        return cls(None, None, 0.0, value)

    @property
    def tensor(self) -> torch.Tensor:
        """(N, 3, H, W) float32 ``d``; the frame's albedo and depth are dropped once it is computed."""
        if self._value is None:
            albedo = unmodulated_albedo(self._albedo, self._depth) if self._blank_rule else self._albedo
            self._value = demodulation_factor(albedo, self._depth, self._eps)
            self._albedo = self._depth = None
        return self._value


class LayerResult:
    """One layer's own output for a frame.

    Attributes:
        scale: layer index, 1 (finest) .. 4.
        log_illum: (1, 3, h, w) denoised log-illumination over ``box``.
        radiance: (1, 3, h, w) the same re-modulated by the layer's downsampled albedo; computed
            on first access from ``demod`` (the frame's full-resolution :class:`Demodulation`)
            unless given, in the scene's units (``log_illum`` is in the input exposure's, ``exposure``).
        box: the exact (core) region of this layer that ``log_illum`` covers, layer pixels.
        computed: the region the UNet actually ran on (box + halo, clipped), layer pixels.
        size: ``(width, height)`` of the whole layer.
    """

    def __init__(self, scale: int, log_illum: torch.Tensor, radiance: torch.Tensor | None, box: Box,
                 computed: Box, size: tuple[int, int], demod: Demodulation | None = None, exposure: float = 1.0):
        self.scale, self.log_illum, self.box, self.computed, self.size = scale, log_illum, box, computed, size
        self._radiance, self._demod, self._exposure = radiance, demod, exposure

    @property
    def radiance(self) -> torch.Tensor:
        if self._radiance is None:
            s = layer_scale(self.scale)
            x0, y0, x1, y1 = self.box
            demod = self._demod.tensor
            h, w = demod.shape[-2:]
            d = downsample_to_layer(demod[..., y0 * s:min(h, y1 * s), x0 * s:min(w, x1 * s)], self.scale)
            self._radiance = (to_radiance(self.log_illum.float(), d) / self._exposure).contiguous()
        return self._radiance

    def __repr__(self) -> str:
        return f"LayerResult(scale={self.scale}, box={self.box}, computed={self.computed}, size={self.size})"


@dataclass
class DenoiseResult:
    """Output of one :meth:`FoveatedDenoiser.__call__`.

    Attributes:
        radiance: (1, 3, H, W) denoised linear HDR radiance.
        layers: scale -> :class:`LayerResult` (layers not computed this frame are absent).
        layout: the frame's :class:`FoveationLayout` (None in full mode).
        timings_ms: wall time per stage ("prepare", "layer4".."layer1", "composite", "total").
    """

    radiance: torch.Tensor
    layers: dict[int, LayerResult]
    layout: FoveationLayout | None
    timings_ms: dict[str, float] = field(default_factory=dict)


# ------------------------------------------------------------------------------- box helpers

def union_box(a: Box | None, b: Box | None) -> Box | None:
    """Smallest box containing both (None is the empty box)."""
    if a is None:
        return b
    if b is None:
        return a
    return (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))


def coarser_box(box: Box, size_coarse: tuple[int, int]) -> Box:
    """The layer-(i+1) pixels under a layer-i box: floor/ceil of half, clipped."""
    x0, y0, x1, y1 = box
    return (x0 // 2, y0 // 2, min(size_coarse[0], -(-x1 // 2)), min(size_coarse[1], -(-y1 // 2)))


def crop(x: torch.Tensor, box: Box) -> torch.Tensor:
    """``x[..., y0:y1, x0:x1]`` for an NCHW tensor."""
    return x[..., box[1]:box[3], box[0]:box[2]]


def sub_box(inner: Box, outer: Box) -> Box:
    """``inner`` expressed relative to ``outer``'s origin."""
    return (inner[0] - outer[0], inner[1] - outer[1], inner[2] - outer[0], inner[3] - outer[1])


# ---------------------------------------------------------------------------------- backends

@dataclass
class FrameFeatures:
    """What :meth:`Backend.features` computes for a frame, for the UNets and :meth:`Backend.finish`.

    Attributes:
        per_scale: scale -> (N, C, h, w) log-compressed features over the scale's computed box
            (C = 10, or 11 with ``history_length``), None where the scale is skipped.
        demod: the frame's :class:`Demodulation` (full resolution).
        depth_scale: the frame's mean depth (:func:`fovden.model.features.frame_depth_scale`; of a
            batch, its first frame's); the new history state keeps depth divided by it.
        length: (N, 1, H, W) float32 this frame's history length n, for the new state; None
            for a network without ``history_length`` (the state then keeps 0).
        acc: this frame's accumulated noisy input (:func:`fovden.model.features.accumulate_input`)
            of a network with ``accumulate_input``, as kept for the next frame (:func:`keep_acc`,
            (N, H, W, 4); :attr:`FoveatedDenoiser.accumulated_input`); else None.
        domains: scale -> (N, 2, h, w) surface domain over the scale's computed box, as
            ``per_scale`` (:func:`fovden.model.features.domain_pyramid` cropped; None where the
            scale is skipped) of a network with ``domain_mask``; None: none to respect (the network
            has no mask, or every pixel of the frame is an ordinary surface).
        exposure: the input exposure ``k`` the frame was read with (``NetworkConfig.exposure_key``;
            :meth:`FoveatedDenoiser.__call__` sets it on the first frame of a history): the network
            sees ``k * color``, the history state and ``acc`` are kept in those units, and stage 3
            hands the radiance out divided by ``k``.
        guides: scale -> (1, 5, h, w) :func:`composite_guides`' values as the fused ``prepare`` wrote them
            for a foveated frame with ``composite_geometry`` (kernels v63); empty: stage 3 builds them.
    """

    per_scale: dict[int, torch.Tensor | None]
    demod: Demodulation
    depth_scale: float
    length: torch.Tensor | None
    acc: torch.Tensor | None = None
    domains: dict[int, torch.Tensor | None] | None = None
    exposure: float = 1.0
    guides: dict[int, torch.Tensor] = field(default_factory=dict)


def any_domain(domains: dict[int, torch.Tensor | None] | None, regions) -> dict[int, torch.Tensor | None] | None:
    """``domains`` (:attr:`FrameFeatures.domains`), or None where the frame holds ordinary surfaces
    only and there is nothing to mask: checked at the coarsest scale, computed over the whole layer,
    whose 2x2 means are > 0 wherever any pixel under them is escaped or blank (1/64 of the pixels)."""
    if domains is None:
        return None
    return domains if bool(domains[max(regions)].any()) else None


def composite_guides(albedo: torch.Tensor, normal: torch.Tensor, depth: torch.Tensor, depth_scale: float,
                     n_scales: int, steps: int) -> dict[int, torch.Tensor]:
    """The geometry that :func:`geometry_composite` upsamples into: scale -> (N, 5, h_i, w_i)
    ``[normal.X, normal.Y, depth / depth_scale, escaped, blank]`` of the whole frame at scales ``n - 1``
    down to ``n - steps``, the 2x2-mean pyramid (:func:`fovden.pyramid.build_pyramid`) of the
    full-resolution G-buffer and surface domain: what the network's features and domains hold at those
    scales (:func:`fovden.model.features.linear_features`, :func:`~fovden.model.features.domain_pyramid`).

    Args:
        albedo: (N, 3, H, W) the frame's own; normal: (N, 3, H, W) camera space; depth: (N, 1, H, W);
        depth_scale: the frame's.
    """
    g = torch.cat((normal[:, 0:2], depth * (1.0 / depth_scale), surface_domain(albedo, depth)), dim=1)
    pyr = build_pyramid(g, n_scales - 1)
    return {i: pyr[i - 1] for i in range(n_scales - steps, n_scales)}


def jbu_log_torch(coarse_log: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:
    """:func:`geometry_composite`'s upsampling step as PyTorch ops: ``log1p(J)``, ``J`` the joint
    bilateral upsampling (:func:`fovden.model.filtering.joint_bilateral_upsample2x`, linear domain,
    with the surface-domain term, bilinear geometry where the ray escaped) of
    ``max(expm1(coarse_log), 0)`` guided by ``guide`` (:func:`composite_guides`'s)."""
    lin = torch.expm1(coarse_log.float()).clamp_min(0.0)
    return torch.log1p(joint_bilateral_upsample2x(lin, guide[:, 0:2], guide[:, 2:3], guide[:, 3:5],
                                                  escaped_bilinear=True))


def escaped_log_input(f: dict[str, torch.Tensor], feats: "FrameFeatures", cfg) -> torch.Tensor:
    """(N, 3, H, W) ``log1p(k color / (1 + eps))``: the log-illumination whose re-modulation by an escaped
    pixel's ``d = 1 + eps`` is its own input ``color`` (``NetworkConfig.escaped_input``,
    ``composite_escaped_input``; ``k`` the input exposure)."""
    return torch.log1p(f["color"] * (feats.exposure / (1.0 + cfg.demod_eps)))


def escaped_radiance(f: dict[str, torch.Tensor], feats: "FrameFeatures", cfg) -> torch.Tensor:
    """(N, 3, H, W) ``max(k color / (1 + eps), 0) (1 + eps)``: an escaped pixel's re-modulated output under
    ``NetworkConfig.escaped_input``, its own input (in the input exposure's units, as the state keeps it):
    what ``max(expm1(escaped_log_input), 0) d`` gives to float rounding, without the round trip through the
    log domain (kernels v71 and later compute the same in ``composite_finish``)."""
    e = 1.0 + cfg.demod_eps
    return (f["color"] * (feats.exposure / e)).clamp_min(0.0) * e


def blank_pixels(f: dict[str, torch.Tensor]) -> torch.Tensor:
    """(N, 1, H, W) bool: the hits whose own albedo is below :data:`BLANK_ALBEDO` in every channel (emitters,
    black BSDFs: the blank-albedo rule's pixels, :func:`fovden.model.features.unmodulated_albedo`; the surface
    domain's ``blank`` class at scale 1)."""
    return (f["depth"] > 0) & (f["albedo"] < BLANK_ALBEDO).all(dim=1, keepdim=True)


def blank_radiance(feats: "FrameFeatures") -> torch.Tensor:
    """(N, 3, H, W) float32: this frame's accumulated input as kept (:func:`keep_acc`, in the input exposure's
    units), the radiance of a blank-albedo pixel with ``NetworkConfig.blank_input``."""
    return feats.acc[..., 0:3].permute(0, 3, 1, 2).float()


def geometry_composite(layers: dict[int, "LayerResult"], layout: FoveationLayout, guides: dict[int, torch.Tensor],
                       steps: int, jbu) -> tuple[torch.Tensor, int]:
    """The first ``steps`` coarse-to-fine steps of the foveated composite at the layers' own resolutions,
    with geometry-aware upsampling (``NetworkConfig.composite_geometry``)::

        C_n = result_n                                   (the whole coarsest layer)
        C_i = lerp(JBU(C_{i+1}), result_i, w_i)          i = n - 1 .. n - steps

    ``JBU`` = ``jbu(C, guides[i])``: log1p of the joint bilateral 2x upsampling of the linear composite
    on scale i's normal, depth and surface domain (Kopf et al. 2007, with SVGF's edge-stopping functions;
    the weights of the network's coarse term, :func:`fovden.model.filtering.joint_bilateral_upsample2x`;
    where the ray escaped the geometry term is 1, the domain term alone keeps sky and surfaces apart:
    an escaped pixel has no surface to match, and the environment's own edges, a sky line over a black
    ground, would otherwise be spread as far as the escaped region reaches), so that in the
    periphery, where the coarse layers are all there is, a lit wall's illumination does not spread over
    the object in front of it (plain bilinear upsampling from layer n blurs every silhouette over
    ``s_n`` = 8 frame pixels); ``w_i`` :meth:`fovden.foveation.FoveationLayout.layer_weight`, layer i's
    smoothstep weight at its own pixel centres, applied over its box. The remaining layers
    (``n - steps - 1`` .. 1) are blended as before, at full resolution, on the bilinear upsampling
    of the returned ``C``.

    Args:
        layers: scale -> :class:`LayerResult` (log-illumination; layer n whole).
        guides: :func:`composite_guides`'s.
        jbu: ``(coarse_log (1, 3, hc, wc), guide (1, 5, h, w)) -> (1, 3, h, w)`` log-illumination:
            :func:`jbu_log_torch` or the fused kernels' ``joint_bilateral_up``.

    Returns:
        ``(C, b)``: (1, 3, h_b, w_b) float32 log-illumination over the whole layer b = n - steps.
    """
    n = layout.n_layers
    out = layers[n].log_illum.float()
    for i in range(n - 1, n - 1 - steps, -1):
        out = jbu(out, guides[i])
        lr = layers.get(i)   # present only where layer i's region meets the frame
        if lr is not None:
            x0, y0, x1, y1 = lr.box
            wgt = layout.layer_weight(i, lr.box, device=out.device)
            win = out[..., y0:y1, x0:x1]
            out[..., y0:y1, x0:x1] = torch.lerp(win, lr.log_illum.float(), wgt)
    return out, n - steps


def drop_non_finite(planar: torch.Tensor) -> torch.Tensor:
    """The finite-history rule, in place on the planar (N, 8, H, W) ``[radiance, depth / scale,
    normal, n]`` of a new history state (both backends; the fused one in ``composite_finish``).

    A pixel with any non-finite value among its first 7 channels (a NaN / Inf that reached the
    network, e.g. through ``FoveatedDenoiser(sanitize=False)``) is **selected** to all zeros, not
    multiplied (``0 * NaN`` is NaN): radiance 0 in the output, and in the history an escaped,
    normal-less pixel of length 0, which the next frame's depth / normal test rejects as a
    disocclusion. So a bad frame never reaches a later frame through the history, neither as a
    UNet feature nor in the temporal blend.
    """
    bad = ~torch.isfinite(planar[:, 0:7]).all(dim=1, keepdim=True)
    return planar.masked_fill_(bad, 0.0)   # unconditional: no host sync on a GPU


def keep_acc(acc: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """The accumulated input (N, 3, H, W) as kept between frames: (N, H, W, 4) pixel-interleaved
    ``[RGB, 0]``, or ``[RGB, rms]`` of an (N, 4, H, W) accumulated input with its moments
    (``NetworkConfig.input_std``) (as the history state, one load a tap) in the history's ``dtype`` (float16
    saturating at :data:`HALF_MAX`), non-finite values 0 (the finite-history rule of
    :func:`drop_non_finite`: the next frame's history is rejected there, and the accumulation
    restarts from that frame's input exactly). The fused ``prepare`` writes the same."""
    n, _, h, w = acc.shape
    kept = acc.new_zeros(n, h, w, 4, dtype=dtype)
    acc = acc.nan_to_num(nan=0.0, posinf=0.0, neginf=0.0)
    if dtype == torch.float16:
        acc = acc.clamp_max(HALF_MAX)
    kept.permute(0, 3, 1, 2)[:, 0:acc.shape[1]].copy_(acc)
    return kept


class Backend:
    """The per-frame stages of :class:`FoveatedDenoiser`, on one kind of ops.

    Two backends compute the same values (to float rounding, ``tests/test_fused.py``):
    :class:`TorchBackend` (PyTorch ops, any device and batch; the ops training uses) and
    :class:`FusedBackend` (the fused CPU kernels of :mod:`fovden.kernels`, batch 1). The
    denoiser picks one per frame (:meth:`FoveatedDenoiser._backend`) and keeps the history
    between frames in one layout for both: the **history state**, a contiguous pixel-interleaved
    (N, H, W, 8) tensor of :attr:`FoveatedDenoiser.history_dtype` holding, per pixel,
    ``[radiance RGB, depth / depth_scale, normal XYZ, n]`` (n the history length,
    :func:`fovden.warp.reproject_history_length`, 0 for a network without ``history_length``;
    float16 saturating at :data:`HALF_MAX`).

    Stages, in order:

    1. :meth:`features`: warp the previous state, test validity, carry the history length, and
       build each scale's features over its computed box;
    2. :meth:`run_scale` per scale, coarse to fine (:meth:`FoveatedDenoiser._run_layers`);
    3. :meth:`finish`: composite, re-modulate, and pack the next history state.

    Attributes:
        model: the network (its ``config`` decides the features, demodulation and history length).
        channels_last: feed the UNets channels-last tensors.
        autocast: device type to run the UNets under float16 autocast on (``"cuda"`` with
            ``half=True``), or None for float32.
    """

    #: run_scale's ``fused`` flag: the kernel-prediction combine in the fused kernels
    fused_combine = False

    def __init__(self, model: MultiScaleDenoiser, channels_last: bool, autocast: str | None = None,
                 unets=None):
        self.model, self.channels_last, self.autocast = model, channels_last, autocast
        #: what runs the UNets (:mod:`fovden.runtimes`), None: the model's own PyTorch UNets
        self.unets = unets

    def accepts(self, f: dict[str, torch.Tensor]) -> bool:
        """Whether this backend can run the frame ``f`` (:meth:`FoveatedDenoiser._frame_to_device`'s)."""
        return True

    def features(self, f: dict[str, torch.Tensor], prev: torch.Tensor | None, prev_scale: float,
                 regions: dict[int, tuple[Box | None, Box | None]], prev_acc: torch.Tensor | None = None,
                 state_dtype: torch.dtype = torch.float16, exposure: float = 1.0) -> FrameFeatures:
        """Stage 1. ``prev``: the history state (N, H, W, 8) as stored, or None (first frame, cut);
        ``prev_scale``: the depth scale its depth is divided by; ``regions``: scale ->
        ``(exact, computed)`` boxes (:meth:`FoveatedDenoiser.regions`); ``prev_acc``: the previous
        accumulated input as kept (N, H, W, 4) (:func:`keep_acc`) of a network
        with ``accumulate_input``, or None; ``state_dtype``: the dtype history is kept in; ``exposure``:
        the input exposure ``k`` (:attr:`FrameFeatures.exposure`; ``prev`` and ``prev_acc`` are in its
        units). Features are
        of the whole frame, so a crop reads the full-resolution history and history length like
        the full run.

        ``f["albedo"]`` is the frame's own albedo, and ``f`` is not changed. With
        ``NetworkConfig.unmodulated_blank_albedo`` the blank-albedo rule
        (:func:`fovden.model.features.unmodulated_albedo`) is applied to what ``d`` is made of (the
        PyTorch backend on a copy, whose ``d`` stage 3 re-modulates with; the fused kernels on the fly,
        here and again in stage 3); the surface domain (``domain_mask``; :attr:`FrameFeatures.domains`)
        is read from the frame's own albedo."""
        raise NotImplementedError

    def run_scale(self, scale: int, features: torch.Tensor, coarse: torch.Tensor | None,
                  domain: torch.Tensor | None = None, coarse_domain: torch.Tensor | None = None) -> torch.Tensor:
        """Stage 2: the UNet and combine of one scale over a computed box.

        Args:
            features: (N, C, h, w) the scale's features over the box (:attr:`FrameFeatures.per_scale`).
            coarse: (N, 3, ceil(h/2), ceil(w/2)) the next coarser result under the box, or None
                at the coarsest scale.
            domain, coarse_domain: the scale's surface domain over the box and the coarser
                scale's under ``coarse`` (:meth:`fovden.model.MultiScaleDenoiser.run_scale`), or None.

        Returns:
            (N, 3, h, w) float32 denoised log-illumination.
        """
        x = self._prep(features)
        if self.autocast is not None:   # float16 UNets; their combine stays PyTorch ops
            with torch.autocast(self.autocast, dtype=torch.float16):
                out = self.model.run_scale(scale, x, coarse, domain=domain, coarse_domain=coarse_domain)
            return out.result.float()
        return self.model.run_scale(scale, x, coarse, fused=self.fused_combine, unets=self.unets, domain=domain,
                                    coarse_domain=coarse_domain).result

    def finish(self, layers: dict[int, LayerResult], layout: FoveationLayout | None, f: dict[str, torch.Tensor],
               feats: FrameFeatures, state_dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """Stage 3: composite the layers (``layout`` None: full mode, layer 1 alone), invert the
        compression, re-modulate with the full-resolution ``d``.

        Returns:
            ``(radiance, state)``: (N, 3, H, W) float32 linear HDR radiance, a new buffer every
            frame (results handed out are never overwritten), and the next history state,
            (N, H, W, 8) contiguous, ``state_dtype`` (see the class docstring).
        """
        raise NotImplementedError

    def _prep(self, x: torch.Tensor) -> torch.Tensor:
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x.contiguous()


class TorchBackend(Backend):
    """The stages as PyTorch ops (:mod:`fovden.warp`, :mod:`fovden.model.features`,
    :mod:`fovden.pyramid`): any device, any batch. Reads the interleaved history state through
    a permuted (N, 8, H, W) view (no copy)."""

    def features(self, f, prev, prev_scale, regions, prev_acc=None, state_dtype=torch.float16,
                 exposure=1.0) -> FrameFeatures:
        cfg = self.model.config
        color = f["color"] * exposure if exposure != 1.0 else f["color"]   # the history is in k's units already
        domains = None
        if cfg.reads_domain:   # from the frame's own albedo, before the rule below
            pyr_d = domain_pyramid(surface_domain(f["albedo"], f["depth"]), self.model.n_scales)
            domains = {i: None if computed is None else crop(pyr_d[i - 1], computed)
                       for i, (_, computed) in regions.items()}
        albedo = unmodulated_albedo(f["albedo"], f["depth"]) if cfg.unmodulated_blank_albedo else f["albedo"]
        state = None if prev is None else prev.permute(0, 3, 1, 2)   # (N, 8, H, W) view of (N, H, W, 8)
        warped_acc = None
        if state is None:
            history = torch.zeros_like(color)
            valid = torch.zeros_like(f["depth"])
        elif cfg.accumulate_input and prev_acc is not None:   # one pass: [radiance, acc, depth, normal]
            k = 4 if cfg.input_std else 3                        # [RGB(, rms)]
            acc_prev = prev_acc.permute(0, 3, 1, 2)[:, 0:k]     # (N, k, H, W) view of (N, H, W, 4)
            packed = torch.cat((state[:, 0:3], acc_prev, state[:, 3:7]), dim=1).float()
            warped, valid = reproject(packed, f["motion"], f["depth"], f["normal"], prev_depth_scale=prev_scale)
            history, warped_acc = warped[:, 0:3], warped[:, 3:3 + k]
        else:
            history, valid = reproject(state[:, :7].float(), f["motion"], f["depth"], f["normal"],
                                       prev_depth_scale=prev_scale)
        length = None
        if cfg.history_length:
            length = reproject_history_length(None if state is None else state[:, 7:8], f["motion"], valid,
                                              HISTORY_LENGTH_MAX)
        acc = relstd = None
        if cfg.accumulate_input:
            acc = accumulate_input(color, warped_acc, length, cfg.accumulate_alpha_min, cfg.input_std)
            relstd = relative_std(acc) if cfg.input_std else None
        scale = frame_depth_scale(f["depth"])
        per_scale = cfg.demodulate_per_scale
        lin, d = linear_features(color if acc is None else acc[:, 0:3], albedo, f["normal"], f["depth"],
                                 history, valid, scale, eps=cfg.demod_eps, demodulate=not per_scale, length=length,
                                 relstd=relstd)
        lin_pyr = build_pyramid(lin, self.model.n_scales)
        d_pyr = build_pyramid(d, self.model.n_scales) if per_scale else None

        def level(i: int, box: Box) -> torch.Tensor:   # scale i's features over box, compressed
            x = crop(lin_pyr[i - 1], box)
            return compress(demodulate(x, crop(d_pyr[i - 1], box)) if per_scale else x)
        pyr = {i: None if computed is None else level(i, computed) for i, (_, computed) in regions.items()}
        # a batch stores every depth / the first frame's scale
        return FrameFeatures(pyr, Demodulation.of(d), float(scale.flatten()[0]), length,
                             None if acc is None else keep_acc(acc, state_dtype), any_domain(domains, regions), exposure)

    def finish(self, layers, layout, f, feats, state_dtype) -> tuple[torch.Tensor, torch.Tensor]:
        log_out = layers[1].log_illum if layout is None else self._composite(layers, layout, f, feats)
        d = feats.demod.tensor
        n, _, h, w = d.shape
        # [radiance (3), depth / depth_scale (1), normal (3), n (1)], planar, then interleaved
        planar = d.new_empty(n, 8, h, w)
        torch.mul(torch.expm1(log_out.float()).clamp_min_(0.0), d, out=planar[:, 0:3])
        if self.model.config.escaped_input:   # an escaped pixel's output is its input, full or foveated
            planar[:, 0:3] = torch.where(f["depth"] <= 0, escaped_radiance(f, feats, self.model.config),
                                         planar[:, 0:3])
        if self.model.config.blank_input:   # a blank-albedo pixel's radiance is its accumulated input
            planar[:, 0:3] = torch.where(blank_pixels(f), blank_radiance(feats), planar[:, 0:3])
        torch.mul(f["depth"], 1.0 / feats.depth_scale, out=planar[:, 3:4])
        planar[:, 4:7] = f["normal"]
        if feats.length is None:
            planar[:, 7:8] = 0.0
        else:
            planar[:, 7:8] = feats.length
        drop_non_finite(planar)
        state = d.new_empty(n, h, w, 8, dtype=state_dtype)
        state.permute(0, 3, 1, 2).copy_(planar.clamp_max(HALF_MAX) if state_dtype == torch.float16 else planar)
        radiance = planar[:, 0:3]   # in the input exposure's units, as the state keeps it
        return (radiance * (1.0 / feats.exposure) if feats.exposure != 1.0 else radiance), state

    def _composite(self, layers: dict[int, LayerResult], layout: FoveationLayout, f: dict[str, torch.Tensor],
                   feats: FrameFeatures) -> torch.Tensor:
        """Coarse-to-fine alpha blend at full resolution, region-wise (paper Sec. 2.1), after
        :func:`geometry_composite`'s first steps with ``NetworkConfig.composite_geometry``."""
        n, h, w = self.model.n_scales, layout.height, layout.width
        base, b = layers[n].log_illum, n
        steps = self.model.config.composite_geometry
        if steps:
            guides = composite_guides(f["albedo"], f["normal"], f["depth"], feats.depth_scale, n, steps)
            base, b = geometry_composite(layers, layout, guides, steps, jbu_log_torch)
        out = _upsample_to(base, layer_scale(b), (h, w))     # (1, 3, H, W)
        if self.model.config.composite_escaped_input:   # an escaped pixel under the finer layers: its input
            out = torch.where(f["depth"] <= 0, escaped_log_input(f, feats, self.model.config), out)
        for i in range(b - 1, 0, -1):
            if i not in layers:
                continue
            s = layer_scale(i)
            region = layout.core_box_frame(i)        # where w_i may be nonzero, frame pixels
            if region is None:
                continue
            lr = layers[i]
            up = _upsample_to(lr.log_illum, s, None)                         # covers lr.box * s
            x0, y0 = lr.box[0] * s, lr.box[1] * s
            up = up[..., region[1] - y0:region[3] - y0, region[0] - x0:region[2] - x0]
            wgt = layout.weight(i, device=out.device, box=region).to(out.dtype)
            target = crop(out, region)
            out[..., region[1]:region[3], region[0]:region[2]] = torch.lerp(target, up, wgt)
        return out


class FusedBackend(Backend):
    """The stages in the fused CPU kernels (:mod:`fovden.kernels`): ``prepare`` (stage 1 in one
    pass), ``kernel_combine`` after each UNet with kernel prediction, ``composite_finish``
    (stage 3 in one pass). They read and write the interleaved history state directly; ``d`` is
    computed only on demand (:class:`Demodulation`). CPU float32 frames of batch 1 only
    (:meth:`accepts`)."""

    fused_combine = True

    def __init__(self, module, model: MultiScaleDenoiser, channels_last: bool, unets=None):
        super().__init__(model, channels_last, unets=unets)
        #: the compiled extension (:func:`fovden.kernels.load`)
        self.kernels = module

    def accepts(self, f) -> bool:
        c = f["color"]
        return c.shape[0] == 1 and c.device.type == "cpu" and c.dtype == torch.float32

    def features(self, f, prev, prev_scale, regions, prev_acc=None, state_dtype=torch.float16,
                 exposure=1.0) -> FrameFeatures:
        cfg = self.model.config
        n = self.model.n_scales
        boxes = [list(regions[i][1]) if regions[i][1] is not None else [0, 0, 0, 0] for i in range(1, n + 1)]
        scale = self.kernels.depth_scale(f["depth"])
        acc = None
        if cfg.accumulate_input:   # written by prepare as kept (keep_acc)
            _, _, h, w = f["color"].shape
            acc = f["color"].new_empty(1, h, w, 4, dtype=state_dtype)
        # the blank-albedo rule (on d, row by row) and the surface domain in the same pass (kernels v40),
        # from the frame's own albedo, which stays as it is: composite_finish applies the rule again
        rule = cfg.unmodulated_blank_albedo
        blank = BLANK_ALBEDO if rule or cfg.reads_domain else 0.0
        # the foveated composite's guides (composite_geometry) from the pyramid's own rows (kernels v63; a
        # copy of 5 planes of scale n - 1 and up, unused by a full frame)
        guide_levels = list(range(n - cfg.composite_geometry, n)) if cfg.reads_domain else []
        outs = self.kernels.prepare(f["color"], f["albedo"], f["normal"], f["depth"], f["motion"],
                                    prev, prev_scale, scale, cfg.demod_eps,
                                    DEPTH_REL_TOL, NORMAL_COS_TOL, boxes, True,
                                    HISTORY_LENGTH_MAX if cfg.history_length else 0,
                                    cfg.demodulate_per_scale, prev_acc, acc,
                                    cfg.accumulate_alpha_min if cfg.accumulate_input else 0.0, cfg.input_std,
                                    blank, rule, cfg.reads_domain, exposure, guide_levels)
        guides = dict(zip(guide_levels, outs[len(outs) - len(guide_levels):])) if guide_levels else {}
        # level i: (1, h, w, C) -> a channels-last (1, C, h, w) view; outs[n]: this frame's n (1, 1, H, W);
        # outs[n + i]: level i's domain (1, 2, h, w) with domain_mask
        pyr = {i: None if regions[i][1] is None else outs[i - 1].permute(0, 3, 1, 2) for i in range(1, n + 1)}
        domains = None
        if cfg.reads_domain:
            domains = {i: None if regions[i][1] is None else outs[n + i] for i in range(1, n + 1)}
        return FrameFeatures(pyr, Demodulation(f["albedo"], f["depth"], cfg.demod_eps, blank_rule=rule), scale,
                             outs[n] if cfg.history_length else None, acc, any_domain(domains, regions), exposure,
                             guides)

    def finish(self, layers, layout, f, feats, state_dtype) -> tuple[torch.Tensor, torch.Tensor]:
        n, cfg = self.model.n_scales, self.model.config
        _, _, h, w = f["color"].shape
        radiance = f["color"].new_empty(1, 3, h, w)
        state = f["color"].new_empty(1, h, w, 8, dtype=state_dtype)
        finer, boxes, scales, regions, radii, bands = [], [], [], [], [], []
        if layout is None:
            base, base_scale, gaze = layers[1].log_illum, 1, (0.0, 0.0)
        else:
            base, b = layers[n].log_illum, n
            steps = self.model.config.composite_geometry
            if steps:   # the guides: prepare's, else one pass each (kernels.composite_guide = composite_guides)
                guides = {i: feats.guides[i] if i in feats.guides else
                          self.kernels.composite_guide(f["albedo"], f["normal"], f["depth"], feats.depth_scale, i,
                                                       BLANK_ALBEDO) for i in range(n - steps, n)}
                base, b = geometry_composite(layers, layout, guides, steps, self._jbu)
            base_scale, gaze = layer_scale(b), layout.gaze
            for i in range(b - 1, 0, -1):
                region = layout.core_box_frame(i)
                if i not in layers or region is None:
                    continue
                lr, s = layers[i], layer_scale(i)
                inside = (lr.box[0] * s <= region[0] and lr.box[1] * s <= region[1]
                          and region[2] <= lr.box[2] * s and region[3] <= lr.box[3] * s)
                if not inside:
                    raise RuntimeError(f"layer {i}: blend region {region} is not covered by its box {lr.box}")
                finer.append(lr.log_illum.float())
                boxes.append(list(lr.box))
                scales.append(s)
                regions.append(list(region))
                radii.append(layout.radii[i - 1])
                bands.append(layout.bands[i - 1])
        self.kernels.composite_finish(radiance, state, base.float(), base_scale, finer, boxes, scales, regions, radii,
                                      bands, float(gaze[0]), float(gaze[1]), f["albedo"], f["normal"], f["depth"],
                                      self.model.config.demod_eps, feats.depth_scale, feats.length,
                                      BLANK_ALBEDO if self.model.config.unmodulated_blank_albedo else 0.0,
                                      1.0 / feats.exposure,
                                      f["color"] if cfg.escaped_input or (layout is not None
                                                                          and cfg.composite_escaped_input) else None,
                                      feats.exposure / (1.0 + cfg.demod_eps), cfg.escaped_input,
                                      feats.acc if cfg.blank_input else None)
        return radiance, state

    def _jbu(self, coarse_log: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:
        """:func:`jbu_log_torch` in the fused kernels (``joint_bilateral_up``, the guide's channels from 0)."""
        return self.kernels.joint_bilateral_up(coarse_log.contiguous(), guide, guide[:, 3:5], None, BOX_DEPTH_SIGMA,
                                               JBU_FLOOR, 0, True)


# ---------------------------------------------------------------------------------- denoiser

class FoveatedDenoiser:
    """Stateful foveated (or full) denoiser; create once, call once per frame.

    Args:
        weights: checkpoint path, or None for the weights shipped with the package.
        display: the :class:`~fovden.foveation.Display` the frames are shown on, or a spec string
            of :func:`fovden.foveation.parse_display` ("paper", "51,30,1920x1080", "hmd:90,1440x1600").
        device: "cpu", "cuda" or a ``torch.device``.
        full: default mode; True runs every layer at full size (no foveation).
        band: smoothstep fade width in frame pixels (None: the foveation model's default).
        channels_last: run the UNets in channels-last memory format (faster on CPU and GPU).
        half: run the UNets under fp16 autocast (CUDA only).
        halo: context pixels, at each layer's own resolution, computed around the exact box of
            layers 1..N-1 (rounded up to the network's alignment). None = :data:`DEFAULT_HALO`
            (0, the paper's layout); ``model.halo`` (the receptive radius) makes the exact box
            equal the full run; smaller halos trade that exactness at the box edges, where the
            blend weight is small, for fewer pixels (see :data:`DEFAULT_HALO` for the measured cost).
        fused: on CPU, run the per-frame fixed work (reprojection, features, pyramid, compositing,
            re-modulation, and with kernel prediction each scale's combine after its UNet) in the
            fused kernels of :mod:`fovden.kernels` (:class:`FusedBackend`; same values as the
            PyTorch path, :class:`TorchBackend`, to float rounding); falls back to PyTorch ops if
            they cannot be built.
        half_history: keep the temporal history (the previous output, depth, normal and, for a
            network with ``history_length``, the history length n; 8 values a pixel) in
            float16, 16 instead of 32 bytes a pixel, as engines keep TAA history buffers; its
            depth is stored relative to that frame's mean depth (:data:`HALF_MAX`); n is a small
            integer, exact in float16.
            Both paths round the same way. False keeps float32, the training path's precision.
        input_scale: the input exposure ``k`` of every history (the network sees ``k * color`` and
            its output is divided by ``k``, as Intel Open Image Denoise's ``inputScale``), for an
            engine that knows its exposure; None (default): the network's autoexposure
            (``NetworkConfig.exposure_key``, set on the first frame of each history; 1 without it).
        runtime: what runs the UNets (:mod:`fovden.runtimes`): ``"torch"`` (default),
            ``"onnxruntime"``, ``"openvino"`` (float32) or ``"openvino-bf16"``; the rest of the
            frame stays on the fused kernels / PyTorch ops either way. CPU only for the ONNX
            runtimes (their graphs are exported once per network and cached).
        sanitize: replace the values of a frame's buffers that cannot be valid (non-finite
            anything, negative radiance / albedo / depth, motion beyond
            :data:`fovden.sequence.MOTION_LIMIT`) as :func:`fovden.sequence.sanitize_layer`
            does on reading a file, so a bad pixel never reaches the network or the history.
            Frames read by :meth:`fovden.sequence.Sequence.read_frame` are already sanitised:
            ``fovden denoise``, ``eval`` and ``bench`` pass False and skip the extra pass over
            the frame (the benchmark times what ``fovden denoise`` runs).

    Example::

        den = FoveatedDenoiser()
        for frame in frames:                         # dict of (1, C, H, W) tensors
            out = den(frame, gaze=(960.0, 540.0))    # out.radiance: (1, 3, H, W)
        den.reset()                                  # camera cut: drop the history
    """

    def __init__(self, weights: str | Path | None = None, display: Display | None = None,
                 device: str | torch.device = "cpu", full: bool = False, band: float | None = None,
                 channels_last: bool = True, half: bool = False, model: MultiScaleDenoiser | None = None,
                 fused: bool = True, halo: int | None = None, half_history: bool = True,
                 sanitize: bool = True, runtime: str = "torch", input_scale: float | None = None):
        self.device = torch.device(device)
        self.sanitize = bool(sanitize)
        if input_scale is not None and not (math.isfinite(float(input_scale)) and float(input_scale) > 0):
            raise FovdenError(f"input scale {input_scale} must be a finite number > 0 (or None: the network's "
                              "autoexposure)")
        #: the fixed input exposure k of every history, or None: the network's rule (exposure_key)
        self.input_scale = None if input_scale is None else float(input_scale)
        if model is None:
            path = Path(weights) if weights is not None else default_weights_path()
            if weights is None and not path.is_file():
                raise FovdenError(f"no shipped weights at {path}; pass --weights FILE (see `fovden train`)")
            model, _ = load_checkpoint(path, self.device)
        self.model = model.to(self.device).eval()
        self.channels_last = channels_last
        if channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        if half and self.device.type != "cuda":
            raise FovdenError("half precision is only supported on CUDA (--device cuda)")
        self.half = half
        self.display = parse_display(display)   # a Display, a --display spec string, or None (the default)
        self.full = full
        self.band = band
        self._state: torch.Tensor | None = None   # the history state (N, H, W, 8), see Backend
        self._state_scale = 1.0                   # the depth scale the state's depth is divided by
        self._exposure = 1.0                      # the history's input exposure k (its radiance is in k's units)
        self._acc: torch.Tensor | None = None     # accumulated input (N, H, W, 4), accumulate_input only
        self.half_history = bool(half_history)
        if runtime != "torch" and half:
            raise FovdenError(f"--half runs the PyTorch UNets under autocast; it does not apply to --backend {runtime}")
        #: the UNet runtime's name (:data:`fovden.runtimes.RUNTIMES`)
        self.runtime = runtime
        self._unets = None if runtime == "torch" else make_runtime(runtime, self.model, self.device)
        self._torch = TorchBackend(self.model, channels_last, "cuda" if half else None, unets=self._unets)
        self._fused_backend: FusedBackend | None = None
        self._fused = kernels.load() if fused and self.device.type == "cpu" else None
        if halo is not None and halo < 0:
            raise FovdenError(f"--halo must be >= 0 pixels, got {halo}")
        #: context pixels (at each layer's resolution) computed around a layer's exact box
        self.halo = DEFAULT_HALO if halo is None else int(halo)

    # ------------------------------------------------------------------------------ public
    def reset(self) -> None:
        """Forget the temporal history (call on a camera cut or a new sequence); the history
        length starts again at 1."""
        self._state, self._state_scale, self._acc = None, 1.0, None
        self._exposure = 1.0

    def layout(self, width: int, height: int, gaze: tuple[float, float]) -> FoveationLayout:
        """The foveation layout this denoiser uses for a frame size and gaze."""
        return make_layout(width, height, gaze, self.display, band=self.band, n_layers=self.model.n_scales)

    def regions(self, layout: FoveationLayout) -> dict[int, tuple[Box | None, Box | None]]:
        """Per layer: ``(exact box, computed box)`` in layer pixels, or ``(None, None)`` if skipped.

        The exact box is the core box widened by 1 (bilinear upsampling footprint) joined with
        what the next finer layer reads from this one; the computed box adds the halo.
        """
        n, m = self.model.n_scales, self.model
        align, halo = m.alignment, self.halo
        out: dict[int, tuple[Box | None, Box | None]] = {}
        need_from_finer: Box | None = None
        for i in range(1, n + 1):
            size = layer_size(layout.width, layout.height, i)
            if i == n:
                whole = (0, 0, size[0], size[1])
                out[i] = (whole, whole)
                break
            core = layout.core_box(i, align=1, margin=1)
            exact = union_box(core, need_from_finer)
            if exact is None:
                out[i] = (None, None)
                need_from_finer = None
                continue
            exact = expand_box(exact, 0, size, align)
            computed = expand_box(exact, halo, size, align)
            out[i] = (exact, computed)
            # the next coarser layer must be exact under the coarse crop this layer reads (+1 bilinear tap)
            coarse_size = layer_size(layout.width, layout.height, i + 1)
            need_from_finer = expand_box(coarser_box(computed, coarse_size), 1, coarse_size)
        return out

    @torch.inference_mode()
    def __call__(self, frame: Mapping[str, torch.Tensor], gaze: tuple[float, float] | None = None,
                 full: bool | None = None) -> DenoiseResult:
        """Denoise one frame.

        Args:
            frame: ``color``, ``albedo``, ``normal``, ``depth``, ``motion`` tensors, each
                (1, C, H, W) float32 (or a :class:`fovden.sequence.Frame`'s ``layers``); linear
                HDR colour, camera-space normals, view depth, backward motion in pixels.
            gaze: ``(x, y)`` continuous pixels; None = frame centre. Ignored in full mode.
            full: override the denoiser's default mode for this frame.

        Returns:
            :class:`DenoiseResult`; the output also becomes the next frame's history.
        """
        t0 = self._clock()
        f = self._frame_to_device(frame)
        _, _, h, w = f["color"].shape
        full = self.full if full is None else full
        layout = None
        if not full:
            gx, gy = gaze if gaze is not None else (w / 2.0, h / 2.0)
            if not (math.isfinite(float(gx)) and math.isfinite(float(gy))):
                raise FovdenError(f"gaze ({gx}, {gy}) is not finite; pass continuous pixel coordinates "
                                  f"inside the {w}x{h} frame (or None for its centre)")
            layout = self.layout(w, h, (float(gx), float(gy)))
        regions = self._whole_regions(w, h) if full else self.regions(layout)
        backend = self._backend(f)
        prev = self._history(f)
        if prev is None:   # a new history: its input exposure (input_scale, else NetworkConfig.exposure_key)
            key = self.model.config.exposure_key
            if self.input_scale is not None:
                self._exposure = self.input_scale
            else:
                self._exposure = float(autoexposure(f["color"][:1], key).flatten()[0]) if key else 1.0
        feats = backend.features(f, prev, self._state_scale, regions, None if prev is None else self._acc,
                                 self.history_dtype, self._exposure)
        timings = {"prepare": self._clock() - t0}
        layers = self._run_layers(backend, feats, regions, (w, h), timings)
        t = self._clock()
        radiance, self._state = backend.finish(layers, layout, f, feats, self.history_dtype)
        self._state_scale = feats.depth_scale
        self._acc = feats.acc
        timings["composite"] = self._clock() - t
        timings["total"] = self._clock() - t0
        return DenoiseResult(radiance, layers, layout, timings)

    @property
    def history_dtype(self) -> torch.dtype:
        """The dtype the temporal history is kept in (float16 with ``half_history``, else float32)."""
        return torch.float16 if self.half_history else torch.float32

    @property
    def fused(self) -> bool:
        """Whether CPU frames of batch 1 run the fused kernels (:mod:`fovden.kernels`)."""
        return self._fused_backend is not None

    @property
    def _fused(self):
        """The fused kernels' module (:func:`fovden.kernels.load`) the :class:`FusedBackend` runs, or
        None. Setting it (tests, ``scripts/kernel_ab.py``) switches the backend of later frames;
        the history carries over, being one layout for both."""
        return None if self._fused_backend is None else self._fused_backend.kernels

    @_fused.setter
    def _fused(self, module) -> None:
        self._fused_backend = None if module is None else FusedBackend(module, self.model, self.channels_last,
                                                                              unets=self._unets)

    # ----------------------------------------------------------------------------- internals
    def _clock(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter() * 1000.0

    def _frame_to_device(self, frame: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = {}
        for name in FRAME_LAYERS:
            if name not in frame:
                raise FovdenError(f"frame has no '{name}' buffer (needs {', '.join(FRAME_LAYERS)})")
            t = frame[name]
            if not isinstance(t, torch.Tensor):
                raise FovdenError(f"frame buffer '{name}' is a {type(t).__name__}, expected a torch.Tensor")
            if t.dim() == 3:
                t = t[None]
            channels = len(LAYERS[name])
            if t.dim() != 4 or t.shape[1] != channels:
                raise FovdenError(f"frame buffer '{name}' has shape {tuple(frame[name].shape)}; expected "
                                  f"(1, {channels}, H, W) or ({channels}, H, W): {name}.{'/'.join(LAYERS[name])}")
            t = t.to(self.device, torch.float32)
            if self.sanitize:
                t = sanitize_layer(name, t)[0]
            out[name] = t.contiguous()   # NCHW planes, as the kernels read
        shape = out["color"].shape[-2:]
        for name, t in out.items():
            if t.shape[-2:] != shape:
                raise FovdenError(f"frame buffer '{name}' is {tuple(t.shape[-2:])}, color is {tuple(shape)}")
        return out   # the blank-albedo rule and the surface domain: Backend.features

    def _whole_regions(self, w: int, h: int) -> dict[int, tuple[Box, Box]]:
        """Full mode: every layer exact and computed over its whole size."""
        out = {}
        for i in range(1, self.model.n_scales + 1):
            size = layer_size(w, h, i)
            out[i] = ((0, 0) + size, (0, 0) + size)
        return out

    def history_state(self) -> torch.Tensor | None:
        """The history kept for the next frame as float32 (1, 8, H, W) ``[radiance, depth, normal,
        n]`` (depth in the frame's own units; n the history length, frames since disocclusion, of a
        network with ``history_length``, else 0; values as stored, e.g. float16-rounded), or None."""
        if self._state is None:
            return None
        state = self._state.permute(0, 3, 1, 2).to(torch.float32, memory_format=torch.contiguous_format, copy=True)
        state[:, 3:4] *= self._state_scale
        state[:, 0:3] /= self._exposure          # kept in the input exposure's units
        return state

    @property
    def exposure(self) -> float:
        """The current history's input exposure ``k`` (the network sees ``k * color``): the fixed
        ``input_scale``, or the autoexposure set on the history's first frame
        (``NetworkConfig.exposure_key``), 1 without either (or before the first frame)."""
        return self._exposure

    @property
    def accumulated_input(self) -> torch.Tensor | None:
        """The accumulated noisy input kept for the next frame, (1, 3, H, W) float32 radiance
        (``NetworkConfig.accumulate_input``; values as stored, e.g. float16-rounded), or None."""
        if self._acc is None:
            return None
        acc = self._acc.permute(0, 3, 1, 2)[:, 0:3].to(torch.float32, memory_format=torch.contiguous_format,
                                                        copy=True)
        return acc / self._exposure if self._exposure != 1.0 else acc   # kept in the exposure's units

    def _history(self, f: dict[str, torch.Tensor]) -> torch.Tensor | None:
        """The history state as stored (N, H, W, 8) (:class:`Backend`; its dtype, depth /
        :attr:`_state_scale`), or None on the first frame / after a size change (a cut)."""
        if self._state is None or self._state.shape[1:3] != f["color"].shape[-2:]:
            return None
        return self._state

    def _backend(self, f: dict[str, torch.Tensor]) -> Backend:
        """The backend for frame ``f``, the one place it is chosen: the fused kernels where they are
        loaded and take the frame (CPU float32, batch 1), else PyTorch ops."""
        fused = self._fused_backend
        return fused if fused is not None and fused.accepts(f) else self._torch

    def _run_layers(self, backend: Backend, feats: FrameFeatures, regions, size: tuple[int, int],
                    timings: dict[str, float]) -> dict[int, LayerResult]:
        """Layer N over the whole frame, then N-1 .. 1 over their computed boxes.

        Each layer reads the next coarser result over the coarse crop under its computed box.
        Returns ``{scale: LayerResult}`` (skipped layers absent).
        """
        n = self.model.n_scales
        layers: dict[int, LayerResult] = {}
        coarse_full: torch.Tensor | None = None   # previous (coarser) layer's result over its computed box
        coarse_box: Box | None = None
        for i in range(n, 0, -1):
            exact, computed = regions[i]
            if exact is None:
                coarse_full, coarse_box = None, None
                continue
            t = self._clock()
            coarse = coarse_domain = None
            domain = None if feats.domains is None else feats.domains[i]   # over `computed`
            if i < n:
                if coarse_full is None:
                    raise RuntimeError(f"layer {i} needs layer {i + 1}, which was not computed")
                size_c = layer_size(size[0], size[1], i + 1)
                coarse = crop(coarse_full, sub_box(coarser_box(computed, size_c), coarse_box))
                if feats.domains is not None:
                    coarse_domain = crop(feats.domains[i + 1], sub_box(coarser_box(computed, size_c), coarse_box))
            res = backend.run_scale(i, feats.per_scale[i], coarse, domain, coarse_domain)   # (1, 3, h_c, w_c) over `computed`
            timings[f"layer{i}"] = self._clock() - t
            log_exact = crop(res, sub_box(exact, computed))
            layers[i] = LayerResult(i, log_exact, None, exact, computed, layer_size(size[0], size[1], i), feats.demod,
                                    feats.exposure)
            coarse_full, coarse_box = res, computed
        return layers


def _upsample_to(x: torch.Tensor, s: int, size: tuple[int, int] | None) -> torch.Tensor:
    """Bilinear upsampling by integer factor ``s`` (``align_corners=False``), cropped to ``size``."""
    if s == 1:
        y = x
    else:
        # NCHW: bilinear upsampling of a channels-last tensor is 3-4x slower on CPU (measured:
        # 135x240 -> 1080p, 22 ms channels-last vs 6 ms NCHW, 2 threads)
        y = F.interpolate(x.contiguous(), scale_factor=float(s), mode="bilinear", align_corners=False)
    if size is not None and tuple(y.shape[-2:]) != tuple(size):
        y = y[..., : size[0], : size[1]].contiguous()
    return y
