"""The network's channel layout, declared once (style guide: OIDN's named channel lists).

Every scale's UNet sees the **per-scale features** below, downsampled to its layer
(2x2 averaging of the linear quantities, then the log compression), followed, at every
scale but the coarsest, by the **coarse** channels: the next coarser scale's denoised
illumination bilinearly upsampled to this scale. Names follow the EXR layer naming of
``docs/sequence-format.md`` where a channel comes from the file.

=================  ====  ===================================================================
name               from  meaning
=================  ====  ===================================================================
illum.R/G/B        file  log1p(down_i(color) / down_i(d)): demodulated noisy illumination, d =
                         demodulation factor (:func:`fovden.model.features.demodulation_factor`),
                         down_i = 2x2 averaging to scale i (see "per-scale demodulation" below)
normal.X/Y         file  camera-space shading normal, x and y (z is implied, facing camera)
depth.Z            file  linear view depth / frame-wide depth scale (never per crop)
history.R/G/B      warp  log1p(down_i(warp(previous final radiance)) / down_i(d)): history
                         demodulated by the *current* frame's albedo
history.valid      warp  1 where reprojection is valid (:func:`fovden.warp.validity_mask`),
                         0 on disocclusions / off-screen; averaged to a fraction at coarse scales
history.length     warp  1 / n, n = frames since the pixel was disoccluded (SVGF's history length,
                         :func:`fovden.warp.reproject_history_length`); averaged like
                         history.valid. Only with ``NetworkConfig.history_length`` (see below)
accum.relstd       warp  relative standard deviation of the luminance samples the accumulated
                         input averages, sqrt(max(E[l^2] - E[l]^2, 0)) / (E[l] + eps), with
                         SVGF's moments (:func:`fovden.model.features.relative_std`); linear,
                         averaged to each scale. Only with ``NetworkConfig.input_std``
coarse.R/G/B       net   upsampled denoised log-illumination of scale i+1 (scales 1..N-1 only)
=================  ====  ===================================================================

Per-scale demodulation (``NetworkConfig.demodulate_per_scale``, the default since the v9
weights): scale i's output is re-modulated by ``down_i(d)`` and compared with ``down_i(reference)``,
so the illumination it should predict is ``down_i(R) / down_i(d)``; ``down_i(color) / down_i(d)``
is an unbiased estimate of exactly that, and a history that is slightly misaligned with the
current albedo (bilinear reprojection) is not amplified by dark albedo before it is averaged.
Older checkpoints averaged the demodulated values, ``down_i(color / d)``; at scale 1 both are
the same. Measured in BENCHMARKS.md (per-layer section).

History length (``NetworkConfig.history_length``, the default of new networks; checkpoints
without the field have the 10 channels before it, :data:`FEATURE_CHANNELS_NO_LENGTH`): per
pixel ``n_t = min(n_{t-1} + 1, HISTORY_LENGTH_MAX)`` where the reprojection is valid, else 1
(also on the first frame), with ``n_{t-1}`` carried by the **nearest** previous pixel (a count,
as in SVGF's Falcor code: it stays an integer, exact in float16, and every path agrees exactly).
The feature is ``1 / n`` (:func:`fovden.model.features.encode_history_length`): the weight a
running mean gives the new frame (SVGF blends with ``max(0.2, 1/n)``), in (0, 1], finest where
the right blend weight changes fastest (n = 1, 2, 3), and near 0 for any long history, so a
network unrolled over T < ``HISTORY_LENGTH_MAX`` frames in training sees values within
``1/T`` of everything inference can feed it.

Each UNet outputs ``OUTPUT_CHANNELS``: the intermediate log-illumination, the compositor
weight (Vogels et al. 2018, Sec. 5) and the temporal blend weight (Hasselgren et al. 2020).
"""

from __future__ import annotations

#: Per-scale features, in tensor order; width = len(FEATURE_CHANNELS).
FEATURE_CHANNELS: tuple[str, ...] = (
    "illum.R", "illum.G", "illum.B",
    "normal.X", "normal.Y",
    "depth.Z",
    "history.R", "history.G", "history.B",
    "history.valid",
    "history.length",
)
#: The per-scale features of networks without the history length (checkpoints before it).
FEATURE_CHANNELS_NO_LENGTH: tuple[str, ...] = FEATURE_CHANNELS[:-1]
#: The per-scale features of a network with ``NetworkConfig.input_std``: one more, last.
FEATURE_CHANNELS_STD: tuple[str, ...] = FEATURE_CHANNELS + ("accum.relstd",)
#: Clamp of the history length n (SVGF's Falcor pass uses 32).
HISTORY_LENGTH_MAX = 32
#: Channels appended at scales that have a coarser scale.
COARSE_CHANNELS: tuple[str, ...] = ("coarse.R", "coarse.G", "coarse.B")
#: UNet outputs, in tensor order.
OUTPUT_CHANNELS: tuple[str, ...] = (
    "out.R", "out.G", "out.B",   # intermediate denoised log-illumination
    "compositor.a",              # weight of the coarse scale's low frequencies (sigmoid)
    "temporal.alpha",            # weight of the warped history (sigmoid, times history.valid)
)
#: Prediction modes (``NetworkConfig.prediction``): ``direct`` predicts the log-illumination
#: (the weights before issue 12); ``kernel`` predicts normalised per-pixel filter weights.
PREDICTIONS = ("direct", "kernel")


def kernel_output_channels(kernel_size: int, history_kernel_size: int, band_gain: bool = False) -> tuple[str, ...]:
    """UNet outputs of a kernel-predicting scale, in tensor order.

    ``kernel.<dy>.<dx>``: logits of the softmax weights over the ``kernel_size``^2 neighbourhood
    of the scale's noisy illumination (row-major, offsets from -k//2); ``hkernel.<dy>.<dx>``:
    the same over the warped history; then the compositor and temporal weights of the direct mode;
    with ``band_gain`` (``NetworkConfig.band_gain``) last ``compositor.b``, the logit of the gain
    ``b = sigmoid(4 logit + 3)`` of the filtered result's detail band (read at scales 1..N-1).
    """
    def taps(prefix: str, k: int) -> tuple[str, ...]:
        r = k // 2
        return tuple(f"{prefix}.{dy}.{dx}" for dy in range(-r, r + 1) for dx in range(-r, r + 1))

    return (taps("kernel", kernel_size) + taps("hkernel", history_kernel_size) + ("compositor.a", "temporal.alpha")
            + (("compositor.b",) if band_gain else ()))


def output_channels(prediction: str, kernel_size: int = 5, history_kernel_size: int = 3,
                    band_gain: bool = False) -> tuple[str, ...]:
    """The UNet output channels of ``prediction`` mode (see :data:`PREDICTIONS`); ``band_gain``
    (kernel prediction only) adds ``compositor.b``."""
    if prediction == "direct":
        if band_gain:
            raise ValueError("the detail band gain (band_gain) exists for kernel prediction only")
        return OUTPUT_CHANNELS
    if prediction == "kernel":
        return kernel_output_channels(kernel_size, history_kernel_size, band_gain)
    raise ValueError(f"unknown prediction {prediction!r}; choose from {PREDICTIONS}")


#: Full input list of a scale that has a coarser neighbour (scale 1..N-1).
INPUT_CHANNELS: tuple[str, ...] = FEATURE_CHANNELS + COARSE_CHANNELS


def feature_channels(history_length: bool = True, input_std: bool = False) -> tuple[str, ...]:
    """The per-scale features of a network with or without the history length channel, and with
    or without the relative standard deviation of the accumulated input (``input_std``, which
    needs the history length)."""
    if input_std:
        if not history_length:
            raise ValueError("accum.relstd (input_std) needs the history length channel")
        return FEATURE_CHANNELS_STD
    return FEATURE_CHANNELS if history_length else FEATURE_CHANNELS_NO_LENGTH


def _slice(names: tuple[str, ...], prefix: str) -> slice:
    """Contiguous slice of the channels in ``names`` that start with ``prefix``."""
    idx = [i for i, n in enumerate(names) if n.startswith(prefix)]
    return slice(idx[0], idx[-1] + 1)


ILLUM = _slice(FEATURE_CHANNELS, "illum.")
NORMAL = _slice(FEATURE_CHANNELS, "normal.")
DEPTH = _slice(FEATURE_CHANNELS, "depth.")
HISTORY = slice(_slice(FEATURE_CHANNELS, "history.R").start, _slice(FEATURE_CHANNELS, "history.B").stop)
VALID = _slice(FEATURE_CHANNELS, "history.valid")
LENGTH = _slice(FEATURE_CHANNELS, "history.length")   # absent without NetworkConfig.history_length
RELSTD = _slice(FEATURE_CHANNELS_STD, "accum.relstd")   # only with NetworkConfig.input_std
#: Channels that are log-compressed after downsampling (linear illumination-like values).
LOG_CHANNELS = (ILLUM, HISTORY)
OUT_RGB = _slice(OUTPUT_CHANNELS, "out.")
OUT_A = _slice(OUTPUT_CHANNELS, "compositor.a")
OUT_ALPHA = _slice(OUTPUT_CHANNELS, "temporal.alpha")


def input_channels(has_coarse: bool, history_length: bool = True, input_std: bool = False) -> tuple[str, ...]:
    """The input channel names of one scale's UNet."""
    feats = feature_channels(history_length, input_std)
    return feats + COARSE_CHANNELS if has_coarse else feats
