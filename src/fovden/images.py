"""Display-referred picture files: read a background image, resize it, write a PNG.

HWC appears only here, at image I/O: every picture is ``(H, W, 3)`` sRGB-encoded (display
referred), float32 in [0, 1] when read and uint8 when written; row 0 is the top of the image.
Linear HDR frames (OpenEXR) are tone-mapped on reading with the project's one tone map
(:func:`fovden.tonemap.tonemap`).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

from .errors import FovdenError


def read_display_image(path: str) -> np.ndarray:
    """A background picture as ``(H, W, 3)`` sRGB-encoded float32 in [0, 1].

    PNG/JPEG are used as stored; an OpenEXR file (linear HDR: ``R, G, B`` or a sequence frame's
    ``color.*``) is shown with the project's tone map (:mod:`fovden.tonemap`).
    """
    if path.lower().endswith(".exr"):
        return _read_exr_display(path)
    import imageio.v3 as iio

    try:
        img = np.asarray(iio.imread(path))
    except (OSError, ValueError) as exc:
        raise FovdenError(f"{path}: cannot read background image ({exc})") from None
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    scale = float(np.iinfo(img.dtype).max) if np.issubdtype(img.dtype, np.integer) else 1.0
    return np.clip(img[..., :3].astype(np.float32) / scale, 0.0, 1.0)


def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resample an ``(H, W, 3)`` float image to ``(height, width, 3)`` (bilinear, antialiased)."""
    if image.shape[:2] == (height, width):
        return image
    t = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float()
    t = torch.nn.functional.interpolate(t, size=(height, width), mode="bilinear",
                                        align_corners=False, antialias=True)
    return t[0].permute(1, 2, 0).clamp(0.0, 1.0).numpy()


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write an ``(H, W, 3)`` uint8 sRGB image as PNG, atomically.

    The image goes to a temporary file in the target folder (created if missing), which is then
    renamed over ``path``, so a reader never sees a partial PNG; a failed write leaves nothing.
    """
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            Image.fromarray(np.ascontiguousarray(image)).save(f, format="PNG")
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _read_exr_display(path: str) -> np.ndarray:
    """Read an EXR's R, G, B (or Y, or a sequence frame's ``color.*``) tone-mapped to sRGB floats.

    Uses the project's one EXR reader (:func:`fovden.sequence.read_exr`) and tone map
    (:func:`fovden.tonemap.tonemap`).
    """
    from .errors import SequenceError
    from .sequence import read_exr
    from .tonemap import tonemap

    try:
        channels, _ = read_exr(path)
    except SequenceError as exc:
        raise FovdenError(f"cannot read background EXR: {exc}") from None
    for names in (("R", "G", "B"), ("color.R", "color.G", "color.B"), ("Y",) * 3):
        if all(n in channels for n in names):
            break
    else:
        raise FovdenError(f"{path}: no R, G, B, color.* or Y channel to draw (has {sorted(channels)})")
    rgb = torch.from_numpy(np.stack([channels[n] for n in names]))
    return tonemap(rgb).permute(1, 2, 0).numpy().astype(np.float32)


__all__ = ["read_display_image", "resize_image", "write_png"]
