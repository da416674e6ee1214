"""Pictures of a foveation layout (matplotlib): which layer contributes where.

The model itself (eccentricities, radii, weights, core boxes) is :mod:`fovden.foveation`; this
module only draws it. Images are ``(H, W, 3)`` display-referred sRGB, x right, y down, origin at
the top-left, in the frame pixels of :mod:`fovden.foveation`'s conventions.
"""

from __future__ import annotations

import numpy as np
import torch

from .foveation import FoveationLayout

#: Layer colours of the layer map (RGB in [0, 1]): layer 1 red .. layer 4 blue.
LAYER_COLOURS = np.array([[0.90, 0.25, 0.20], [0.95, 0.70, 0.15], [0.30, 0.75, 0.35],
                          [0.25, 0.45, 0.90]], dtype=np.float32)


def draw_layer_map(layout: FoveationLayout, background: np.ndarray | None = None,
                   align: int = 1, opacity: float = 0.35) -> np.ndarray:
    """Picture of the layout: layers tinted by their composite weight, rings, core boxes, gaze.

    Args:
        layout: the layout to draw.
        background: ``(H, W, 3)`` display-referred (sRGB-encoded) float in [0, 1] at the frame
            size, or ``None`` for a mid-grey canvas.
        align: alignment of the drawn core boxes.
        opacity: strength of the layer tint over the background.

    Returns:
        ``(H, W, 3)`` uint8 sRGB image of the frame's size.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Rectangle

    w, h = layout.width, layout.height
    if background is None:
        background = np.full((h, w, 3), 0.5, dtype=np.float32)
    if background.shape != (h, w, 3):
        raise ValueError(f"background must be ({h}, {w}, 3), got {background.shape}")
    weights = torch.cat(layout.composite_weights(), dim=1)[0].permute(1, 2, 0).numpy()  # (H, W, N)
    colours = LAYER_COLOURS[np.arange(layout.n_layers) % len(LAYER_COLOURS)]
    tint = weights @ colours  # (H, W, 3)
    image = (1.0 - opacity) * np.clip(background, 0.0, 1.0) + opacity * tint

    dpi = 100
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.imshow(image, extent=(0, w, h, 0), interpolation="nearest")
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.axis("off")
    lw = max(0.5, min(w, h) / 400)
    for i in range(1, layout.n_layers):
        colour = colours[i - 1]
        r, b = layout.radii[i - 1], layout.bands[i - 1]
        ax.add_patch(Circle(layout.gaze, r, fill=False, color=colour, lw=lw))
        ax.add_patch(Circle(layout.gaze, r - b, fill=False, color=colour, lw=lw * 0.5, ls="--"))
        box = layout.core_box_frame(i, align)
        if box is not None:
            x0, y0, x1, y1 = box
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, color=colour,
                                   lw=lw * 0.5, ls=":"))
        ax.text(layout.gaze[0] + r * 0.7071, layout.gaze[1] - r * 0.7071, f"L{i}", color=colour,
                fontsize=max(4.0, min(w, h) / 60), clip_on=True)
    ax.add_patch(Circle(layout.gaze, max(1.5, min(w, h) / 150), color=(1.0, 0.0, 0.0)))
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[:h, :w, :3])


__all__ = ["LAYER_COLOURS", "draw_layer_map"]
