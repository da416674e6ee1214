#!/usr/bin/env python
"""What float16 UNets cost in quality, emulated on the CPU (no GPU was lent to measure ``--half``).

``FoveatedDenoiser(half=True)`` runs every scale's UNet under ``torch.autocast("cuda",
float16)``. This script runs the same network with the UNets under ``torch.autocast("cpu",
float16)`` - float16 convolution inputs, weights and outputs, like the CUDA path; the
compositor, temporal blend and everything outside the UNets stay float32 in both - and compares
it with float32 on sequences with a reference: relMSE and tone-mapped PSNR of both against the
reference, and the relative difference between the two outputs. It measures the rounding, not
the speed, and CPU and cuDNN kernels may accumulate differently, so it is an estimate of the
CUDA path's quality loss, not a measurement of it.

Usage::

    .venv/bin/python scripts/half_precision_cpu.py /work/data/val/seq_000{1,2,3,4} [--gaze X Y]
"""

from __future__ import annotations

import argparse
import statistics

import torch

from fovden import metrics
from fovden.infer import FoveatedDenoiser
from fovden.sequence import REQUIRED_LAYERS, open_sequence
from fovden.tonemap import tonemap


class _CpuHalfDenoiser(FoveatedDenoiser):
    """The UNets under CPU float16 autocast (the CUDA path's ``half=True``, emulated)."""

    def _backend(self, f):
        backend = super()._backend(f)     # features and finish as usual (fused kernels on CPU)
        backend.autocast = "cpu"           # Backend.run_scale: UNets under float16 autocast
        return backend


def compare(seq_dir: str, full: bool, gaze) -> dict[str, float]:
    """Mean over frames of relMSE / PSNR of float32 and float16 outputs, and their difference."""
    seq = open_sequence(seq_dir)
    a, b = FoveatedDenoiser(full=full), _CpuHalfDenoiser(full=full)
    rows = []
    with torch.no_grad():
        for t in range(len(seq)):
            frame = seq.read_frame(t)
            inputs = {k: frame.layers[k] for k in REQUIRED_LAYERS}
            ref = frame.reference.float()
            g = gaze or (seq.width / 2.0, seq.height / 2.0)
            x32, x16 = a(inputs, gaze=g).radiance, b(inputs, gaze=g).radiance
            rows.append({
                "relmse32": metrics.relmse(x32, ref), "relmse16": metrics.relmse(x16, ref),
                "psnr32": metrics.psnr(tonemap(x32), tonemap(ref)), "psnr16": metrics.psnr(tonemap(x16), tonemap(ref)),
                "diff": metrics.relmse(x16, x32),
            })
    return {k: statistics.fmean(r[k] for r in rows) for k in rows[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sequences", nargs="+", metavar="SEQ_DIR")
    ap.add_argument("--gaze", type=float, nargs=2, default=None, metavar=("X", "Y"),
                    help="foveated runs' gaze in pixels (default: the frame centre)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print("| sequence | mode | relMSE float32 | relMSE float16 (CPU autocast) | PSNR float32 | PSNR float16 | relMSE(float16 vs float32) |")
    print("|---|---|---|---|---|---|---|")
    for seq in args.sequences:
        for full in (True, False):
            r = compare(seq, full, args.gaze)
            print(f"| {seq} | {'full' if full else 'foveated'} | {r['relmse32']:.6f} | {r['relmse16']:.6f} | "
                  f"{r['psnr32']:.3f} | {r['psnr16']:.3f} | {r['diff']:.2e} |")


if __name__ == "__main__":
    main()
