"""The foveation model: which layer (scale) is needed where, and how layers are blended.

Guenther et al. 2012 ("Foveated 3D graphics", Sec. 3) model the minimum angle of resolution
(MAR) as linear in retinal eccentricity ``e``: ``w(e) = m e + w0`` (degrees). The paper (Milef &
Kalantari 2021, Sec. 2.1) uses this with N = 4 layers, layer i downsampled by ``s_i = 2^(i-1)``:
layer i+1, whose pixels subtend ``s_{i+1} w*``, is sharp enough beyond the eccentricity where the
MAR reaches that angle, which gives Eq. 1, ``e_i = (s_{i+1} w* - w0) / m``. Layer i is therefore
needed only inside a disc of radius ``r_i`` (pixels) around the gaze; layer N (the coarsest) is
needed everywhere.

Conventions
-----------
* Pixel coordinates are continuous: pixel (i, j) (column i, row j) covers [i, i+1) x [j, j+1),
  its centre is (i + 0.5, j + 0.5); x right, y down, origin at the top-left.
* Layers are numbered 1 (finest, full resolution) to N (coarsest). Layer i has size
  ceil(W / 2^(i-1)) x ceil(H / 2^(i-1)); a frame point x maps to x / 2^(i-1) on its grid.
* Angles are in degrees, screen lengths in cm, radii in pixels (display or frame, as named).
* A frame whose size differs from the display's is shown full-width on it, so its radii are the
  display radii times ``frame_width / display.width_px``.
* Weights are float32 tensors ``(1, 1, H, W)`` at full frame resolution, in [0, 1].
* Compositing runs from the coarsest layer to the finest (alpha blending, paper Sec. 2.1):
  ``out = L_N``; for i = N-1 .. 1: ``out = lerp(out, L_i, w_i)``, with every ``L_i`` already
  upsampled to full resolution.

Pictures of a layout are drawn by :mod:`fovden.foveation_plot`; picture files are read and
written by :mod:`fovden.images`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import torch

from .boxes import Box, box_area, expand_box
from .errors import FovdenError

#: The paper's number of layers (scales), Sec. 2.
N_LAYERS = 4

#: Default width of the smoothstep fade as a fraction of each layer's radius; see
#: :func:`make_layout` for why it is relative.
BAND_FRACTION = 0.25


# --------------------------------------------------------------------------------------------
# Display geometry and Eq. 1
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Display:
    """A viewing set-up. Defaults: Guenther et al. 2012's desktop display, as used by the paper.

    Attributes:
        width_cm: physical width of the image area, cm (51 cm).
        distance_cm: eye-to-screen viewing distance ``D``, cm (59 cm).
        width_px, height_px: display resolution, pixels (1920 x 1080). Pixels are square, so
            ``px_per_cm = width_px / width_cm`` holds vertically too.
        w0_deg: the MAR at the fovea, ``w0`` in degrees (1/48 deg; Guenther et al. 2012).
        m: the MAR slope, degrees of MAR per degree of eccentricity (0.0220, the conservative
            user-validated value of Guenther et al. 2012).
        w_star_deg: the display's angular resolution ``w*`` in degrees; ``None`` derives it from
            the geometry (see :attr:`w_star`), which is what makes another display consistent.
    """

    width_cm: float = 51.0
    distance_cm: float = 59.0
    width_px: int = 1920
    height_px: int = 1080
    w0_deg: float = 1.0 / 48.0
    m: float = 0.0220
    w_star_deg: float | None = None

    def __post_init__(self) -> None:
        checks = [
            ("width_cm", "--display-width-cm", self.width_cm),
            ("distance_cm", "--distance-cm", self.distance_cm),
            ("width_px", "--display-width-px", self.width_px),
            ("height_px", "--display-height-px", self.height_px),
            ("m", "--m", self.m),
        ]
        if self.w_star_deg is not None:
            checks.append(("w_star_deg", "--w-star", self.w_star_deg))
        for name, flag, value in checks:
            if not (math.isfinite(value) and value > 0):
                raise FovdenError(f"display {name} ({flag}) must be a positive number, got {value!r}")
        if not (math.isfinite(self.w0_deg) and self.w0_deg >= 0):
            raise FovdenError(f"display w0_deg (--w0) must be a non-negative number, got {self.w0_deg!r}")

    @property
    def px_per_cm(self) -> float:
        """Display pixels per cm of screen."""
        return self.width_px / self.width_cm

    @property
    def w_star(self) -> float:
        """``w*`` in degrees: the angle subtended by 2 pixels centred on the screen centre.

        Two pixels span ``2 / px_per_cm`` cm, i.e. ``1 / px_per_cm`` on each side of the centre, so
        ``w* = 2 atan((1 / px_per_cm) / D)``; 0.0516 deg for the default display, the paper's value.
        An explicit ``w_star_deg`` wins.
        """
        if self.w_star_deg is not None:
            return float(self.w_star_deg)
        return math.degrees(2.0 * math.atan((1.0 / self.px_per_cm) / self.distance_cm))


#: Named displays for :func:`parse_display`. Only set-ups whose geometry is stated in a source.
DISPLAY_PRESETS: dict[str, Display] = {
    # Guenther et al. 2012's desktop display, as used by the paper (Milef & Kalantari 2021,
    # Sec. 2.1): 51 cm wide, seen from 59 cm, 1920x1080.
    "paper": Display(),
}

#: Distance (cm) of the flat virtual image an HMD spec is converted to. Any value gives the same
#: layout: w* and the pixel radii depend only on the field of view and the pixel count.
HMD_DISTANCE_CM = 100.0


def parse_display(spec: "str | Display | None") -> Display:
    """A :class:`Display` from a ``--display`` spec (or a ``Display``, returned as is; None: the default).

    Forms:
        * a preset name: ``paper`` (see :data:`DISPLAY_PRESETS`);
        * ``WIDTH_CM,DISTANCE_CM[,WIDTH_PX[xHEIGHT_PX]]``: a flat screen ``WIDTH_CM`` wide seen from
          ``DISTANCE_CM``; the resolution defaults to 1920x1080, a height to the width x 9/16;
        * ``hmd:FOV_X_DEG,WIDTH_PX[xHEIGHT_PX]``: a head-mounted display's per-eye horizontal field
          of view (degrees) and per-eye resolution, converted to the equivalent flat image at
          :data:`HMD_DISTANCE_CM`: a flat virtual image at distance ``D`` filling the field of
          view is ``2 D tan(FOV_X / 2)`` wide. Lens distortion is ignored (pixels are taken as
          equally sized across that flat image): the radii are those of an undistorted flat image
          of the same field of view and pixel count.

    The MAR model (``w0``, ``m``) keeps Guenther et al. 2012's values. Raises
    :class:`FovdenError` (one line) for a spec that does not parse or has non-positive values.
    """
    if spec is None:
        return Display()
    if isinstance(spec, Display):
        return spec
    text = str(spec).strip().lower()
    if text in DISPLAY_PRESETS:
        return DISPLAY_PRESETS[text]
    if text.startswith("hmd:"):
        return _parse_hmd(spec, text[4:])
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (2, 3) or not all(parts):
        raise FovdenError(_display_usage(spec, "expected a preset name, WIDTH_CM,DISTANCE_CM[,WIDTH_PX[xHEIGHT_PX]] "
                                               "or hmd:FOV_X_DEG,WIDTH_PX[xHEIGHT_PX]"))
    width_cm = _spec_number(spec, "WIDTH_CM", parts[0])
    distance_cm = _spec_number(spec, "DISTANCE_CM", parts[1])
    width_px, height_px = _spec_pixels(spec, parts[2]) if len(parts) == 3 else (Display.width_px, Display.height_px)
    return Display(width_cm=width_cm, distance_cm=distance_cm, width_px=width_px, height_px=height_px)


def _parse_hmd(spec, body: str) -> Display:
    parts = [p.strip() for p in body.split(",")]
    if len(parts) != 2 or not all(parts):
        raise FovdenError(_display_usage(spec, "expected hmd:FOV_X_DEG,WIDTH_PX[xHEIGHT_PX], e.g. hmd:90,1440x1600"))
    fov = _spec_number(spec, "FOV_X_DEG", parts[0])
    if fov >= 180.0:
        raise FovdenError(_display_usage(spec, f"FOV_X_DEG must be below 180 degrees, got {fov:g}"))
    width_px, height_px = _spec_pixels(spec, parts[1])
    width_cm = 2.0 * HMD_DISTANCE_CM * math.tan(math.radians(fov) / 2.0)   # flat image filling the FOV
    return Display(width_cm=width_cm, distance_cm=HMD_DISTANCE_CM, width_px=width_px, height_px=height_px)


def _display_usage(spec, why: str) -> str:
    presets = ", ".join(DISPLAY_PRESETS)
    return f"--display {spec!r}: {why} (presets: {presets})"


def _spec_number(spec, name: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (math.isfinite(value) and value > 0):
        raise FovdenError(_display_usage(spec, f"{name} must be a positive number, got {text!r}"))
    return value


def _spec_pixels(spec, text: str) -> tuple[int, int]:
    """``WIDTH_PX`` or ``WIDTH_PXxHEIGHT_PX``; a missing height is the width x 9/16 (16:9)."""
    parts = text.split("x")
    if len(parts) > 2 or not all(p.strip().isdigit() and int(p) > 0 for p in parts):
        raise FovdenError(_display_usage(spec, f"pixels must be WIDTH_PX or WIDTH_PXxHEIGHT_PX (positive "
                                               f"integers), got {text!r}"))
    width = int(parts[0])
    height = int(parts[1]) if len(parts) == 2 else max(1, round(width * 9 / 16))
    return width, height


def display_layout(display: Display, frame_sizes=(), n_layers: int = N_LAYERS) -> dict:
    """JSON-ready summary of a display and the layer radii it gives (what the commands print).

    ``frame_sizes``: ``(width, height)`` pairs of the frames shown full-width on it; each gets its
    radii in frame pixels (:func:`radii_frame_px`).
    """
    sizes = sorted({(int(w), int(h)) for w, h in frame_sizes})
    return {
        "width_cm": display.width_cm, "distance_cm": display.distance_cm,
        "width_px": display.width_px, "height_px": display.height_px,
        "w0_deg": display.w0_deg, "m": display.m, "w_star_deg": display.w_star,
        "eccentricities_deg": eccentricities_deg(display, n_layers),
        "radii_display_px": radii_display_px(display, n_layers),
        "frames": [{"width": w, "height": h, "radii_frame_px": radii_frame_px(display, w, n_layers)}
                   for w, h in sizes],
    }


def format_display_layout(summary: dict, name: str | None = None) -> str:
    """One log line of a :func:`display_layout` summary (``name``: the spec it came from)."""
    d = summary
    radii = lambda rs: ", ".join(f"{r:.1f}" for r in rs)  # noqa: E731
    text = (f"display{f' {name}' if name else ''}: {d['width_cm']:.4g} cm wide at {d['distance_cm']:.4g} cm, "
            f"{d['width_px']}x{d['height_px']} px; w* = {d['w_star_deg']:.5f} deg; layer 1..{len(d['radii_display_px'])} "
            f"radii {radii(d['radii_display_px'])} display px")
    for f in d["frames"]:
        text += f"; {radii(f['radii_frame_px'])} px at {f['width']}x{f['height']}"
    return text


def layer_scale(i: int) -> int:
    """Downsampling factor of layer i (1-based): ``s_i = 2^(i-1)`` (paper Sec. 2.1; s_3 = 4)."""
    if i < 1:
        raise ValueError(f"layers are numbered from 1, got {i}")
    return 2 ** (i - 1)


def eccentricities_deg(display: Display = Display(), n_layers: int = N_LAYERS) -> list[float]:
    """Outer eccentricity ``e_i`` (degrees) of layers i = 1 .. N-1.

    Guenther et al. 2012 / paper Eq. 1: ``e_i = (s_{i+1} w* - w0) / m``. A negative value means
    layer i+1 is sharp enough even at the fovea (a display finer than the eye resolves).
    """
    _check_layers(n_layers)
    w_star = display.w_star
    return [(layer_scale(i + 1) * w_star - display.w0_deg) / display.m for i in range(1, n_layers)]


def radii_display_px(display: Display = Display(), n_layers: int = N_LAYERS) -> list[float]:
    """Radius ``r_i`` (display pixels) of layers i = 1 .. N-1 around the gaze.

    ``r_i = D tan(e_i) * px_per_cm`` (paper Sec. 2.1), clamped to 0 for a negative ``e_i``.
    Raises :class:`FovdenError` when some ``e_i`` reaches 90 degrees (no finite radius).
    """
    radii = []
    for i, e in enumerate(eccentricities_deg(display, n_layers), start=1):
        if e >= 90.0:
            raise FovdenError(
                f"layer {i}'s eccentricity is {e:.1f} deg (>= 90): this display is too coarse for "
                f"the foveation model; check --w-star/--display-width-px/--distance-cm/--m"
            )
        radii.append(max(0.0, display.distance_cm * math.tan(math.radians(e)) * display.px_per_cm))
    return radii


def radii_frame_px(display: Display, frame_width: int, n_layers: int = N_LAYERS) -> list[float]:
    """Radii of layers 1 .. N-1 in pixels of a ``frame_width``-wide frame shown full-width."""
    scale = frame_width / display.width_px
    return [r * scale for r in radii_display_px(display, n_layers)]


def layer_size(width: int, height: int, i: int) -> tuple[int, int]:
    """Size ``(width_i, height_i)`` of layer i: ``ceil(W / 2^(i-1)), ceil(H / 2^(i-1))``."""
    s = layer_scale(i)
    return -(-width // s), -(-height // s)


def smoothstep(e0, e1, x):
    """Hermite cubic step: 0 for ``x <= e0``, 1 for ``x >= e1``, ``3t^2 - 2t^3`` between.

    Works on Python floats and on tensors (``x`` a tensor, ``e0``/``e1`` floats). ``e1 <= e0``
    gives a hard step at ``e1``.
    """
    if isinstance(x, torch.Tensor):
        if e1 <= e0:
            return (x >= e1).to(x.dtype if x.is_floating_point() else torch.float32)
        t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0)
        return t * t * (3.0 - 2.0 * t)
    if e1 <= e0:
        return 1.0 if x >= e1 else 0.0
    t = min(1.0, max(0.0, (x - e0) / (e1 - e0)))
    return t * t * (3.0 - 2.0 * t)


# --------------------------------------------------------------------------------------------
# The layout of one frame size + gaze
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FoveationLayout:
    """Everything foveation needs for one frame size and gaze.

    Attributes:
        width, height: full frame size in pixels (layer 1).
        gaze: ``(x, y)`` in continuous frame pixels (may lie outside the frame).
        radii: radii ``r_i`` of layers 1 .. N-1 in frame pixels (non-increasing not required).
        band: width of the smoothstep fade in frame pixels, the same for every layer; ``None``
            uses ``band_fraction * r_i`` per layer (the default, see :func:`make_layout`).
        band_fraction: fade width relative to each radius, used when ``band`` is ``None``.
        n_layers: N; layer N is the base layer, weight 1 everywhere.

    Layer i's blend weight is ``w_i = 1 - smoothstep(r_i - b_i, r_i, d)`` with ``d`` the distance
    from a pixel centre to the gaze, so it is exactly 0 from ``d >= r_i`` on: nothing of layer i
    is needed outside its disc. ``b_i`` is clamped to ``[0, r_i]``.
    """

    width: int
    height: int
    gaze: tuple[float, float]
    radii: tuple[float, ...]
    band: float | None = None
    band_fraction: float = BAND_FRACTION
    n_layers: int = N_LAYERS
    _bands: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check_layers(self.n_layers)
        if self.width < 1 or self.height < 1:
            raise FovdenError(f"frame size must be positive, got {self.width}x{self.height}")
        radii = tuple(float(r) for r in self.radii)
        if len(radii) != self.n_layers - 1 or not all(math.isfinite(r) and r >= 0 for r in radii):
            raise FovdenError(f"need {self.n_layers - 1} finite non-negative radii, got {self.radii!r}")
        if self.band is not None and not (math.isfinite(self.band) and self.band >= 0):
            raise FovdenError(f"--band must be a non-negative number of pixels, got {self.band!r}")
        if not (math.isfinite(self.band_fraction) and 0 <= self.band_fraction <= 1):
            raise FovdenError(f"--band-fraction must lie in [0, 1], got {self.band_fraction!r}")
        bands = tuple(
            min(r, self.band if self.band is not None else self.band_fraction * r) for r in radii
        )
        object.__setattr__(self, "radii", radii)
        object.__setattr__(self, "gaze", (float(self.gaze[0]), float(self.gaze[1])))
        object.__setattr__(self, "_bands", bands)

    # ---- per-layer geometry -----------------------------------------------------------------
    @property
    def bands(self) -> tuple[float, ...]:
        """Effective fade width ``b_i`` (frame pixels) of layers 1 .. N-1."""
        return self._bands

    def layer_size(self, i: int) -> tuple[int, int]:
        """``(width_i, height_i)`` of layer i."""
        self._check_layer(i)
        return layer_size(self.width, self.height, i)

    def weight(self, i: int, device=None, box: Box | None = None) -> torch.Tensor:
        """Blend weight of layer i, float32 ``(1, 1, H, W)`` at full frame resolution, in [0, 1].

        ``w_i = 1 - smoothstep(r_i - b_i, r_i, |p - gaze|)`` at pixel centres ``p``; layer N is 1
        everywhere. ``box = (x0, y0, x1, y1)`` (half-open, frame pixels) returns only that window,
        shape ``(1, 1, y1 - y0, x1 - x0)``, for region-wise compositing.
        """
        self._check_layer(i)
        x0, y0, x1, y1 = box if box is not None else (0, 0, self.width, self.height)
        if i == self.n_layers:
            return torch.ones(1, 1, y1 - y0, x1 - x0, dtype=torch.float32, device=device)
        r, b = self.radii[i - 1], self._bands[i - 1]
        d = self._distance(x0, y0, x1, y1, device)
        return (1.0 - smoothstep(r - b, r, d))[None, None]

    def layer_weight(self, i: int, box: Box, device=None) -> torch.Tensor:
        """Blend weight of layer i at its own pixels, float32 ``(1, 1, y1 - y0, x1 - x0)`` over
        ``box`` (half-open, layer-i pixels): ``w_i`` (:meth:`weight`) at each layer-i pixel's centre
        in frame pixels, ``((x + 0.5) s_i, (y + 0.5) s_i)``. What the geometry-aware composite
        (``NetworkConfig.composite_geometry``, :func:`fovden.infer.geometry_composite`) blends layer i
        with, at layer i's resolution; 0 outside the layer's :meth:`core_box`, as :meth:`weight` is."""
        self._check_layer(i)
        x0, y0, x1, y1 = box
        if i == self.n_layers:
            return torch.ones(1, 1, y1 - y0, x1 - x0, dtype=torch.float32, device=device)
        s = float(layer_scale(i))
        xs = (torch.arange(x0, x1, dtype=torch.float32, device=device) + 0.5) * s - self.gaze[0]
        ys = (torch.arange(y0, y1, dtype=torch.float32, device=device) + 0.5) * s - self.gaze[1]
        d = torch.sqrt(ys[:, None] ** 2 + xs[None, :] ** 2)
        r, b = self.radii[i - 1], self._bands[i - 1]
        return (1.0 - smoothstep(r - b, r, d))[None, None]

    def composite_weights(self, device=None) -> list[torch.Tensor]:
        """Effective contribution ``c_i`` of layers 1 .. N to the composite, each ``(1, 1, H, W)``.

        Unrolling the coarse-to-fine lerp gives ``c_i = w_i prod_{j<i} (1 - w_j)`` for i < N and
        ``c_N = prod_{j<N} (1 - w_j)``; they sum to 1 everywhere.
        """
        remaining = torch.ones(1, 1, self.height, self.width, dtype=torch.float32, device=device)
        out = []
        for i in range(1, self.n_layers):
            w = self.weight(i, device)
            out.append(remaining * w)
            remaining = remaining * (1.0 - w)
        out.append(remaining)
        return out

    def core_box(self, i: int, align: int = 1, margin: int = 0) -> Box | None:
        """Layer i's core region ``(x0, y0, x1, y1)``, half-open, in layer-i pixels.

        The bounding box of the part of layer i's disc (radius ``r_i / s_i`` around
        ``gaze / s_i``) that lies inside the layer, widened by ``margin`` layer pixels (e.g. 1 for
        the footprint of bilinear upsampling), expanded outward to multiples of ``align`` and
        clipped to the layer. It holds every layer-i pixel that overlaps the open disc, hence
        every pixel under which the full-resolution weight ``w_i`` is nonzero. ``None`` when the
        disc misses the frame; layer N's box is the whole layer.
        """
        self._check_layer(i)
        if align < 1 or margin < 0:
            raise FovdenError(f"--align must be >= 1 and margin >= 0, got align={align}, margin={margin}")
        wi, hi = self.layer_size(i)
        if i == self.n_layers:
            return (0, 0, wi, hi)
        s = layer_scale(i)
        cx, cy, r = self.gaze[0] / s, self.gaze[1] / s, self.radii[i - 1] / s
        span = _disc_rect_span(cx, cy, r, wi, hi)
        if span is None:
            return None
        (ax, bx), (ay, by) = span
        tight = (math.floor(ax), math.floor(ay), math.ceil(bx), math.ceil(by))
        return expand_box(tight, margin, (wi, hi), align)

    def core_box_frame(self, i: int, align: int = 1, margin: int = 0) -> Box | None:
        """:meth:`core_box` mapped to frame pixels (times ``s_i``, clipped to the frame)."""
        box = self.core_box(i, align, margin)
        if box is None:
            return None
        s = layer_scale(i)
        x0, y0, x1, y1 = box
        return (x0 * s, y0 * s, min(self.width, x1 * s), min(self.height, y1 * s))

    def coverage(self, i: int, align: int = 1, margin: int = 0) -> float:
        """Fraction of layer i's pixels inside its core box (0 when there is none)."""
        wi, hi = self.layer_size(i)
        return box_area(self.core_box(i, align, margin)) / (wi * hi)

    def speedup_bound(self, align: int = 1, margin: int = 0) -> float:
        """Pixel-count bound on the foveation speed-up: all layers' pixels / core-box pixels."""
        full = sum(math.prod(self.layer_size(i)) for i in range(1, self.n_layers + 1))
        core = sum(box_area(self.core_box(i, align, margin)) for i in range(1, self.n_layers + 1))
        return full / core

    # ---- helpers ----------------------------------------------------------------------------
    def _distance(self, x0: int, y0: int, x1: int, y1: int, device) -> torch.Tensor:
        """Distance (frame pixels) from the centres of pixels [x0, x1) x [y0, y1) to the gaze."""
        xs = torch.arange(x0, x1, dtype=torch.float32, device=device) + 0.5 - self.gaze[0]
        ys = torch.arange(y0, y1, dtype=torch.float32, device=device) + 0.5 - self.gaze[1]
        return torch.sqrt(ys[:, None] ** 2 + xs[None, :] ** 2)  # (h, w)

    def _check_layer(self, i: int) -> None:
        if not 1 <= i <= self.n_layers:
            raise ValueError(f"layer index must be in 1..{self.n_layers}, got {i}")


def make_layout(
    width: int,
    height: int,
    gaze: tuple[float, float],
    display: Display = Display(),
    band: float | None = None,
    n_layers: int = N_LAYERS,
    band_fraction: float = BAND_FRACTION,
) -> FoveationLayout:
    """The layout of a ``width`` x ``height`` frame, shown full-width on ``display``, at ``gaze``.

    ``band`` (frame pixels) fixes the smoothstep fade width for every layer. The default
    (``None``) fades over ``band_fraction * r_i`` = a quarter of each radius, because (a) the
    Guenther et al. 2012 MAR is linear in eccentricity, so a fade proportional to the radius is
    the same relative eccentricity range at every layer boundary (a fixed width would be a soft
    blur around layer 1 yet a hard seam at layer 3); (b) it scales with the frame exactly as the
    radii do, so a 384x216 preview shows the 1080p layout at 0.2; (c) it stays inside the disc,
    keeping layer i unneeded beyond ``r_i``, while inner 3/4 of each disc is pure layer i.
    """
    radii = radii_frame_px(display, width, n_layers)
    return FoveationLayout(width, height, tuple(gaze), tuple(radii), band, band_fraction, n_layers)


def composite(layers_fullres: Sequence[torch.Tensor], layout: FoveationLayout) -> torch.Tensor:
    """Reference foveated composite of N layers already upsampled to full resolution.

    Args:
        layers_fullres: N tensors ``(B, C, H, W)`` (any float dtype, any colour space - the
            blend is linear), layer 1 first; ``H, W`` = the layout's frame size.
        layout: the frame's :class:`FoveationLayout`.

    Returns:
        ``(B, C, H, W)``: ``out = L_N``, then ``out = lerp(out, L_i, w_i)`` for i = N-1 .. 1
        (coarse-to-fine alpha blending, paper Sec. 2.1).
    """
    if len(layers_fullres) != layout.n_layers:
        raise ValueError(f"need {layout.n_layers} layers, got {len(layers_fullres)}")
    for i, layer in enumerate(layers_fullres, start=1):
        if layer.dim() != 4 or tuple(layer.shape[-2:]) != (layout.height, layout.width):
            raise ValueError(
                f"layer {i} must be (B, C, {layout.height}, {layout.width}) at full resolution, "
                f"got {tuple(layer.shape)}"
            )
    out = layers_fullres[-1]
    for i in range(layout.n_layers - 1, 0, -1):
        layer = layers_fullres[i - 1]
        w = layout.weight(i, device=layer.device).to(layer.dtype)
        out = torch.lerp(out, layer, w)
    return out


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------
def foveation_report(layout: FoveationLayout, display: Display, align: int = 1) -> dict:
    """JSON-ready description of a layout: display, w*, e_i, r_i, sizes, core boxes, coverage."""
    ecc = eccentricities_deg(display, layout.n_layers)
    r_disp = radii_display_px(display, layout.n_layers)
    layers = []
    for i in range(1, layout.n_layers + 1):
        base = i == layout.n_layers
        box = layout.core_box(i, align)
        layers.append({
            "layer": i,
            "scale": layer_scale(i),
            "eccentricity_deg": None if base else ecc[i - 1],
            "radius_display_px": None if base else r_disp[i - 1],
            "radius_frame_px": None if base else layout.radii[i - 1],
            "band_frame_px": None if base else layout.bands[i - 1],
            "size": list(layout.layer_size(i)),
            "core_box": None if box is None else list(box),
            "core_box_frame": None if box is None else list(layout.core_box_frame(i, align)),
            "core_pixels": box_area(box),
            "coverage": layout.coverage(i, align),
        })
    full = sum(math.prod(layer["size"]) for layer in layers)
    core = sum(layer["core_pixels"] for layer in layers)
    return {
        "display": {
            "width_cm": display.width_cm, "distance_cm": display.distance_cm,
            "width_px": display.width_px, "height_px": display.height_px,
            "w0_deg": display.w0_deg, "m": display.m,
            "w_star_deg": display.w_star, "w_star_derived": display.w_star_deg is None,
            "px_per_cm": display.px_per_cm,
        },
        "frame": {"width": layout.width, "height": layout.height,
                  "scale_to_display": layout.width / display.width_px},
        "gaze": list(layout.gaze),
        "band": "fraction" if layout.band is None else "pixels",
        "band_value": layout.band_fraction if layout.band is None else layout.band,
        "align": align,
        "layers": layers,
        "full_pixels": full,
        "core_pixels": core,
        "speedup_bound": full / core,
    }


# --------------------------------------------------------------------------------------------
# Private helpers
# --------------------------------------------------------------------------------------------
def _check_layers(n_layers: int) -> None:
    if n_layers < 2:
        raise FovdenError(f"foveation needs at least 2 layers, got {n_layers}")


def _disc_rect_span(cx: float, cy: float, r: float, w: int, h: int):
    """x- and y-extent of (open disc at (cx, cy), radius r) intersected with [0, w] x [0, h].

    The vertical line at x meets the intersection iff ``(x - cx)^2 < r^2 - dy^2`` with ``dy`` the
    distance from ``cy`` to [0, h] (and likewise for y). ``None`` when the disc misses the rect.
    """
    dx = max(0.0, -cx, cx - w)
    dy = max(0.0, -cy, cy - h)
    if dx * dx + dy * dy >= r * r:
        return None
    hx = math.sqrt(r * r - dy * dy)
    hy = math.sqrt(r * r - dx * dx)
    return (max(0.0, cx - hx), min(float(w), cx + hx)), (max(0.0, cy - hy), min(float(h), cy + hy))
