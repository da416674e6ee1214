"""Denoise a sequence on disk: the library behind ``fovden denoise`` (the CLI only parses).

Reads a sequence (``docs/sequence-format.md``), runs :class:`fovden.infer.FoveatedDenoiser`
frame by frame with a gaze per frame, and writes ``OUT/frame_NNNN.exr`` (``R``, ``G``, ``B``,
linear HDR), optionally PNGs, a video and every layer's own output.
"""

from __future__ import annotations

import math
import os
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence as Seq

from tqdm import tqdm

from .errors import FovdenError
from .infer import FoveatedDenoiser
from .sequence import default_frame_name, gaze_for_frames, open_sequence, read_gaze_trace, write_rgb_exr

XY = tuple[float, float]


@dataclass
class GazeSource:
    """Where the per-frame gaze came from, and the gaze of every frame."""

    description: str
    per_frame: list[XY]


def _beyond_note(table, n: int) -> str:
    """``"; N rows past the last frame ignored"`` for a gaze table longer than the sequence."""
    beyond = sum(1 for f in table if f >= n)
    return f"; {beyond} row{'s' if beyond != 1 else ''} for frames past frame {n - 1} ignored" if beyond else ""


def resolve_gaze(seq, gaze_xy: XY | None, gaze_file: str | Path | None, gaze_pass: int | None = None) -> GazeSource:
    """Pick the gaze: ``--gaze`` or ``--gaze-file`` (either overrides ``gaze.csv``), else
    the sequence's ``gaze.csv``, else the frame centre. Frames a file does not list keep the
    last listed gaze (before the first listed frame: the frame centre); rows for frames past the
    sequence's last are ignored, for both files alike (:func:`fovden.sequence.gaze_for_frames`),
    and the description says how many.

    ``gaze_file`` is ``frame,x,y`` or a recorded ``pass,frame,x,y`` trace (``fovden view``);
    ``gaze_pass`` picks the pass of the latter (default 0, the first loop)."""
    n, centre = len(seq), (seq.width / 2.0, seq.height / 2.0)
    if gaze_xy is not None and gaze_file is not None:
        raise FovdenError("give either --gaze or --gaze-file, not both")
    if gaze_xy is not None:
        if not all(math.isfinite(v) for v in gaze_xy):
            raise FovdenError(f"--gaze {gaze_xy[0]},{gaze_xy[1]}: the gaze must be finite pixel coordinates")
        return GazeSource(f"--gaze {gaze_xy[0]:g},{gaze_xy[1]:g}", [tuple(gaze_xy)] * n)
    if gaze_pass is not None and gaze_file is None:
        raise FovdenError("--gaze-pass picks a pass of a recorded trace; give the trace with --gaze-file")
    if gaze_file is not None:
        passes = read_gaze_trace(gaze_file)
        chosen = 0 if gaze_pass is None else int(gaze_pass)
        if chosen not in passes:
            have = ", ".join(str(p) for p in sorted(passes)) or "none"
            raise FovdenError(f"--gaze-pass {chosen}: {gaze_file} has no rows for pass {chosen} (passes: {have})")
        table = passes[chosen]
        which = f" (pass {chosen} of {len(passes)})" if len(passes) > 1 or gaze_pass is not None else ""
        return GazeSource(f"--gaze-file {gaze_file}{which}{_beyond_note(table, n)}", gaze_for_frames(table, n, centre))
    if seq.gaze:
        return GazeSource(f"{Path(seq.info.path) / 'gaze.csv'}{_beyond_note(seq.gaze, n)}",
                          gaze_for_frames(seq.gaze, n, centre))
    return GazeSource(f"no gaze given: the frame centre ({centre[0]:g}, {centre[1]:g})", [centre] * n)


@dataclass
class DenoiseRun:
    """Summary of :func:`denoise_sequence`: where outputs went and median timings (ms)."""

    out_dir: Path
    frames: int
    mode: str
    gaze: str
    median_ms: dict[str, float] = field(default_factory=dict)
    sanitized_pixels: int = 0
    video: Path | None = None

    def to_dict(self) -> dict:
        return {"out_dir": str(self.out_dir), "frames": self.frames, "mode": self.mode, "gaze": self.gaze,
                "median_ms": self.median_ms, "sanitized_pixels": self.sanitized_pixels,
                "video": str(self.video) if self.video else None}


def _check_output_dir(seq_dir: Path, out_dir: Path) -> None:
    """Refuse an output folder that is an input, or that cannot be written; make it.

    An output folder that already holds a run (``frame_NNNN.exr`` from an earlier ``fovden
    denoise``) is reused: its files of the same names are replaced, others are left alone. A
    folder holding a ``sequence.json`` is a sequence (an input) and is refused.
    """
    if out_dir.resolve() == seq_dir.resolve():
        raise FovdenError(f"--out {out_dir} is the input sequence's folder; choose another folder "
                          "(inputs are never overwritten)")
    if (out_dir / "sequence.json").exists():
        raise FovdenError(f"--out {out_dir} holds a sequence.json: it is a sequence (an input), not an "
                          "output folder; choose another folder (inputs are never overwritten)")
    if out_dir.exists() and not out_dir.is_dir():
        raise FovdenError(f"--out {out_dir} is a file, not a folder")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FovdenError(f"--out {out_dir}: cannot create the folder ({exc.strerror})") from None
    if not os.access(out_dir, os.W_OK | os.X_OK):
        raise FovdenError(f"--out {out_dir}: the folder is not writable; choose another or fix its permissions")


def denoise_sequence(seq_dir: str | Path, out_dir: str | Path, *, denoiser: FoveatedDenoiser,
                     gaze_xy: XY | None = None, gaze_file: str | Path | None = None,
                     gaze_pass: int | None = None, png: bool = False, video: str | Path | None = None, video_overlay: bool = True,
                     save_layers: bool = False, frames: Seq[int] | None = None,
                     progress: bool = True, log=print) -> DenoiseRun:
    """Denoise every frame of the sequence at ``seq_dir`` into ``out_dir``.

    Args:
        denoiser: a fresh :class:`FoveatedDenoiser` (its mode decides full vs foveated).
        gaze_xy / gaze_file / gaze_pass: gaze override (see :func:`resolve_gaze`).
        png: also write ``frame_NNNN.png`` (tone-mapped sRGB, :mod:`fovden.tonemap`).
        video: write an MP4 of the output (with gaze marker + layer outlines if ``video_overlay``).
        save_layers: write ``layer{i}/frame_NNNN.exr``, each layer's own output at its own
            resolution; in foveated mode the computed core is the EXR data window inside the
            layer's full-size display window.
        frames: subset of frame indices (default: all).
    """
    from .tonemap import to_srgb8, save_png
    from .video import VideoWriter, overlay

    seq_dir, out_dir = Path(seq_dir), Path(out_dir)
    seq = open_sequence(seq_dir)
    layers = ("color", "albedo", "normal", "depth", "motion")
    seq.check_headers(layers)          # a bad frame fails the run here, before any output is written
    gaze = resolve_gaze(seq, gaze_xy, gaze_file, gaze_pass)
    _check_output_dir(seq_dir, out_dir)
    mode = "full" if denoiser.full else "foveated"
    log(f"fovden denoise: {len(seq)} frames {seq.width}x{seq.height}, {mode}; gaze: {gaze.description}")
    writer = VideoWriter(video, fps=seq.info.fps) if video else None
    times: dict[str, list[float]] = {}
    sanitized = 0
    indices = list(frames) if frames is not None else list(range(len(seq)))
    denoiser.reset()
    for idx in tqdm(indices, desc="denoise", unit="frame", disable=not progress):
        frame = seq.read_frame(idx, layers=layers)
        sanitized += frame.sanitized_total
        result = denoiser(frame.layers, gaze=gaze.per_frame[idx])
        for k, v in result.timings_ms.items():
            times.setdefault(k, []).append(v)
        name = default_frame_name(idx)
        write_rgb_exr(out_dir / name, result.radiance)
        if png or writer:
            img = to_srgb8(result.radiance)
            if png:
                save_png(out_dir / name.replace(".exr", ".png"), result.radiance)
            if writer:
                writer.append(overlay(img, result.layout, layers=True) if video_overlay else img)
        if save_layers:
            for i, layer in result.layers.items():
                write_rgb_exr(out_dir / f"layer{i}" / name, layer.radiance, data_window=layer.box,
                              display_size=layer.size)
    video_path = writer.close() if writer else None
    median = {k: round(statistics.median(v), 3) for k, v in times.items()}
    return DenoiseRun(out_dir, len(indices), mode, gaze.description, median, sanitized, video_path)
