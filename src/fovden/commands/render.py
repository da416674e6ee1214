"""``fovden render``: render sequences (noisy color, G-buffer, motion, reference) with Mitsuba 3."""

from __future__ import annotations

import argparse
import sys

from .common import add_json, write_json

HELP = "render training/test sequences with Mitsuba 3 (procedural, cornell or a Mitsuba XML scene)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..render.animation import CAMERA_MOTIONS

    src = p.add_argument_group("scene")
    src.add_argument("--scene", choices=("procedural", "cornell"), default="procedural",
                     help="built-in scene: a seeded procedural scene or the Cornell box (default: procedural)")
    src.add_argument("--scene-file", metavar="FILE.xml", default=None,
                     help="render this Mitsuba 3 XML scene instead, animating its camera")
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
    out.add_argument("--frames", type=int, default=16, help="frames per sequence (default: 16)")
    out.add_argument("--width", type=int, default=256, help="frame width in pixels (default: 256)")
    out.add_argument("--height", type=int, default=256, help="frame height in pixels (default: 256)")
    out.add_argument("--spp", type=int, default=1, help="samples per pixel of the noisy color (default: 1)")
    out.add_argument("--reference-spp", type=int, default=1024,
                     help="samples per pixel of the reference (default: 1024; 0 = none)")
    out.add_argument("--no-reference", action="store_true", help="render no reference layer")
    out.add_argument("--fps", type=float, default=30.0, help="frame rate recorded in sequence.json (default: 30)")
    out.add_argument("--count", type=int, default=1,
                     help="render K sequences with consecutive seeds into DIR/seq_XXXX (XXXX = seed)")
    out.add_argument("--shard", default=None, metavar="I/N",
                     help="render only sequences k with k %% N == I (for job arrays; default 0/1)")
    out.add_argument("--variant", default=None,
                     help="Mitsuba variant (default: cuda_ad_rgb with a GPU, else llvm_ad_rgb, else scalar_rgb)")
    out.add_argument("--quiet", action="store_true", help="no progress bars")
    add_json(p)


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
