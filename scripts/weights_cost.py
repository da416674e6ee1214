#!/usr/bin/env python
"""Time two checkpoints against each other, interleaved frame by frame, at 1920x1080.

    .venv/bin/python scripts/weights_cost.py weights-wip/kernel-real-v15.pt weights-wip/kernel-real-v16.pt \\
        --json bench/issue12/cost_v16_s20.json

One synthetic frame (random albedo, normals near the camera axis, depth about 3; the top fifth of the
frame escaped, as ``fovden bench --sky 0.2``), foveated at the centre and at the corner and full, 2
warm-up rounds then ``--rounds`` rounds in which each checkpoint runs each mode once, in turn, so that
the machine's drift (this session's 2-core guests vary by up to 30 % from run to run) falls on both
alike. Reports the median milliseconds per mode and the ratio B / A. The timings of ``fovden bench``
are the ones to quote; this script measures what a switch that does not change the weights costs.
"""

import argparse
import json
import platform
import statistics
import sys
import time

import torch

from fovden.infer import FoveatedDenoiser

MODES = (("centre", (960.0, 540.0)), ("corner", (0.0, 0.0)), ("full", None))


def synthetic_frame(h: int = 1080, w: int = 1920, sky: float = 0.2, seed: int = 0) -> dict[str, torch.Tensor]:
    """A (1, C, h, w) frame dict of :class:`FoveatedDenoiser`'s layers; the top ``sky`` of the rows escaped."""
    g = torch.Generator().manual_seed(seed)
    normal = torch.randn(1, 3, h, w, generator=g) * 0.1 + torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
    frame = {"color": torch.rand(1, 3, h, w, generator=g) ** 3 * 2,
             "albedo": torch.rand(1, 3, h, w, generator=g) * 0.8 + 0.1,
             "normal": torch.nn.functional.normalize(normal, dim=1),
             "depth": torch.rand(1, 1, h, w, generator=g) * 0.1 + 3.0, "motion": torch.zeros(1, 2, h, w)}
    rows = int(round(sky * h))
    frame["depth"][..., :rows, :] = 0.0
    frame["normal"][..., :rows, :] = 0.0
    frame["albedo"][..., :rows, :] = 0.0
    return frame


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", help="checkpoint A (the baseline)")
    p.add_argument("b", help="checkpoint B")
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", help="write the medians here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    frame = synthetic_frame()
    dens = {"a": FoveatedDenoiser(weights=args.a, sanitize=False), "b": FoveatedDenoiser(weights=args.b, sanitize=False)}
    full = {k: FoveatedDenoiser(model=d.model, full=True, sanitize=False) for k, d in dens.items()}
    times = {k: {m: [] for m, _ in MODES} for k in dens}
    with torch.no_grad():
        for r in range(2 + args.rounds):
            for k in dens:
                for mode, gaze in MODES:
                    den = full[k] if gaze is None else dens[k]
                    t = time.perf_counter()
                    den(frame) if gaze is None else den(frame, gaze=gaze)
                    if r >= 2:
                        times[k][mode].append((time.perf_counter() - t) * 1e3)
    med = {k: {m: statistics.median(v) for m, v in t.items()} for k, t in times.items()}
    out = {"a": args.a, "b": args.b, "rounds": args.rounds, "threads": args.threads, "cpu": platform.processor()
           or platform.machine(), "median_ms": med, "ratio_b_over_a": {m: med["b"][m] / med["a"][m] for m, _ in MODES}}
    for mode, _ in MODES:
        print(f"{mode:7s} A {med['a'][mode]:8.1f} ms  B {med['b'][mode]:8.1f} ms  B/A {out['ratio_b_over_a'][mode]:.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
