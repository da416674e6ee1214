"""``fovden export onnx --weights W --out DIR``: the per-scale UNets as ONNX, with a manifest.

The library side is :mod:`fovden.export_onnx`; how another engine rebuilds the per-frame step
from what it writes is ``docs/onnx.md``.
"""

from __future__ import annotations

import argparse

from .common import add_json, write_json

HELP = "export the network for other engines: per-scale UNets as ONNX + manifest.json + test vectors"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="format", metavar="FORMAT")
    sub.required = True
    p = sub.add_parser("onnx", help="per-scale UNets as ONNX (dynamic height and width), manifest.json "
                       "(channels, transforms, combine / compositor / temporal formulas, network config) "
                       "and test vectors; docs/onnx.md",
                       description="Write each scale's UNet as ONNX, a JSON manifest of everything around "
                       "the UNets, and per-UNet test vectors (docs/onnx.md).")
    p.add_argument("--weights", metavar="FILE", help="checkpoint (default: the shipped weights)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.add_argument("--opset", type=int, default=None, metavar="N",
                   help="ONNX opset (default 18, read by ONNX Runtime >= 1.14)")
    p.add_argument("--vector-size", default=None, metavar="WxH",
                   help="frame size of the test vectors (default 44x36)")
    p.add_argument("--no-check", action="store_true",
                   help="do not run the exported graphs in ONNX Runtime on the test vectors")
    add_json(p)


def _size(text: str) -> tuple[int, int]:
    from ..errors import FovdenError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise FovdenError(f"--vector-size {text!r}: expected WxH, e.g. 44x36") from None
    if w < 8 or h < 8:
        raise FovdenError(f"--vector-size {text!r}: at least 8x8, so that every scale has a pixel")
    return w, h


def run(args) -> int:
    from ..export_onnx import DEFAULT_OPSET, VECTOR_SIZE, export_onnx

    size = _size(args.vector_size) if args.vector_size else VECTOR_SIZE
    result = export_onnx(args.out, weights=args.weights, opset=args.opset or DEFAULT_OPSET,
                         vector_size=size, check=not args.no_check)
    m = result.manifest
    summary = {"out": str(result.out_dir), "prediction": m["prediction"], "opset": m["opset"],
               "unets": [s["file"] for s in m["scales"]], "files": len(result.files),
               "onnxruntime_max_abs_diff": {f"scale{i}": d for i, d in result.max_abs_diff.items()}}
    if args.json:
        write_json(args.json, summary)
        if args.json == "-":
            return 0
    print(f"wrote {len(result.files)} files to {result.out_dir} ({m['prediction']} prediction, opset {m['opset']})")
    for s in m["scales"]:
        diff = result.max_abs_diff.get(s["scale"])
        check = f", ONNX Runtime vs PyTorch max |diff| {diff:.2e}" if diff is not None else ""
        print(f"  scale {s['scale']}: {s['file']}  {len(s['input_channels'])} -> {s['output_channel_count']} "
              f"channels, H and W multiples of {s['alignment']}{check}")
    if not result.max_abs_diff and not args.no_check:
        print("  (not checked: onnxruntime is not installed; pip install 'fovden[export]')")
    print("  manifest.json, vectors/ (docs/onnx.md)")
    return 0
