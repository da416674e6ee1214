#!/usr/bin/env python3
"""Time per-scale UNet width candidates at 1920x1080 with untrained weights (issue 12, section 4).

    OMP_NUM_THREADS=2 python scripts/width_candidates.py --out bench/issue12/widths [--frames 5]

Frame time does not depend on weight values, so each candidate is a randomly initialised kernel
network (history length on, the shipped layout otherwise) of the given per-scale widths. All
candidates are timed in one process, one after another, with the same synthetic frames
(``fovden.bench.run_bench``); OIDN is timed with the first and again with the last candidate,
so drift of the machine shows. Writes one ``fovden bench`` JSON per candidate and
``summary.json`` / ``summary.md``: full, centre and corner ms, the ratios over full and over OIDN
fast, and which of the budget's four targets hold:

    foveated centre <= 0.25 x OIDN fast, corner <= 0.12 x OIDN fast,
    full / centre >= 6, full / corner >= 15.

Run nothing else on the machine meanwhile: timings of a loaded machine are not comparable.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

#: name -> per-scale widths (scale 1 = full resolution first); 2 convs per level everywhere.
CANDIDATES: dict[str, tuple[tuple[int, ...], ...]] = {
    "uniform-16-24-32": ((16, 24, 32),) * 4,                               # the shipped widths
    "s1-24-32-48": ((24, 32, 48),) + ((16, 24, 32),) * 3,
    "s1-32-48-64": ((32, 48, 64),) + ((16, 24, 32),) * 3,
    "s12-24-32-48": ((24, 32, 48),) * 2 + ((16, 24, 32),) * 2,
    "s1-24-32-48-s34-24-32-48": ((24, 32, 48),) + ((16, 24, 32),) + ((24, 32, 48),) * 2,
    "uniform-24-32-48": ((24, 32, 48),) * 4,
}

BUDGET = {"centre_over_oidn_fast": 0.25, "corner_over_oidn_fast": 0.12,
          "full_over_centre": 6.0, "full_over_corner": 15.0}


def _checkpoint(path: Path, widths) -> None:
    from fovden.model import MultiScaleDenoiser, save_checkpoint
    from fovden.model.network import NetworkConfig

    torch.manual_seed(0)
    config = NetworkConfig(scale_widths=widths)
    save_checkpoint(path, MultiScaleDenoiser(config), meta={"note": "random init: timing only"})


def _row(name: str, widths, result: dict, oidn_fast_ms: float) -> dict:
    m = result["modes"]
    full, centre, corner = (m[k]["median_ms"] for k in ("full", "foveated-centre", "foveated-corner"))
    cfg = result["config"]
    row = {"name": name, "size": f"{cfg['width']}x{cfg['height']}", "scale_widths": [list(w) for w in widths], "full_ms": full, "centre_ms": centre,
           "corner_ms": corner, "oidn_fast_ms": oidn_fast_ms,
           "centre_over_oidn_fast": centre / oidn_fast_ms, "corner_over_oidn_fast": corner / oidn_fast_ms,
           "full_over_centre": full / centre, "full_over_corner": full / corner}
    row["holds"] = {
        "centre_over_oidn_fast": row["centre_over_oidn_fast"] <= BUDGET["centre_over_oidn_fast"],
        "corner_over_oidn_fast": row["corner_over_oidn_fast"] <= BUDGET["corner_over_oidn_fast"],
        "full_over_centre": row["full_over_centre"] >= BUDGET["full_over_centre"],
        "full_over_corner": row["full_over_corner"] >= BUDGET["full_over_corner"],
    }
    row["fits"] = all(row["holds"].values())
    return row


def _markdown(rows: list[dict], machine: dict, oidn: list[float]) -> str:
    lines = [f"Per-scale width candidates, untrained weights, {rows[0]['size']}, one run on {machine.get('cpu')} "
             f"({machine.get('torch_threads')} threads, load average before {machine.get('load_average', ['?'])[0]:.2f}); OIDN fast {oidn[0]:.1f} ms at the start, {oidn[-1]:.1f} ms "
             "at the end (ratios use the mean of the two).", "",
             "| candidate (scale 1; 2; 3; 4) | full ms | centre ms | corner ms | full/centre | full/corner | "
             "centre/OIDN fast | corner/OIDN fast | fits the budget |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        widths = "; ".join(",".join(str(c) for c in w) for w in r["scale_widths"])
        lines.append(f"| {r['name']} ({widths}) | {r['full_ms']:.1f} | {r['centre_ms']:.1f} | {r['corner_ms']:.1f} | "
                     f"{r['full_over_centre']:.2f}x | {r['full_over_corner']:.2f}x | "
                     f"{r['centre_over_oidn_fast']:.3f} | {r['corner_over_oidn_fast']:.3f} | "
                     f"{'yes' if r['fits'] else 'no: ' + ', '.join(k for k, v in r['holds'].items() if not v)} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from fovden.bench import BenchConfig, run_bench
    from fovden.runtime import keep_freed_memory

    keep_freed_memory()   # as the fovden CLI does for `fovden bench` (fovden.runtime): without it
                          # every large per-frame tensor is page-faulted again, and full frames
                          # measured 1590 ms instead of about 1050 ms here

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder for the per-candidate JSONs and the summary")
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--only", nargs="*", help="candidate names (default: all)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = args.only or list(CANDIDATES)
    unknown = [n for n in names if n not in CANDIDATES]
    if unknown:
        print(f"width_candidates.py: unknown candidate(s) {unknown}; choose from {list(CANDIDATES)}", file=sys.stderr)
        return 2
    results, oidn = {}, []
    with tempfile.TemporaryDirectory() as tmp:
        for i, name in enumerate(names):
            ckpt = Path(tmp) / f"{name}.pt"
            _checkpoint(ckpt, CANDIDATES[name])
            with_oidn = i in (0, len(names) - 1)
            cfg = BenchConfig(width=args.width, height=args.height, frames=args.frames, warmup=args.warmup, weights=str(ckpt), threads=args.threads,
                              oidn=with_oidn, svgf=False)
            print(f"[{i + 1}/{len(names)}] {name}: {CANDIDATES[name]}" + (" + OIDN" if with_oidn else ""), flush=True)
            res = run_bench(cfg, log=lambda *_: None).to_dict()
            res["candidate"] = {"name": name, "scale_widths": [list(w) for w in CANDIDATES[name]]}
            (out / f"{name}.json").write_text(json.dumps(res, indent=1))
            if with_oidn:
                oidn.append(res["modes"]["oidn-fast"]["median_ms"])
            results[name] = res
    oidn_ms = sum(oidn) / len(oidn)
    rows = [_row(n, CANDIDATES[n], results[n], oidn_ms) for n in names]
    machine = next(iter(results.values()))["machine"]
    summary = {"machine": machine, "oidn_fast_ms": oidn, "budget": BUDGET, "rows": rows}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    (out / "summary.md").write_text(_markdown(rows, machine, oidn))
    print(_markdown(rows, machine, oidn))
    return 0


if __name__ == "__main__":
    sys.exit(main())
