#!/usr/bin/env python3
"""Where a network loses or creates light: every layer's frame mean against the reference's.

    scripts/layer_energy.py --weights W SEQ [SEQ ..]

For each sequence (the on-disk format of docs/sequence-format.md, with a reference), runs the
full (unfoveated) denoiser and prints, averaged over the frames, ``mean(x) / mean(ref)`` for the
noisy input and for each layer's own output re-modulated by its downsampled albedo (layer 1 is
the full output), then layer 1's per-frame ratios. A layer that is darker than the coarser one
loses the light there (docs/method.md, "Energy renormalisation").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "src"))

from fovden import metrics                          # noqa: E402
from fovden.errors import FovdenError               # noqa: E402
from fovden.infer import FoveatedDenoiser           # noqa: E402
from fovden.sequence import open_sequence           # noqa: E402

INPUTS = ("color", "albedo", "normal", "depth", "motion")


def layer_ratios(den: FoveatedDenoiser, seq_path: str) -> tuple[list[float], list[float]]:
    """``(mean ratios [noisy, layer 1, .., layer N], layer 1's per-frame ratios)`` of one sequence."""
    seq = open_sequence(seq_path)
    den.reset()
    rows: list[list[float]] = []
    for t in range(len(seq)):
        frame = seq.read_frame(t)
        if frame.reference is None:
            raise FovdenError(f"{seq_path}: frame {t} has no reference; layer_energy needs one")
        res = den({k: frame.layers[k] for k in INPUTS})
        mean_ref = metrics.frame_mean(frame.reference.float())
        rows.append([metrics.frame_mean(frame.color) / mean_ref]
                    + [metrics.frame_mean(res.layers[i].radiance) / mean_ref for i in sorted(res.layers)])
    means = [sum(col) / len(col) for col in zip(*rows)]
    return means, [r[1] for r in rows]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sequences", nargs="+", help="sequence folders with references")
    p.add_argument("--weights", default=None, help="weights file (default: the shipped weights)")
    args = p.parse_args(argv)
    try:
        den = FoveatedDenoiser(args.weights, full=True, sanitize=False)
        for path in args.sequences:
            means, frames = layer_ratios(den, path)
            layers = " / ".join(f"{m:.3f}" for m in means[1:])
            print(f"{path}: noisy {means[0]:.3f}; layers 1..{len(means) - 1}: {layers}")
            print("  layer 1 by frame: " + " ".join(f"{v:.3f}" for v in frames))
    except FovdenError as exc:
        print(f"layer_energy: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
