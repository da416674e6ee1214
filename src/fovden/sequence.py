"""Sequence I/O: the frame-sequence interchange format (``shared/docs/sequence-format.md``, v1).

A sequence is a directory with ``sequence.json``, one multi-channel scanline EXR per frame
(``frame_0000.exr`` ...; channel names ``layer.channel``) and an optional ``gaze.csv``.

Conventions
-----------
* Frames come out as float32 **NCHW** tensors, ``(1, C, H, W)`` with ``C = len(LAYERS[name])``
  and the channels in the order of :data:`LAYERS`. EXR pixel data is HWC only inside this module.
* Pixel (0, 0) is the top-left pixel; x right, y down. ``motion`` is backward, in pixels;
  ``normal`` is camera space, OpenGL convention (+X right, +Y up, +Z towards the viewer).
* ``color`` / ``reference`` are linear, scene-referred HDR radiance. On read, non-finite or
  negative values are replaced by 0 and the touched pixels counted (format doc, "Reading rules");
  this is never an error. The auxiliary layers are sanitised too (:func:`sanitize_layer`: what
  cannot be a valid value becomes what the format writes where there is no surface or no
  history), counted per layer the same way, so one bad pixel never turns a frame, or through
  the history every later frame, into NaN.
* Every file is written atomically (temporary name in the same directory, then ``os.replace``),
  and :class:`SequenceWriter` refuses to write into the directories it was told are inputs.

Errors in a sequence on disk raise :class:`fovden.errors.SequenceError` naming the file (and
frame / channel) and what is wrong.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Union

import numpy as np
import torch

from .errors import SequenceError

FORMAT_NAME = "fovden-sequence"
FORMAT_VERSION = 1
#: Versions of ``sequence.json`` this module reads.
SUPPORTED_VERSIONS = (1,)
SEQUENCE_JSON = "sequence.json"
GAZE_CSV = "gaze.csv"

#: Layer name -> its channels, in tensor order. The EXR channel names are ``f"{layer}.{ch}"``.
LAYERS: dict[str, tuple[str, ...]] = {
    "color": ("R", "G", "B"),
    "albedo": ("R", "G", "B"),
    "normal": ("X", "Y", "Z"),
    "depth": ("Z",),
    "motion": ("X", "Y"),
    "reference": ("R", "G", "B"),
}
REQUIRED_LAYERS = ("color", "albedo", "normal", "depth", "motion")
OPTIONAL_LAYERS = ("reference",)
#: Radiance layers: sanitised on read (non-finite or negative -> 0, counted).
RADIANCE_LAYERS = ("color", "reference")
#: Depth at or above this (scene units) is "at infinity": read as 0, an escaped ray, like a
#: non-finite or negative depth. Renderers that write FLT_MAX (3.4e38) for the sky are common, and
#: a sum of such values overflows the frame's depth scale.
DEPTH_INFINITE = 1e30
#: Motion is clamped to +-MOTION_LIMIT pixels; a non-finite motion becomes +MOTION_LIMIT in x and
#: y, which points off-screen (for any frame smaller than that), so the pixel gets no history.
MOTION_LIMIT = 1e6
#: Layers :class:`SequenceWriter` stores as HALF (noise-free [0, 1] / unit-vector data).
#: Radiance, depth and motion stay FLOAT (precision matters for training and reprojection).
HALF_LAYERS = ("albedo", "normal")

ArrayLike = Union[torch.Tensor, np.ndarray]
XY = tuple[float, float]


def channel_names(layer: str) -> list[str]:
    """EXR channel names of ``layer``, e.g. ``channel_names("depth") == ["depth.Z"]``."""
    return [f"{layer}.{c}" for c in LAYERS[layer]]


# --------------------------------------------------------------------------------------------
# EXR I/O
# --------------------------------------------------------------------------------------------

@contextlib.contextmanager
def _atomic_target(path: Path, suffix: str) -> Iterator[Path]:
    """Yield a temporary sibling of ``path`` (ending in ``suffix``); rename it onto ``path`` on success.

    The temporary file is removed if the body raises, so a target is complete or absent.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}{suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _window(box: Any) -> tuple[int, int, int, int]:
    """OpenEXR ``(min, max)`` inclusive box -> ``(x0, y0, x1, y1)`` with exclusive ``x1, y1``."""
    (x0, y0), (x1, y1) = box
    return int(x0), int(y0), int(x1) + 1, int(y1) + 1


def _header_dict(raw: Mapping[str, Any]) -> dict:
    """Plain-Python view of an OpenEXR header (``channels`` as a sorted list of names)."""
    header: dict = {}
    for key, value in raw.items():
        if key == "channels":
            header[key] = sorted(c.name for c in value)
        else:
            header[key] = value
    x0, y0, x1, y1 = _window(raw["dataWindow"])
    dx0, dy0, dx1, dy1 = _window(raw["displayWindow"])
    header["data_window"] = (x0, y0, x1, y1)
    header["display_window"] = (dx0, dy0, dx1, dy1)
    header["display_size"] = (dx1 - dx0, dy1 - dy0)
    header["size"] = (x1 - x0, y1 - y0)
    return header


def read_exr_header(path: str | os.PathLike) -> dict:
    """Read only the header of the EXR at ``path`` (cheap: no pixel data).

    Returns the header with ``channels`` as a sorted list of names, plus ``data_window`` /
    ``display_window`` as ``(x0, y0, x1, y1)`` (exclusive ``x1, y1``), ``display_size`` and
    ``size`` (the data window's) as ``(W, H)``.
    """
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise SequenceError(f"{path}: file does not exist")
    try:
        with OpenEXR.File(str(path), header_only=True) as f:
            return _header_dict(f.header())
    except Exception as exc:  # OpenEXR raises RuntimeError / ValueError for corrupt files
        raise SequenceError(f"{path}: not a readable OpenEXR file ({exc})") from None


def read_exr(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """Read every channel of the (first part of the) EXR at ``path``.

    Returns ``(channels, header)``: ``channels`` maps each channel name to an ``(H, W)`` float32
    array of the **data window** (HALF values are widened exactly, so they keep their bits);
    ``header`` is :func:`read_exr_header`'s dict plus ``channel_types`` (name -> ``"HALF"`` /
    ``"FLOAT"`` / ``"UINT"``). The data window's offset inside the display window is
    ``header["data_window"][:2]``.
    """
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise SequenceError(f"{path}: file does not exist")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            header = _header_dict(f.header())
            raw_channels = f.channels()
            channels, types = {}, {}
            for name, ch in raw_channels.items():
                types[name] = ch.type().name
                channels[name] = np.ascontiguousarray(ch.pixels, dtype=np.float32)
    except SequenceError:
        raise
    except Exception as exc:  # truncated / corrupt data
        raise SequenceError(f"{path}: not a readable OpenEXR file ({exc})") from None
    if not channels and header["channels"]:
        raise SequenceError(f"{path}: pixel data cannot be read (truncated or corrupt EXR)")
    header["channel_types"] = types
    return channels, header


def write_exr(
    path: str | os.PathLike,
    channels: Mapping[str, np.ndarray],
    half: Iterable[str] = (),
    data_window: tuple[int, int, int, int] | None = None,
    display_size: tuple[int, int] | None = None,
) -> None:
    """Write a single-part scanline EXR (ZIP compression) atomically.

    Args:
        path: target file; its parent directory is created if needed.
        channels: channel name -> ``(H, W)`` array (cast to float32, or float16 for ``half``);
            all the same shape.
        half: channel names to store as HALF; names not in ``channels`` are ignored.
        data_window: ``(x0, y0, x1, y1)``, exclusive ``x1, y1``: where the ``H x W`` pixels sit in
            the display window (``x1 - x0 == W``, ``y1 - y0 == H``). Default ``(0, 0, W, H)``.
        display_size: ``(W, H)`` of the display window; default: just large enough to hold the
            data window from (0, 0).
    """
    import OpenEXR

    path = Path(path)
    if not channels:
        raise ValueError(f"{path}: no channels to write")
    half = set(half)
    shapes = {np.shape(a) for a in channels.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"{path}: channels must all be 2-D arrays of one shape, got {sorted(shapes)}")
    h, w = next(iter(shapes))
    x0, y0, x1, y1 = data_window if data_window is not None else (0, 0, w, h)
    if (x1 - x0, y1 - y0) != (w, h):
        raise ValueError(f"{path}: data window {data_window} is {x1 - x0}x{y1 - y0} but the arrays are {w}x{h}")
    dw, dh = display_size if display_size is not None else (max(x1, 1), max(y1, 1))
    pixels = {
        name: np.ascontiguousarray(a, dtype=np.float16 if name in half else np.float32)
        for name, a in channels.items()
    }
    header = {
        "compression": OpenEXR.ZIP_COMPRESSION,
        "type": OpenEXR.scanlineimage,
        "dataWindow": (np.array([x0, y0], np.int32), np.array([x1 - 1, y1 - 1], np.int32)),
        "displayWindow": (np.array([0, 0], np.int32), np.array([dw - 1, dh - 1], np.int32)),
    }
    with _atomic_target(path, ".exr") as tmp:
        try:
            with OpenEXR.File(header, pixels) as f:  # OpenEXR.File consumes the dict it is given
                f.write(str(tmp))
        except Exception as exc:
            raise SequenceError(f"{path}: cannot write EXR ({exc})") from None


def _to_hwc(image: ArrayLike, channels: int | None = None) -> np.ndarray:
    """``(1, C, H, W)`` / ``(C, H, W)`` tensor, or ``(H, W, C)`` / ``(1, C, H, W)`` numpy -> HWC float32."""
    if isinstance(image, torch.Tensor):
        t = image.detach().to("cpu", torch.float32)
        if t.dim() == 4:
            if t.shape[0] != 1:
                raise ValueError(f"expected one image (1, C, H, W), got batch shape {tuple(t.shape)}")
            t = t[0]
        if t.dim() != 3:
            raise ValueError(f"expected a (1, C, H, W) or (C, H, W) tensor, got shape {tuple(t.shape)}")
        arr = t.permute(1, 2, 0).numpy()
    else:
        arr = np.asarray(image, dtype=np.float32)
        if arr.ndim == 4:
            if arr.shape[0] != 1:
                raise ValueError(f"expected one image (1, C, H, W), got batch shape {arr.shape}")
            arr = arr[0].transpose(1, 2, 0)
        elif arr.ndim == 2:
            arr = arr[:, :, None]
        if arr.ndim != 3:
            raise ValueError(f"expected an (H, W, C) array, got shape {arr.shape}")
    if channels is not None and arr.shape[2] != channels:
        raise ValueError(f"expected {channels} channels, got {arr.shape[2]} (HWC shape {arr.shape})")
    return np.ascontiguousarray(arr, dtype=np.float32)


def write_rgb_exr(
    path: str | os.PathLike,
    rgb: ArrayLike,
    half: bool = False,
    data_window: tuple[int, int, int, int] | None = None,
    display_size: tuple[int, int] | None = None,
) -> None:
    """Write a linear RGB image as channels ``R, G, B`` (atomic; see :func:`write_exr`).

    ``rgb``: ``(1, 3, H, W)`` / ``(3, H, W)`` tensor or ``(H, W, 3)`` numpy, linear radiance.
    """
    hwc = _to_hwc(rgb, 3)
    chans = {c: hwc[:, :, i] for i, c in enumerate("RGB")}
    write_exr(path, chans, half=chans if half else (), data_window=data_window, display_size=display_size)


# --------------------------------------------------------------------------------------------
# Frames, sequence metadata
# --------------------------------------------------------------------------------------------

def _count_pixels(bad: torch.Tensor) -> int:
    """Number of (H, W) positions of a ``(..., C, H, W)`` mask where any channel is set."""
    return int(bad.reshape(-1, *bad.shape[-3:]).any(dim=-3).sum())


def _within(x: torch.Tensor, low: float, high: float, high_inclusive: bool = True) -> bool:
    """True when every value of ``x`` lies in ``[low, high]`` (``[low, high)`` without ``high_inclusive``);
    False where any is NaN (``torch.aminmax`` propagates it). One reduction over ``x``, about 1/15 of the
    time of the element-wise masks that :func:`sanitize_layer` builds, so a clean buffer (nearly every
    rendered one) skips them: at 1920x1080 on a 2-core AMD EPYC, 4-5 ms a 3-channel buffer against 50-85."""
    if x.numel() == 0:
        return True
    lo, hi = torch.aminmax(x)
    lo, hi = float(lo), float(hi)
    return lo >= low and (hi <= high if high_inclusive else hi < high)


def _replace(x: torch.Tensor, bad: torch.Tensor, value: float) -> tuple[torch.Tensor, int]:
    """``x`` with ``value`` where ``bad``, and the number of (H, W) positions touched (``x`` kept)."""
    if not bool(bad.any()):
        return x, 0
    return torch.where(bad, torch.full((), value, dtype=x.dtype), x), _count_pixels(bad)


def sanitize_radiance(x: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Replace non-finite and negative values of radiance ``x`` (``(..., C, H, W)``) by 0.

    Returns ``(clean, pixels)``: ``pixels`` counts the (H, W) positions where any channel was
    replaced (format doc, "Reading rules"). ``x`` is not modified.
    """
    if x.is_floating_point() and _within(x, 0.0, torch.finfo(x.dtype).max):   # clean: nothing to replace
        return x, 0
    return _replace(x, ~torch.isfinite(x) | (x < 0), 0.0)


def sanitize_layer(layer: str, x: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Make one layer's ``(..., C, H, W)`` values usable; returns ``(clean, pixels changed)``.

    The rules (what a value that cannot be valid becomes; ``x`` is not modified):

    ==================  ==========================================================================
    color, reference    non-finite or negative -> 0 (:func:`sanitize_radiance`, format doc)
    albedo              non-finite or negative -> 0
    normal              a pixel with any non-finite component -> (0, 0, 0), the escaped-ray value
    depth               non-finite, negative or >= :data:`DEPTH_INFINITE` -> 0 (an escaped ray:
                        not demodulated, never reprojected onto)
    motion              a pixel with any non-finite component -> (+MOTION_LIMIT, +MOTION_LIMIT):
                        off-screen, so that pixel takes no history; others clamped to
                        +-:data:`MOTION_LIMIT` (counted only when a value changes)
    ==================  ==========================================================================
    """
    if layer in RADIANCE_LAYERS or layer == "albedo":
        return sanitize_radiance(x)
    if x.is_floating_point():   # the common case, a clean buffer: one reduction instead of the masks below
        big = torch.finfo(x.dtype).max
        clean = {"depth": (0.0, DEPTH_INFINITE, False), "normal": (-big, big, True),
                 "motion": (-MOTION_LIMIT, MOTION_LIMIT, True)}.get(layer)
        if clean is not None and _within(x, *clean):
            return x, 0
    finite = torch.isfinite(x)
    if layer == "depth":
        return _replace(x, ~finite | (x < 0) | (x >= DEPTH_INFINITE), 0.0)
    if layer not in ("normal", "motion"):
        raise ValueError(f"unknown layer {layer!r}; known: {list(LAYERS)}")
    pixel_bad = (~finite).any(dim=-3, keepdim=True).expand_as(x)   # any component non-finite
    if layer == "normal":
        return _replace(x, pixel_bad, 0.0)
    bad = pixel_bad | (x.abs() > MOTION_LIMIT)
    if not bool(bad.any()):
        return x, 0
    clean = torch.where(pixel_bad, torch.full((), MOTION_LIMIT, dtype=x.dtype), x.clamp(-MOTION_LIMIT, MOTION_LIMIT))
    return clean, _count_pixels(bad)


@dataclass
class Frame:
    """One frame of a sequence.

    ``layers``: layer name -> ``(1, C, H, W)`` float32 tensor, C = ``len(LAYERS[name])``, channels in
    :data:`LAYERS` order. ``sanitized``: layer -> number of pixels whose values were replaced
    (:func:`sanitize_layer`).
    """

    index: int
    layers: dict[str, torch.Tensor]
    sanitized: dict[str, int] = field(default_factory=dict)

    def _get(self, name: str) -> torch.Tensor:
        try:
            return self.layers[name]
        except KeyError:
            raise KeyError(f"frame {self.index} was read without the {name!r} layer") from None

    @property
    def color(self) -> torch.Tensor:
        """Noisy radiance, linear HDR, ``(1, 3, H, W)``."""
        return self._get("color")

    @property
    def albedo(self) -> torch.Tensor:
        """First-hit albedo in [0, 1], ``(1, 3, H, W)``."""
        return self._get("albedo")

    @property
    def normal(self) -> torch.Tensor:
        """Camera-space shading normal (OpenGL: +X right, +Y up, +Z to viewer), ``(1, 3, H, W)``."""
        return self._get("normal")

    @property
    def depth(self) -> torch.Tensor:
        """Linear view-axis depth, scene units, 0 where the ray escapes, ``(1, 1, H, W)``."""
        return self._get("depth")

    @property
    def motion(self) -> torch.Tensor:
        """Backward motion in pixels (x right, y down), ``(1, 2, H, W)``."""
        return self._get("motion")

    @property
    def reference(self) -> torch.Tensor | None:
        """High-spp radiance, linear HDR, ``(1, 3, H, W)``, or None when not read / not present."""
        return self.layers.get("reference")

    @property
    def sanitized_total(self) -> int:
        """Sum of :attr:`sanitized` over the layers."""
        return sum(self.sanitized.values())

    def to(self, device: torch.device | str) -> "Frame":
        """A copy of this frame with every layer on ``device``."""
        return Frame(self.index, {k: v.to(device) for k, v in self.layers.items()}, dict(self.sanitized))


@dataclass
class SequenceInfo:
    """The parsed ``sequence.json`` (see the format doc for each key's meaning)."""

    path: Path
    width: int
    height: int
    frame_count: int
    fps: float = 30.0
    spp: int | None = None
    reference_spp: int | None = None
    fov_x_deg: float | None = None
    scene: str | None = None
    files: list[str] = field(default_factory=list)
    #: Per-frame row-major 4x4 camera-to-world (None for frames without one); None if no frame has one.
    camera_to_world: list | None = None
    meta: dict = field(default_factory=dict)


@dataclass
class ValidationReport:
    """What :meth:`Sequence.validate` found: every frame opened and checked.

    ``sanitized``: frame index -> {layer: pixels replaced}, only frames that had any;
    ``sanitized_total``: layer -> pixels replaced over the whole sequence.
    """

    path: Path
    width: int
    height: int
    frame_count: int
    layers: list[str]
    channels: list[str]
    sanitized: dict[int, dict[str, int]]
    sanitized_total: dict[str, int]
    has_gaze: bool

    @property
    def sanitized_pixels(self) -> int:
        """Total number of sanitised pixels, all layers and frames."""
        return sum(self.sanitized_total.values())


def _json_error(path: Path, message: str) -> SequenceError:
    return SequenceError(f"{path}: {message}")


def _get_int(meta: dict, key: str, path: Path, *, required: bool, minimum: int = 1) -> int | None:
    if key not in meta or meta[key] is None:
        if required:
            raise _json_error(path, f"missing required key {key!r} (an integer >= {minimum})")
        return None
    value = meta[key]
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise _json_error(path, f"{key!r} must be an integer >= {minimum}, got {value!r}")
    return value


def _get_float(meta: dict, key: str, path: Path, *, lo: float, hi: float = math.inf) -> float | None:
    value = meta.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (lo < value < hi):
        raise _json_error(path, f"{key!r} must be a number in ({lo:g}, {hi:g}), got {value!r}")
    return float(value)


def _check_matrix(m: Any, path: Path, index: int) -> list[list[float]]:
    ok = (
        isinstance(m, list) and len(m) == 4
        and all(isinstance(r, list) and len(r) == 4 for r in m)
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for r in m for v in r)
    )
    if not ok:
        raise _json_error(path, f"frames[{index}].camera_to_world must be a 4x4 list of finite numbers (row-major)")
    return [[float(v) for v in r] for r in m]


def default_frame_name(index: int) -> str:
    """``frame_0000.exr`` style name of frame ``index``."""
    return f"frame_{index:04d}.exr"


def _parse_frames(meta: dict, path: Path, frame_count: int) -> tuple[list[str], list | None]:
    frames = meta.get("frames")
    if frames is None:
        return [default_frame_name(i) for i in range(frame_count)], None
    if not isinstance(frames, list) or len(frames) != frame_count:
        got = f"a list of {len(frames)}" if isinstance(frames, list) else type(frames).__name__
        raise _json_error(path, f"'frames' must be a list of frame_count={frame_count} entries, got {got}")
    files, mats = [], []
    for i, entry in enumerate(frames):
        if not isinstance(entry, dict):
            raise _json_error(path, f"frames[{i}] must be an object like {{\"file\": \"{default_frame_name(i)}\"}}")
        name = entry.get("file", default_frame_name(i))
        if not isinstance(name, str) or not name or os.path.isabs(name):
            raise _json_error(path, f"frames[{i}].file must be a file name relative to the sequence directory, got {name!r}")
        files.append(name)
        m = entry.get("camera_to_world")
        mats.append(None if m is None else _check_matrix(m, path, i))
    return files, (mats if any(m is not None for m in mats) else None)


def read_sequence_json(seq_dir: str | os.PathLike) -> SequenceInfo:
    """Parse and validate ``seq_dir/sequence.json`` (does not look at the frames)."""
    seq_dir = Path(seq_dir)
    if not seq_dir.is_dir():
        raise SequenceError(f"{seq_dir}: not a directory (a sequence is a directory holding {SEQUENCE_JSON} and frame EXRs)")
    path = seq_dir / SEQUENCE_JSON
    if not path.is_file():
        raise SequenceError(f"{path}: missing; a sequence directory needs {SEQUENCE_JSON} with \"format\": \"{FORMAT_NAME}\"")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise _json_error(path, f"malformed JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from None
    except UnicodeDecodeError as exc:
        raise _json_error(path, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    if not isinstance(meta, dict):
        raise _json_error(path, f"must hold a JSON object, got {type(meta).__name__}")
    if meta.get("format") != FORMAT_NAME:
        raise _json_error(path, f"'format' is {meta.get('format')!r}, expected {FORMAT_NAME!r}")
    version = meta.get("version")
    if isinstance(version, bool) or version not in SUPPORTED_VERSIONS:
        supported = ", ".join(str(v) for v in SUPPORTED_VERSIONS)
        raise _json_error(path, f"unsupported 'version' {version!r}; this fovden reads version {supported}")
    width = _get_int(meta, "width", path, required=True)
    height = _get_int(meta, "height", path, required=True)
    frame_count = _get_int(meta, "frame_count", path, required=True)
    files, mats = _parse_frames(meta, path, frame_count)
    scene = meta.get("scene")
    if scene is not None and not isinstance(scene, str):
        raise _json_error(path, f"'scene' must be a string, got {scene!r}")
    fps = _get_float(meta, "fps", path, lo=0.0)
    return SequenceInfo(
        path=seq_dir, width=width, height=height, frame_count=frame_count,
        fps=30.0 if fps is None else fps,
        spp=_get_int(meta, "spp", path, required=False),
        reference_spp=_get_int(meta, "reference_spp", path, required=False),
        fov_x_deg=_get_float(meta, "fov_x_deg", path, lo=0.0, hi=180.0),
        scene=scene, files=files, camera_to_world=mats, meta=meta,
    )


def _check_frame_header(path: Path, header: dict, info: SequenceInfo, layers: Iterable[str]) -> None:
    """Raise if the EXR ``header`` of ``path`` has the wrong size or lacks a channel of ``layers``."""
    w, h = header["size"]
    if (w, h) != (info.width, info.height):
        raise SequenceError(
            f"{path}: frame is {w}x{h} pixels but {SEQUENCE_JSON} says {info.width}x{info.height}")
    x0, y0 = header["data_window"][:2]
    if (x0, y0) != (0, 0):
        raise SequenceError(
            f"{path}: data window starts at ({x0}, {y0}); frames must hold the full image from pixel (0, 0)")
    present = set(header["channels"])
    for layer in layers:
        for name in channel_names(layer):
            if name not in present:
                have = ", ".join(sorted(present)) or "no channels"
                raise SequenceError(
                    f"{path}: missing channel {name} (layer {layer!r} needs {'/'.join(channel_names(layer))}); "
                    f"the file has: {have}")


class Sequence:
    """A sequence directory opened for reading (see :func:`open_sequence`).

    Attributes:
        info: the parsed ``sequence.json``.
        has_reference: frame 0 carries ``reference.R/G/B`` (then every frame must).
        gaze: frame -> gaze ``(x, y)`` in continuous pixels from ``gaze.csv``, or None without one.
        channels: sorted channel names of frame 0.
    """

    def __init__(self, info: SequenceInfo):
        self.info = info
        self.path = info.path
        self.paths = [info.path / f for f in info.files]
        missing = [(i, p) for i, p in enumerate(self.paths) if not p.is_file()]
        if missing:
            i, p = missing[0]
            more = f" (and {len(missing) - 1} more frame files)" if len(missing) > 1 else ""
            raise SequenceError(f"{p}: frame {i} is missing{more}; {SEQUENCE_JSON} lists {info.frame_count} frames")
        header = read_exr_header(self.paths[0])
        _check_frame_header(self.paths[0], header, info, REQUIRED_LAYERS)
        self.channels: list[str] = header["channels"]
        self.has_reference = all(n in self.channels for n in channel_names("reference"))
        gaze_path = info.path / GAZE_CSV
        self.gaze: dict[int, XY] | None = None
        #: rows of ``gaze.csv`` for frames past the last one (ignored: :func:`gaze_for_frames`)
        self.gaze_beyond = 0
        if gaze_path.is_file():
            self.gaze = read_gaze_csv(gaze_path)
            self.gaze_beyond = sum(1 for f in self.gaze if f >= info.frame_count)

    @property
    def width(self) -> int:
        return self.info.width

    @property
    def height(self) -> int:
        return self.info.height

    @property
    def layers(self) -> list[str]:
        """Layers read by default: the required ones, plus ``reference`` when present."""
        return list(REQUIRED_LAYERS) + (["reference"] if self.has_reference else [])

    def __len__(self) -> int:
        return self.info.frame_count

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.read_frame(i)

    def __repr__(self) -> str:
        return f"Sequence({str(self.path)!r}, {self.width}x{self.height}, {len(self)} frames)"

    def check_headers(self, layers: Iterable[str] | None = None) -> None:
        """Check every frame's EXR header (readable, size, data window, the channels of ``layers``,
        default :attr:`layers`) without reading pixels; raise :class:`SequenceError` naming the
        first bad frame. Writers call it before their first output, so that a run either fails
        at once or completes."""
        layers = self.layers if layers is None else list(layers)
        for i, path in enumerate(self.paths):
            try:
                _check_frame_header(path, read_exr_header(path), self.info, layers)
            except SequenceError as exc:
                raise SequenceError(f"frame {i}: {exc}") from None

    def read_frame(self, index: int, layers: Iterable[str] | None = None) -> Frame:
        """Read frame ``index`` as float32 ``(1, C, H, W)`` tensors, radiance sanitised.

        ``layers``: which layers to return (default :attr:`layers`). Validates the file's size and
        the requested channels; raises :class:`SequenceError` naming the file otherwise.
        """
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} out of range: {self.path} has {len(self)} frames")
        layers = self.layers if layers is None else list(layers)
        unknown = [n for n in layers if n not in LAYERS]
        if unknown:
            raise ValueError(f"unknown layer(s) {unknown}; known: {list(LAYERS)}")
        path = self.paths[index]
        channels, header = read_exr(path)
        _check_frame_header(path, header, self.info, layers)
        out, sanitized = {}, {}
        for layer in layers:
            planes = []
            for name in channel_names(layer):
                plane = channels[name]
                if plane.shape != (self.height, self.width):  # subsampled channel
                    raise SequenceError(f"{path}: channel {name} is {plane.shape[1]}x{plane.shape[0]} "
                                        f"(subsampled?); expected {self.width}x{self.height}")
                planes.append(plane)
            t = torch.from_numpy(np.stack(planes)[None])  # (1, C, H, W)
            out[layer], sanitized[layer] = sanitize_layer(layer, t)
        return Frame(index=index, layers=out, sanitized=sanitized)

    __getitem__ = read_frame

    def validate(self, progress: bool = False) -> ValidationReport:
        """Open every frame (header and pixel data) and check it; count sanitised pixels.

        Raises :class:`SequenceError` at the first invalid frame. ``progress`` shows a tqdm bar.
        """
        from tqdm import tqdm

        per_frame: dict[int, dict[str, int]] = {}
        total = {layer: 0 for layer in self.layers}
        for i in tqdm(range(len(self)), desc="validating", unit="frame", disable=not progress, leave=False):
            frame = self.read_frame(i)
            for layer, n in frame.sanitized.items():
                total[layer] += n
            if frame.sanitized_total:
                per_frame[i] = {k: v for k, v in frame.sanitized.items() if v}
        return ValidationReport(
            path=self.path, width=self.width, height=self.height, frame_count=len(self),
            layers=self.layers, channels=list(self.channels), sanitized=per_frame,
            sanitized_total=total, has_gaze=self.gaze is not None,
        )

    def gaze_for_frames(self, default_xy: XY) -> list[XY]:
        """Per-frame gaze from ``gaze.csv`` (see :func:`gaze_for_frames`); ``default_xy`` without one."""
        return gaze_for_frames(self.gaze or {}, len(self), default_xy)


def open_sequence(path: str | os.PathLike) -> Sequence:
    """Open the sequence directory ``path``: parse ``sequence.json``, check that every frame file
    exists, check frame 0's header (size, required channels) and read ``gaze.csv`` if present.

    Frames' pixels are read lazily (:meth:`Sequence.read_frame`); :meth:`Sequence.validate` reads all.
    """
    return Sequence(read_sequence_json(path))


# --------------------------------------------------------------------------------------------
# gaze.csv
# --------------------------------------------------------------------------------------------

def read_gaze_csv(path: str | os.PathLike) -> dict[int, XY]:
    """Read ``gaze.csv``: header ``frame,x,y``, one row per listed frame.

    ``x, y`` are continuous pixel coordinates (x right, y down, origin at the top-left corner of
    pixel (0, 0)). Returns frame index -> ``(x, y)``. Errors name the file and line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise SequenceError(f"{path}: not UTF-8 text") from None
    rows = [r for r in csv.reader(io.StringIO(text))]
    numbered = [(n, r) for n, r in enumerate(rows, start=1) if any(c.strip() for c in r)]
    if not numbered or [c.strip().lower() for c in numbered[0][1]] != ["frame", "x", "y"]:
        first = ",".join(numbered[0][1]) if numbered else "(empty file)"
        raise SequenceError(f"{path}: line 1: header must be 'frame,x,y', got {first!r}")
    gaze: dict[int, XY] = {}
    for line, row in numbered[1:]:
        if len(row) != 3:
            raise SequenceError(f"{path}: line {line}: expected 3 values 'frame,x,y', got {len(row)}: {','.join(row)!r}")
        try:
            frame = int(row[0])
            x, y = float(row[1]), float(row[2])
        except ValueError:
            raise SequenceError(f"{path}: line {line}: expected an integer frame and numbers x,y, got {','.join(row)!r}") from None
        if frame < 0 or not (math.isfinite(x) and math.isfinite(y)):
            raise SequenceError(f"{path}: line {line}: frame must be >= 0 and x,y finite, got {','.join(row)!r}")
        if frame in gaze:
            raise SequenceError(f"{path}: line {line}: frame {frame} is listed twice")
        gaze[frame] = (x, y)
    return gaze


#: Header of a recorded gaze trace (``fovden view --record``): one row per frame denoised, in order.
GAZE_TRACE_COLUMNS = ("pass", "frame", "x", "y")


def read_gaze_trace(path: str | os.PathLike) -> dict[int, dict[int, XY]]:
    """Read a gaze file in either form: ``frame,x,y`` (``gaze.csv``) or ``pass,frame,x,y``.

    The second form is what ``fovden view`` records: one row per frame in the order denoised,
    ``pass`` counting the loops over the sequence (0 = the first). ``x, y`` are continuous pixel
    coordinates as in :func:`read_gaze_csv`. Returns pass -> (frame -> ``(x, y)``); a
    ``frame,x,y`` file is pass 0. Errors name the file and line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise SequenceError(f"{path}: not UTF-8 text") from None
    numbered = [(n, r) for n, r in enumerate(csv.reader(io.StringIO(text)), start=1) if any(c.strip() for c in r)]
    header = [c.strip().lower() for c in numbered[0][1]] if numbered else []
    if header != list(GAZE_TRACE_COLUMNS):
        return {0: read_gaze_csv(path)}   # frame,x,y (or its error message)
    passes: dict[int, dict[int, XY]] = {}
    for line, row in numbered[1:]:
        where = f"{path}: line {line}"
        if len(row) != 4:
            raise SequenceError(f"{where}: expected 4 values 'pass,frame,x,y', got {len(row)}: {','.join(row)!r}")
        try:
            pass_index, frame = int(row[0]), int(row[1])
            x, y = float(row[2]), float(row[3])
        except ValueError:
            raise SequenceError(f"{where}: expected integers pass,frame and numbers x,y, got {','.join(row)!r}") from None
        if pass_index < 0 or frame < 0 or not (math.isfinite(x) and math.isfinite(y)):
            raise SequenceError(f"{where}: pass and frame must be >= 0 and x,y finite, got {','.join(row)!r}")
        table = passes.setdefault(pass_index, {})
        if frame in table:
            raise SequenceError(f"{where}: frame {frame} of pass {pass_index} is listed twice")
        table[frame] = (x, y)
    return passes


def write_gaze_csv(path: str | os.PathLike, gaze: Mapping[int, XY]) -> None:
    """Write ``gaze`` (frame -> ``(x, y)`` pixels) as ``gaze.csv`` atomically, frames ascending.

    Values are written with ``repr`` so they read back bit-identical.
    """
    path = Path(path)
    lines = ["frame,x,y"] + [f"{int(f)},{float(x)!r},{float(y)!r}" for f, (x, y) in sorted(gaze.items())]
    with _atomic_target(path, ".csv") as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")


def gaze_for_frames(gaze: Mapping[int, XY], frame_count: int, default_xy: XY) -> list[XY]:
    """Expand a sparse frame -> gaze map to one ``(x, y)`` per frame.

    A frame the map does not list keeps the previous frame's gaze; frames before the first listed
    one use ``default_xy``. Rows for frames at or past ``frame_count`` are ignored: a recorded
    trace may be longer than the sequence (a live viewer records as long as it runs). The same
    rule holds for a sequence's ``gaze.csv`` and for ``fovden denoise --gaze-file``.
    """
    out: list[XY] = []
    current = (float(default_xy[0]), float(default_xy[1]))
    for i in range(frame_count):
        if i in gaze:
            current = (float(gaze[i][0]), float(gaze[i][1]))
        out.append(current)
    return out


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------

def _same_dir(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and os.path.samefile(a, b))
    except OSError:
        return False


class SequenceWriter:
    """Write a sequence directory: frames one by one (atomic), then ``sequence.json`` by :meth:`finish`.

    Storage: ``color``, ``reference``, ``depth`` and ``motion`` as FLOAT; ``albedo`` and
    ``normal`` as HALF (:data:`HALF_LAYERS`). Frames written by an earlier, interrupted run are
    complete (atomic writes), so a renderer can resume by skipping :meth:`frame_exists` frames.

    Args:
        out_dir: the sequence directory (created).
        width, height: frame size in pixels.
        fps, spp, reference_spp, fov_x_deg, scene: ``sequence.json`` fields (format doc).
        extra_meta: additional ``sequence.json`` keys (producers' own; must not clash with the format's).
        protect: input directories that must never be written to; ``out_dir`` being one of them
            raises :class:`SequenceError`.
    """

    _RESERVED = ("format", "version", "width", "height", "frame_count", "frames",
                 "fps", "spp", "reference_spp", "fov_x_deg", "scene")

    def __init__(self, out_dir: str | os.PathLike, width: int, height: int, *, fps: float = 30.0,
                 spp: int | None = None, reference_spp: int | None = None, fov_x_deg: float | None = None,
                 scene: str | None = None, extra_meta: dict | None = None,
                 protect: Iterable[str | os.PathLike] = ()):
        self.out_dir = Path(out_dir)
        for p in protect:
            if _same_dir(self.out_dir, Path(p)):
                raise SequenceError(
                    f"{self.out_dir}: refusing to write into the input sequence directory {p}; choose another output directory")
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise SequenceError(f"{self.out_dir}: exists and is not a directory")
        if int(width) < 1 or int(height) < 1:
            raise ValueError(f"width and height must be >= 1, got {width}x{height}")
        clash = sorted(set(extra_meta or {}) & set(self._RESERVED))
        if clash:
            raise ValueError(f"extra_meta must not set format keys {clash}; pass them as arguments")
        self.width, self.height = int(width), int(height)
        self.meta: dict[str, Any] = {"fps": float(fps), "spp": spp, "reference_spp": reference_spp,
                                     "fov_x_deg": fov_x_deg, "scene": scene}
        self.extra_meta = dict(extra_meta or {})
        self.cameras: dict[int, list[list[float]]] = {}
        self._layer_set: tuple[str, ...] | None = None
        self.out_dir.mkdir(parents=True, exist_ok=True)

    def frame_path(self, index: int) -> Path:
        """Path of frame ``index`` (``frame_0000.exr`` style)."""
        return self.out_dir / default_frame_name(index)

    def frame_exists(self, index: int) -> bool:
        """True when frame ``index`` was written completely (writes are atomic)."""
        return self.frame_path(index).is_file()

    def set_camera_to_world(self, index: int, camera_to_world: Any) -> None:
        """Record frame ``index``'s row-major 4x4 camera-to-world (e.g. for a frame skipped on resume)."""
        m = np.asarray(camera_to_world.detach().cpu() if isinstance(camera_to_world, torch.Tensor)
                       else camera_to_world, dtype=np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise ValueError(f"camera_to_world of frame {index} must be a finite 4x4 matrix, got shape {m.shape}")
        self.cameras[index] = m.tolist()

    def write_frame(self, index: int, layers: Mapping[str, ArrayLike], camera_to_world: Any = None) -> Path:
        """Write frame ``index`` atomically and return its path.

        ``layers``: layer name -> ``(1, C, H, W)`` / ``(C, H, W)`` tensor or ``(H, W, C)`` numpy,
        linear float values in the format doc's conventions; all of :data:`REQUIRED_LAYERS`, and
        ``reference`` optionally (then in every frame). ``camera_to_world``: row-major 4x4 or None.
        """
        if index < 0:
            raise ValueError(f"frame index must be >= 0, got {index}")
        unknown = sorted(set(layers) - set(LAYERS))
        missing = [n for n in REQUIRED_LAYERS if n not in layers]
        if unknown or missing:
            raise ValueError(f"frame {index}: unknown layers {unknown}, missing layers {missing}; "
                             f"layers are {list(LAYERS)}")
        names = tuple(n for n in LAYERS if n in layers)
        if self._layer_set is not None and names != self._layer_set:
            raise ValueError(f"frame {index} has layers {list(names)} but earlier frames had {list(self._layer_set)}")
        channels: dict[str, np.ndarray] = {}
        for layer in names:
            try:
                hwc = _to_hwc(layers[layer], len(LAYERS[layer]))
            except ValueError as exc:
                raise ValueError(f"frame {index}, layer {layer!r}: {exc}") from None
            if hwc.shape[:2] != (self.height, self.width):
                raise ValueError(f"frame {index}, layer {layer!r}: size {hwc.shape[1]}x{hwc.shape[0]}, "
                                 f"expected {self.width}x{self.height}")
            for i, name in enumerate(channel_names(layer)):
                channels[name] = hwc[:, :, i]
        half = [n for layer in HALF_LAYERS if layer in names for n in channel_names(layer)]
        if camera_to_world is not None:
            self.set_camera_to_world(index, camera_to_world)
        path = self.frame_path(index)
        write_exr(path, channels, half=half)
        self._layer_set = names
        return path

    def finish(self, frame_count: int | None = None) -> Path:
        """Write ``sequence.json`` atomically and return its path.

        ``frame_count``: default one past the highest frame present in ``out_dir``. Every frame
        ``0..frame_count-1`` must exist.
        """
        if frame_count is None:
            frame_count = 0
            while self.frame_exists(frame_count):
                frame_count += 1
        missing = [i for i in range(frame_count) if not self.frame_exists(i)]
        if frame_count < 1 or missing:
            raise SequenceError(f"{self.out_dir}: cannot finish a sequence of {frame_count} frames; "
                                f"missing frame files {[default_frame_name(i) for i in missing[:5]]}")
        frames = []
        for i in range(frame_count):
            entry: dict[str, Any] = {"file": default_frame_name(i)}
            if i in self.cameras:
                entry["camera_to_world"] = self.cameras[i]
            frames.append(entry)
        meta: dict[str, Any] = {"format": FORMAT_NAME, "version": FORMAT_VERSION,
                                "width": self.width, "height": self.height, "frame_count": frame_count}
        meta.update({k: v for k, v in self.meta.items() if v is not None})
        meta.update(self.extra_meta)
        meta["frames"] = frames
        path = self.out_dir / SEQUENCE_JSON
        with _atomic_target(path, ".json") as tmp:
            tmp.write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
        return path


__all__ = [
    "FORMAT_NAME", "FORMAT_VERSION", "SUPPORTED_VERSIONS", "LAYERS", "REQUIRED_LAYERS", "OPTIONAL_LAYERS",
    "RADIANCE_LAYERS", "HALF_LAYERS", "channel_names", "read_exr", "read_exr_header", "write_exr",
    "write_rgb_exr", "sanitize_radiance", "Frame", "SequenceInfo", "ValidationReport", "Sequence",
    "open_sequence", "read_sequence_json", "read_gaze_csv", "read_gaze_trace", "GAZE_TRACE_COLUMNS",
    "write_gaze_csv", "gaze_for_frames",
    "SequenceWriter", "default_frame_name",
]
