"""``fovden demo``: the README's main command (render, denoise foveated + full, video, report)."""

from __future__ import annotations

from . import common

HELP = "render a built-in scene, denoise it foveated and full, write a video, a comparison PNG and a report"


def add_arguments(p) -> None:
    p.add_argument("--out", default="demo_out", metavar="DIR", help="output folder (default: demo_out)")
    p.add_argument("--weights", metavar="FILE", help="checkpoint (default: the shipped weights)")
    p.add_argument("--width", type=int, default=384)
    p.add_argument("--height", type=int, default=216)
    p.add_argument("--frames", type=int, default=48, help="rendered frames (default 48; the video plays them "
                   "forward and back twice)")
    p.add_argument("--reference-spp", type=int, default=64)
    common.add_device(p)
    common.add_json(p)


def run(args) -> int:
    from ..demo import DemoConfig, run_demo
    from ..errors import FovdenError

    if args.frames < 2 or args.width < 16 or args.height < 16:
        raise FovdenError("the demo needs at least 2 frames of 16x16 pixels")
    device = common.resolve_device(args.device)
    cfg = DemoConfig(width=args.width, height=args.height, frames=args.frames, reference_spp=args.reference_spp)
    summary = run_demo(args.out, cfg=cfg, weights=args.weights, device=str(device),
                       log=(lambda *a: None) if args.json == "-" else print)
    common.write_json(args.json, summary)
    return 0
