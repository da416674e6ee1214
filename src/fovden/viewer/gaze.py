"""Where the viewer's gaze comes from: the pointer, an external tracker, or a recorded trace.

Convention: gaze points are continuous pixel coordinates of the frame, as ``--gaze`` takes them
(x right, y down, origin at the top-left corner of pixel (0, 0), so pixel (i, j)'s centre is
(i + 0.5, j + 0.5)). External samples may instead be normalised to [0, 1] and may have their
origin at the bottom-left (:func:`parse_gaze_payload` converts them).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

from ..sequence import gaze_for_frames, read_gaze_trace

XY = tuple[float, float]

#: Gaze sources a page can pick. ``auto``: an external sample younger than
#: :data:`EXTERNAL_FRESH_S` wins, else the pointer.
GAZE_SOURCES = ("auto", "pointer", "external", "trace")
#: An external sample this old (seconds) or younger drives ``auto`` sessions.
EXTERNAL_FRESH_S = 1.0
ORIGINS = ("top-left", "bottom-left")


@dataclass(frozen=True)
class GazeSample:
    """One gaze sample as it arrived.

    ``x, y``: frame pixels (module convention). ``client_t``: the sender's own timestamp (the
    page's ``performance.now()`` in ms for the pointer), echoed back with the frame that used
    the sample so the page can measure gaze-to-display latency; ``arrived``: ``time.monotonic()``
    on the server; ``id``: increasing per source, so a frame can say whether its sample is new.
    """

    x: float
    y: float
    client_t: float | None
    arrived: float
    id: int


def _number(payload: dict, key: str) -> float:
    value = payload.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"'{key}' must be a finite number, got {value!r}")
    return float(value)


def parse_gaze_payload(payload: object, width: int, height: int) -> tuple[XY, float | None]:
    """``{"x", "y"[, "normalized"][, "origin"][, "t"]}`` -> (frame pixels, sender timestamp).

    ``normalized`` (default false): x, y are fractions of the frame's width and height.
    ``origin``: ``"top-left"`` (default) or ``"bottom-left"`` (y up, as Pupil Labs exports).
    Raises ValueError with a message for the sender.
    """
    if not isinstance(payload, dict):
        raise ValueError("expected a JSON object like {\"x\": 960, \"y\": 540}")
    x, y = _number(payload, "x"), _number(payload, "y")
    normalized = payload.get("normalized", False)
    if not isinstance(normalized, bool):
        raise ValueError(f"'normalized' must be true or false, got {normalized!r}")
    origin = payload.get("origin", "top-left")
    if origin not in ORIGINS:
        raise ValueError(f"'origin' must be one of {', '.join(ORIGINS)}, got {origin!r}")
    if normalized:
        x, y = x * width, y * height
    if origin == "bottom-left":
        y = height - y
    t = payload.get("t")
    t = float(t) if isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t) else None
    return (x, y), t


class LatestGaze:
    """The latest sample of one source (the server's external gaze, or a page's pointer)."""

    def __init__(self) -> None:
        self.sample: GazeSample | None = None
        self._count = 0

    def put(self, xy: XY, client_t: float | None = None) -> GazeSample:
        self._count += 1
        self.sample = GazeSample(float(xy[0]), float(xy[1]), client_t, time.monotonic(), self._count)
        return self.sample

    def fresh(self, max_age_s: float) -> GazeSample | None:
        """The sample if it arrived within ``max_age_s`` seconds, else None."""
        s = self.sample
        return s if s is not None and time.monotonic() - s.arrived <= max_age_s else None


class GazeTrace:
    """A recorded trace (``frame,x,y`` or ``pass,frame,x,y``) played frame by frame.

    Pass p of the viewer plays the trace's p-th pass (cyclically); within a pass a frame the
    trace does not list keeps the previous frame's gaze (before the first listed one: the frame
    centre), as ``fovden denoise --gaze-file`` reads it (:func:`fovden.sequence.gaze_for_frames`).
    """

    def __init__(self, path: str | Path, frame_count: int, width: int, height: int):
        self.path = Path(path)
        passes = read_gaze_trace(self.path)
        centre = (width / 2.0, height / 2.0)
        self.passes = [gaze_for_frames(passes[p], frame_count, centre) for p in sorted(passes)]
        if not self.passes:
            self.passes = [[centre] * frame_count]

    def at(self, pass_index: int, frame: int) -> XY:
        return self.passes[pass_index % len(self.passes)][frame]


__all__ = ["GAZE_SOURCES", "EXTERNAL_FRESH_S", "GazeSample", "LatestGaze", "GazeTrace", "parse_gaze_payload"]
