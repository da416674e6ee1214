"""``fovden bench``: median frame times of full vs foveated fovden, Intel Open Image Denoise and SVGF."""

from __future__ import annotations

from . import common

HELP = "time full vs foveated denoising (gaze centre/corner) against OIDN fast/balanced/high and SVGF"


def add_arguments(p) -> None:
    p.add_argument("--width", type=int, default=1920, help="frame width in pixels (default: 1920)")
    p.add_argument("--height", type=int, default=1080, help="frame height in pixels (default: 1080)")
    common.add_device(p)
    common.add_display(p)
    p.add_argument("--frames", type=int, default=10, help="timed frames per mode; the median is reported "
                   "(default: 10)")
    p.add_argument("--warmup", type=int, default=2, help="untimed warm-up frames per mode (default: 2)")
    p.add_argument("--weights", metavar="FILE", help="checkpoint (default: the shipped weights, or a "
                   "randomly initialised network when none are shipped)")
    p.add_argument("--threads", type=int, default=None, help="intra-op threads for torch and OIDN "
                   "(default: library defaults)")
    p.add_argument("--no-oidn", action="store_true", help="skip the OIDN baselines")
    p.add_argument("--no-svgf", action="store_true", help="skip the SVGF baseline (Schied et al. 2017)")
    p.add_argument("--no-fused", action="store_true", help="time the PyTorch reference path instead of the "
                   "fused CPU kernels (fovden.kernels) for warp, features, pyramid and compositing")
    p.add_argument("--moving-gaze", action="store_true", help="also time a foveated mode whose gaze follows "
                   "fovden eval's moving path, so the crop shapes change every frame")
    p.add_argument("--sky", type=float, default=0.0, metavar="FRACTION",
                   help="make the top FRACTION of every frame's rows escaped rays (sky), so that the "
                        "surface-domain mask of the kernels is timed: the synthetic scene has none, and a "
                        "frame without sky or blank-albedo pixels skips it (default: 0)")
    common.add_backend(p, several=True)
    common.add_halo(p)
    common.add_history(p)
    common.add_json(p)


def run(args) -> int:
    from ..bench import BenchConfig, format_report, run_bench
    from ..foveation import N_LAYERS

    device = common.resolve_device(args.device)
    display = common.resolve_display(args.display)
    cfg = BenchConfig(width=args.width, height=args.height, device=device.type, frames=args.frames,
                      warmup=args.warmup, weights=args.weights, threads=args.threads, oidn=not args.no_oidn,
                      svgf=not args.no_svgf,
                      fused=not args.no_fused, halo=args.halo,
                      half_history=not args.fp32_history, display=display,
                      runtimes=args.backend, moving_gaze=args.moving_gaze, sky=args.sky)
    quiet = args.json == "-"
    layout = common.log_display(display, args.display, [(cfg.width, cfg.height)], N_LAYERS,
                                log=(lambda *a: None) if quiet else print)
    result = run_bench(cfg, log=(lambda *a: None) if quiet else print)
    if not quiet:
        print()
        print(format_report(result))
    common.write_json(args.json, {**result.to_dict(), "display_layout": layout})
    return 0
