"""``fovden gaze import FILE``: an eye tracker's recording as a sequence's per-frame gaze (``gaze.csv``)."""

from __future__ import annotations

import argparse

from ..errors import FovdenError

HELP = "gaze traces: import an eye tracker's recording (Pupil Labs, or any timestamped x,y CSV) as gaze.csv"


def _columns(text: str) -> tuple[str, str, str]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3 or not all(parts):
        raise argparse.ArgumentTypeError(f"invalid --columns {text!r}: expected three names TIME,X,Y")
    return parts[0], parts[1], parts[2]


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="gaze_command", metavar="ACTION")
    sub.required = True
    imp = sub.add_parser("import", help="resample a recording to one gaze per frame (frame,x,y; pixels)",
                         description="Frame k's gaze is the trace at its first timestamp + START + k / FPS; gaps "
                         "(blinks, low confidence, off the surface, before / after the trace) take the nearest valid "
                         "sample, and the number of frames filled is reported.")
    imp.add_argument("file", metavar="FILE", help="the recording (CSV; tab- or semicolon-separated also read)")
    imp.add_argument("--format", required=True, choices=("pupil", "xy"),
                     help="pupil: a Pupil Player export (gaze_positions_on_surface_<name>.csv or gaze_positions.csv, "
                     "normalised, origin bottom-left); xy: a time column and x, y (see --columns)")
    imp.add_argument("--width", type=int, required=True, metavar="W", help="frame width in pixels")
    imp.add_argument("--height", type=int, required=True, metavar="H", help="frame height in pixels")
    imp.add_argument("--fps", type=float, required=True, metavar="F", help="the sequence's frame rate")
    imp.add_argument("--out", default="gaze.csv", metavar="FILE", help="output gaze file (default gaze.csv)")
    imp.add_argument("--start", type=float, default=0.0, metavar="S",
                     help="seconds after the trace's first timestamp at which frame 0 is shown (default 0; may be negative)")
    imp.add_argument("--frames", type=int, default=None, metavar="N",
                     help="number of frames to write (default: every frame within the trace)")
    imp.add_argument("--min-confidence", type=float, default=0.6, metavar="C",
                     help="pupil: samples below this confidence are gaps (default 0.6)")
    imp.add_argument("--columns", type=_columns, default=("t", "x", "y"), metavar="T,X,Y",
                     help="xy: names of the time, x and y columns (default t,x,y)")
    imp.add_argument("--time-unit", choices=("s", "ms", "us", "ns"), default="s",
                     help="xy: unit of the time column (default s)")
    imp.add_argument("--normalized", action="store_true", help="xy: x, y are fractions of the width / height")
    imp.add_argument("--origin", choices=("top-left", "bottom-left"), default="top-left",
                     help="xy: where (0, 0) is; bottom-left means y grows upwards (default top-left)")


def run(args) -> int:
    from pathlib import Path

    from ..gaze_import import import_gaze
    from ..sequence import write_gaze_csv

    if args.gaze_command != "import":   # pragma: no cover - argparse allows only the listed actions
        raise FovdenError(f"unknown action {args.gaze_command!r}")
    out = Path(args.out)
    if out.is_dir():
        raise FovdenError(f"--out {out} is a folder; give a file name, e.g. {out / 'gaze.csv'}")
    if out.resolve() == Path(args.file).resolve():
        raise FovdenError(f"--out {out} is the input recording; choose another file")
    result = import_gaze(args.file, args.format, args.width, args.height, args.fps, start=args.start,
                         frames=args.frames, min_confidence=args.min_confidence, columns=args.columns,
                         normalized=args.normalized, origin=args.origin, time_unit=args.time_unit)
    write_gaze_csv(out, result.gaze)
    print(f"fovden gaze import: {result.summary(args.file)}; wrote {out}")
    return 0
