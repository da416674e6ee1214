"""``fovden eval SEQ_DIR...``: quality of full / foveated fovden, OIDN, SVGF and the noisy input vs the reference."""

from __future__ import annotations

import argparse
from pathlib import Path

from . import common

HELP = ("measure fovden (full and foveated), OIDN, SVGF and the noisy input against the reference: "
        "the paper's per-layer tests, relMSE/PSNR/SSIM/FLIP, temporal error, FovVideoVDP, light bounds")


def add_arguments(p) -> None:
    p.add_argument("seq_dirs", nargs="+", metavar="SEQ_DIR", help="sequence folders with a reference layer")
    common.add_gaze(p, default=None)
    p.add_argument("--gaze-file", metavar="FILE", help="per-frame gaze CSV (header frame,x,y; pixels) for every "
                   "sequence; overrides each sequence's gaze.csv (default: gaze.csv, else the frame centre)")
    p.add_argument("--weights", metavar="FILE", help="checkpoint (default: the shipped weights)")
    common.add_device(p)
    common.add_display(p)
    p.add_argument("--band", type=float, default=None, help="smoothstep fade width in frame pixels "
                   "(default: a quarter of each layer radius)")
    common.add_backend(p)
    common.add_halo(p)
    common.add_history(p)
    p.add_argument("--frames", type=int, default=None, metavar="N", help="evaluate the first N frames only")
    p.add_argument("--exposure", type=_exposure, default=1.0, metavar="S",
                   help="multiply every frame's colour and reference by S (> 0) as they are read, before any "
                   "method sees them: the scene with every emitter S times brighter, to measure how the "
                   "denoisers cope with scenes brighter or darker than their training data (default 1; "
                   "recorded as each sequence's 'exposure' in the JSON)")
    p.add_argument("--no-fvvdp", action="store_true", help="skip FovVideoVDP (the slowest metric)")
    p.add_argument("--no-svgf", action="store_true", help="skip the SVGF baseline (Schied et al. 2017)")
    p.add_argument("--gazes", type=_gazes, default=(), metavar="LIST",
                   help="also evaluate the foveated output once per gaze of the comma LIST of center (W/2,H/2), "
                   "corner (0,0), moving (a 3:2 Lissajous path over the middle 80%% of the frame, written as "
                   "gaze_moving_<scene>.csv beside the report or JSON), each with its own denoiser history and "
                   "FovVideoVDP of every method fixated at that gaze (issue 12, section 6); default: none")
    p.add_argument("--report", metavar="DIR", help="write DIR/report.md, DIR/fig3_layers.png, DIR/comparison.png")
    common.add_json(p)


def _gazes(text: str) -> tuple[str, ...]:
    from ..evaluate import parse_gazes

    try:
        return parse_gazes(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _exposure(text: str) -> float:
    from ..evaluate import parse_exposure

    try:
        return parse_exposure(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def run(args) -> int:
    from ..evaluate import EvalConfig, evaluate, to_json, write_gaze_csvs, write_report
    from ..foveation import N_LAYERS
    from ..sequence import read_sequence_json

    device = common.resolve_device(args.device)
    display = common.resolve_display(args.display)
    quiet = args.json == "-"
    sizes = [(i.width, i.height) for i in (read_sequence_json(s) for s in args.seq_dirs)]
    layout = common.log_display(display, args.display, sizes, N_LAYERS, log=(lambda *a: None) if quiet else print)
    gaze = (lambda w, h: args.gaze.resolve(w, h)) if args.gaze is not None else None
    config = EvalConfig(frames=args.frames, fvvdp=not args.no_fvvdp, svgf=not args.no_svgf, gazes=args.gazes,
                        exposure=args.exposure)
    results = evaluate(args.seq_dirs, weights=args.weights, device=device, gaze_xy=gaze,
                       gaze_file=args.gaze_file, display=display, band=args.band, halo=args.halo,
                       half_history=not args.fp32_history, config=config, progress=not quiet,
                       log=(lambda *a: None) if quiet else print, runtime=args.backend)
    if args.report:
        paths = write_report(results, args.report)
    elif args.json and args.json != "-":   # no report folder: the moving gaze's CSV goes beside the JSON
        write_gaze_csvs(results, Path(args.json).parent)
    if not quiet:
        _print_summary(results)
        if args.report:
            print(f"report: {paths['report']}")
    common.write_json(args.json, {**to_json(results), "display_layout": layout})
    return 0


def _verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def _print_summary(results: dict) -> None:
    from ..evaluate import METHOD_LABELS

    for r in results["sequences"]:
        print(f"{r['scene']}: per-layer relMSE test1/test2: "
              + ", ".join(f"L{i} {v['test1']:.4g}/{v['test2']:.4g}" for i, v in sorted(r["per_layer"].items())))
        for m, row in r["metrics"].items():
            cells = ", ".join(f"{k} {v:.4g}" for k, v in row.items() if isinstance(v, float))
            print(f"  {METHOD_LABELS[m]:>16}: {cells}")
        for m, v in r.get("light", {}).items():
            print(f"  {METHOD_LABELS[m]:>16}: peak ratio {v['peak_ratio']:.3g} {_verdict(v['peak_pass'])}, "
                  f"energy ratio {v['energy_ratio']:.4f} {_verdict(v['energy_pass'])}, worst frame energy excess "
                  f"{v['energy_excess_max']:.4f} {_verdict(v['energy_excess_pass'])}")
    for r in results["sequences"]:
        for g, b in r.get("gazes", {}).items():
            jod = (b.get("fvvdp_jod") or {}).get("foveated")
            print(f"  gaze {g}: foveated relMSE {b['metrics']['foveated']['relmse']:.4g}"
                  + (f", FovVideoVDP {jod:.3f} JOD" if jod is not None else "")
                  + (f"; gaze file {b['csv']}" if b.get("csv") else ""))
    targets = results.get("targets")
    if targets:
        s = targets["summary"]
        print(f"issue 12 targets: {s['met']} met, {s['missed']} missed, {s['not_measured']} not measured")
        for sec in ("section5", "section6"):
            for tid, t in targets[sec]["targets"].items():
                fig = "-" if t["figure"] is None else f"{t['figure']:.4g}"
                tail = "" if t["measured"] else f" ({t['reason']})"
                print(f"  {sec[-1]} {tid}: {fig} {t['op']} {t['threshold']:g}: {t['status']}{tail}")
    t = results["target"]
    if t["holds"]:
        print(f"target holds: {t['rule']}")
    else:
        worst = max(t["misses"], key=lambda m: m["ratio"])
        print(f"target MISSED: {t['rule']}; {len(t['misses'])} miss(es), worst {worst['scene']} "
              f"layer {worst['layer']} ratio {worst['ratio']:.3g}")
