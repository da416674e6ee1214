"""The per-frame recurrent step, written once for training, validation and inference.

For frame t (Milef & Kalantari 2021, Sec. 2; channel layout in :mod:`fovden.model.channels`)::

    history_t = backward_warp(radiance_{t-1}, motion_t)            # zeros on the first frame
    valid_t   = validity_mask(motion_t, depth_t, normal_t,
                              depth_{t-1}, normal_{t-1})            # zeros on the first frame
    n_t       = valid_t ? min(nearest_warp(n_{t-1}) + 1, 32) : 1    # history length, 1 on the first
                                                                    # frame (reproject_history_length)
    acc_t     = lerp(backward_warp(acc_{t-1}), color_t, max(0.2, 1 / n_t))   # with accumulate_input
                                                                    # (features.accumulate_input), else color_t;
                                                                    # with input_std also the luminance rms,
                                                                    # and relstd_t = relative_std(acc_t)
    feats, d  = linear_features(acc_t, albedo_t, normal_t, depth_t,
                                history_t, valid_t, depth_scale_t,
                                n_t if the network has history_length)  # scale of the WHOLE frame
    outs      = model(feature_pyramid(feats, N, d))                 # outs[0] = layer 1 (finest);
                                                                    # scale i demodulated by down_i(d)
    radiance_t = to_radiance(outs[0].result, d)                     # final linear HDR output
    layer i's radiance = to_radiance(outs[i-1].result, downsample_to_layer(d, i))

``radiance_{t-1}`` is the previous **final** output radiance, so the history is demodulated by
the *current* frame's albedo inside :func:`linear_features`, exactly as foveated inference
feeds it. All tensors are float32 NCHW, radiance linear scene-referred HDR; motion backward, in
pixels (x right, y down); normals camera space, OpenGL (+Y up).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import torch

from ..model.channels import HISTORY_LENGTH_MAX
from ..model.features import (accumulate_input, autoexposure, domain_pyramid, feature_pyramid, surface_domain, frame_depth_scale, linear_features, relative_std,
                              to_radiance, unmodulated_albedo)
from ..model.network import ScaleOutput
from ..pyramid import downsample_to_layer
from ..warp import reproject, reproject_history_length


@dataclass
class FrameInputs:
    """One frame's buffers (a batch of N frames at the same time index).

    Attributes:
        color: (N, 3, H, W) noisy radiance, linear HDR.
        albedo: (N, 3, H, W) first-hit albedo in [0, 1].
        normal: (N, 3, H, W) camera-space normal (OpenGL: +X right, +Y up, +Z to viewer).
        depth: (N, 1, H, W) linear view depth, 0 where the ray escaped.
        motion: (N, 2, H, W) backward motion in pixels (x right, y down).
        depth_scale: (N, 1, 1, 1) :func:`frame_depth_scale` of the **whole** frame, also when
            the other buffers are a crop of it.
        reference: (N, 3, H, W) high-spp radiance, or None (not needed to denoise).
    """

    color: torch.Tensor
    albedo: torch.Tensor
    normal: torch.Tensor
    depth: torch.Tensor
    motion: torch.Tensor
    depth_scale: torch.Tensor
    reference: torch.Tensor | None = None

    @classmethod
    def from_full_frame(cls, color, albedo, normal, depth, motion, reference=None) -> "FrameInputs":
        """Inputs of an uncropped frame: the depth scale is computed from ``depth`` itself."""
        return cls(color, albedo, normal, depth, motion, frame_depth_scale(depth), reference)

    @classmethod
    def from_clip(cls, clip: Mapping[str, torch.Tensor], t: int) -> "FrameInputs":
        """Frame ``t`` of a clip batch from :class:`fovden.train.data.SequenceClips`.

        ``clip`` maps ``color, albedo, normal, depth, motion, reference`` to (N, T, C, H, W)
        and ``depth_scale`` to (N, T, 1, 1, 1).
        """
        ref = clip.get("reference")
        return cls(clip["color"][:, t], clip["albedo"][:, t], clip["normal"][:, t], clip["depth"][:, t],
                   clip["motion"][:, t], clip["depth_scale"][:, t], None if ref is None else ref[:, t])

    def contiguous(self, memory_format: torch.memory_format = torch.contiguous_format) -> "FrameInputs":
        """The same buffers laid out in ``memory_format`` (``torch.channels_last`` is much faster
        for the small convolutions of the UNets on CPU with oneDNN)."""
        lay = (lambda x: None if x is None else x.contiguous(memory_format=memory_format))
        return FrameInputs(*(lay(getattr(self, f)) for f in
                             ("color", "albedo", "normal", "depth", "motion", "depth_scale", "reference")))

    def to(self, device: torch.device | str) -> "FrameInputs":
        move = (lambda x: None if x is None else x.to(device, non_blocking=True))
        return FrameInputs(*(move(getattr(self, f)) for f in
                             ("color", "albedo", "normal", "depth", "motion", "depth_scale", "reference")))


@dataclass
class RecurrentState:
    """What a step leaves for the next one, plus the inputs it used (for losses and tests).

    Attributes:
        radiance: (N, 3, H, W) this frame's final output radiance (linear HDR), with its graph.
        depth, normal: this frame's G-buffer, for the next frame's :func:`validity_mask`.
        history: (N, 3, H, W) the warped previous radiance this frame was fed.
        valid: (N, 1, H, W) the validity this frame was fed (0 = history rejected).
        d: (N, 3, H, W) this frame's demodulation factor (``radiance = illumination * d``).
        length: (N, 1, H, W) this frame's history length ``n`` (frames since disocclusion, 1 where
            the history was rejected; :func:`fovden.warp.reproject_history_length`), carried to
            the next frame whether or not the network reads it; None counts as 1 everywhere.
        acc: (N, 3, H, W) this frame's accumulated noisy input (:func:`fovden.model.features.accumulate_input`)
            of a network with ``accumulate_input``, (N, 4, H, W) ``[RGB, rms]`` with ``input_std``, else None.
        exposure: (N, 1, 1, 1) the sequence's input exposure ``k`` (``NetworkConfig.exposure_key``,
            :func:`fovden.model.features.autoexposure` of its first frame), or None (off). Radiance,
            history and ``acc`` are kept in the scene's own units; the network sees them times ``k``,
            and ``d`` includes ``1 / k`` (``radiance = illumination * d``).
    """

    radiance: torch.Tensor
    depth: torch.Tensor
    normal: torch.Tensor
    history: torch.Tensor
    valid: torch.Tensor
    d: torch.Tensor
    length: torch.Tensor | None = None
    acc: torch.Tensor | None = None
    exposure: torch.Tensor | None = None

    def detached(self) -> "RecurrentState":
        """The same state cut from the autograd graph (truncated back-propagation / inference)."""
        return RecurrentState(*(None if getattr(self, f) is None else getattr(self, f).detach() for f in
                                ("radiance", "depth", "normal", "history", "valid", "d", "length", "acc",
                                 "exposure")))


def warped_history(frame: FrameInputs, prev: RecurrentState | None
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """``(history, valid, acc)`` for ``frame``: the previous output (and accumulated input, where the
    state has one) warped by this frame's motion.

    Returns (N, 3, H, W) linear radiance, an (N, 1, H, W) {0, 1} mask and the (N, 3, H, W) warped
    accumulated input (N, 4, H, W with its moments) or None; zeros and None when ``prev`` is None (the first
    frame of a sequence).
    """
    if prev is None:
        return torch.zeros_like(frame.color), torch.zeros_like(frame.depth), None
    # the same one-pass reprojection as inference (fovden.infer): [radiance, (acc,) depth, normal] packed
    quantity = (prev.radiance,) if prev.acc is None else (prev.radiance, prev.acc)
    packed = torch.cat(quantity + (prev.depth, prev.normal), dim=1)
    warped, valid = reproject(packed, frame.motion, frame.depth, frame.normal)
    return warped[:, 0:3], valid, (None if prev.acc is None else warped[:, 3:3 + prev.acc.shape[1]])


def history_length(frame: FrameInputs, prev: RecurrentState | None, valid: torch.Tensor) -> torch.Tensor:
    """This frame's (N, 1, H, W) history length ``n`` from the previous state's and ``valid``
    (:func:`fovden.warp.reproject_history_length`, nearest previous pixel, clamped at
    :data:`~fovden.model.channels.HISTORY_LENGTH_MAX`); ones on the first frame."""
    prev_length = None if prev is None else prev.length
    if prev is not None and prev_length is None:
        prev_length = torch.ones_like(valid)
    return reproject_history_length(prev_length, frame.motion, valid, HISTORY_LENGTH_MAX)


def scale_features(model, frame: FrameInputs, history: torch.Tensor, valid: torch.Tensor,
                   length: torch.Tensor | None = None, color: torch.Tensor | None = None,
                   relstd: torch.Tensor | None = None) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Every scale's compressed features for ``frame``, demodulated as ``model``'s config says.

    ``length``: the (N, 1, H, W) history length (:func:`history_length`, e.g. a
    :class:`RecurrentState`'s ``length``); required when the network has ``history_length``,
    ignored otherwise. ``color``: the (N, 3, H, W) radiance the illumination features are made
    of, the accumulated input of a network with ``accumulate_input``; None: ``frame.color``.
    ``relstd``: the (N, 1, H, W) ``accum.relstd`` feature, required with ``input_std``.

    Returns ``(pyramid, d)``: ``[scale1, ..., scaleN]`` (N, C, h_i, w_i) and the (N, 3, H, W)
    demodulation factor.
    """
    config = model.config
    per_scale = config.demodulate_per_scale
    if config.history_length and length is None:
        raise ValueError("this network reads the history length: pass scale_features(..., length=state.length)")
    if config.input_std and relstd is None:
        raise ValueError("this network reads accum.relstd: pass scale_features(..., relstd=relative_std(acc))")
    albedo = unmodulated_albedo(frame.albedo, frame.depth) if config.unmodulated_blank_albedo else frame.albedo
    feats, d = linear_features(frame.color if color is None else color, albedo, frame.normal, frame.depth, history, valid,
                               frame.depth_scale, eps=config.demod_eps, demodulate=not per_scale,
                               length=length if config.history_length else None,
                               relstd=relstd if config.input_std else None)
    return feature_pyramid(feats, config.n_scales, d if per_scale else None), d


def denoise_step(model, frame: FrameInputs, prev_state: RecurrentState | None, detach_coarse: bool = False
                 ) -> tuple[torch.Tensor, list[ScaleOutput], RecurrentState]:
    """Denoise one frame at every scale, full size (training / ``--full`` inference).

    Args:
        model: a :class:`fovden.model.MultiScaleDenoiser` (or a ``torch.compile`` of one).
        frame: this frame's buffers; ``frame.depth_scale`` from the whole frame.
        prev_state: the previous step's state, or None on the first frame.
        detach_coarse: see :meth:`fovden.model.MultiScaleDenoiser.forward` (training only).

    Returns:
        ``(radiance, outs, new_state)``: (N, 3, H, W) float32 linear HDR output, the
        per-scale :class:`ScaleOutput` list (index 0 = layer 1), and the state for frame t+1.
    """
    history, valid, warped_acc = warped_history(frame, prev_state)
    length = history_length(frame, prev_state, valid)
    acc = relstd = None
    config = model.config
    k = sequence_exposure(config, frame, prev_state)
    color, fed = frame.color, history                       # what the network sees: times k
    if k is not None:
        color, fed = color * k, history * k
        warped_acc = None if warped_acc is None else warped_acc * k
    if config.accumulate_input:                             # SVGF's accumulation of the input (and moments)
        acc = accumulate_input(color, warped_acc, length, config.accumulate_alpha_min, config.input_std)
        relstd = relative_std(acc) if config.input_std else None
    pyramid, d = scale_features(model, frame, fed, valid, length, color=color if acc is None else acc[:, 0:3],
                                relstd=relstd)
    domains = None
    if config.reads_domain:   # the kernels stay within a surface domain
        domains = domain_pyramid(surface_domain(frame.albedo, frame.depth), config.n_scales)
    outs = model(pyramid, detach_coarse=detach_coarse, domains=domains)   # coarse-to-fine, [layer1..layerN]
    if k is not None:                                       # back to the scene's units
        d = d / k
        acc = None if acc is None else acc / k
    radiance = to_radiance(outs[0].result.float(), d)               # re-modulate by the albedo
    return radiance, outs, RecurrentState(radiance, frame.depth, frame.normal, history, valid, d, length, acc, k)


def sequence_exposure(config, frame: FrameInputs, prev: RecurrentState | None) -> torch.Tensor | None:
    """The (N, 1, 1, 1) input exposure of a network with ``exposure_key``: the previous state's, or on
    a sequence's first frame :func:`~fovden.model.features.autoexposure` of its colour (as
    :class:`fovden.infer.FoveatedDenoiser` sets it on the first frame of every history); None: off."""
    if not config.exposure_key:
        return None
    if prev is not None and prev.exposure is not None:
        return prev.exposure
    return autoexposure(frame.color.detach(), config.exposure_key)


def layer_radiances(outs: Sequence[ScaleOutput], d: torch.Tensor) -> list[torch.Tensor]:
    """Every layer's re-modulated radiance: element i-1 is layer i, (N, 3, ceil(H/2^(i-1)), ...)."""
    return [to_radiance(o.result.float(), downsample_to_layer(d, i)) for i, o in enumerate(outs, start=1)]


@dataclass
class StepRecord:
    """One unrolled frame: its output radiance, per-scale outputs and the state it produced."""

    radiance: torch.Tensor
    outs: list[ScaleOutput]
    state: RecurrentState


def unroll(model, frames: Sequence[FrameInputs], detach_history: bool = False,
           state: RecurrentState | None = None, detach_coarse: bool = False) -> list[StepRecord]:
    """Run :func:`denoise_step` over consecutive frames, feeding each its predecessor's output.

    ``detach_history`` cuts the gradient through the history (truncated BPTT); the default
    back-propagates through the whole unroll, as the network learns from its own history.
    ``detach_coarse``: see :meth:`fovden.model.MultiScaleDenoiser.forward`.
    """
    records = []
    for frame in frames:
        prev = state.detached() if (detach_history and state is not None) else state
        radiance, outs, state = denoise_step(model, frame, prev, detach_coarse)
        records.append(StepRecord(radiance, outs, state))
    return records
