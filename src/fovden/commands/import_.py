"""``fovden import cycles EXR_DIR --out DIR``: convert renders made elsewhere into a fovden sequence.

The library side is :mod:`fovden.blender.cycles`; the conventions and the camera JSON are in
``docs/blender.md``.
"""

from __future__ import annotations

import argparse
import sys

from .common import add_json, write_json

HELP = "convert renders made elsewhere (Blender Cycles multilayer EXRs) into a fovden sequence"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="source", metavar="SOURCE")
    sub.required = True
    p = sub.add_parser("cycles", help="Blender Cycles multilayer EXRs (one per frame) -> a fovden sequence",
                       description="Convert Cycles multilayer EXRs (passes Combined or Noisy Image, Denoising "
                       "Albedo, Denoising Normal, Z, Vector; consecutive frames) into a fovden sequence "
                       "(docs/blender.md).")
    p.add_argument("exr_dir", metavar="EXR_DIR", help="folder of the EXRs, one per frame, ordered by the frame "
                   "number in their names")
    p.add_argument("--out", required=True, metavar="DIR", help="the sequence directory to write")
    p.add_argument("--camera", metavar="FILE", default=None,
                   help="camera JSON: per-frame camera-to-world and field of view (docs/blender.md; "
                        "fovden render --blend --keep-exr writes one)")
    p.add_argument("--gbuffer-dir", metavar="DIR", default=None,
                   help="take albedo, normal, depth and motion from these EXRs (a separate pixel-centre "
                        "G-buffer render) instead of EXR_DIR's")
    p.add_argument("--reference-dir", metavar="DIR", default=None,
                   help="high-sample EXRs of the same frames: their colour becomes the reference layer")
    p.add_argument("--view-layer", default=None, help="view layer to read when the files have several")
    p.add_argument("--fps", type=float, default=None, help="frame rate (default: the camera JSON's, else 30)")
    add_json(p)


def run(args: argparse.Namespace) -> int:
    from ..blender.cycles import import_cycles

    result = import_cycles(args.exr_dir, args.out, camera=args.camera, gbuffer_dir=args.gbuffer_dir,
                           reference_dir=args.reference_dir, view_layer=args.view_layer, fps=args.fps)
    for note in result.notes:
        print(f"fovden import: note: {note}", file=sys.stderr)
    print(f"{args.out}: {result.frames} frames from Blender frames {result.blender_frames[0]}-"
          f"{result.blender_frames[-1]} ({result.color_pass}, {result.spp} spp)", file=sys.stderr)
    write_json(args.json, result.to_json())
    return 0
