"""``fovden render``: render sequences (noisy color, G-buffer, motion, reference) with Mitsuba 3,
or a .blend's animation with Blender Cycles (``--blend``, :mod:`fovden.blender.render`)."""

from __future__ import annotations

import argparse
import sys

from .common import add_json, write_json

HELP = ("render training/test sequences with Mitsuba 3 (procedural, cornell or a Mitsuba XML scene), "
        "or a .blend's animation with Blender Cycles (--blend)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..render.animation import CAMERA_MOTIONS

    src = p.add_argument_group("scene")
    src.add_argument("--scene", choices=("procedural", "cornell"), default="procedural",
                     help="built-in scene: a seeded procedural scene or the Cornell box (default: procedural)")
    src.add_argument("--scene-file", metavar="FILE.xml", default=None,
                     help="render this Mitsuba 3 XML scene instead, animating its camera")
    src.add_argument("--blend", metavar="FILE.blend", default=None,
                     help="render this .blend's animation with Cycles through Blender's Python (bpy) instead: "
                          "its own camera and motion, --frames A:B in Blender frame numbers (docs/blender.md)")
    src.add_argument("--seed", type=int, default=0,
                     help="seed of the first sequence: scene layout/motion (procedural) and Monte-Carlo noise")
    src.add_argument("--camera-motion", choices=CAMERA_MOTIONS + ("random",), default=None,
                     help="camera path (default: drawn from the seed for procedural, orbit otherwise); "
                          "random: kind, nominal speed (0.5-8 px/frame, see --camera-speed) and direction "
                          "drawn from each sequence's seed (--scene-file)")
    src.add_argument("--camera-speed", type=float, default=None, metavar="PX",
                     help="nominal camera speed in px/frame at the rendered width: what a pan turns at the "
                          "image centre, how fast an orbit moves content at infinity (its target stays put), "
                          "a truck content at the target's depth, a dolly the image edge there; the median "
                          "pixel can move much less (docs/rendering.md) (default: drawn for procedural, "
                          "2 otherwise)")
    src.add_argument("--object-speed", type=float, default=None, metavar="PX",
                     help="nominal speed of moving objects in px/frame, converted at the camera's distance to its "
                          "target (cornell: to the tall box, which it moves sideways)")
    src.add_argument("--textured", action="store_true", help="cornell: textured floor, back wall and boxes")
    src.add_argument("--max-depth", type=int, default=None,
                     help="path tracer's maximum path length (default: 8; --scene-file: the file's own, "
                          "set through its $max_depth parameter where it declares one)")

    out = p.add_argument_group("output")
    out.add_argument("--out", required=True, metavar="DIR",
                     help="output sequence directory (with --count > 1: parent of seq_XXXX directories)")
    out.add_argument("--frames", type=_frames_arg, default=None, metavar="N|A:B",
                     help="frames per sequence (default: 16); --blend: A:B, the inclusive range of Blender "
                          "frames (default: the scene's frame range)")
    out.add_argument("--width", type=int, default=None,
                     help="frame width in pixels (default: 256; --blend: the scene's resolution)")
    out.add_argument("--height", type=int, default=None,
                     help="frame height in pixels (default: 256; --blend: the scene's resolution)")
    out.add_argument("--spp", type=int, default=1, help="samples per pixel of the noisy color (default: 1)")
    out.add_argument("--reference-spp", type=int, default=1024,
                     help="samples per pixel of the reference (default: 1024; 0 = none)")
    out.add_argument("--no-reference", action="store_true", help="render no reference layer")
    out.add_argument("--fps", type=float, default=None,
                     help="frame rate recorded in sequence.json (default: 30; --blend: the scene's)")
    out.add_argument("--count", type=int, default=1,
                     help="render K sequences with consecutive seeds into DIR/seq_XXXX (XXXX = seed)")
    out.add_argument("--shard", default=None, metavar="I/N",
                     help="render only sequences k with k %% N == I (for job arrays; default 0/1)")
    out.add_argument("--variant", default=None,
                     help="Mitsuba variant (default: cuda_ad_rgb with a GPU, else llvm_ad_rgb, else scalar_rgb)")
    out.add_argument("--quiet", action="store_true", help="no progress bars")
    blend = p.add_argument_group("--blend (Cycles)")
    blend.add_argument("--gbuffer-spp", type=int, default=4,
                       help="samples of the G-buffer pass, all at the pixel centre (default: 4)")
    blend.add_argument("--threads", type=int, default=0,
                       help="Cycles CPU threads (default: 0, Blender's choice)")
    blend.add_argument("--view-layer", default=None, help="the view layer to render (default: the scene's)")
    blend.add_argument("--keep-exr", metavar="DIR", default=None,
                       help="keep Cycles' raw EXRs and camera.json here (input of fovden import cycles)")
    add_json(p)


def _frames_arg(text: str):
    """``N`` (a frame count) -> int; ``A:B`` (Blender frames, inclusive) -> (A, B)."""
    if ":" in text:
        try:
            a, b = (int(v) for v in text.split(":"))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected N or A:B, got {text!r}") from None
        if b < a:
            raise argparse.ArgumentTypeError(f"{text}: the last frame is before the first")
        return (a, b)
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or A:B, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"at least 1 frame, got {n}")
    return n


def _run_blend(args: argparse.Namespace) -> int:
    from ..blender.render import render_blend
    from ..errors import RenderError

    if args.scene_file or args.count != 1 or args.shard:
        raise RenderError("--blend renders one .blend; it does not take --scene-file, --count or --shard")
    if isinstance(args.frames, int):
        raise RenderError(f"--blend: --frames takes A:B, Blender's frame numbers (got {args.frames})")
    result = render_blend(args.blend, args.out, frames=args.frames, width=args.width, height=args.height,
                          spp=args.spp, reference_spp=0 if args.no_reference else args.reference_spp,
                          gbuffer_spp=args.gbuffer_spp, seed=args.seed, threads=args.threads, fps=args.fps,
                          view_layer=args.view_layer, keep_exr=args.keep_exr, quiet=args.quiet)
    print(f"{args.out}: {result.frames} frames from Blender frames {result.blender_frames[0]}-"
          f"{result.blender_frames[-1]} (Cycles, {result.spp} spp, reference {result.reference_spp} spp)",
          file=sys.stderr, flush=True)
    write_json(args.json, result.to_json())
    return 0


def _spec_factory(args, width: int):
    """A function seed -> SceneSpec for the chosen scene source."""
    from ..errors import RenderError
    from ..render.scenes import ProceduralConfig, cornell_scene, procedural_scene, xml_scene

    if args.scene_file:
        kw = dict(camera_motion=args.camera_motion or "orbit", camera_speed=args.camera_speed,
                  frames=args.frames, max_depth=args.max_depth)
        if kw["camera_motion"] == "random":
            return lambda seed: xml_scene(args.scene_file, width, seed=seed, **kw)
        spec = xml_scene(args.scene_file, width, **kw)
        return lambda seed: spec
    if args.camera_motion == "random":
        raise RenderError("--camera-motion random is for --scene-file scenes (procedural scenes draw their own)")
    if args.scene == "cornell":
        return lambda seed: cornell_scene(width, camera_motion=args.camera_motion or "orbit",
                                          camera_speed=2.0 if args.camera_speed is None else args.camera_speed,
                                          object_speed=args.object_speed or 0.0, textured=args.textured)
    cfg = ProceduralConfig(camera_motion=args.camera_motion, camera_speed=args.camera_speed,
                           object_speed=args.object_speed)
    return lambda seed: procedural_scene(seed, width, cfg)


def run(args: argparse.Namespace) -> int:
    if args.blend:
        return _run_blend(args)
    from ..errors import RenderError
    if isinstance(args.frames, tuple):
        raise RenderError("--frames A:B is for --blend; Mitsuba scenes take a frame count N")
    args.frames = 16 if args.frames is None else args.frames
    args.width = 256 if args.width is None else args.width
    args.height = 256 if args.height is None else args.height
    args.fps = 30.0 if args.fps is None else args.fps
    from ..render.backend import select_variant
    from ..render.renderer import RenderConfig, parse_shard, render_many

    shard = parse_shard(args.shard)
    config = RenderConfig(width=args.width, height=args.height, frames=args.frames, spp=args.spp,
                          reference_spp=0 if args.no_reference else args.reference_spp, fps=args.fps,
                          variant=args.variant,
                          max_depth=args.max_depth if args.max_depth is not None or args.scene_file else 8)
    variant = select_variant(args.variant)
    make_spec = _spec_factory(args, args.width)
    protect = [args.scene_file] if args.scene_file else []
    def report(r) -> None:
        n = len(r.rendered)
        per = r.seconds / n if n else 0.0
        print(f"{r.out_dir}: {n} frames rendered ({per:.2f} s/frame), {len(r.skipped)} already done "
              f"[{r.scene}, seed {r.seed}, {variant}]", file=sys.stderr, flush=True)

    results = render_many(make_spec, args.out, config, seed=args.seed, count=args.count, shard=shard,
                          progress=not args.quiet, protect=protect, on_result=report)
    write_json(args.json, {"variant": variant, "config": config.__dict__, "sequences": [r.to_json() for r in results]})
    return 0
