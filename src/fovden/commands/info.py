"""``fovden info SEQ_DIR``: validate a sequence and summarise it."""

from __future__ import annotations

import argparse
import sys

from .common import add_json, write_json

HELP = "validate a frame sequence (every frame) and print its size, frames, channels and sanitised pixels"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("seq_dir", metavar="SEQ_DIR", help="sequence directory (holds sequence.json)")
    add_json(parser)


def _payload(seq, report) -> dict:
    info = seq.info
    return {
        "path": str(info.path),
        "width": info.width,
        "height": info.height,
        "frame_count": info.frame_count,
        "fps": info.fps,
        "spp": info.spp,
        "reference_spp": info.reference_spp,
        "fov_x_deg": info.fov_x_deg,
        "scene": info.scene,
        "layers": report.layers,
        "channels": report.channels,
        "has_reference": seq.has_reference,
        "has_camera": info.camera_to_world is not None,
        "gaze_csv": report.has_gaze,
        "gaze_frames": len(seq.gaze) if seq.gaze is not None else 0,
        "sanitized_pixels": report.sanitized_pixels,
        "sanitized_total": report.sanitized_total,
        "sanitized_frames": {str(i): counts for i, counts in report.sanitized.items()},
    }


def _text(p: dict) -> str:
    opt = lambda v: "-" if v is None else f"{v:g}" if isinstance(v, float) else str(v)  # noqa: E731
    lines = [
        f"sequence   {p['path']}" + (f"  (scene {p['scene']})" if p["scene"] else ""),
        f"size       {p['width']}x{p['height']}",
        f"frames     {p['frame_count']} at {opt(p['fps'])} fps",
        f"spp        {opt(p['spp'])} (reference {opt(p['reference_spp'])})",
        f"layers     {', '.join(p['layers'])}",
        f"channels   {', '.join(p['channels'])}",
        f"camera     {'yes' if p['has_camera'] else 'no'}",
        f"gaze.csv   {'yes (%d frames listed)' % p['gaze_frames'] if p['gaze_csv'] else 'no'}",
    ]
    per_layer = ", ".join(f"{k} {v}" for k, v in p["sanitized_total"].items())
    lines.append(f"sanitised  {p['sanitized_pixels']} pixels (values that cannot be valid replaced, "
                 f"fovden.sequence.sanitize_layer; per layer: {per_layer})")
    for i, counts in p["sanitized_frames"].items():
        lines.append(f"  frame {i}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from ..sequence import open_sequence

    seq = open_sequence(args.seq_dir)
    report = seq.validate(progress=sys.stderr.isatty())
    payload = _payload(seq, report)
    if args.json == "-":
        write_json("-", payload)
    else:
        print(_text(payload))
        write_json(args.json, payload)
    return 0
