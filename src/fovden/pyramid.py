"""Image pyramids at factor 2, shared by the network, foveated inference and the metrics.

Convention: layer 1 is the full-resolution image, layer i has size
``ceil(H / 2^(i-1)) x ceil(W / 2^(i-1))``. Odd sizes are handled by replicating the last
row/column before 2x2 averaging, so every coarse pixel is the mean of a 2x2 block of fine
pixels whose centres surround the coarse pixel's centre (pixel-centre convention
``(i + 0.5) * 2 = 2i + 1``). Upsampling is bilinear with ``align_corners=False``, which
maps pixel centres consistently with that averaging.

All functions take and return float32 NCHW tensors and are differentiable; they are local
(a pixel depends on a few neighbours only), so running them on a crop aligned to even
coordinates gives the crop of the full result away from the crop's border.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def downsample2x(x: torch.Tensor) -> torch.Tensor:
    """2x2 box average: (N, C, H, W) -> (N, C, ceil(H/2), ceil(W/2)).

    Odd sizes replicate the last row/column first. This is the "bilinear downsampling at
    factor 2" of the paper's Fig. 3 (a bilinear filter at exactly factor 2 is a 2x2 box).
    """
    h, w = x.shape[-2:]
    if h % 2 or w % 2:
        x = F.pad(x, (0, w % 2, 0, h % 2), mode="replicate")
        h, w = h + h % 2, w + w % 2
    if x.is_contiguous():
        # Bilinear sampling at exactly half the size (align_corners=False) reads each output at
        # the centre of its 2x2 block with weights 1/4: the same box average (to 1 ulp), and on
        # CPU ~3x faster than avg_pool2d for NCHW tensors (measured: 10 x 1080p channels, 6.8 vs
        # 20.2 ms, 2 threads). Channels-last tensors keep avg_pool2d, which is fast for them.
        return F.interpolate(x, size=(h // 2, w // 2), mode="bilinear", align_corners=False)
    return F.avg_pool2d(x, 2)


def upsample2x(x: torch.Tensor, size: tuple[int, int] | None = None) -> torch.Tensor:
    """Bilinear 2x upsampling (``align_corners=False``): (N, C, h, w) -> (N, C, 2h, 2w).

    ``size=(H, W)`` crops the result to the fine layer's size (H <= 2h, W <= 2w), the
    inverse of :func:`downsample2x`'s ceil rounding.
    """
    y = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
    if size is not None:
        y = y[..., : size[0], : size[1]]
    return y


def downsample_to_layer(x: torch.Tensor, layer: int) -> torch.Tensor:
    """``x`` (N, C, H, W) reduced to layer ``layer``'s size: repeated :func:`downsample2x`.

    Layer 1 is ``x`` unchanged; layer i has size ``ceil(H / 2^(i-1)) x ceil(W / 2^(i-1))``. This
    is the "bilinear downsampling at factor 2" of the paper's Fig. 3 per-layer tests.

    Raises:
        ValueError: ``layer < 1`` (layers are numbered from 1).
    """
    if layer < 1:
        raise ValueError(f"downsample_to_layer: layers are numbered from 1, got {layer}")
    for _ in range(layer - 1):
        x = downsample2x(x)
    return x


def build_pyramid(x: torch.Tensor, n_layers: int = 4) -> list[torch.Tensor]:
    """``[layer1, layer2, ..., layerN]`` of ``x`` (N, C, H, W); element 0 is ``x`` itself."""
    levels = [x]
    for _ in range(n_layers - 1):
        levels.append(downsample2x(levels[-1]))
    return levels


def low_pass(x: torch.Tensor) -> torch.Tensor:
    """``up(down(x))``: the low-frequency part of ``x`` at the same size (Vogels et al. 2018, Sec. 5)."""
    return upsample2x(downsample2x(x), size=tuple(x.shape[-2:]))
