"""Eye-tracker recordings to per-frame gaze (``gaze.csv``): the library behind ``fovden gaze import``.

Formats (``docs/viewer.md``, "Gaze from eye trackers", says how to export them):

* ``pupil``: Pupil Player exports, told apart by their columns. The Surface Tracker's
  ``gaze_positions_on_surface_<name>.csv`` (``gaze_timestamp``, ``x_norm``, ``y_norm``,
  ``on_surf``, ``confidence``; normalised to the surface, here the display) and, for a
  head-mounted recording whose world view is the rendered image, ``gaze_positions.csv``
  (``gaze_timestamp``, ``norm_pos_x``, ``norm_pos_y``, ``confidence``). Both are normalised with
  the origin at the **bottom-left** (y up), so ``x_px = x_norm * W`` and ``y_px = (1 - y_norm) * H``.
  A sample below the confidence threshold, or off the surface, is invalid.
* ``xy``: any CSV (or tab- / semicolon-separated) file with a header and a time column and x, y
  columns (names given by ``columns``); time in seconds, ms, us or ns; x, y in frame pixels or
  normalised to [0, 1]; origin top-left (y down) or bottom-left (y up). An empty or non-numeric
  x or y cell (a blink, lost tracking) is an invalid sample.

Resampling: frame k's time is ``t0 + start + k / fps``, with ``t0`` the trace's first timestamp.
Its gaze is the sample nearest in time if that sample is valid and at most one frame period
(``1 / fps``) away; otherwise (blinks, low confidence, off the surface, a hole in the trace, the
frames before it starts or after it ends) the nearest *valid* sample, and the frame counts as
filled (of two samples as near, the earlier). Output coordinates are continuous frame pixels (x right, y down, origin at the top-left
corner of pixel (0, 0)), the convention of ``--gaze`` and ``gaze.csv``.
"""

from __future__ import annotations

import bisect
import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

from .errors import FovdenError

XY = tuple[float, float]

FORMATS = ("pupil", "xy")
ORIGINS = ("top-left", "bottom-left")
#: Seconds per unit of the ``xy`` format's time column.
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
#: Pupil Labs exports: layout -> (time, x, y) columns; ``surface`` also has ``on_surf``.
PUPIL_LAYOUTS = {
    "surface": ("gaze_timestamp", "x_norm", "y_norm"),
    "world": ("gaze_timestamp", "norm_pos_x", "norm_pos_y"),
}
DEFAULT_MIN_CONFIDENCE = 0.6


@dataclass
class Sample:
    """One sample of a trace: time (s), position in frame pixels (module convention), validity."""

    t: float
    x: float
    y: float
    valid: bool


@dataclass
class Trace:
    """A parsed recording: its samples in time order and why samples were invalid."""

    samples: list[Sample]
    layout: str
    invalid: dict[str, int] = field(default_factory=dict)


@dataclass
class ImportResult:
    """Per-frame gaze and what it took: ``gaze`` frame -> ``(x, y)`` frame pixels."""

    gaze: dict[int, XY]
    filled: int
    trace: Trace
    fps: float
    start: float

    @property
    def frames(self) -> int:
        return len(self.gaze)

    def summary(self, path: str | Path) -> str:
        s = self.trace.samples
        dropped = ", ".join(f"{n} {why}" for why, n in self.trace.invalid.items() if n)
        return (f"{self.frames} frames at {self.fps:g} fps from {len(s)} samples "
                f"({s[-1].t - s[0].t:.3f} s) of {path} ({self.trace.layout}); {self.filled} frame"
                f"{'s' if self.filled != 1 else ''} filled from the nearest valid sample"
                + (f" (invalid samples: {dropped})" if dropped else ""))


# ------------------------------------------------------------------------------------ reading

def _read_table(path: Path) -> tuple[list[str], list[list[str]]]:
    """Header and rows of a delimited text file (``,``, tab or ``;``, whichever the header uses most)."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise FovdenError(f"{path}: file does not exist") from None
    except UnicodeDecodeError:
        raise FovdenError(f"{path}: not UTF-8 text") from None
    lines = text.splitlines()
    first = next((ln for ln in lines if ln.strip()), "")
    if not first:
        raise FovdenError(f"{path}: empty file (expected a header line and one sample per row)")
    delimiter = max(",\t;", key=first.count)
    rows = [r for r in csv.reader(io.StringIO(text), delimiter=delimiter) if any(c.strip() for c in r)]
    return [c.strip() for c in rows[0]], rows[1:]


def _column(header: list[str], name: str, path: Path) -> int:
    if name in header:
        return header.index(name)
    folded = [h.lower() for h in header]
    if name.strip().lower() in folded:
        return folded.index(name.strip().lower())
    raise FovdenError(f"{path}: no column {name!r}; the header has {', '.join(repr(h) for h in header)}")


def _float(cell: str) -> float | None:
    try:
        v = float(cell)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def _cell(row: list[str], i: int) -> str:
    return row[i].strip() if i < len(row) else ""


def _time(row: list[str], i: int, scale: float, path: Path, line: int) -> float:
    t = _float(_cell(row, i))
    if t is None:
        raise FovdenError(f"{path}: data row {line}: the time {_cell(row, i)!r} is not a number")
    return t * scale


def read_pupil(path: str | Path, width: int, height: int, min_confidence: float = DEFAULT_MIN_CONFIDENCE) -> Trace:
    """A Pupil Player export (surface or world gaze, told apart by the columns) as frame pixels."""
    path = Path(path)
    header, rows = _read_table(path)
    lower = [h.lower() for h in header]
    layout = next((k for k, cols in PUPIL_LAYOUTS.items() if all(c in lower for c in cols)), None)
    if layout is None:
        raise FovdenError(f"{path}: not a Pupil Labs gaze export: expected the columns of "
                          "gaze_positions_on_surface_<name>.csv (gaze_timestamp, x_norm, y_norm, on_surf, confidence) "
                          f"or gaze_positions.csv (gaze_timestamp, norm_pos_x, norm_pos_y, confidence); got {', '.join(header)}")
    it, ix, iy = (_column(header, c, path) for c in PUPIL_LAYOUTS[layout])
    ic = _column(header, "confidence", path)
    ion = _column(header, "on_surf", path) if layout == "surface" else None
    invalid = {f"below confidence {min_confidence:g}": 0, "off the surface": 0, "missing x or y": 0}
    samples = []
    for line, row in enumerate(rows, start=1):
        t = _time(row, it, 1.0, path, line)
        x, y, conf = _float(_cell(row, ix)), _float(_cell(row, iy)), _float(_cell(row, ic))
        reason = None
        if x is None or y is None:
            reason = "missing x or y"
        elif conf is None or conf < min_confidence:
            reason = f"below confidence {min_confidence:g}"
        elif ion is not None and _cell(row, ion).lower() not in ("true", "1"):
            reason = "off the surface"
        if reason:
            invalid[reason] += 1
        samples.append(Sample(t, (x or 0.0) * width, (1.0 - (y or 0.0)) * height, reason is None))
    return _finish(Trace(samples, f"Pupil Labs {layout} export", invalid), path)


def read_xy(path: str | Path, width: int, height: int, columns: tuple[str, str, str] = ("t", "x", "y"),
            normalized: bool = False, origin: str = "top-left", time_unit: str = "s") -> Trace:
    """A generic timestamped x, y trace (module docstring) as frame pixels."""
    path = Path(path)
    if origin not in ORIGINS:
        raise FovdenError(f"--origin {origin}: choose {' or '.join(ORIGINS)}")
    if time_unit not in TIME_UNITS:
        raise FovdenError(f"--time-unit {time_unit}: choose one of {', '.join(TIME_UNITS)}")
    header, rows = _read_table(path)
    it, ix, iy = (_column(header, c, path) for c in columns)
    scale = TIME_UNITS[time_unit]
    invalid = {"missing x or y": 0}
    samples = []
    for line, row in enumerate(rows, start=1):
        t = _time(row, it, scale, path, line)
        x, y = _float(_cell(row, ix)), _float(_cell(row, iy))
        if x is None or y is None:
            invalid["missing x or y"] += 1
            samples.append(Sample(t, 0.0, 0.0, False))
            continue
        if normalized:
            x, y = x * width, y * height
        if origin == "bottom-left":
            y = height - y
        samples.append(Sample(t, x, y, True))
    units = "normalised" if normalized else "pixels"
    return _finish(Trace(samples, f"xy: {units}, origin {origin}, time in {time_unit}", invalid), path)


def _finish(trace: Trace, path: Path) -> Trace:
    if not trace.samples:
        raise FovdenError(f"{path}: no samples (only a header)")
    trace.samples.sort(key=lambda s: s.t)   # stable: equal times keep the file's order
    if not any(s.valid for s in trace.samples):
        dropped = ", ".join(f"{n} {why}" for why, n in trace.invalid.items() if n)
        raise FovdenError(f"{path}: no valid sample among {len(trace.samples)} ({dropped})")
    return trace


# ---------------------------------------------------------------------------------- resampling

def _nearest(times: list[float], t: float) -> int:
    """Index of the time nearest ``t`` in sorted ``times``; a tie (to 1 ns, so that rounding in the
    timestamps cannot decide it) goes to the earlier one."""
    i = bisect.bisect_left(times, t)
    if i == 0:
        return 0
    if i == len(times):
        return len(times) - 1
    return i - 1 if t - times[i - 1] <= times[i] - t + 1e-9 else i


def resample(trace: Trace, fps: float, start: float = 0.0, frames: int | None = None) -> ImportResult:
    """One gaze per frame (module docstring). ``frames`` defaults to every frame whose time lies
    within the trace: ``floor((t_last - t0 - start) * fps) + 1`` (at least 1)."""
    if not (fps > 0 and math.isfinite(fps)):
        raise FovdenError(f"--fps {fps}: must be a positive number")
    if not math.isfinite(start):
        raise FovdenError(f"--start {start}: must be a finite number of seconds")
    s = trace.samples
    t0 = s[0].t + start
    if frames is None:
        frames = max(1, math.floor((s[-1].t - t0) * fps + 1e-6) + 1)   # 1e-6: a timestamp a rounding error early
    if frames < 1:
        raise FovdenError(f"--frames {frames}: must be >= 1")
    times = [x.t for x in s]
    valid = [x for x in s if x.valid]
    valid_times = [x.t for x in valid]
    period = 1.0 / fps
    gaze, filled = {}, 0
    for k in range(frames):
        t = t0 + k / fps
        near = s[_nearest(times, t)]
        if not (near.valid and abs(near.t - t) <= period):
            near = valid[_nearest(valid_times, t)]
            filled += 1
        gaze[k] = (near.x, near.y)
    return ImportResult(gaze, filled, trace, fps, start)


def import_gaze(path: str | Path, fmt: str, width: int, height: int, fps: float, *, start: float = 0.0,
                frames: int | None = None, min_confidence: float = DEFAULT_MIN_CONFIDENCE,
                columns: tuple[str, str, str] = ("t", "x", "y"), normalized: bool = False,
                origin: str = "top-left", time_unit: str = "s") -> ImportResult:
    """Read a recording in format ``fmt`` and resample it to one gaze per frame."""
    if fmt not in FORMATS:
        raise FovdenError(f"--format {fmt}: choose one of {', '.join(FORMATS)}")
    if width < 1 or height < 1:
        raise FovdenError(f"--width/--height {width}x{height}: the frame size must be positive")
    if fmt == "pupil":
        if not 0.0 <= min_confidence <= 1.0:
            raise FovdenError(f"--min-confidence {min_confidence}: must lie in [0, 1]")
        trace = read_pupil(path, width, height, min_confidence)
    else:
        trace = read_xy(path, width, height, columns, normalized, origin, time_unit)
    return resample(trace, fps, start, frames)


__all__ = ["FORMATS", "ORIGINS", "TIME_UNITS", "PUPIL_LAYOUTS", "DEFAULT_MIN_CONFIDENCE", "Sample", "Trace",
           "ImportResult", "read_pupil", "read_xy", "resample", "import_gaze"]
