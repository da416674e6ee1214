"""Frame overlays and MP4 writing (imageio-ffmpeg) for ``denoise --video`` and the demo."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import FovdenError
from .foveation import FoveationLayout
from .foveation_plot import draw_layer_map


def overlay(image: np.ndarray, layout: FoveationLayout | None, layers: bool = True) -> np.ndarray:
    """Draw the gaze marker (and, with ``layers``, the layer outlines) over an sRGB8 image.

    Args:
        image: (H, W, 3) uint8 sRGB.
        layout: the frame's foveation layout (None: returned unchanged).
    """
    if layout is None:
        return image
    if not layers:
        out = image.copy()
        gx, gy = int(layout.gaze[0]), int(layout.gaze[1])
        r = max(2, min(image.shape[:2]) // 100)
        ys, xs = np.ogrid[: image.shape[0], : image.shape[1]]
        out[(xs - gx) ** 2 + (ys - gy) ** 2 <= r * r] = (255, 0, 0)
        return out
    return draw_layer_map(layout, background=image.astype(np.float32) / 255.0, opacity=0.0)


def layer_map(layout: FoveationLayout) -> np.ndarray:
    """(H, W, 3) uint8 picture of which layer contributes where (tinted, with rings)."""
    return draw_layer_map(layout, background=None, opacity=0.8)


class VideoWriter:
    """H.264 MP4 writer; pads frames to even sizes (yuv420p). Written to a temporary name, then renamed."""

    def __init__(self, path: str | os.PathLike, fps: float = 30.0):
        import imageio.v2 as imageio

        self.path = Path(path)
        if self.path.suffix.lower() not in (".mp4", ".mov", ".mkv"):
            raise FovdenError(f"{self.path}: video output must end in .mp4 (or .mov/.mkv)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(self.path.stem + f".tmp{os.getpid()}" + self.path.suffix)
        self._writer = imageio.get_writer(self._tmp, fps=fps, codec="libx264", quality=8,
                                          macro_block_size=1, pixelformat="yuv420p")

    def append(self, image: np.ndarray) -> None:
        """Append one (H, W, 3) uint8 frame."""
        h, w = image.shape[:2]
        if h % 2 or w % 2:
            image = np.pad(image, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        self._writer.append_data(image)

    def close(self) -> Path:
        self._writer.close()
        os.replace(self._tmp, self.path)
        return self.path
