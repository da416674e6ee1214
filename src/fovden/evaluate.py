"""Quality evaluation against references: the library behind ``fovden eval`` (issue 6).

For every sequence with a ``reference`` layer it runs, frame by frame on the same inputs,

* ``full``: :class:`fovden.infer.FoveatedDenoiser` with every layer at full size,
* ``foveated``: the same network, foveated around the per-frame gaze,
* ``oidn``: Intel Open Image Denoise, quality "high", albedo + normal, ``cleanAux``
  (:class:`fovden.baselines.oidn.OIDNDenoiser`),
* ``svgf``: Spatiotemporal Variance-Guided Filtering (Schied et al. 2017) on the same demodulated
  inputs and G-buffer (:class:`fovden.baselines.svgf.SVGFDenoiser`; ``--no-svgf`` skips it),
* ``noisy``: the input ``color`` itself,

and measures (definitions in :mod:`fovden.metrics`):

* the paper's two per-layer tests (Milef & Kalantari 2021, Fig. 3), on the full-mode run:
  test 1 = relMSE of layer i's own output against the reference downsampled to layer i;
  test 2 = relMSE of layer 1's output downsampled to layer i against the same;
* per method: relMSE (linear HDR), PSNR and SSIM (tone-mapped), FLIP, the temporal error
  outside disocclusions, the temporal error inside the blend bands, and FovVideoVDP (foveated at
  the gaze, the foveation display's geometry, a standard SDR display's photometry);
* per method, issue 12's bounds on output that creates light, on every frame (frame 0
  included): the peak ratio against the noisy input nearby and the energy ratio / per-frame
  energy excess against the reference (:func:`fovden.metrics.light_bounds`), with pass flags.

With ``EvalConfig.gazes`` (``fovden eval --gazes center,corner,moving``) the foveated output is
also evaluated once per named gaze in the same pass over the frames (issue 12, section 6): each
gaze has a foveated denoiser of its own (its own temporal history, reset per sequence), its own
per-frame metrics and light bounds, and FovVideoVDP of *every* method fixated at that gaze (the
metric is foveated, so full / noisy / OIDN / SVGF are scored per gaze too, on the same stored
frames: only the metric depends on the gaze). ``center`` = (W/2, H/2), ``corner`` = (0, 0),
``moving`` = :func:`moving_gaze_path`. A gaze whose per-frame path equals the primary gaze's
(``--gaze`` / ``--gaze-file`` / ``gaze.csv`` / the centre) reuses the primary foveated run and its
FovVideoVDP scores: the same denoiser fed the same gazes gives the same frames.

:func:`eval_targets` turns the results into issue 12's target checks (sections 5 and 6), each
with its figures, threshold and ``met`` (never true where a figure was not measured).

Per-frame metrics are means over frames; video metrics pool over the whole sequence.
Frames kept for the video metrics are stored as float16 on the CPU (12 MB per 1080p frame and
method) - the temporal error and FovVideoVDP tone-map them, where float16's 2^-11 relative
rounding is far below the 1/255 of an sRGB code value.

All images are float32 NCHW ``(1, 3, H, W)`` linear HDR radiance unless named ``*_tm``; pixel
coordinates are continuous (pixel (i, j)'s centre is (i + 0.5, j + 0.5), x right, y down).
"""

from __future__ import annotations

import math
import operator
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, Protocol, Sequence as Seq

import numpy as np
import torch
from tqdm import tqdm

from . import metrics
from .denoise import resolve_gaze
from .errors import SequenceError
from .foveation import Display, FoveationLayout, make_layout
from .infer import DenoiseResult
from .report_format import finite_mean as _mean, format_number as _fmt
from .sequence import REQUIRED_LAYERS, open_sequence
from .tonemap import to_srgb8, tonemap
from .train.data import scale_exposure
from .warp import validity_mask

XY = tuple[float, float]
#: Methods in the order of every table and of the comparison strip (reference last there).
METHODS = ("noisy", "oidn", "svgf", "full", "foveated")
METHOD_LABELS = {"noisy": "noisy input", "oidn": "OIDN high", "svgf": "SVGF", "full": "fovden full",
                 "foveated": "fovden foveated"}
#: Short panel labels of the comparison strip's caption.
STRIP_LABELS = {"noisy": "noisy", "oidn": "OIDN", "svgf": "SVGF", "full": "full", "foveated": "foveated",
                "reference": "reference"}
#: Issue 6 target: test 1 <= RATIO_TARGET * test 2 at every layer.
RATIO_TARGET = 1.5
#: Gazes ``--gazes`` accepts, in the order of every table.
GAZE_NAMES = ("center", "corner", "moving")
#: The moving gaze's Lissajous period in seconds (see :func:`moving_gaze_path`).
MOVING_GAZE_PERIOD_S = 20.0


class FrameDenoiser(Protocol):
    """What the evaluation needs of a denoiser (:class:`fovden.infer.FoveatedDenoiser` fits)."""

    def __call__(self, frame: Mapping[str, torch.Tensor], gaze: XY | None = None) -> DenoiseResult: ...

    def reset(self) -> None: ...


@dataclass
class EvalConfig:
    """Options of one evaluation.

    Attributes:
        frames: evaluate the first ``frames`` frames only (None: all); video metrics need >= 2.
        fvvdp: run FovVideoVDP (the slowest metric; tests switch it off).
        oidn_quality: OIDN quality of the baseline ("high", as issue 6 asks).
        svgf: also run the SVGF baseline (:class:`fovden.baselines.svgf.SVGFDenoiser`).
        strip_frame: frame index of the comparison strip (None: the middle evaluated frame,
            late enough for the temporal history of the recurrent denoiser to matter).
        photometry: pyfvvdp display photometry (``metrics.DEFAULT_PHOTOMETRY``, a 200 cd/m^2 SDR
            monitor: our radiance has no absolute unit, so the frames are shown tone-mapped).
        gazes: extra gazes the foveated output is evaluated at (names of :data:`GAZE_NAMES`,
            see :func:`gaze_path`); empty: only the primary gaze.
        exposure: every frame's ``color`` and ``reference`` are multiplied by this factor (> 0)
            as they are read, before any method sees them: the same scene with every emitter
            that much brighter (radiance has no absolute unit, so a scene fovden has never seen
            may be far brighter or darker than its training scenes). 1: the files as they are.
    """

    frames: int | None = None
    fvvdp: bool = True
    oidn_quality: str = "high"
    svgf: bool = True
    strip_frame: int | None = None
    photometry: str = metrics.DEFAULT_PHOTOMETRY
    gazes: tuple[str, ...] = ()
    exposure: float = 1.0

    def __post_init__(self) -> None:
        self.gazes = parse_gazes(self.gazes)
        self.exposure = parse_exposure(self.exposure)


def parse_exposure(value: str | float) -> float:
    """``value`` as an exposure factor: a finite number > 0 (``ValueError`` otherwise)."""
    try:
        factor = float(value)
    except (TypeError, ValueError):
        factor = math.nan
    if not (math.isfinite(factor) and factor > 0.0):
        raise ValueError(f"exposure '{value}' is not a finite number > 0 (e.g. 0.125 or 8)")
    return factor


# ------------------------------------------------------------------------------------ gazes

def parse_gazes(value: str | Iterable[str]) -> tuple[str, ...]:
    """``"center,corner,moving"`` (or an iterable of names) -> the names, in the given order.

    ``centre`` is accepted for ``center``. Raises ValueError for an unknown or repeated name.
    """
    items = value.split(",") if isinstance(value, str) else list(value)
    names: list[str] = []
    for item in items:
        name = str(item).strip().lower()
        name = "center" if name == "centre" else name
        if name not in GAZE_NAMES:
            raise ValueError(f"unknown gaze {item!r}: expected a comma list of {', '.join(GAZE_NAMES)}")
        if name in names:
            raise ValueError(f"gaze {name!r} given twice")
        names.append(name)
    if isinstance(value, str) and not names:
        raise ValueError(f"no gaze in {value!r}: expected a comma list of {', '.join(GAZE_NAMES)}")
    return tuple(names)


def moving_gaze_path(width: int, height: int, frames: int, fps: float,
                     period_s: float = MOVING_GAZE_PERIOD_S) -> list[XY]:
    """The ``moving`` gaze: a 3:2 Lissajous curve over the middle 80 % of the frame.

    Frame ``k`` (time ``t = k / fps``; fps <= 0 counts as 30) looks at::

        x = W/2 + 0.4 W sin(3 w t),  y = H/2 + 0.4 H sin(2 w t),  w = 2 pi / period_s

    so the path starts at the centre, stays within [0.1 W, 0.9 W] x [0.1 H, 0.9 H] and closes after
    ``period_s`` seconds (20 s). It is fastest at the start: 1.2 W w and 0.8 H w pixels a second along x
    and y, about 20 degrees a second on the paper's 51 cm display seen from 59 cm (a slow smooth
    pursuit, 26 px a frame at 1920x1080 and 30 fps) whatever the frame size, since the frame fills
    the display's width. Deterministic; :func:`write_gaze_csvs` writes it for ``--gaze-file``.
    """
    fps = fps if fps and fps > 0 else 30.0
    w = 2.0 * math.pi / period_s
    return [(width / 2.0 + 0.4 * width * math.sin(3.0 * w * k / fps),
             height / 2.0 + 0.4 * height * math.sin(2.0 * w * k / fps)) for k in range(frames)]


def gaze_path(name: str, width: int, height: int, frames: int, fps: float) -> list[XY]:
    """Per-frame gaze of a named gaze: ``center`` = (W/2, H/2), ``corner`` = (0, 0) (the
    ``--gaze`` conventions), ``moving`` = :func:`moving_gaze_path`."""
    if name == "center":
        return [(width / 2.0, height / 2.0)] * frames
    if name == "corner":
        return [(0.0, 0.0)] * frames
    if name == "moving":
        return moving_gaze_path(width, height, frames, fps)
    raise ValueError(f"unknown gaze {name!r}: expected one of {', '.join(GAZE_NAMES)}")


def _gaze_description(name: str, width: int, height: int) -> str:
    if name == "center":
        return f"center ({width / 2:g}, {height / 2:g})"
    if name == "corner":
        return "corner (0, 0)"
    return (f"moving: Lissajous x = W/2 + 0.4 W sin(3 w t), y = H/2 + 0.4 H sin(2 w t), "
            f"w = 2 pi / {MOVING_GAZE_PERIOD_S:g} s")


# --------------------------------------------------------------------------------- per layer

def per_layer_tests(layers: Mapping[int, torch.Tensor], full_output: torch.Tensor,
                    reference: torch.Tensor) -> dict[int, dict[str, float]]:
    """The paper's two per-layer tests for one frame (Milef & Kalantari 2021, Fig. 3).

    Args:
        layers: layer i -> layer i's own *whole* output, (1, 3, ceil(H / 2^(i-1)),
            ceil(W / 2^(i-1))) linear HDR radiance (a full-mode run).
        full_output: (1, 3, H, W) layer 1's full-resolution output.
        reference: (1, 3, H, W) reference radiance.

    Returns:
        layer i -> ``{"test1": relMSE(layer_i, down_i(ref)), "test2": relMSE(down_i(full_output),
        down_i(ref))}``, ``down_i`` = :func:`fovden.metrics.downsample_to_layer` (2x2 averaging
        repeated, the paper's "bilinear downsampling").
    """
    if full_output.shape != reference.shape:
        raise ValueError(f"per_layer_tests: output {tuple(full_output.shape)} and reference "
                         f"{tuple(reference.shape)} differ")
    out: dict[int, dict[str, float]] = {}
    for i in sorted(layers):
        ref_i = metrics.downsample_to_layer(reference, i)
        if layers[i].shape != ref_i.shape:
            raise ValueError(f"per_layer_tests: layer {i} output is {tuple(layers[i].shape)}, the layer is "
                             f"{tuple(ref_i.shape)}; pass whole layers (a full-mode run)")
        out[i] = {"test1": metrics.relmse(layers[i], ref_i),
                  "test2": metrics.relmse(metrics.downsample_to_layer(full_output, i), ref_i)}
    return out


def layer_ratio(test1: float, test2: float) -> float:
    """``test1 / test2`` (1 when both are 0, inf when only test 2 is 0)."""
    if test2 > 0:
        return test1 / test2
    return 1.0 if test1 == 0 else math.inf


def check_layer_target(per_layer: Mapping[int, Mapping[str, float]], ratio: float = RATIO_TARGET) -> list[dict]:
    """Layers where test 1 exceeds ``ratio`` x test 2 (issue 6 target); empty when it holds."""
    misses = []
    for i, v in sorted(per_layer.items()):
        r = layer_ratio(v["test1"], v["test2"])
        if not r <= ratio:
            misses.append({"layer": int(i), "test1": v["test1"], "test2": v["test2"], "ratio": r})
    return misses


# ------------------------------------------------------------------------------- band masks

def blend_band_mask(layout: FoveationLayout, device=None) -> torch.Tensor:
    """(1, 1, H, W) bool: pixels where ``0 < w_i < 1`` for some layer i < N (the fade bands)."""
    band = torch.zeros(1, 1, layout.height, layout.width, dtype=torch.bool, device=device)
    for i in range(1, layout.n_layers):
        w = layout.weight(i, device)
        band |= (w > 0) & (w < 1)
    return band


# ------------------------------------------------------------------------------ accumulators

@dataclass
class _Stream:
    """One method's per-frame metrics and the frames kept for the video metrics."""

    frame_metrics: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in ("relmse", "psnr", "ssim", "flip")})
    frames: list[torch.Tensor] = field(default_factory=list)   # (1, 3, H, W) float16, CPU
    ms: list[float] = field(default_factory=list)

    def add(self, x: torch.Tensor, ref: torch.Tensor, ms: float | None = None) -> None:
        x = x.float().cpu()
        x_tm, ref_tm = tonemap(x), tonemap(ref)
        m = self.frame_metrics
        m["relmse"].append(metrics.relmse(x, ref))
        m["psnr"].append(metrics.psnr(x_tm, ref_tm))
        m["ssim"].append(metrics.ssim(x_tm, ref_tm))
        m["flip"].append(metrics.flip(x, ref))
        self.frames.append(x.half())
        if ms is not None:
            self.ms.append(ms)


def _sync(device: str | torch.device) -> None:
    """Wait for the device's queued work (CUDA), so that wall times measure it."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _is_moving(per_frame: Seq[XY]) -> bool:
    return len(set(per_frame)) > 1


# ---------------------------------------------------------------------------------- sequence

def evaluate_sequence(seq_path: str | Path, *, full: FrameDenoiser, foveated: FrameDenoiser,
                      oidn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor] | None,
                      svgf: Callable[[Mapping[str, torch.Tensor]], torch.Tensor] | None = None,
                      gaze_xy: XY | Callable[[int, int], XY] | None = None,
                      gaze_file: str | Path | None = None, display: Display = Display(),
                      band: float | None = None, config: EvalConfig = EvalConfig(),
                      gaze_denoisers: Mapping[str, FrameDenoiser] | None = None,
                      metric_device: str | torch.device = "cpu", progress: bool = True, log=print) -> dict:
    """Evaluate one sequence; see the module docstring for what is measured.

    Args:
        seq_path: sequence folder (``docs/sequence-format.md``) with a ``reference`` layer.
        full: denoiser whose results carry every layer whole (``FoveatedDenoiser(full=True)``).
        foveated: the foveated denoiser (its result's ``layout`` gives the blend bands; without
            one the layout is rebuilt from ``display`` and ``band``).
        oidn: ``oidn(color, albedo, normal) -> (1, 3, H, W)`` or None to skip the baseline.
        svgf: ``svgf(frame) -> (1, 3, H, W)`` (a :class:`fovden.baselines.svgf.SVGFDenoiser`: the
            frame's inputs on ``metric_device``; its ``reset()`` is called first) or None to skip it.
        gaze_xy: fixed gaze, or a function ``(width, height) -> (x, y)``; ``gaze_file`` a
            per-frame gaze CSV; neither: the sequence's ``gaze.csv``, else the frame centre.
        display: the display the frames fill the width of (foveation and FovVideoVDP geometry).
        gaze_denoisers: ``config.gazes`` name -> a foveated denoiser of that gaze's own (distinct
            objects, not ``full`` or ``foveated``; each is reset here). A gaze whose path equals the
            primary gaze's reuses the primary run and needs none.
        metric_device: where FovVideoVDP runs.

    Returns:
        A dict (non-finite numbers still as floats; :func:`to_json` makes it strict JSON) with
        ``path``, ``scene`` (the folder name), ``scene_kind`` (``sequence.json``'s scene),
        ``width, height, frames, fps, exposure, gaze, gaze_moving``, ``per_layer`` (layer -> test1, test2,
        ratio), ``target_misses``, ``metrics`` (method -> metric -> value), ``light`` (method ->
        :func:`fovden.metrics.light_bounds`' peak / energy figures and pass flags), ``fvvdp``
        (display used), ``median_ms``, ``strip_frame`` and ``strip`` (method -> (1, 3, H, W) frame),
        ``gaze_center`` (the primary gaze is (W/2, H/2) in every frame) and ``gazes``: per
        ``config.gazes`` name ``{"gaze", "description", "per_frame" ([x, y] per frame), "moving",
        "same_as_primary", "metrics": {"foveated": ...}, "light": {"foveated": ...}, "fvvdp_jod"
        (method -> JOD fixated at this gaze, None without FovVideoVDP), "median_ms", "replay",
        "csv"}`` (``csv``: set by :func:`write_gaze_csvs`).

    Raises:
        SequenceError: the sequence has no reference, or fewer frames than asked for.
    """
    seq = open_sequence(seq_path)
    if not seq.has_reference:
        raise SequenceError(f"{seq.path}: has no reference layer (reference.R/G/B); fovden eval needs "
                            "sequences rendered with a reference (fovden render --reference-spp N)")
    n = len(seq) if config.frames is None else config.frames
    if not 1 <= n <= len(seq):
        raise SequenceError(f"{seq.path}: --frames {n} asked for, the sequence has {len(seq)} frames")
    if callable(gaze_xy):
        gaze_xy = gaze_xy(seq.width, seq.height)
    gaze = resolve_gaze(seq, gaze_xy, gaze_file)
    strip_at = config.strip_frame if config.strip_frame is not None else n // 2
    if not 0 <= strip_at < n:
        raise SequenceError(f"{seq.path}: comparison frame {strip_at} is not among the {n} evaluated frames")
    log(f"fovden eval: {seq.path} ({seq.width}x{seq.height}, {n} frames); gaze: {gaze.description}"
        + (f"; exposure x{config.exposure:g}" if config.exposure != 1.0 else ""))
    primary = [(float(x), float(y)) for x, y in gaze.per_frame[:n]]
    centre = (seq.width / 2.0, seq.height / 2.0)
    # extra gazes: name -> per-frame path and the denoiser that runs it (None: the primary run's)
    paths = {g: gaze_path(g, seq.width, seq.height, n, seq.info.fps) for g in config.gazes}
    runs: dict[str, FrameDenoiser | None] = {}
    for g, path in paths.items():
        if path == primary:
            runs[g] = None
            continue
        den = (gaze_denoisers or {}).get(g)
        if den is None:
            raise ValueError(f"evaluate_sequence: gaze {g!r} needs a foveated denoiser of its own (gaze_denoisers)")
        if any(den is other for other in [full, foveated] + [d for d in runs.values() if d is not None]):
            raise ValueError(f"evaluate_sequence: gaze {g!r}'s denoiser is shared with another run; each gaze "
                             "needs its own temporal history")
        runs[g] = den
        den.reset()
    if paths:
        log("  gazes: " + ", ".join(f"{g}" + (" (= primary gaze)" if runs[g] is None else "") for g in paths))

    skipped = {"oidn": oidn is None, "svgf": svgf is None}
    streams = {m: _Stream() for m in METHODS if not skipped.get(m, False)}
    light = {m: metrics.LightBoundsAccumulator() for m in streams}
    refs: list[torch.Tensor] = []
    motions: list[torch.Tensor] = []
    valids: list[torch.Tensor | None] = [None]
    bands: list[torch.Tensor] = []
    per_layer_frames: list[dict[int, dict[str, float]]] = []
    strip: dict[str, torch.Tensor] = {}
    g_streams = {g: _Stream() for g, den in runs.items() if den is not None}
    g_light = {g: metrics.LightBoundsAccumulator() for g in g_streams}
    g_bands: dict[str, list[torch.Tensor]] = {g: [] for g in g_streams}
    prev = None
    full.reset()
    foveated.reset()
    if svgf is not None and hasattr(svgf, "reset"):
        svgf.reset()
    for t in tqdm(range(n), desc=f"eval {seq.path.name}", unit="frame", disable=not progress):
        frame = seq.read_frame(t)
        if config.exposure != 1.0:
            frame.layers = scale_exposure(frame.layers, config.exposure)
        inputs = {k: frame.layers[k] for k in REQUIRED_LAYERS}
        ref = frame.reference.float()
        res_full = full(inputs, gaze=gaze.per_frame[t])
        per_layer_frames.append(per_layer_tests({i: lr.radiance.cpu() for i, lr in res_full.layers.items()},
                                                res_full.layers[1].radiance.cpu(), ref))
        res_fov = foveated(inputs, gaze=gaze.per_frame[t])
        outs = {"noisy": frame.color, "full": res_full.radiance, "foveated": res_fov.radiance}
        ms = {"full": res_full.timings_ms.get("total"), "foveated": res_fov.timings_ms.get("total")}
        if oidn is not None:
            t0 = time.perf_counter()
            outs["oidn"] = oidn(frame.color, frame.albedo, frame.normal)
            ms["oidn"] = (time.perf_counter() - t0) * 1000.0
        if svgf is not None:
            on_device = {k: v.to(metric_device) for k, v in inputs.items()}
            _sync(metric_device)
            t0 = time.perf_counter()
            outs["svgf"] = svgf(on_device)
            _sync(metric_device)
            ms["svgf"] = (time.perf_counter() - t0) * 1000.0
        # light bounds: m = the noisy input's 33x33 window maximum in this frame and the previous one
        window_max = metrics.noisy_window_max(frame.color, prev.color if prev is not None else None)
        mean_noisy, mean_ref = metrics.frame_mean(frame.color), metrics.frame_mean(ref)
        for m in streams:
            x = outs[m].float().cpu()
            streams[m].add(x, ref, ms.get(m))
            light[m].add(x, window_max, mean_noisy, mean_ref)
        layout = res_fov.layout or make_layout(seq.width, seq.height, gaze.per_frame[t], display, band=band)
        bands.append(blend_band_mask(layout))
        for g in g_streams:   # the same frame, foveated at each extra gaze by that gaze's denoiser
            res_g = runs[g](inputs, gaze=paths[g][t])
            x = res_g.radiance.float().cpu()
            g_streams[g].add(x, ref, res_g.timings_ms.get("total"))
            g_light[g].add(x, window_max, mean_noisy, mean_ref)
            lay = res_g.layout or make_layout(seq.width, seq.height, paths[g][t], display, band=band)
            g_bands[g].append(blend_band_mask(lay))
            del res_g, x
        if prev is not None:
            # Disocclusion test on the G-buffer: SVGF-style depth + normal agreement (fovden.warp).
            valids.append(validity_mask(frame.motion, frame.depth, frame.normal, prev.depth, prev.normal).bool())
        prev = frame
        refs.append(ref.half())
        motions.append(frame.motion)
        if t == strip_at:
            strip = {m: x.float().cpu() for m, x in outs.items()} | {"reference": ref}

    per_layer = _mean_per_layer(per_layer_frames)
    result = {
        "path": str(seq.path), "scene": seq.path.name, "scene_kind": seq.info.scene, "width": seq.width,
        "height": seq.height, "frames": n, "fps": seq.info.fps, "exposure": config.exposure,
        "input_exposure": getattr(full, "exposure", None),   # the denoiser's k (FoveatedDenoiser.exposure)
        "gaze": gaze.description,
        "gaze_moving": _is_moving(gaze.per_frame[:n]), "gaze_center": all(g == centre for g in primary),
        "per_layer": per_layer,
        "target_misses": check_layer_target(per_layer), "metrics": {},
        "light": {m: acc.result() for m, acc in light.items()}, "fvvdp": None,
        "median_ms": {m: round(statistics.median(s.ms), 3) for m, s in streams.items() if s.ms},
        "strip_frame": strip_at, "strip": strip,
    }
    for m, s in streams.items():
        row = {k: _mean(v) for k, v in s.frame_metrics.items()}
        row |= _video_metrics(s.frames, refs, motions, valids, bands)
        result["metrics"][m] = row
    if config.fvvdp:
        result["fvvdp"] = _fvvdp_all(streams, refs, seq.info.fps, gaze.per_frame[:n], display, config,
                                      metric_device, result)
    result["gazes"] = {}
    for g, path in paths.items():
        block = {"gaze": g, "description": _gaze_description(g, seq.width, seq.height),
                 "per_frame": [list(xy) for xy in path], "moving": _is_moving(path),
                 "same_as_primary": runs[g] is None,
                 "replay": None if g == "moving" else f"--gaze {g}", "csv": None}
        if runs[g] is None:   # identical gazes, identical denoiser history: the primary run's figures
            block["metrics"] = {"foveated": dict(result["metrics"]["foveated"])}
            block["light"] = {"foveated": dict(result["light"]["foveated"])}
            block["median_ms"] = result["median_ms"].get("foveated")
            block["fvvdp_jod"] = ({m: result["metrics"][m]["fvvdp_jod"] for m in streams} if config.fvvdp
                                  else None)
        else:
            s = g_streams.pop(g)
            row = {k: _mean(v) for k, v in s.frame_metrics.items()}
            row |= _video_metrics(s.frames, refs, motions, valids, g_bands.pop(g))
            block["metrics"] = {"foveated": row}
            block["light"] = {"foveated": g_light[g].result()}
            block["median_ms"] = round(statistics.median(s.ms), 3) if s.ms else None
            block["fvvdp_jod"] = None
            if config.fvvdp:   # every method's stored frames, fixated where this gaze's denoiser looked
                jods = {}
                for m in streams:
                    frames = s.frames if m == "foveated" else streams[m].frames
                    jods[m] = _fvvdp(frames, refs, seq.info.fps, path, display, config, metric_device)["jod"]
                block["fvvdp_jod"] = jods
                row["fvvdp_jod"] = jods["foveated"]
            del s
        result["gazes"][g] = block
    return result


def _mean_per_layer(frames: Seq[Mapping[int, Mapping[str, float]]]) -> dict[int, dict[str, float]]:
    """Mean over frames of each layer's test 1 / test 2, plus their ratio."""
    out = {}
    for i in frames[0]:
        t1 = statistics.fmean(f[i]["test1"] for f in frames)
        t2 = statistics.fmean(f[i]["test2"] for f in frames)
        out[i] = {"test1": t1, "test2": t2, "ratio": layer_ratio(t1, t2)}
    return out


def _video_metrics(frames: Seq[torch.Tensor], refs: Seq[torch.Tensor], motions: Seq[torch.Tensor],
                   valids: Seq[torch.Tensor | None], bands: Seq[torch.Tensor]) -> dict[str, float | None]:
    """Temporal error outside disocclusions, and inside the blend bands (swept region)."""
    if len(frames) < 2:
        return {"temporal": None, "temporal_band": None}
    # a band pixel at t is one inside a fade band at t-1 or t: where a layer boundary sweeps over
    swept = [bands[0]] + [bands[t - 1] | bands[t] for t in range(1, len(bands))]
    return {"temporal": metrics.temporal_error(frames, refs, motions, valids),
            "temporal_band": metrics.temporal_error(frames, refs, motions, valids, regions=swept)}


def _fvvdp_all(streams: Mapping[str, _Stream], refs: Seq[torch.Tensor], fps: float, gaze: Seq[XY],
               display: Display, config: EvalConfig, device, result: dict) -> dict:
    """FovVideoVDP JOD of every method; the frames fill ``display``'s width (its height follows
    the frames' aspect ratio), foveated at the per-frame gaze."""
    info = None
    for m, s in streams.items():
        r = _fvvdp(s.frames, refs, fps, gaze, display, config, device)
        result["metrics"][m]["fvvdp_jod"] = r["jod"]
        info = r
    return {k: info[k] for k in ("display", "display_description", "ppd", "width_cm", "distance_cm", "foveated")}


def _fvvdp(frames: Seq[torch.Tensor], refs: Seq[torch.Tensor], fps: float, gaze: Seq[XY], display: Display,
           config: EvalConfig, device) -> dict:
    """FovVideoVDP of one method's frames, fixated at the per-frame ``gaze``."""
    h, w = refs[0].shape[-2:]
    return metrics.fovvideovdp(frames, refs, fps, list(gaze), display_width_cm=display.width_cm,
                               display_distance_cm=display.distance_cm, display_width_px=display.width_px,
                               display_height_px=max(1, round(display.width_px * h / w)),
                               photometry=config.photometry, device=device)


# ------------------------------------------------------------------------------- many scenes

def make_denoisers(weights: str | Path | None, device: str | torch.device = "cpu",
                   display: Display | None = None, band: float | None = None, halo: int | None = None,
                   half_history: bool = True, runtime: str = "torch"):
    """``(full, foveated)`` :class:`~fovden.infer.FoveatedDenoiser` pair sharing one network
    (``runtime``: what runs the UNets, :mod:`fovden.runtimes`)."""
    from .infer import FoveatedDenoiser

    # sanitize=False: eval reads its frames with Sequence.read_frame, which sanitises them
    full = FoveatedDenoiser(weights=weights, display=display, device=device, full=True, band=band,
                            half_history=half_history, sanitize=False, runtime=runtime)
    fov = FoveatedDenoiser(model=full.model, display=display, device=device, full=False, band=band, halo=halo,
                           half_history=half_history, sanitize=False, runtime=runtime)
    return full, fov


def make_gaze_denoisers(full, names: Iterable[str], display: Display | None = None, band: float | None = None,
                        halo: int | None = None, half_history: bool = True) -> dict:
    """One foveated :class:`~fovden.infer.FoveatedDenoiser` per gaze name, sharing ``full``'s network
    (and device) but each with its own temporal history."""
    from .infer import FoveatedDenoiser

    return {g: FoveatedDenoiser(model=full.model, display=display, device=full.device, full=False, band=band,
                                halo=halo, half_history=half_history, sanitize=False, runtime=full.runtime)
            for g in names}


def evaluate(seq_paths: Seq[str | Path], *, weights: str | Path | None = None,
             device: str | torch.device = "cpu", gaze_xy: XY | Callable[[int, int], XY] | None = None,
             gaze_file: str | Path | None = None, display: Display | None = None, band: float | None = None,
             halo: int | None = None, half_history: bool = True, config: EvalConfig = EvalConfig(), denoisers=None,
             gaze_denoisers: Mapping[str, FrameDenoiser] | None = None, progress: bool = True, log=print,
             runtime: str = "torch") -> dict:
    """Evaluate several sequences and summarise them (see :func:`evaluate_sequence`).

    ``denoisers``: a ``(full, foveated)`` pair to use instead of loading ``weights``;
    ``gaze_denoisers``: one foveated denoiser per ``config.gazes`` name (default: built by
    :func:`make_gaze_denoisers` when the pair was loaded here; given ``denoisers``, pass them too).

    Returns:
        ``{"weights", "device", "display", "config", "sequences": [...], "mean": {"per_layer",
        "metrics", "light"}, "target": {"ratio_max", "holds", "misses"}, "targets": ...}``;
        ``mean["light"]`` is, per method, the worst figure of any scene and whether every scene
        passed; ``targets`` is :func:`eval_targets` (issue 12, sections 5 and 6).
    """
    from .baselines.oidn import OIDNDenoiser
    from .baselines.svgf import SVGFDenoiser

    display = display or Display()
    full, fov = denoisers if denoisers is not None else make_denoisers(weights, device, display, band, halo, half_history,
                                                                                   runtime)
    if gaze_denoisers is None and config.gazes:
        if denoisers is not None:
            raise ValueError("evaluate: with denoisers and config.gazes, pass gaze_denoisers too")
        gaze_denoisers = make_gaze_denoisers(full, config.gazes, display, band, halo, half_history)
    svgf = SVGFDenoiser() if config.svgf else None
    results = []
    with OIDNDenoiser(quality=config.oidn_quality, device=device) as oidn:
        for path in seq_paths:
            results.append(evaluate_sequence(path, full=full, foveated=fov, oidn=oidn, svgf=svgf, gaze_xy=gaze_xy,
                                             gaze_file=gaze_file, display=display, band=band, config=config,
                                             gaze_denoisers=gaze_denoisers, metric_device=device,
                                             progress=progress, log=log))
    mean = _mean_over_scenes(results)
    misses = [dict(m, scene=r["scene"]) for r in results for m in r["target_misses"]]
    misses += [dict(m, scene="mean") for m in check_layer_target(mean["per_layer"])]
    layer_target = {"rule": f"test1 <= {RATIO_TARGET} x test2 at every layer, every scene and their mean",
                    "ratio_max": RATIO_TARGET, "holds": not misses, "misses": misses}
    return {
        "weights": str(weights) if weights is not None else "shipped (fovden/weights/default.pt)",
        "device": str(device), "backend": getattr(full, "runtime", "torch"), "display": asdict(display),
        "config": asdict(config),
        "halo": getattr(fov, "halo", None), "fused_kernels": getattr(fov, "fused", None),
        "history": str(getattr(fov, "history_dtype", torch.float32)).removeprefix("torch."),
        "sequences": results, "mean": mean, "target": layer_target,
        "targets": eval_targets(results, (display.width_px, display.height_px)),
    }


def _mean_over_scenes(results: Seq[dict]) -> dict:
    layers = sorted(results[0]["per_layer"])
    per_layer = {}
    for i in layers:
        t1 = statistics.fmean(r["per_layer"][i]["test1"] for r in results)
        t2 = statistics.fmean(r["per_layer"][i]["test2"] for r in results)
        per_layer[i] = {"test1": t1, "test2": t2, "ratio": layer_ratio(t1, t2)}
    table = {}
    for m in results[0]["metrics"]:
        keys = results[0]["metrics"][m]
        table[m] = {k: _mean(r["metrics"][m].get(k) for r in results) for k in keys}
    return {"per_layer": per_layer, "metrics": table, "light": _light_over_scenes(results)}


def _light_over_scenes(results: Seq[dict]) -> dict:
    """Per method: the largest peak ratio and energy excess of any scene, the energy ratios'
    range, and whether every scene passed all three bounds."""
    out = {}
    for m in results[0].get("light", {}):
        rows = [r["light"][m] for r in results if m in r.get("light", {})]
        out[m] = {"peak_ratio_max": max(v["peak_ratio"] for v in rows),
                  "energy_ratio_min": min(v["energy_ratio"] for v in rows),
                  "energy_ratio_max": max(v["energy_ratio"] for v in rows),
                  "energy_excess_max": max(v["energy_excess_max"] for v in rows),
                  "all_pass": all(v["peak_pass"] and v["energy_pass"] and v["energy_excess_pass"] for v in rows),
                  "scenes": len(rows)}
    return out


# ---------------------------------------------------------------------- issue 12 targets

#: Issue 12, section 5: the full output against OIDN 2 high (means of per-scene figures) and SVGF.
RELMSE_VS_OIDN_MEAN = 1.5      # mean over scenes of relMSE(full) / relMSE(OIDN) <= 1.5
RELMSE_VS_OIDN_MAX = 3.0       # ... and no scene above 3
JOD_VS_OIDN_MIN = -0.3         # mean of JOD(full) - JOD(OIDN), gaze at the centre, >= -0.3
TEMPORAL_VS_OIDN_MEAN = 0.7    # mean of temporal(full) / temporal(OIDN) <= 0.7
#: Issue 12, section 6: the foveated output's JOD at its own gaze, every display-size scene and gaze.
FOV_VS_FULL_MIN = -0.2         # JOD(foveated) - JOD(full) >= -0.2 ("within 0.2 JOD of full": not below by more)
FOV_VS_NOISY_MIN = 1.0         # JOD(foveated) - JOD(noisy) >= 1.0
FOV_VS_SVGF_MIN = 0.0          # JOD(foveated) - JOD(SVGF) > 0

_OPS = {"<=": operator.le, ">=": operator.ge, ">": operator.gt}
_GAZE_ADVICE = "--gazes " + ",".join(GAZE_NAMES)


def _why_missing(r: Mapping, m: str, key: str) -> str:
    """Why method ``m``'s ``key`` is absent from a sequence result."""
    if m not in r.get("metrics", {}):
        return {"svgf": "SVGF was skipped (--no-svgf)", "oidn": "OIDN was not run"}.get(m, f"{m} was not run")
    if key == "fvvdp_jod":
        return "FovVideoVDP was not run (--no-fvvdp)"
    if key == "temporal":
        return "the temporal error needs at least 2 frames"
    return f"{METHOD_LABELS.get(m, m)} has no {key}"


def _figure(v) -> float | None:
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else v


def _metric(r: Mapping, m: str, key: str) -> tuple[float | None, str | None]:
    """``(value, None)`` or ``(None, why it was not measured)``."""
    v = _figure(r.get("metrics", {}).get(m, {}).get(key))
    return (v, None) if v is not None else (None, _why_missing(r, m, key))


def _centre_jod(r: Mapping, m: str) -> tuple[float | None, str | None]:
    """Method ``m``'s FovVideoVDP with the gaze at the centre: the ``center`` gaze run if there
    is one, else the primary run if its gaze was (W/2, H/2) in every frame."""
    if m not in r.get("metrics", {}):
        return None, _why_missing(r, m, "fvvdp_jod")
    block = r.get("gazes", {}).get("center")
    if block is not None:
        v = _figure((block.get("fvvdp_jod") or {}).get(m))
        return (v, None) if v is not None else (None, _why_missing(r, m, "fvvdp_jod"))
    if r.get("gaze_center"):
        return _metric(r, m, "fvvdp_jod")
    return None, (f"FovVideoVDP was not measured with the gaze at the centre (gaze: {r.get('gaze')}); "
                  "add --gazes center")


def _combine(a: tuple, b: tuple, fn) -> tuple[float | None, str | None]:
    (va, why_a), (vb, why_b) = a, b
    if va is None or vb is None:
        return None, why_a or why_b
    return fn(va, vb), None


def _ratio(a: float, b: float) -> float:
    return layer_ratio(a, b)


def _target(section: int, rule: str, op: str, threshold: float, aggregate: str, entries: Seq[dict],
            reason: str | None = None) -> dict:
    """One target: ``entries`` (each with ``value`` and, where not measured, ``reason``) reduced by
    ``aggregate`` (mean / max / min) and compared with ``threshold``. Not measured (``met`` False)
    when there is no entry, an entry has no value, or ``reason`` is given."""
    missing = sorted({f"{e['scene']}: {e['reason']}" for e in entries if e["value"] is None})
    if reason is None and not entries:
        reason = "no scene"
    if reason is None and missing:
        reason = "; ".join(missing)
    measured = reason is None
    figure = None
    if measured:
        values = [e["value"] for e in entries]
        figure = {"mean": _mean, "max": max, "min": min}[aggregate](values)
    met = bool(measured and figure is not None and _OPS[op](figure, threshold))
    return {"section": section, "rule": rule, "aggregate": aggregate, "figure": figure, "op": op,
            "threshold": threshold, "per_scene": [{k: v for k, v in e.items() if k != "reason"} for e in entries],
            "measured": measured, "met": met,
            "status": "MET" if met else ("MISSED" if measured else "not measured"), "reason": reason}


def _check(figure: float | None, op: str, threshold: float, reason: str | None) -> dict:
    measured = figure is not None
    met = bool(measured and _OPS[op](figure, threshold))
    return {"figure": figure, "op": op, "threshold": threshold, "measured": measured, "met": met,
            "status": "MET" if met else ("MISSED" if measured else "not measured"),
            "reason": None if measured else reason}


#: Section 6 checks: id -> (other method, op, threshold, rule).
_SECTION6 = {
    "foveated_vs_full": ("full", ">=", FOV_VS_FULL_MIN,
                         f"foveated within {-FOV_VS_FULL_MIN:g} JOD of full: JOD(foveated) - JOD(full) >= {FOV_VS_FULL_MIN:g}"),
    "foveated_vs_noisy": ("noisy", ">=", FOV_VS_NOISY_MIN,
                          f"foveated at least {FOV_VS_NOISY_MIN:g} JOD above the noisy input"),
    "foveated_vs_svgf": ("svgf", ">", FOV_VS_SVGF_MIN, "foveated above SVGF: JOD(foveated) - JOD(SVGF) > 0"),
}


def eval_targets(sequences: Seq[Mapping], display_size: tuple[int, int] = (1920, 1080)) -> dict:
    """Issue 12's target checks (sections 5 and 6) on :func:`evaluate_sequence` results.

    Section 5, the ``full`` output, per scene and as the mean of per-scene figures: relMSE ratio
    full / OIDN (mean <= 1.5, no scene above 3), FovVideoVDP difference full - OIDN with the gaze at
    the centre (mean >= -0.3 JOD), temporal error ratio full / OIDN (mean <= 0.7), and in every scene
    JOD(full) >= JOD(SVGF) (centre gaze) and relMSE(full) <= relMSE(SVGF); plus the paper's per-layer
    test (test 1 <= 1.5 test 2 at every layer of every scene). Centre-gaze JODs come from the
    ``center`` gaze run (``--gazes center``) or from the primary run when its gaze was the centre.

    Section 6, per scene and ``--gazes`` gaze, FovVideoVDP fixated at that gaze: JOD(foveated) -
    JOD(full) >= -0.2 (foveated no more than 0.2 JOD below full), JOD(foveated) - JOD(noisy) >= 1,
    JOD(foveated) > JOD(SVGF). The section's targets (worst case over scenes and gazes) count only the
    scenes of ``display_size`` (the issue judges foveated quality at the display's own size) and need
    all of center, corner and moving for each of them.

    A target or check whose figure is missing (a skipped method, no FovVideoVDP, one frame) is
    ``"not measured"`` with ``met`` False and a ``reason``.

    Returns:
        ``{"section5": {"targets": {id: target}, "scenes": [...]}, "section6": {"targets": ...,
        "scenes": [...], "display_size": [W, H]}, "summary": {"met", "missed", "not_measured",
        "all_met"}}``; a target is ``{"section", "rule", "aggregate", "figure", "op", "threshold",
        "per_scene": [{"scene", "path", ("gaze",) "value"}], "measured", "met", "status", "reason"}``.
    """
    scenes5, fig5 = [], {}
    for r in sequences:
        figs = {
            "relmse_ratio_oidn": _combine(_metric(r, "full", "relmse"), _metric(r, "oidn", "relmse"), _ratio),
            "relmse_ratio_svgf": _combine(_metric(r, "full", "relmse"), _metric(r, "svgf", "relmse"), _ratio),
            "temporal_ratio_oidn": _combine(_metric(r, "full", "temporal"), _metric(r, "oidn", "temporal"), _ratio),
            "jod_diff_oidn": _combine(_centre_jod(r, "full"), _centre_jod(r, "oidn"), operator.sub),
            "jod_diff_svgf": _combine(_centre_jod(r, "full"), _centre_jod(r, "svgf"), operator.sub),
        }
        if "per_layer" in r:
            figs["layer_ratio_max"] = (max(layer_ratio(v["test1"], v["test2"]) for v in r["per_layer"].values()), None)
        scenes5.append({"scene": r["scene"], "path": r.get("path"), "size": [r["width"], r["height"]]}
                       | {k: v for k, (v, _) in figs.items()})
        for k, (v, why) in figs.items():
            fig5.setdefault(k, []).append({"scene": r["scene"], "path": r.get("path"), "value": v, "reason": why})
    t5 = {
        "relmse_vs_oidn_mean": _target(5, f"mean over scenes of relMSE(full) / relMSE(OIDN) <= {RELMSE_VS_OIDN_MEAN:g}",
                                       "<=", RELMSE_VS_OIDN_MEAN, "mean", fig5.get("relmse_ratio_oidn", [])),
        "relmse_vs_oidn_max": _target(5, f"relMSE(full) / relMSE(OIDN) <= {RELMSE_VS_OIDN_MAX:g} in every scene",
                                      "<=", RELMSE_VS_OIDN_MAX, "max", fig5.get("relmse_ratio_oidn", [])),
        "fvvdp_vs_oidn_mean": _target(5, f"mean over scenes of JOD(full) - JOD(OIDN), gaze at the centre, >= "
                                      f"{JOD_VS_OIDN_MIN:g}", ">=", JOD_VS_OIDN_MIN, "mean", fig5.get("jod_diff_oidn", [])),
        "temporal_vs_oidn_mean": _target(5, f"mean over scenes of temporal(full) / temporal(OIDN) <= "
                                         f"{TEMPORAL_VS_OIDN_MEAN:g}", "<=", TEMPORAL_VS_OIDN_MEAN, "mean",
                                         fig5.get("temporal_ratio_oidn", [])),
        "fvvdp_vs_svgf_every_scene": _target(5, "JOD(full) >= JOD(SVGF), gaze at the centre, in every scene",
                                             ">=", 0.0, "min", fig5.get("jod_diff_svgf", [])),
        "relmse_vs_svgf_every_scene": _target(5, "relMSE(full) <= relMSE(SVGF) in every scene",
                                              "<=", 1.0, "max", fig5.get("relmse_ratio_svgf", [])),
    }
    if "layer_ratio_max" in fig5 and len(fig5["layer_ratio_max"]) == len(sequences):
        t5["per_layer_fig3"] = _target(5, f"per-layer test (paper Fig. 3): test1 <= {RATIO_TARGET:g} x test2 at "
                                       "every layer of every scene", "<=", RATIO_TARGET, "max", fig5["layer_ratio_max"])

    w, h = (int(v) for v in display_size)
    scenes6, entries6 = [], {k: [] for k in _SECTION6}
    reason6 = None
    at_size = [r for r in sequences if (r["width"], r["height"]) == (w, h)]
    if not at_size:
        reason6 = f"no scene at the display size {w}x{h} (issue 12 judges foveated quality there)"
    for r in sequences:
        here = (r["width"], r["height"]) == (w, h)
        lacking = [g for g in GAZE_NAMES if g not in r.get("gazes", {})]
        if here and lacking and reason6 is None:
            reason6 = f"{r['scene']}: gaze(s) {', '.join(lacking)} not evaluated (run with {_GAZE_ADVICE})"
        for g, block in r.get("gazes", {}).items():
            jods = block.get("fvvdp_jod")
            jod = {m: _figure((jods or {}).get(m)) for m in ("foveated", "full", "noisy", "svgf", "oidn")}
            checks = {}
            for cid, (other, op, thr, _) in _SECTION6.items():
                if jods is None:
                    why = "FovVideoVDP was not run (--no-fvvdp)"
                elif jod["foveated"] is None:
                    why = _why_missing(r, "foveated", "fvvdp_jod")
                elif jod[other] is None:
                    why = _why_missing(r, other, "fvvdp_jod")
                else:
                    why = None
                fig = None if why else jod["foveated"] - jod[other]
                checks[cid] = _check(fig, op, thr, why)
                if here:
                    entries6[cid].append({"scene": r["scene"], "path": r.get("path"), "gaze": g, "value": fig,
                                          "reason": f"gaze {g}: {why}" if why else None})
            scenes6.append({"scene": r["scene"], "path": r.get("path"), "size": [r["width"], r["height"]],
                            "gaze": g, "at_display_size": here, "jod": jod, "checks": checks})
    t6 = {cid: _target(6, f"{rule}, every scene at {w}x{h} and gaze ({', '.join(GAZE_NAMES)})", op, thr, "min",
                       entries6[cid], reason6)
          for cid, (_, op, thr, rule) in _SECTION6.items()}

    every = list(t5.values()) + list(t6.values())
    summary = {"met": sum(t["met"] for t in every), "missed": sum(t["measured"] and not t["met"] for t in every),
               "not_measured": sum(not t["measured"] for t in every), "all_met": all(t["met"] for t in every)}
    return {"section5": {"targets": t5, "scenes": scenes5},
            "section6": {"targets": t6, "scenes": scenes6, "display_size": [w, h]}, "summary": summary}


def write_gaze_csvs(results: dict, out_dir: str | Path) -> list[Path]:
    """Write every moving gaze as ``out_dir/gaze_moving_<scene>.csv`` (``frame,x,y``, the evaluated
    frames; replay with ``fovden denoise SEQ --gaze-file FILE``) and record each file in its gaze
    block's ``csv`` and ``replay``. Returns the files written."""
    from .sequence import write_gaze_csv

    out = Path(out_dir)
    written: list[Path] = []
    for r in results["sequences"]:
        for g, block in r.get("gazes", {}).items():
            if not block.get("moving"):
                continue
            stem = f"gaze_{g}_{r['scene']}"
            path = out / f"{stem}.csv"
            k = 1
            while path in written:
                path, k = out / f"{stem}_{k}.csv", k + 1
            out.mkdir(parents=True, exist_ok=True)
            write_gaze_csv(path, {t: tuple(xy) for t, xy in enumerate(block["per_frame"])})
            block["csv"] = str(path)
            block["replay"] = f"fovden denoise {r['path']} --out OUT --gaze-file {path}"
            written.append(path)
    return written


def to_json(results: dict):
    """``results`` without tensors, with non-finite floats as None (strict JSON) and int keys as str."""
    if isinstance(results, dict):
        return {str(k): to_json(v) for k, v in results.items() if k != "strip"}
    if isinstance(results, (list, tuple)):
        return [to_json(v) for v in results]
    if isinstance(results, float) and not math.isfinite(results):
        return None
    return results


# ------------------------------------------------------------------------------------ report

def plot_fig3(results: dict, path: str | Path) -> Path:
    """Bar chart like the paper's Fig. 3: per scene (and their mean) the relMSE of layers 1..4,
    test 1 (each layer's own output) next to test 2 (layer 1 downsampled)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [(r["scene"], r["per_layer"]) for r in results["sequences"]]
    if len(groups) > 1:
        groups.append(("mean", results["mean"]["per_layer"]))
    layers = sorted(groups[0][1])
    fig, axes = plt.subplots(1, len(groups), figsize=(3.2 * len(groups) + 0.6, 3.6), squeeze=False)
    x = np.arange(len(layers))
    for ax, (name, pl) in zip(axes[0], groups):
        ax.bar(x - 0.2, [pl[i]["test1"] for i in layers], 0.4, label="test 1: layer output", color="#3b75af")
        ax.bar(x + 0.2, [pl[i]["test2"] for i in layers], 0.4, label="test 2: layer 1 downsampled", color="#ef8636")
        ax.set_xticks(x, [f"layer {i}" for i in layers])
        ax.set_title(name)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("relMSE")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def comparison_strip(frames: Mapping[str, torch.Tensor], path: str | Path, min_width: int = 192) -> Path:
    """PNG of one frame side by side, tone-mapped: noisy | OIDN | SVGF | full | foveated | reference
    (the methods present), each panel labelled (panels narrower than ``min_width`` are enlarged,
    nearest neighbour)."""
    from PIL import Image, ImageDraw

    order = [m for m in METHODS if m in frames] + ["reference"]
    h, w = frames["reference"].shape[-2:]
    k = max(1, math.ceil(min_width / w))
    label_h, gap = 16, 4
    canvas = Image.new("RGB", (len(order) * (w * k + gap) - gap, h * k + label_h), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for j, m in enumerate(order):
        img = Image.fromarray(to_srgb8(frames[m])).resize((w * k, h * k), Image.NEAREST)
        x0 = j * (w * k + gap)
        canvas.paste(img, (x0, label_h))
        draw.text((x0 + 2, 2), METHOD_LABELS.get(m, m), fill=(0, 0, 0))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(path)
    return path


def _layer_table(per_layer: Mapping[int, Mapping[str, float]]) -> list[str]:
    rows = ["| layer | test 1 relMSE | test 2 relMSE | test1 / test2 | within 1.5x |", "|---|---|---|---|---|"]
    for i, v in sorted(per_layer.items()):
        ok = "yes" if v["ratio"] <= RATIO_TARGET else "**no**"
        rows.append(f"| {i} | {_fmt(v['test1'])} | {_fmt(v['test2'])} | {_fmt(v['ratio'], 3)} | {ok} |")
    return rows


_METRIC_COLUMNS = (("relmse", "relMSE"), ("psnr", "PSNR dB"), ("ssim", "SSIM"), ("flip", "FLIP"),
                   ("temporal", "temporal err"), ("temporal_band", "temporal err (bands)"),
                   ("fvvdp_jod", "FovVideoVDP JOD"))


def _metric_table(table: Mapping[str, Mapping[str, float]]) -> list[str]:
    cols = [(k, name) for k, name in _METRIC_COLUMNS if any(k in row for row in table.values())]
    rows = ["| method | " + " | ".join(n for _, n in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for m in METHODS:
        if m in table:
            rows.append(f"| {METHOD_LABELS[m]} | " + " | ".join(_fmt(table[m].get(k)) for k, _ in cols) + " |")
    return rows


def _pass(ok: bool) -> str:
    return "PASS" if ok else "**MISS**"


def _light_table(light: Mapping[str, Mapping]) -> list[str]:
    """Issue 12's light bounds of one sequence: a row per method with PASS / MISS."""
    lo, hi = metrics.ENERGY_RATIO_RANGE
    rows = [f"| method | peak ratio (<= 1) | energy ratio ({lo:g}-{hi:g}) | worst per-frame energy excess "
            f"(<= {metrics.ENERGY_EXCESS_MAX:g}) |", "|---|---|---|---|"]
    for m in METHODS:
        if m in light:
            v = light[m]
            rows.append(f"| {METHOD_LABELS[m]} | {_fmt(v['peak_ratio'], 3)} {_pass(v['peak_pass'])} | "
                        f"{_fmt(v['energy_ratio'], 4)} {_pass(v['energy_pass'])} | "
                        f"{_fmt(v['energy_excess_max'], 4)} {_pass(v['energy_excess_pass'])} |")
    return rows


_LIGHT_NOTE = (f"Light bounds (issue 12), every frame including frame 0: peak ratio = max over pixels, channels "
               f"and frames of out / ({metrics.PEAK_MARGIN:g} (m + {metrics.PEAK_REF_FRACTION:g} mean_ref)), m = "
               f"the largest noisy-input value within {metrics.PEAK_RADIUS} px in the frame or the previous one, "
               "mean_ref = the frame's mean reference radiance; energy ratio = mean(out) / mean(ref) over the "
               "sequence; energy excess = |mean_out / mean_ref - 1| - |mean_noisy / mean_ref - 1| per frame, "
               "its maximum over frames.")


def _status(t: Mapping) -> str:
    if t["met"]:
        return "MET"
    return "**MISSED**" if t["measured"] else f"not measured ({t['reason']})"


_TARGET_LABELS = {
    "relmse_vs_oidn_mean": "relMSE full / OIDN, mean of scenes",
    "relmse_vs_oidn_max": "relMSE full / OIDN, worst scene",
    "fvvdp_vs_oidn_mean": "JOD full - OIDN (gaze centre), mean of scenes",
    "temporal_vs_oidn_mean": "temporal error full / OIDN, mean of scenes",
    "fvvdp_vs_svgf_every_scene": "JOD full - SVGF (gaze centre), worst scene",
    "relmse_vs_svgf_every_scene": "relMSE full / SVGF, worst scene",
    "per_layer_fig3": "per-layer test 1 / test 2 (Fig. 3), worst layer and scene",
    "foveated_vs_full": "JOD foveated - full, worst scene and gaze",
    "foveated_vs_noisy": "JOD foveated - noisy, worst scene and gaze",
    "foveated_vs_svgf": "JOD foveated - SVGF, worst scene and gaze",
}


def _targets_section(targets: Mapping) -> list[str]:
    """report.md's issue 12 targets: the verdict table, section 5 per scene, section 6 per scene and gaze."""
    s5, s6 = targets["section5"], targets["section6"]
    w, h = s6["display_size"]
    sm = targets["summary"]
    lines = ["## Issue 12 targets (sections 5 and 6)", "",
             f"{sm['met']} met, {sm['missed']} missed, {sm['not_measured']} not measured. Section 5 judges the full "
             "output on every scene given (the issue asks for its `val-real` set at 1 spp); section 6 the foveated "
             f"output with FovVideoVDP fixated where the denoiser had the gaze, on the scenes at the display size "
             f"{w}x{h} only, at each of {', '.join(GAZE_NAMES)} (`{_GAZE_ADVICE}`). A target whose figures were not "
             "all measured is never met.", "",
             "| section | target | figure | threshold | status |", "|---|---|---|---|---|"]
    for sec, block in ((5, s5), (6, s6)):
        for tid, t in block["targets"].items():
            lines.append(f"| {sec} | {_TARGET_LABELS.get(tid, tid)} | {_fmt(t['figure'], 3)} | {t['op']} "
                         f"{t['threshold']:g} | {_status(t)} |")
    lines += ["", "Section 5 per scene (full output; JOD with the gaze at the centre):", "",
              "| scene | size | relMSE full / OIDN | JOD full - OIDN | temporal full / OIDN | JOD full - SVGF | "
              "relMSE full / SVGF |", "|---|---|---|---|---|---|---|"]
    for row in s5["scenes"]:
        lines.append(f"| {row['scene']} | {row['size'][0]}x{row['size'][1]} | {_fmt(row['relmse_ratio_oidn'], 3)} | "
                     f"{_fmt(row['jod_diff_oidn'], 3)} | {_fmt(row['temporal_ratio_oidn'], 3)} | "
                     f"{_fmt(row['jod_diff_svgf'], 3)} | {_fmt(row['relmse_ratio_svgf'], 3)} |")
    lines += [""]
    if s6["scenes"]:
        lines += ["Section 6 per scene and gaze (FovVideoVDP JOD, fixated at the gaze):", "",
                  f"| scene | size | gaze | foveated | full | noisy | SVGF | OIDN | foveated - full (>= {FOV_VS_FULL_MIN:g}) "
                  f"| foveated - noisy (>= {FOV_VS_NOISY_MIN:g}) | foveated - SVGF (> {FOV_VS_SVGF_MIN:g}) |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for row in s6["scenes"]:
            j = row["jod"]
            cells = []
            for cid in _SECTION6:
                c = row["checks"][cid]
                cells.append(f"{_fmt(c['figure'], 3)} {'MET' if c['met'] else '**MISSED**'}" if c["measured"]
                             else "not measured")
            size = f"{row['size'][0]}x{row['size'][1]}" + ("" if row["at_display_size"] else " (not counted)")
            lines.append(f"| {row['scene']} | {size} | {row['gaze']} | "
                         + " | ".join(_fmt(j[m], 3) for m in ("foveated", "full", "noisy", "svgf", "oidn"))
                         + " | " + " | ".join(cells) + " |")
        lines += [""]
    return lines


def _gaze_table(r: Mapping) -> list[str]:
    """Per gaze of one sequence: the foveated output's metrics and light bounds."""
    rows = ["Foveated output per gaze (each with its own denoiser history; FovVideoVDP in the section 6 table):", "",
            "| gaze | path | relMSE | PSNR dB | SSIM | FLIP | temporal err | temporal err (bands) | peak ratio | "
            "energy ratio | ms |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for g, b in r["gazes"].items():
        m, lb = b["metrics"]["foveated"], b["light"]["foveated"]
        where = b["description"] + (f" (`{Path(b['csv']).name}`)" if b.get("csv") else "")
        where += " (= primary gaze)" if b["same_as_primary"] else ""
        rows.append(f"| {g} | {where} | {_fmt(m['relmse'])} | {_fmt(m['psnr'])} | {_fmt(m['ssim'])} | "
                    f"{_fmt(m['flip'])} | {_fmt(m['temporal'])} | {_fmt(m['temporal_band'])} | "
                    f"{_fmt(lb['peak_ratio'], 3)} {_pass(lb['peak_pass'])} | {_fmt(lb['energy_ratio'], 4)} "
                    f"{_pass(lb['energy_pass'])} | {_fmt(b['median_ms'], 1)} |")
    return rows


def write_report(results: dict, out_dir: str | Path) -> dict[str, Path]:
    """Write ``out_dir/report.md``, ``fig3_layers.png`` and ``comparison.png`` (first sequence's
    comparison frame; further sequences get ``comparison_<k>.png``), and each moving gaze as a
    CSV (:func:`write_gaze_csvs`, which records the files in ``results``). Returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"report": out / "report.md", "fig3": plot_fig3(results, out / "fig3_layers.png")}
    for k, path in enumerate(write_gaze_csvs(results, out)):
        paths[f"gaze{k}"] = path
    lines = ["# fovden eval", "",
             f"Weights: `{results['weights']}`; device: {results['device']}; foveated halo: "
             f"{results.get('halo')} px; fused CPU kernels: {results.get('fused_kernels')}; "
             f"history: {results.get('history', 'float32')}. ",
             "Metrics: relMSE on linear HDR radiance (eps 0.01); PSNR, SSIM, FLIP, temporal error and "
             "FovVideoVDP on the tone-mapped sRGB frames (`fovden.tonemap`). Temporal error: MSE between the "
             "output's and the reference's warped frame-to-frame differences, outside disocclusions; "
             "'(bands)': only pixels inside a foveation fade band (0 < w_i < 1) in the frame or its predecessor.",
             "", _LIGHT_NOTE, ""]
    d = results["display"]
    fv = next((r["fvvdp"] for r in results["sequences"] if r.get("fvvdp")), None)
    geometry = f"frames fill the width of a {d['width_cm']:g} cm display seen from {d['distance_cm']:g} cm"
    if fv:
        lines += [f"FovVideoVDP: foveated at the per-frame gaze; geometry: {geometry}; photometry: pyfvvdp "
                  f"`{fv['display']}` ({fv['display_description'].split(', seen from')[0]}).", ""]
    else:
        lines += ["FovVideoVDP: not run (--no-fvvdp).", ""]
    if results.get("targets"):
        lines += _targets_section(results["targets"])
    t = results["target"]
    verdict = "**holds**" if t["holds"] else "**missed**"
    lines += ["## Per-layer quality (paper Fig. 3)", "",
              "Test 1: each layer's own output (full-mode run) vs the reference downsampled to the layer; "
              "test 2: layer 1's output downsampled to the layer vs the same.", "",
              f"Target (issue 6): {t['rule']}: {verdict}."]
    lines += [f"- miss: {m['scene']} layer {m['layer']}: ratio {_fmt(m['ratio'], 3)}" for m in t["misses"]]
    lines += ["", "![Fig. 3](fig3_layers.png)", ""]
    for k, r in enumerate(results["sequences"]):
        lines += [f"### {r['scene']}", "", f"`{r['path']}`, {r['width']}x{r['height']}, {r['frames']} frames, "
                  f"gaze: {r['gaze']}" + (" (moving)" if r["gaze_moving"] else " (static)")
                  + (f"; colour and reference scaled by {r['exposure']:g} (--exposure)"
                     if r.get("exposure", 1.0) != 1.0 else ""), ""]
        lines += _layer_table(r["per_layer"]) + [""]
        lines += _metric_table(r["metrics"]) + [""]
        if r.get("light"):
            lines += _light_table(r["light"]) + [""]
        if r.get("gazes"):
            lines += _gaze_table(r) + [""]
        if r["median_ms"]:
            lines += ["Median ms per frame during eval (not a benchmark, see `fovden bench`): "
                      + ", ".join(f"{METHOD_LABELS[m]} {v:.1f}" for m, v in r["median_ms"].items()), ""]
        if r.get("strip"):
            name = "comparison.png" if k == 0 else f"comparison_{k}.png"
            paths[f"strip{k}"] = comparison_strip(r["strip"], out / name)
            panels = [m for m in METHODS if m in r["strip"]] + ["reference"]
            lines += [f"Frame {r['strip_frame']}: " + " | ".join(STRIP_LABELS.get(m, m) for m in panels), "",
                      f"![comparison]({name})", ""]
    if len(results["sequences"]) > 1:
        lines += ["## Mean over scenes", ""] + _layer_table(results["mean"]["per_layer"]) + [""]
        lines += _metric_table(results["mean"]["metrics"]) + [""]
        if results["mean"].get("light"):
            lines += ["Light bounds over the scenes (worst scene):", "",
                      "| method | peak ratio | energy ratio range | energy excess | every scene passes |",
                      "|---|---|---|---|---|"]
            for m in METHODS:
                v = results["mean"]["light"].get(m)
                if v:
                    lines.append(f"| {METHOD_LABELS[m]} | {_fmt(v['peak_ratio_max'], 3)} | "
                                 f"{_fmt(v['energy_ratio_min'], 4)}-{_fmt(v['energy_ratio_max'], 4)} | "
                                 f"{_fmt(v['energy_excess_max'], 4)} | {'yes' if v['all_pass'] else '**no**'} |")
            lines += [""]
    paths["report"].write_text("\n".join(lines))
    return paths
