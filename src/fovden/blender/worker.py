"""Render a .blend's animation with Cycles into raw multilayer EXRs + a camera JSON.

This file runs in **Blender's Python** (the ``bpy`` module, e.g. ``.venv/blender/bin/python``),
started by :func:`fovden.blender.render.render_blend` as a script, never imported by fovden
itself: it imports only ``bpy`` and the standard library (no torch, no numpy, no fovden), so it
works in an interpreter whose numpy is older than fovden's.

For each frame ``f`` of ``--frames A:B`` it renders up to three Cycles passes of the scene's
active camera and writes, under ``--out``::

    gbuffer/frame_<f:04d>.exr    Denoising Albedo / Denoising Normal, Depth (Z pass), Vector:
                                 Gaussian filter of width GBUFFER_FILTER_WIDTH px (every sample
                                 at the pixel centre), --gbuffer-spp samples, one fixed seed
    color/frame_<f:04d>.exr      Combined at --spp samples, box filter (uniform over the pixel),
                                 animated seed --seed
    reference/frame_<f:04d>.exr  Combined at --reference-spp samples (absent when 0), another seed
    camera.json                  per-frame camera-to-world + field of view (docs/blender.md)

Each EXR is Blender's own multilayer OpenEXR (one part per pass, channels
``<view layer>.<pass>.<channel>``), exactly what a user would save, so
:mod:`fovden.blender.cycles` converts them with the code of ``fovden import cycles``.

Errors a user can fix (no camera, an orthographic camera, lens shift) print one line starting
with ``fovden-blender-worker: error:`` and exit with status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

# This folder holds fovden's cycles.py / render.py: as the script's folder it would be first on
# sys.path and shadow Blender's own "cycles" add-on (the engine would then be missing).
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]

#: Gaussian filter width (pixels) of the G-buffer pass: every sample lands within ~0.005 px of the
#: centre. (Not Box: Blender hands Cycles a width of 1 px for Box whatever filter_width says; a
#: Box "0.01" G-buffer still averages normals across silhouettes, measured in docs/blender.md.)
GBUFFER_FILTER_WIDTH = 0.01
#: Offset between the colour and the reference seeds (both are animated: Cycles adds the frame).
REFERENCE_SEED_OFFSET = 1_000_003
CAMERA_FORMAT = "fovden-camera"


class UserError(Exception):
    """Something the user changes in the .blend or on the command line (one-line message)."""


def _parse_frames(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.split(":"))
    except ValueError:
        raise UserError(f"--frames must be A:B (Blender frame numbers, inclusive), got {text!r}") from None
    if b < a:
        raise UserError(f"--frames {text}: the last frame is before the first")
    return a, b


def _matrix_rows(m) -> list[list[float]]:
    return [[float(m[i][j]) for j in range(4)] for i in range(4)]


def camera_record(bpy, scene, width: int, height: int) -> dict:
    """The active camera at the current frame: ``camera_to_world`` (row-major 4x4, scale removed;
    Blender's camera space is already OpenGL's: +X right, +Y up, looking along -Z) and
    ``fov_x_deg`` from Cycles' own projection matrix at ``width x height``."""
    from mathutils import Matrix

    cam = scene.camera
    loc, rot, _scale = cam.matrix_world.decompose()
    c2w = Matrix.LocRotScale(loc, rot, None)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    proj = cam.calc_matrix_camera(depsgraph, x=width, y=height,
                                  scale_x=scene.render.pixel_aspect_x, scale_y=scene.render.pixel_aspect_y)
    return {"frame": scene.frame_current, "camera_to_world": _matrix_rows(c2w),
            "fov_x_deg": math.degrees(2.0 * math.atan(1.0 / proj[0][0])),
            "fov_y_deg": math.degrees(2.0 * math.atan(1.0 / proj[1][1]))}


def check_scene(scene, width: int, height: int) -> list[str]:
    """Raise :class:`UserError` for what fovden's format cannot represent; return notes."""
    notes = []
    cam = scene.camera
    if cam is None:
        raise UserError("the scene has no active camera (Scene Properties > Camera)")
    if cam.type != "CAMERA" or cam.data.type != "PERSP":
        raise UserError(f"camera {cam.name!r}: Lens > Type must be Perspective (fovden's format is a pinhole camera)")
    if abs(cam.data.shift_x) > 1e-6 or abs(cam.data.shift_y) > 1e-6:
        raise UserError(f"camera {cam.name!r}: Lens > Shift X/Y must be 0 (the format has no off-centre projection)")
    if abs(scene.render.pixel_aspect_x - scene.render.pixel_aspect_y) > 1e-6:
        raise UserError("Output Properties > Format > Aspect X/Y must be equal (square pixels)")
    if scene.render.use_motion_blur:
        notes.append("Render Properties > Motion Blur was on: turned off for this render "
                     "(Cycles writes no Vector pass with motion blur)")
    if scene.render.use_border:
        notes.append("Output Properties > Format > Render Region was on: turned off (full frames)")
    return notes


def _configure_common(scene, width: int, height: int, threads: int) -> None:
    r = scene.render
    r.engine = "CYCLES"
    scene.cycles.device = "CPU" if threads else scene.cycles.device
    r.resolution_x, r.resolution_y, r.resolution_percentage = width, height, 100
    r.use_motion_blur = False
    r.use_border = False
    r.use_compositing = False      # the render layers, not a user's composite
    r.use_sequencer = False
    r.use_persistent_data = True   # the scene is re-rendered three times per frame
    if threads:
        r.threads_mode = "FIXED"
        r.threads = threads
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False    # exactly --spp samples in every pixel
    im = r.image_settings
    im.media_type = "MULTI_LAYER_IMAGE"
    im.file_format = "OPEN_EXR_MULTILAYER"
    im.color_depth = "32"
    im.exr_codec = "ZIP"


def _set_passes(scene, gbuffer: bool) -> None:
    for vl in scene.view_layers:
        vl.use_pass_combined = True
        vl.use_pass_z = gbuffer
        vl.use_pass_vector = gbuffer
        vl.use_pass_normal = False
        vl.cycles.denoising_store_passes = gbuffer


def _render(bpy, scene, path: str) -> None:
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True, scene=scene.name)
    if not os.path.isfile(path):
        raise RuntimeError(f"Cycles did not write {path}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fovden-blender-worker", description=__doc__.split("\n")[0])
    p.add_argument("--blend", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--frames", default=None, help="A:B inclusive (default: the scene's frame range)")
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--spp", type=int, default=1)
    p.add_argument("--reference-spp", type=int, default=0)
    p.add_argument("--gbuffer-spp", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="Cycles threads (0 = Blender's default)")
    p.add_argument("--view-layer", default=None)
    args = p.parse_args(argv)
    try:
        import bpy
    except ImportError as exc:
        print(f"fovden-blender-worker: error: cannot import bpy in {sys.executable} ({exc})", file=sys.stderr)
        return 2
    try:
        if not os.path.isfile(args.blend):
            raise UserError(f"{args.blend}: no such .blend file")
        bpy.ops.wm.open_mainfile(filepath=os.path.abspath(args.blend), load_ui=False)
        scene = bpy.context.scene
        if args.view_layer is not None and args.view_layer not in scene.view_layers:
            raise UserError(f"no view layer {args.view_layer!r}; the scene has {[v.name for v in scene.view_layers]}")
        for vl in scene.view_layers:   # render only the chosen (or every enabled) view layer
            if args.view_layer is not None:
                vl.use = vl.name == args.view_layer
        a, b = _parse_frames(args.frames) if args.frames else (scene.frame_start, scene.frame_end)
        width = args.width or scene.render.resolution_x * scene.render.resolution_percentage // 100
        height = args.height or scene.render.resolution_y * scene.render.resolution_percentage // 100
        for note in check_scene(scene, width, height):
            print(f"fovden-blender-worker: note: {note}", file=sys.stderr)
        _configure_common(scene, width, height, args.threads)
        out = os.path.abspath(args.out)
        for sub in ("gbuffer", "color", "reference"):
            os.makedirs(os.path.join(out, sub), exist_ok=True)
        frames = []
        for f in range(a, b + 1):
            scene.frame_set(f)
            frames.append(camera_record(bpy, scene, width, height))
            name = f"frame_{f:04d}.exr"
            # G-buffer: every sample at the pixel centre, noise-free data passes
            _set_passes(scene, gbuffer=True)
            scene.cycles.samples = args.gbuffer_spp
            scene.cycles.pixel_filter_type = "GAUSSIAN"
            scene.cycles.filter_width = GBUFFER_FILTER_WIDTH
            scene.cycles.use_animated_seed = False
            scene.cycles.seed = 0
            _render(bpy, scene, os.path.join(out, "gbuffer", name))
            # colour (and reference): box filter over the whole pixel, animated seeds
            _set_passes(scene, gbuffer=False)
            scene.cycles.pixel_filter_type = "BOX"      # Blender passes Box to Cycles as 1 px wide
            scene.cycles.filter_width = 1.0
            scene.cycles.use_animated_seed = True
            for sub, spp, seed in (("color", args.spp, args.seed),
                                   ("reference", args.reference_spp, args.seed + REFERENCE_SEED_OFFSET)):
                if spp <= 0:
                    continue
                scene.cycles.samples = spp
                scene.cycles.seed = seed
                _render(bpy, scene, os.path.join(out, sub, name))
            print(f"fovden-blender-worker: frame {f} done", file=sys.stderr, flush=True)
        camera = {"format": CAMERA_FORMAT, "version": 1, "width": width, "height": height,
                  "fps": scene.render.fps / scene.render.fps_base, "scene": os.path.basename(args.blend),
                  "frames": frames}
        tmp = os.path.join(out, "camera.json.tmp")
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(camera, fh, indent=2)
        os.replace(tmp, os.path.join(out, "camera.json"))
    except UserError as exc:
        print(f"fovden-blender-worker: error: {args.blend}: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
