"""Cycles' multilayer EXRs -> a fovden sequence (``fovden import cycles``; docs/blender.md).

What Blender 5.0.1's Cycles writes, measured against renders with known geometry
(``tests/test_blender.py``; how each was found is in ``docs/blender.md``):

==================  =======================================================================
Cycles pass         as stored, and what fovden writes
==================  =======================================================================
``Combined``        linear scene-referred RGBA; ``Noisy Image`` instead where the user's
                    render was denoised. -> ``color`` (alpha dropped)
``Denoising         first (non-specular) hit albedo, 0 where the ray escapes. -> ``albedo``
Albedo``
``Denoising         **camera space with +Z pointing away from the viewer** (Cycles' own camera
Normal``            space: +X right, +Y up, looking along +Z); 0 where the ray escapes.
                    -> ``normal`` = (X, Y, -Z), renormalised (a filtered pass is shorter)
``Depth`` (Z pass)  view-axis depth in scene units; 1e10 where the ray escapes. -> ``depth``
                    (0 where escaped). ``Denoising Depth`` is *not* view depth: it is the ray
                    length from the near clip plane, so it is not used.
``Vector``          X, Y: backward motion (previous minus current position) in pixels with
                    **y up** (Blender's raster); Z, W: forward motion. 0 where the ray
                    escapes. -> ``motion`` = (X, -Y); escaped pixels get the camera rotation's
                    motion at infinity when cameras are known; frame 0 gets zeros.
==================  =======================================================================

Blender 5.0 writes a *multi-part* OpenEXR (one part per pass, each named
``<view layer>.<pass>``): a reader that opens only the first part sees Combined alone. This
module reads every part.

Arrays: EXR pixel data is ``(H, W)`` per channel, row 0 the **top** row (Blender flips its
bottom-up buffers when saving); layers handed to :class:`fovden.sequence.SequenceWriter` are
``(H, W, C)`` float32.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..errors import FovdenError

#: Colour passes, in order of preference (``Noisy Image`` exists only when the render was denoised).
COLOR_PASSES = ("Noisy Image", "Combined")
ALBEDO_PASS = "Denoising Albedo"
NORMAL_PASS = "Denoising Normal"
DEPTH_PASS = "Depth"
VECTOR_PASS = "Vector"
_DENOISING_DATA = ("View Layer Properties > Passes > Data > Denoising Data (Cycles), "
                   "which needs Render Properties > Sampling > Render > Denoise on or the pass box ticked")
#: Where each pass is switched on in Blender (for the one-line error messages).
PASS_SETTING = {
    "Combined": "View Layer Properties > Passes > Data > Combined",
    ALBEDO_PASS: "View Layer Properties > Passes > Data > Denoising Data",
    NORMAL_PASS: "View Layer Properties > Passes > Data > Denoising Data",
    DEPTH_PASS: "View Layer Properties > Passes > Data > Z",
    VECTOR_PASS: ("View Layer Properties > Passes > Data > Vector, with Render Properties > Motion Blur "
                  "off (Cycles writes no Vector pass while motion blur is on)"),
}
#: Depth at or above this is Cycles' "no hit" (it writes 1e10).
DEPTH_NO_HIT = 1e9
#: A pixel is a surface where the Denoising Normal is at least this long (a pass filtered over a
#: silhouette is shorter: mostly sky then).
MIN_NORMAL_LENGTH = 0.5
#: Motion written where the previous camera did not see a direction (off-screen, no history).
MOTION_OFF_SCREEN = 1e6
CAMERA_FORMAT = "fovden-camera"


class CyclesImportError(FovdenError):
    """Cycles EXRs or a camera JSON that cannot become a fovden sequence (one-line message)."""


# --------------------------------------------------------------------------------------------
# Reading Cycles EXRs
# --------------------------------------------------------------------------------------------

@dataclass
class CyclesExr:
    """One Cycles EXR, every part read.

    ``passes``: ``(view layer, pass) -> {channel: (H, W) float32}`` (view layer ``""`` for
    files without one, e.g. a compositor File Output node's); ``header``: the first part's
    header (``Frame``, ``cycles.<layer>.samples`` ...); ``size``: ``(W, H)``.
    """

    path: Path
    passes: dict[tuple[str, str], dict[str, np.ndarray]]
    header: dict
    size: tuple[int, int]

    @property
    def view_layers(self) -> list[str]:
        return sorted({layer for layer, _ in self.passes})

    def frame_number(self) -> int | None:
        """Blender's frame number: the header's ``Frame``, else the last digits of the file name."""
        value = self.header.get("Frame")
        try:
            return int(str(value))
        except (TypeError, ValueError):
            pass
        digits = re.findall(r"\d+", self.path.stem)
        return int(digits[-1]) if digits else None

    def samples(self, layer: str) -> int | None:
        try:
            return int(str(self.header.get(f"cycles.{layer}.samples")))
        except (TypeError, ValueError):
            return None


def read_cycles_exr(path: str | os.PathLike) -> CyclesExr:
    """Read every part and channel of a (multi-part) multilayer EXR written by Blender."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise CyclesImportError(f"{path}: file does not exist")
    passes: dict[tuple[str, str], dict[str, np.ndarray]] = {}
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            header = dict(f.parts[0].header)
            sizes = set()
            for part in f.parts:
                (x0, y0), (x1, y1) = part.header["dataWindow"]
                (dx0, dy0), (dx1, dy1) = part.header["displayWindow"]
                if (int(x0), int(y0), int(x1), int(y1)) != (int(dx0), int(dy0), int(dx1), int(dy1)):
                    raise CyclesImportError(
                        f"{path}: part {part.name()!r} covers only a region of the frame; turn off "
                        "Output Properties > Format > Render Region (or Crop to Render Region)")
                sizes.add((int(x1 - x0) + 1, int(y1 - y0) + 1))
                for name, ch in part.channels.items():
                    bits = name.rsplit(".", 2)
                    if len(bits) == 3:
                        layer, pass_name, chan = bits
                    elif len(bits) == 2:
                        layer, (pass_name, chan) = "", bits
                    else:
                        continue
                    passes.setdefault((layer, pass_name), {})[chan] = np.asarray(ch.pixels, dtype=np.float32)
    except CyclesImportError:
        raise
    except Exception as exc:
        raise CyclesImportError(f"{path}: not a readable OpenEXR file ({exc})") from None
    if len(sizes) != 1:
        raise CyclesImportError(f"{path}: its parts have different sizes {sorted(sizes)}")
    return CyclesExr(path, passes, header, sizes.pop())


def exr_frame_number(path: str | os.PathLike) -> int | None:
    """:meth:`CyclesExr.frame_number` of the EXR at ``path`` from its header alone (no pixels)."""
    import OpenEXR

    path = Path(path)
    try:
        with OpenEXR.File(str(path), header_only=True) as f:
            header = dict(f.parts[0].header)
    except Exception as exc:
        raise CyclesImportError(f"{path}: not a readable OpenEXR file ({exc})") from None
    return CyclesExr(path, {}, header, (0, 0)).frame_number()


def _pick_layer(exr: CyclesExr, view_layer: str | None) -> str:
    layers = exr.view_layers
    if view_layer is not None:
        if view_layer not in layers:
            raise CyclesImportError(f"{exr.path}: no view layer {view_layer!r}; the file has {layers}")
        return view_layer
    if len(layers) != 1:
        raise CyclesImportError(f"{exr.path}: several view layers {layers}; choose one with --view-layer")
    return layers[0]


def _channels(exr: CyclesExr, layer: str, pass_name: str, chans: Sequence[str], role: str) -> np.ndarray:
    """``(H, W, len(chans))`` float32 of ``layer.pass_name``; a one-line error naming the pass and
    the Blender setting when it is missing. ``chans`` entries may list alternatives: ``"Z|V"``."""
    data = exr.passes.get((layer, pass_name))
    where = f"{exr.path}: {role} needs the {pass_name!r} pass"
    if data is None:
        have = sorted(p for l, p in exr.passes if l == layer)
        raise CyclesImportError(f"{where} of view layer {layer!r}, which is missing (the file has {have}): "
                                f"enable {PASS_SETTING.get(pass_name, pass_name)} and render again")
    out = []
    for alt in chans:
        name = next((c for c in alt.split("|") if c in data), None)
        if name is None:
            raise CyclesImportError(f"{where}; its channel {alt!r} is missing (it has {sorted(data)})")
        out.append(data[name])
    return np.stack(out, axis=-1)


def color_pass(exr: CyclesExr, layer: str) -> tuple[str, np.ndarray]:
    """``(pass name, (H, W, 3))``: ``Noisy Image`` if present (a denoised render), else ``Combined``."""
    for name in COLOR_PASSES:
        if (layer, name) in exr.passes:
            return name, _channels(exr, layer, name, "RGB", "color")
    return "Combined", _channels(exr, layer, "Combined", "RGB", "color")


@dataclass
class GBuffer:
    """A frame's converted auxiliary layers, ``(H, W, C)`` float32 in the format's conventions.

    ``escaped``: ``(H, W)`` bool, where the primary ray left the scene. ``vector_all_zero``:
    every channel of the Vector pass is exactly 0 (what Cycles writes with motion blur on).
    """

    albedo: np.ndarray
    normal: np.ndarray
    depth: np.ndarray
    motion: np.ndarray
    escaped: np.ndarray
    vector_all_zero: bool = False


def convert_gbuffer(exr: CyclesExr, layer: str) -> GBuffer:
    """Cycles' Denoising Albedo / Denoising Normal / Depth / Vector -> fovden's conventions.

    normal = (X, Y, -Z) / length (Cycles' camera space looks along +Z); depth = the Z pass
    (view depth), 0 where escaped; motion = (Vector.X, -Vector.Y) (Blender's raster y runs up).
    Escaped pixels (no Denoising Normal, or the Z pass's 1e10) get normal 0, depth 0, albedo 0;
    their motion is left to :func:`sky_motion`.
    """
    albedo = _channels(exr, layer, ALBEDO_PASS, "RGB", "albedo")
    n = _channels(exr, layer, NORMAL_PASS, "XYZ", "normal")
    depth = _channels(exr, layer, DEPTH_PASS, ["Z|V"], "depth")
    vec = _channels(exr, layer, VECTOR_PASS, "XY", "motion")
    length = np.linalg.norm(n, axis=-1)
    d = depth[..., 0]
    escaped = ~(np.isfinite(length) & (length >= MIN_NORMAL_LENGTH) & np.isfinite(d) & (d > 0) & (d < DEPTH_NO_HIT))
    safe = np.where(escaped, 1.0, length)[..., None]
    normal = np.where(escaped[..., None], 0.0, n / safe) * np.array([1.0, 1.0, -1.0], np.float32)
    normal = np.where(escaped[..., None], 0.0, normal)          # no -0.0 noise where escaped
    motion = np.stack([vec[..., 0], -vec[..., 1]], axis=-1)
    return GBuffer(albedo=np.where(escaped[..., None], 0.0, albedo).astype(np.float32),
                   normal=normal.astype(np.float32),
                   depth=np.where(escaped, 0.0, d)[..., None].astype(np.float32),
                   motion=motion.astype(np.float32), escaped=escaped,
                   vector_all_zero=not any(np.any(a != 0) for a in exr.passes[(layer, VECTOR_PASS)].values()))


# --------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------

@dataclass
class Camera:
    """One frame's pinhole camera: ``camera_to_world`` row-major 4x4 (camera space OpenGL: +X
    right, +Y up, looking along -Z, which is Blender's camera space), horizontal field of view;
    square pixels, no lens shift."""

    camera_to_world: np.ndarray
    fov_x_deg: float


def read_camera_json(path: str | os.PathLike) -> dict[int, Camera]:
    """Read a camera JSON (docs/blender.md): Blender frame number -> :class:`Camera`."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CyclesImportError(f"{path}: camera file does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CyclesImportError(f"{path}: not a JSON file ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != CAMERA_FORMAT or data.get("version") != 1:
        raise CyclesImportError(f"{path}: not a camera file: expected \"format\": \"{CAMERA_FORMAT}\", \"version\": 1")
    frames = data.get("frames")
    if not isinstance(frames, list) or not frames:
        raise CyclesImportError(f"{path}: \"frames\" must be a non-empty list")
    cams: dict[int, Camera] = {}
    for i, entry in enumerate(frames):
        where = f"{path}: frames[{i}]"
        try:
            frame = int(entry["frame"])
            m = np.asarray(entry["camera_to_world"], dtype=np.float64)
            fov = float(entry["fov_x_deg"])
        except (KeyError, TypeError, ValueError):
            raise CyclesImportError(f"{where}: needs \"frame\" (int), \"camera_to_world\" (4x4) and \"fov_x_deg\"") from None
        if m.shape != (4, 4) or not np.isfinite(m).all() or not 0 < fov < 180:
            raise CyclesImportError(f"{where}: camera_to_world must be a finite 4x4 and 0 < fov_x_deg < 180")
        if frame in cams:
            raise CyclesImportError(f"{where}: frame {frame} is listed twice")
        cams[frame] = Camera(m, fov)
    return cams


def pixel_rays(width: int, height: int, fov_x_deg: float) -> np.ndarray:
    """``(H, W, 3)`` camera-space (OpenGL) directions through the pixel centres, z = -1."""
    tx = math.tan(math.radians(fov_x_deg) / 2)
    ty = tx * height / width
    x = ((np.arange(width) + 0.5) * 2 / width - 1) * tx
    y = (1 - (np.arange(height) + 0.5) * 2 / height) * ty
    X, Y = np.meshgrid(x, y)
    return np.stack([X, Y, -np.ones_like(X)], axis=-1)


def sky_motion(cur: Camera, prev: Camera, width: int, height: int) -> np.ndarray:
    """``(H, W, 2)`` backward motion (pixels, y down) of directions at infinity: what the camera's
    rotation from ``prev`` to ``cur`` does (translation moves nothing at infinity). Directions
    behind the previous camera get :data:`MOTION_OFF_SCREEN`."""
    d = pixel_rays(width, height, cur.fov_x_deg)
    world = d @ cur.camera_to_world[:3, :3].T
    p = world @ prev.camera_to_world[:3, :3]          # R_prev^T applied to row vectors
    tx = math.tan(math.radians(prev.fov_x_deg) / 2)
    ty = tx * height / width
    ahead = p[..., 2] < -1e-9
    z = np.where(ahead, -p[..., 2], 1.0)
    px = (p[..., 0] / z / tx + 1) / 2 * width
    py = (1 - p[..., 1] / z / ty) / 2 * height
    cx = np.arange(width)[None, :] + 0.5
    cy = np.arange(height)[:, None] + 0.5
    m = np.stack([px - cx, py - cy], axis=-1)
    return np.where(ahead[..., None], m, MOTION_OFF_SCREEN).astype(np.float32)


# --------------------------------------------------------------------------------------------
# The conversion
# --------------------------------------------------------------------------------------------

def list_exrs(directory: str | os.PathLike, role: str = "EXR_DIR") -> list[Path]:
    """The ``*.exr`` files of ``directory`` sorted by their frame number (last digits of the name)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise CyclesImportError(f"{directory}: {role} is not a directory")
    files = [p for p in directory.iterdir() if p.suffix.lower() == ".exr" and p.is_file()]
    if not files:
        raise CyclesImportError(f"{directory}: no .exr files ({role})")

    def key(p: Path):
        digits = re.findall(r"\d+", p.stem)
        return (int(digits[-1]) if digits else -1, p.name)
    return sorted(files, key=key)


@dataclass
class ImportResult:
    out_dir: Path
    frames: int
    blender_frames: list[int]
    color_pass: str
    spp: int | None
    reference_spp: int | None
    has_camera: bool
    sky_pixels_from_camera: int = 0
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        d = dict(self.__dict__)
        d["out_dir"] = str(self.out_dir)
        return d


def import_cycles(exr_dir: str | os.PathLike, out_dir: str | os.PathLike, *,
                  camera: str | os.PathLike | dict | None = None,
                  gbuffer_dir: str | os.PathLike | None = None,
                  reference_dir: str | os.PathLike | None = None,
                  view_layer: str | None = None, fps: float | None = None,
                  scene: str | None = None, extra_meta: dict | None = None,
                  log=None) -> ImportResult:
    """Convert Cycles EXRs (one per frame, consecutive Blender frames) to a fovden sequence.

    Args:
        exr_dir: the colour EXRs (``Noisy Image`` / ``Combined``); also the G-buffer passes
            unless ``gbuffer_dir`` is given.
        out_dir: the sequence directory to write (never one of the inputs).
        camera: a camera JSON path (docs/blender.md) or its parsed frame -> :class:`Camera` map;
            gives ``frames[].camera_to_world``, ``fov_x_deg`` and the sky's motion.
        gbuffer_dir: EXRs with the G-buffer passes rendered separately (``fovden render --blend``
            renders them at the pixel centres), matched to the colour EXRs by frame number.
        reference_dir: EXRs whose colour pass becomes the optional ``reference`` layer.
        view_layer: which view layer to read when a file has several.
        fps: frame rate (default: the camera JSON's, else 30).
    """
    from ..sequence import SequenceWriter

    say = log or (lambda msg: None)
    out_dir = Path(out_dir)
    inputs = [Path(p) for p in (exr_dir, gbuffer_dir, reference_dir) if p is not None]
    color_files = list_exrs(exr_dir)
    cam_meta: dict = {}
    if isinstance(camera, (str, os.PathLike)):
        cam_path = Path(camera)
        cams = read_camera_json(cam_path)
        try:
            cam_meta = json.loads(cam_path.read_text(encoding="utf-8"))
        except Exception:
            cam_meta = {}
    else:
        cams = camera

    def by_frame(directory, role) -> dict[int, Path]:
        table = {}
        for p in list_exrs(directory, role):
            n = exr_frame_number(p)
            if n in table:
                raise CyclesImportError(f"{p}: frame {n} again ({table[n].name} has it too)")
            table[n] = p
        return table
    gb_table = by_frame(gbuffer_dir, "--gbuffer-dir") if gbuffer_dir is not None else None
    ref_table = by_frame(reference_dir, "--reference-dir") if reference_dir is not None else None

    writer = None
    prev_cam: Camera | None = None
    prev_number: int | None = None
    numbers: list[int] = []
    result = None
    for index, path in enumerate(color_files):
        exr = read_cycles_exr(path)
        layer = _pick_layer(exr, view_layer)
        number = exr.frame_number()
        if number is None:
            raise CyclesImportError(f"{path}: no frame number (neither a 'Frame' header nor digits in the name)")
        if prev_number is not None and number != prev_number + 1:
            raise CyclesImportError(
                f"{path}: frame {number} follows frame {prev_number}; the Vector pass points to the previous "
                "Blender frame, so the files must be consecutive frames (Output Properties > Frame Range > Step 1)")
        w, h = exr.size
        if writer is None:
            width, height = w, h
        elif (w, h) != (width, height):
            raise CyclesImportError(
                f"{path}: {w}x{h} pixels but {color_files[0].name} has {width}x{height}; render every frame at "
                "one Output Properties > Format > Resolution X/Y and %")
        cname, color = color_pass(exr, layer)
        def companion(table, directory, what):
            """The other pass file of this frame (G-buffer / reference), its size checked."""
            if number not in table:
                raise CyclesImportError(f"{directory}: no {what} EXR of frame {number} (for {path.name})")
            other = read_cycles_exr(table[number])
            if other.size != (width, height):
                raise CyclesImportError(f"{other.path}: {other.size[0]}x{other.size[1]} pixels, "
                                        f"the colour is {width}x{height}")
            return other
        gexr = exr if gb_table is None else companion(gb_table, gbuffer_dir, "G-buffer")
        gb = convert_gbuffer(gexr, _pick_layer(gexr, view_layer or layer))
        layers = {"color": color, "albedo": gb.albedo, "normal": gb.normal, "depth": gb.depth, "motion": gb.motion}
        ref_spp = None
        if ref_table is not None:
            rexr = companion(ref_table, reference_dir, "reference")
            rlayer = _pick_layer(rexr, view_layer or layer)
            layers["reference"] = color_pass(rexr, rlayer)[1]
            ref_spp = rexr.samples(rlayer)
        cam = None
        if cams is not None:
            if number not in cams:
                raise CyclesImportError(f"{camera if not isinstance(camera, dict) else 'camera'}: no camera for "
                                        f"Blender frame {number} ({path.name})")
            cam = cams[number]
        if index > 0 and gb.vector_all_zero and not (
                cam is not None and prev_cam is not None
                and np.allclose(cam.camera_to_world, prev_cam.camera_to_world) and cam.fov_x_deg == prev_cam.fov_x_deg):
            raise CyclesImportError(
                f"{gexr.path}: the 'Vector' pass is zero in every pixel, which is what Cycles writes when "
                "Render Properties > Motion Blur is on; turn it off and render again (for a truly static shot "
                "pass --camera to show that the camera does not move)")
        if index == 0:
            layers["motion"] = np.zeros_like(gb.motion)   # the format: frame 0 carries zeros
        elif cam is not None and prev_cam is not None and gb.escaped.any():
            sky = sky_motion(cam, prev_cam, width, height)
            layers["motion"] = np.where(gb.escaped[..., None], sky, gb.motion)
        if writer is None:
            writer = SequenceWriter(
                out_dir, width, height,
                fps=fps if fps is not None else float(cam_meta.get("fps", 30.0)),
                spp=exr.samples(layer), reference_spp=ref_spp,
                fov_x_deg=cam.fov_x_deg if cam is not None else None,
                scene=scene or cam_meta.get("scene") or exr.header.get("Scene"),
                extra_meta={"source": "blender-cycles", "blender_frame_start": number,
                            "color_pass": cname, **(extra_meta or {})},
                protect=inputs)
            result = ImportResult(out_dir, 0, [], cname, exr.samples(layer), ref_spp, cams is not None)
            if cams is None:
                result.notes.append("no --camera: sequence.json has no camera matrices, and escaped rays keep "
                                    "Cycles' zero motion")
        writer.write_frame(index, layers, camera_to_world=cam.camera_to_world if cam is not None else None)
        if index > 0 and cam is not None and prev_cam is not None:
            result.sky_pixels_from_camera += int(gb.escaped.sum())
        numbers.append(number)
        prev_cam, prev_number = cam, number
        say(f"frame {number} -> {writer.frame_path(index).name}")
    writer.finish(len(color_files))
    result.frames = len(color_files)
    result.blender_frames = numbers
    return result
