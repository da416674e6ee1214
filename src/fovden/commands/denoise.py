"""``fovden denoise SEQ_DIR --out OUT_DIR``: denoise a sequence, foveated around a gaze or full."""

from __future__ import annotations

from . import common

HELP = "denoise a sequence (foveated around the gaze, or --full) and write EXR/PNG/video outputs"


def add_arguments(p) -> None:
    p.add_argument("seq_dir", metavar="SEQ_DIR", help="input sequence folder (sequence.json + frames)")
    p.add_argument("--out", required=True, metavar="OUT_DIR", help="output folder (never the input)")
    common.add_gaze(p, default=None)
    p.add_argument("--gaze-file", metavar="FILE", help="per-frame gaze CSV (header frame,x,y; pixels), or a "
                   "trace recorded by `fovden view` (pass,frame,x,y); overrides the sequence's gaze.csv")
    p.add_argument("--gaze-pass", type=int, default=None, metavar="N",
                   help="which pass (loop) of a recorded pass,frame,x,y trace to replay (default 0, the first)")
    p.add_argument("--full", action="store_true", help="no foveation: every layer at full size")
    p.add_argument("--weights", metavar="FILE", help="checkpoint (default: the shipped weights)")
    common.add_device(p)
    common.add_display(p)
    p.add_argument("--band", type=float, default=None, help="smoothstep fade width in frame pixels "
                   "(default: a quarter of each layer radius)")
    p.add_argument("--png", action="store_true", help="also write tone-mapped sRGB PNGs")
    p.add_argument("--video", metavar="FILE.mp4", help="write an MP4 of the output")
    p.add_argument("--no-overlay", action="store_true", help="video without gaze marker / layer outlines")
    p.add_argument("--save-layers", action="store_true", help="write every layer's own output to layer{1..4}/")
    p.add_argument("--half", action="store_true", help="fp16 UNets (CUDA only)")
    p.add_argument("--input-scale", type=float, default=None, metavar="S",
                   help="multiply the colour by S before the network and divide its output by S, instead of "
                        "the network's autoexposure (Intel Open Image Denoise's inputScale): for a renderer that "
                        "knows its exposure, S = 0.18 / the log-average luminance it shows (default: autoexposure "
                        "from each history's first frame)")
    common.add_backend(p)
    common.add_halo(p)
    common.add_history(p)
    common.add_json(p)


def run(args) -> int:
    from ..denoise import denoise_sequence
    from ..infer import FoveatedDenoiser
    from ..sequence import read_sequence_json

    device = common.resolve_device(args.device)
    display = common.resolve_display(args.display)
    info = read_sequence_json(args.seq_dir)
    den = FoveatedDenoiser(weights=args.weights, display=display, device=device, full=args.full, band=args.band,
                           half=args.half,
                           halo=args.halo, half_history=not args.fp32_history, runtime=args.backend,
                           sanitize=False, input_scale=args.input_scale)   # denoise_sequence reads frames with read_frame: sanitised
    gaze_xy = args.gaze.resolve(info.width, info.height) if args.gaze is not None else None
    quiet = args.json == "-"
    layout = common.log_display(display, args.display, [(info.width, info.height)], den.model.n_scales,
                                log=(lambda *a: None) if quiet else print)
    result = denoise_sequence(args.seq_dir, args.out, denoiser=den, gaze_xy=gaze_xy, gaze_file=args.gaze_file,
                              gaze_pass=args.gaze_pass,
                              png=args.png, video=args.video, video_overlay=not args.no_overlay,
                              save_layers=args.save_layers, progress=not quiet,
                              log=(lambda *a: None) if quiet else print)
    if not quiet:
        print(f"wrote {result.frames} frames to {result.out_dir}" + (f", video {result.video}" if result.video else ""))
        parts = ", ".join(f"{k} {v:.1f}" for k, v in result.median_ms.items() if k != "total")
        print(f"median ms per frame: total {result.median_ms.get('total', 0):.1f} ({parts})")
        if result.sanitized_pixels:
            print(f"sanitised {result.sanitized_pixels} input pixels (non-finite or out-of-range values; "
                  "`fovden info` lists them per frame and layer)")
    common.write_json(args.json, {**result.to_dict(), "display_layout": layout})
    return 0
