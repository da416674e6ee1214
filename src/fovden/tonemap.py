"""The one tone map of fovden: PNGs, videos and every tone-mapped metric use it.

Definition (applied per pixel and per RGB channel, ``c`` = linear scene-referred radiance)::

    v = max(exposure * c, 0)           # negative / NaN radiance -> 0
    t = v / (1 + v)                    # Reinhard et al. 2002, "Photographic Tone Reproduction
                                       #   for Digital Images", Eq. 3 (simple global operator)
    s = OETF_sRGB(t)                   # IEC 61966-2-1:1999 sRGB transfer function

    OETF_sRGB(t) = 12.92 t                    if t <= 0.0031308
                   1.055 t^(1/2.4) - 0.055    otherwise

Properties: monotone non-decreasing, ``0 -> 0``, ``inf -> 1``, output in [0, 1] and display
encoded (sRGB). Reinhard is applied per channel (not on luminance) so that no channel can
exceed 1 and no gamut clipping is needed; highlights desaturate towards white. Radiance 1
maps to Reinhard 0.5, i.e. sRGB code ~0.735, so scenes exposed around 1 stay mid-range.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import torch

__all__ = ["reinhard", "srgb_oetf", "tonemap", "to_srgb8", "save_png"]


def reinhard(x: torch.Tensor) -> torch.Tensor:
    """Reinhard et al. 2002, Eq. 3, per channel: ``x / (1 + x)`` of ``max(x, 0)`` (NaN -> 0)."""
    v = torch.nan_to_num(x, nan=0.0, posinf=float("inf")).clamp_min(0.0)
    return torch.where(torch.isinf(v), torch.ones_like(v), v / (1.0 + v))


def srgb_oetf(t: torch.Tensor) -> torch.Tensor:
    """sRGB transfer function (IEC 61966-2-1:1999): linear [0, 1] -> display-encoded [0, 1]."""
    t = t.clamp(0.0, 1.0)
    return torch.where(t <= 0.0031308, 12.92 * t, 1.055 * t.clamp_min(0.0031308).pow(1.0 / 2.4) - 0.055)


def tonemap(x: torch.Tensor, exposure: float = 1.0) -> torch.Tensor:
    """Tone map linear HDR radiance to display-encoded sRGB in [0, 1].

    Args:
        x: linear scene-referred HDR radiance, any shape (typically (N, 3, H, W) float32).
        exposure: linear scale applied before the tone curve.

    Returns:
        Tensor of ``x``'s shape and dtype, sRGB-encoded, in [0, 1] (``*_tm`` in fovden names).
    """
    return srgb_oetf(reinhard(x * exposure))


def to_srgb8(x: torch.Tensor, exposure: float = 1.0) -> np.ndarray:
    """Tone map and quantise one frame for PNG / video.

    Args:
        x: (1, 3, H, W) or (3, H, W) linear HDR radiance.

    Returns:
        (H, W, 3) uint8 numpy array, sRGB, rounded to nearest.
    """
    if x.dim() == 4:
        if x.shape[0] != 1:
            raise ValueError(f"to_srgb8: expected one frame (1, 3, H, W), got {tuple(x.shape)}")
        x = x[0]
    if x.dim() != 3 or x.shape[0] != 3:
        raise ValueError(f"to_srgb8: expected (3, H, W) RGB, got {tuple(x.shape)}")
    tm = tonemap(x.detach().float().cpu(), exposure)
    return (tm * 255.0 + 0.5).floor().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).contiguous().numpy()


def save_png(path: str | os.PathLike, x: torch.Tensor, exposure: float = 1.0) -> None:
    """Write a tone-mapped 8-bit sRGB PNG of ``x`` ((1, 3, H, W) linear HDR) atomically.

    The image is written to a temporary file in the target directory and renamed over
    ``path``, so a reader never sees a partial PNG.
    """
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = Image.fromarray(to_srgb8(x, exposure))
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            img.save(f, format="PNG")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
