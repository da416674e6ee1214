"""Frame time with a moving gaze vs a fixed one, interleaved (1080p synthetic sequence).

With a moving gaze every layer's crop changes shape from frame to frame, so oneDNN may build new
convolution primitives each frame. This times two denoisers frame by frame, alternating: one
with the gaze fixed 400 px right of the centre, one pursuing a 400 x 300 px ellipse around the
centre at 23 px per frame (a smooth pursuit, about 14 deg/s on the default display at 90 Hz).

    .venv/bin/python scripts/moving_gaze.py [--frames 30]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from fovden import runtime
from fovden.bench import synthetic_frame
from fovden.infer import FoveatedDenoiser


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30, help="timed frames per denoiser (default 30)")
    ap.add_argument("--warmup", type=int, default=3)
    args = ap.parse_args()
    runtime.keep_freed_memory()
    torch.set_num_threads(2)
    w, h = 1920, 1080
    frames = [synthetic_frame(w, h, t) for t in range(4)]
    fixed, moving = FoveatedDenoiser(), FoveatedDenoiser()
    times: dict[str, list[float]] = {"fixed gaze": [], "moving gaze": []}
    for i in range(args.frames + args.warmup):
        angle = i * 23.0 / 400.0
        plan = (("fixed gaze", fixed, (w / 2 + 400.0, h / 2)),
                ("moving gaze", moving, (w / 2 + 400.0 * math.cos(angle), h / 2 + 300.0 * math.sin(angle))))
        for name, den, gaze in plan if i % 2 == 0 else plan[::-1]:
            t0 = time.perf_counter()
            den(frames[i % len(frames)], gaze=gaze)
            if i >= args.warmup:
                times[name].append((time.perf_counter() - t0) * 1e3)
    for name, ts in times.items():
        print(f"{name}: median {statistics.median(ts):.1f} ms (min {min(ts):.1f}, max {max(ts):.1f}) over {len(ts)} frames")


if __name__ == "__main__":
    main()
