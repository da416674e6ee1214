#!/usr/bin/env python
"""What the foveated halo costs and buys at 1080p (BENCHMARKS.md, "Halo").

For each halo, on the bench's synthetic 1080p sequence (fovden.bench.synthetic_frame), gaze at
the centre and at the corner: the median frame time of the foveated denoiser, and how far its
output moves from the exact result (halo = the network's receptive radius, where every layer's
exact box equals the full run): relMSE and the largest per-pixel relative deviation over the
first 3 frames.

    .venv/bin/python scripts/halo_study.py --json bench/halo1080.json
"""

from __future__ import annotations

import argparse
import json
import statistics

import torch

from fovden.bench import synthetic_frame
from fovden.infer import FoveatedDenoiser
from fovden.runtime import keep_freed_memory


def relmse(x: torch.Tensor, ref: torch.Tensor) -> float:
    return ((x - ref) ** 2 / (ref ** 2 + 0.01)).mean().item()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--frames", type=int, default=8, help="frames per run (the first 2 are warm-up for timing)")
    ap.add_argument("--halos", type=int, nargs="+", default=[32, 16, 8, 0])
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    keep_freed_memory()
    frames = [synthetic_frame(args.width, args.height, t) for t in range(args.frames)]
    exact = FoveatedDenoiser(halo=None)
    exact.halo = exact.model.halo
    rows = []
    for gaze in [(args.width / 2.0, args.height / 2.0), (0.0, 0.0)]:
        exact.reset()
        ref = [exact(f, gaze=gaze).radiance.clone() for f in frames[:3]]
        for halo in args.halos:
            den = FoveatedDenoiser(model=exact.model, halo=halo)
            res = [den(f, gaze=gaze) for f in frames]
            row = {
                "gaze": gaze, "halo": halo,
                "median_ms": statistics.median(r.timings_ms["total"] for r in res[2:]),
                "relmse_vs_exact": max(relmse(res[t].radiance, ref[t]) for t in range(3)),
                "max_rel_dev": max(((res[t].radiance - ref[t]).abs() / (ref[t].abs() + 0.01)).max().item()
                                   for t in range(3)),
                "computed_px": sum((b[2] - b[0]) * (b[3] - b[1]) for b in (l.computed for l in res[-1].layers.values())),
            }
            rows.append(row)
            print(f"gaze {gaze}: halo {halo:2d}: {row['median_ms']:6.1f} ms, relMSE vs exact "
                  f"{row['relmse_vs_exact']:.2e}, max deviation {100 * row['max_rel_dev']:.2f} %, "
                  f"{row['computed_px']} px computed", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"size": [args.width, args.height], "exact_halo": exact.model.halo, "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
