"""One page's viewer state: its denoisers, its place in the loop, its gaze and its recording.

A :class:`ViewerSession` denoises the sequence in order, frame 0, 1, ..., N-1, then again from 0
(``pass`` + 1; the wrap is a camera cut, so both denoisers are ``reset()``). Every frame goes
through the foveated *and* the full denoiser whatever the page shows, so switching views never
changes what either computes (``fovden view --no-full`` drops the full one). The full network
runs first; the gaze of a frame is taken after it, just before the foveated denoiser runs
(:meth:`ViewerSession.choose_gaze`), so the full network's time is not part of the
gaze-to-display latency; it is recorded as one ``pass,frame,x,y`` row.

Frames travel to the page as one binary WebSocket message (:func:`pack_frame`)::

    uint32 little-endian n | n bytes of UTF-8 JSON (the header) | image 0 | image 1 ...

the header's ``sizes`` giving each image's length (JPEG, sRGB, tone-mapped by
:mod:`fovden.tonemap`) in the order of its ``views``.
"""

from __future__ import annotations

import asyncio
import io
import json
import secrets
import struct
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..errors import FovdenError
from ..foveation import Display, FoveationLayout
from ..foveation_plot import LAYER_COLOURS
from ..sequence import REQUIRED_LAYERS, Frame, Sequence, default_frame_name, write_rgb_exr
from ..tonemap import to_srgb8
from .frames import FrameStore, OIDNCache
from .gaze import EXTERNAL_FRESH_S, GAZE_SOURCES, GazeSample, GazeTrace, LatestGaze, XY, parse_gaze_payload

#: Views a page can ask for (``reference`` only when the sequence has one, ``oidn`` when pyoidn
#: is installed).
METHODS = ("noisy", "foveated", "full", "reference", "oidn")
#: A session whose page went away is kept this long (seconds) for the page to reconnect to it.
RESUME_S = 120.0
#: Playback speeds a page can pick, x the sequence's fps; 0 = as fast as the denoiser runs.
SPEEDS = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0)


@dataclass
class ViewerOptions:
    """Server-wide settings (``fovden view``'s options)."""

    jpeg_quality: int = 85
    record: Path | None = None        # session 1 writes this file, session n its stem + "-n"
    dump_frames: Path | None = None   # float EXRs of every denoised frame, for tests / offline checks
    default_source: str = "auto"
    full: bool = True                 # run the full (non-foveated) denoiser too, every frame
    display: Display = field(default_factory=Display)   # sets the foveated denoiser's layer radii


class Shared:
    """What all sessions of one server share: the sequence, the network, the frame store, the OIDN
    cache, the external gaze and one compute thread (frames of all sessions are denoised one at
    a time: on a CPU, two at once only halve each other's speed)."""

    def __init__(self, seq: Sequence, model, device: torch.device, oidn: OIDNCache,
                 options: ViewerOptions, trace: GazeTrace | None = None):
        self.seq, self.model, self.device, self.oidn, self.options, self.trace = seq, model, device, oidn, options, trace
        self.store = FrameStore(seq)
        self.external = LatestGaze()
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fovden-view")

    @property
    def methods(self) -> list[str]:
        return [m for m in METHODS if (m != "reference" or self.seq.has_reference)
                and (m != "oidn" or not self.oidn.unavailable) and (m != "full" or self.options.full)]

    def close(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)
        self.oidn.close()


@dataclass
class FrameOutputs:
    """One denoised frame: every view's linear HDR radiance (1, 3, H, W) (``oidn`` added on first
    use), the foveated layout, the gaze used and the timings (ms)."""

    pass_index: int
    frame: int
    gaze: XY
    source: str
    sample: GazeSample | None
    sample_new: bool
    images: dict[str, torch.Tensor]
    inputs: Frame
    layout: FoveationLayout
    ms: dict[str, float] = field(default_factory=dict)


def layout_json(layout: FoveationLayout) -> dict:
    """The layer map as the page draws it: rings (radius, fade band) and core boxes, frame pixels."""
    boxes = [layout.core_box_frame(i, 1) for i in range(1, layout.n_layers)]
    return {"gaze": list(layout.gaze), "radii": list(layout.radii), "bands": list(layout.bands),
            "boxes": [list(b) if b is not None else None for b in boxes]}


def pack_frame(header: dict, images: list[bytes]) -> bytes:
    """One binary frame message (module docstring)."""
    header = dict(header, sizes=[len(b) for b in images])
    head = json.dumps(header, separators=(",", ":")).encode()
    return b"".join([struct.pack("<I", len(head)), head, *images])


def unpack_frame(message: bytes) -> tuple[dict, list[bytes]]:
    """Inverse of :func:`pack_frame` (for clients written in Python, and the tests)."""
    (n,) = struct.unpack_from("<I", message)
    header = json.loads(message[4:4 + n])
    images, at = [], 4 + n
    for size in header["sizes"]:
        images.append(message[at:at + size])
        at += size
    return header, images


def encode_jpeg(radiance: torch.Tensor, quality: int) -> bytes:
    """(1, 3, H, W) linear HDR -> JPEG bytes of the tone-mapped sRGB image."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(to_srgb8(radiance)).save(buf, format="JPEG", quality=int(quality))
    return buf.getvalue()


def record_path(base: Path, number: int) -> Path:
    """Session 1 records to ``base``; session n > 1 to ``base``'s stem + ``-n`` + suffix."""
    return base if number == 1 else base.with_name(f"{base.stem}-{number}{base.suffix}")


class ViewerSession:
    """One page's state (kept across a reconnect). See the module docstring.

    Control messages (:meth:`handle`, JSON objects from the page): ``gaze`` {x, y, t} (frame
    pixels, the page's timestamp), ``view`` {a, b} (b null: no split), ``play``, ``pause``,
    ``step``, ``speed`` {value}, ``source`` {value}, ``ack`` {seq}.
    """

    def __init__(self, shared: Shared, number: int, paused: bool = False):
        from ..infer import FoveatedDenoiser

        self.shared, self.number = shared, number
        self.id = secrets.token_hex(8)
        dev = shared.device
        display = shared.options.display
        self.foveated = FoveatedDenoiser(model=shared.model, display=display, device=dev, sanitize=False)
        self.full = FoveatedDenoiser(model=shared.model, display=display, device=dev, full=True, sanitize=False) \
            if shared.options.full else None
        seq = shared.seq
        self.centre = (seq.width / 2.0, seq.height / 2.0)
        self.pass_index, self.next_frame, self.frames_denoised = 0, 0, 0
        self.playing, self.speed, self.steps, self.rerender = not paused, 1.0, 0, False
        self.views: tuple[str, str | None] = ("foveated", None)
        self.source = "trace" if shared.trace is not None else shared.options.default_source
        self.pointer = LatestGaze()
        self.rows: list[tuple[int, int, float, float]] = []
        self.last: FrameOutputs | None = None
        self._last_sample: tuple[str, int] | None = None
        self._wake: asyncio.Event | None = None
        self._lock = threading.Lock()
        self.detached_at: float | None = None
        self.stream = None   # the connection showing this session (fovden.viewer.server.Stream), if any
        self._record = None
        if shared.options.record is not None:
            path = record_path(shared.options.record, number)
            self._record = open(path, "w", buffering=1, encoding="utf-8")
            self._record.write("pass,frame,x,y\n")
            self.record_file: Path | None = path
        else:
            self.record_file = None

    # ------------------------------------------------------------------------------ control
    @property
    def wake(self) -> asyncio.Event:
        if self._wake is None:
            self._wake = asyncio.Event()
        return self._wake

    @property
    def attached(self) -> bool:
        return self.stream is not None

    def describe(self) -> dict:
        seq = self.shared.seq
        return {"type": "hello", "session": self.id, "number": self.number, "width": seq.width,
                "height": seq.height, "frames": len(seq), "fps": seq.info.fps, "methods": self.shared.methods,
                "oidn_unavailable": self.shared.oidn.unavailable, "has_reference": seq.has_reference,
                "sources": [s for s in GAZE_SOURCES if s != "trace" or self.shared.trace is not None],
                "source": self.source, "views": list(self.views), "playing": self.playing, "speed": self.speed,
                "speeds": list(SPEEDS), "pass": self.pass_index, "next_frame": self.next_frame,
                "colours": LAYER_COLOURS.tolist(), "record_url": f"/api/sessions/{self.id}/gaze.csv",
                "record_file": str(self.record_file) if self.record_file else None}

    def handle(self, msg: object) -> str | None:
        """Apply one control message; returns an error text for the page, or None."""
        if not isinstance(msg, dict):
            return "expected a JSON object"
        kind = msg.get("type")
        if kind == "gaze":
            try:
                xy, t = parse_gaze_payload(msg, self.shared.seq.width, self.shared.seq.height)
            except ValueError as exc:
                return f"gaze: {exc}"
            self.pointer.put(xy, t)
            return None
        if kind == "view":
            a, b = msg.get("a"), msg.get("b")
            methods = self.shared.methods
            if a not in methods or (b is not None and b not in methods):
                return f"view: choose from {', '.join(methods)} (got {a!r}, {b!r})"
            self.views = (a, b)
            self.rerender = True
        elif kind == "play":
            self.playing = True
        elif kind == "pause":
            self.playing = False
        elif kind == "step":
            self.playing = False
            self.steps += 1
        elif kind == "speed":
            value = msg.get("value")
            if value not in SPEEDS:
                return f"speed: choose from {', '.join(str(s) for s in SPEEDS)} (0 = as fast as possible)"
            self.speed = float(value)
        elif kind == "source":
            value = msg.get("value")
            if value not in GAZE_SOURCES or (value == "trace" and self.shared.trace is None):
                return f"source: choose from {', '.join(self.describe()['sources'])}"
            self.source = value
        else:
            return f"unknown message type {kind!r}"
        self.wake.set()
        return None

    @property
    def period_s(self) -> float:
        """Seconds between frames at the current speed (0: no pacing)."""
        return 0.0 if self.speed == 0 else 1.0 / (self.shared.seq.info.fps * self.speed)

    def choose_gaze(self) -> tuple[XY, str, GazeSample | None]:
        """The gaze of the next frame, and where it came from."""
        if self.source == "trace" and self.shared.trace is not None:
            return self.shared.trace.at(self.pass_index, self.next_frame), "trace", None
        ext = self.shared.external.fresh(EXTERNAL_FRESH_S) if self.source == "auto" else self.shared.external.sample
        if self.source in ("auto", "external") and ext is not None:
            return (ext.x, ext.y), "external", ext
        if self.source in ("auto", "pointer") and self.pointer.sample is not None:
            s = self.pointer.sample
            return (s.x, s.y), "pointer", s
        return (self.last.gaze if self.last is not None else self.centre), "none", None

    # ------------------------------------------------------------------- compute (worker thread)
    def advance(self) -> FrameOutputs:
        """Denoise the next frame, full then foveated (with the gaze of that moment); record it."""
        with self._lock:
            p, k = self.pass_index, self.next_frame
            t0 = time.perf_counter()
            frame = self.shared.store.read(k)
            t1 = time.perf_counter()
            if k == 0:   # the start of a pass: a camera cut for both denoisers
                self.foveated.reset()
                if self.full is not None:
                    self.full.reset()
            inputs = {name: frame.layers[name] for name in REQUIRED_LAYERS}
            images = {"noisy": frame.color}
            ms = {"read": (t1 - t0) * 1e3}
            if self.full is not None:
                full = self.full(inputs)
                images["full"] = full.radiance.cpu()
                ms["full"] = full.timings_ms.get("total", 0.0)
            gaze, source, sample = self.choose_gaze()   # as late as possible: the freshest gaze
            fov = self.foveated(inputs, gaze=gaze)
            images["foveated"] = fov.radiance.cpu()
            ms["foveated"] = fov.timings_ms.get("total", 0.0)
            if frame.reference is not None:
                images["reference"] = frame.reference
            key = (source, sample.id) if sample is not None else None
            new = key is not None and key != self._last_sample
            self._last_sample = key
            out = FrameOutputs(p, k, (float(gaze[0]), float(gaze[1])), source, sample, new, images, frame, fov.layout, ms)
            self._record_row(out)
            self.next_frame = k + 1
            if self.next_frame == len(self.shared.seq):
                self.next_frame, self.pass_index = 0, p + 1
            self.frames_denoised += 1
            self.last = out
            return out

    def _record_row(self, out: FrameOutputs) -> None:
        row = (out.pass_index, out.frame, out.gaze[0], out.gaze[1])
        self.rows.append(row)
        if self._record is not None:
            self._record.write(f"{row[0]},{row[1]},{row[2]!r},{row[3]!r}\n")
        dump = self.shared.options.dump_frames
        if dump is not None:
            base = dump / f"s{self.number}" / f"pass{out.pass_index}"
            for method in [m for m in ("foveated", "full") if m in out.images]:
                write_rgb_exr(base / method / default_frame_name(out.frame), out.images[method])

    def encode(self, out: FrameOutputs, views: tuple[str, str | None], seq_no: int, rerender: bool) -> bytes:
        """The binary frame message of ``out`` showing ``views`` (OIDN computed on first use)."""
        t0 = time.perf_counter()
        names = [v for v in views if v is not None]
        blobs, errors = [], []
        for name in names:
            if name == "oidn" and "oidn" not in out.images:
                t = time.perf_counter()
                try:
                    out.images["oidn"] = self.shared.oidn.get(out.frame, out.inputs)
                except FovdenError as exc:
                    errors.append(str(exc))
                    out.images["oidn"] = out.images["noisy"]
                out.ms["oidn"] = (time.perf_counter() - t) * 1e3
            blobs.append(encode_jpeg(out.images[name], self.shared.options.jpeg_quality))
        ms = dict(out.ms, encode=(time.perf_counter() - t0) * 1e3)
        s = out.sample
        header = {"type": "frame", "seq": seq_no, "pass": out.pass_index, "frame": out.frame, "views": names,
                  "gaze": list(out.gaze), "source": out.source, "gaze_id": s.id if s else None,
                  "gaze_t": s.client_t if s else None, "gaze_new": bool(out.sample_new and not rerender),
                  "gaze_age_ms": (time.monotonic() - s.arrived) * 1e3 if s else None,
                  "rerender": rerender, "ms": {k: round(v, 2) for k, v in ms.items()},
                  "layout": layout_json(out.layout), "errors": errors}
        return pack_frame(header, blobs)

    def csv_text(self) -> str:
        """The recording so far, ``pass,frame,x,y`` (x, y written with ``repr``: exact floats)."""
        return "pass,frame,x,y\n" + "".join(f"{p},{k},{x!r},{y!r}\n" for p, k, x, y in self.rows)

    def close(self) -> None:
        if self._record is not None:
            self._record.close()
            self._record = None


class Sessions:
    """The server's sessions by id; a page reconnecting with its id gets its session back."""

    def __init__(self, shared: Shared):
        self.shared = shared
        self.by_id: dict[str, ViewerSession] = {}
        self.count = 0

    def attach(self, wanted: str | None, paused: bool = False) -> tuple[ViewerSession, bool]:
        """The session ``wanted`` if it still exists (resumed = True), else a new one. A session
        that a connection still shows is taken over (the server closes the older connection:
        a page that reconnects before the server noticed it had gone)."""
        self.reap()
        s = self.by_id.get(wanted) if wanted else None
        resumed = s is not None
        if s is None:
            self.count += 1
            s = ViewerSession(self.shared, self.count, paused=paused)
            self.by_id[s.id] = s
        s.detached_at = None
        return s, resumed

    def detach(self, s: ViewerSession) -> None:
        s.stream, s.detached_at = None, time.monotonic()
        s.steps = 0

    def reap(self) -> None:
        """Drop sessions whose page has been gone longer than :data:`RESUME_S`."""
        now = time.monotonic()
        for sid, s in list(self.by_id.items()):
            if s.stream is None and s.detached_at is not None and now - s.detached_at > RESUME_S:
                s.close()
                del self.by_id[sid]

    def close(self) -> None:
        for s in self.by_id.values():
            s.close()


__all__ = ["METHODS", "SPEEDS", "RESUME_S", "ViewerOptions", "Shared", "FrameOutputs", "ViewerSession", "Sessions",
           "pack_frame", "unpack_frame", "encode_jpeg", "layout_json", "record_path"]
