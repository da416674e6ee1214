"""``fovden bench``: frame times of full vs foveated denoising, against Intel Open Image Denoise.

What is timed (issue #6): one whole denoising step on in-memory tensors, as an engine would
call it - :class:`fovden.infer.FoveatedDenoiser` ``__call__`` (warp of the history, features,
pyramid, every UNet, compositing), without file I/O or input generation. The denoiser is
called on consecutive frames of one synthetic sequence (:mod:`fovden.synthetic`, scene
``"pan"``) so the temporal (warp) path runs; each mode (full, foveated centre, foveated corner)
has its own history, and the modes are interleaved frame by frame so that drift in a shared
machine's speed affects them alike. OIDN
(:class:`fovden.baselines.oidn.OIDNDenoiser`) is timed on the same frames, device and run, at
qualities ``fast``, ``balanced``, ``high``, and so is SVGF (Schied et al. 2017,
:class:`fovden.baselines.svgf.SVGFDenoiser`, PyTorch on the same device; mode ``svgf``), on
consecutive frames so that its temporal accumulation runs.

Reported per mode: the median wall time per frame after ``warmup`` frames (and the median of
each stage of :attr:`DenoiseResult.timings_ms`), the speed-ups, the pixel-count bound on the
speed-up (whole-layer pixels / pixels the UNets ran on, halos included) next to the bound
without halos (:meth:`FoveationLayout.speedup_bound`), thread count and peak memory.
"""

from __future__ import annotations

import math
import platform
import resource
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch

from . import kernels
from .boxes import box_area
from .errors import FovdenError
from .foveation import Display, layer_size, parse_display
from .infer import DenoiseResult, FoveatedDenoiser
from .runtime import allocator_status
from .synthetic import synthetic_frame

#: Issue #6's targets (1920x1080, this machine's CPU).
TARGET_SPEEDUP_CENTRE = 6.0    # full / foveated, gaze at the centre (paper's worst case; paper: 4.8x)
TARGET_SPEEDUP_CORNER = 15.0   # full / foveated, gaze at (0, 0) (paper: 7.1x)
TARGET_OIDN_FRACTION = 0.25    # foveated time <= a quarter of OIDN "fast"

OIDN_QUALITIES = ("fast", "balanced", "high")
STAGES = ("prepare", "layer4", "layer3", "layer2", "layer1", "composite")


@dataclass
class BenchConfig:
    """Settings of one benchmark run.

    Attributes:
        width, height: frame size in pixels (the issue's targets are for 1920x1080).
        device: "cpu" or "cuda".
        frames: timed frames per mode (the median is reported).
        warmup: untimed frames per mode before those (allocator, caches, oneDNN kernels).
        weights: checkpoint path; None = the shipped weights, or a randomly initialised
            network if none are shipped (frame time does not depend on weight values).
        threads: intra-op threads for torch and OIDN; None = library defaults.
        oidn: also time OIDN at every quality.
        svgf: also time the SVGF baseline.
        seed: seed of the synthetic sequence and of a random network.
        fused: use the fused CPU kernels (:mod:`fovden.kernels`) for the per-frame fixed work;
            False times the PyTorch reference path.
        halo: context pixels around the finer layers' regions (None: the network's, exact).
        half_history: keep the temporal history in float16 (the denoiser's default).
        display: the display the frames fill the width of; sets the layer radii (the paper's).
        runtimes: what runs the UNets (:data:`fovden.runtimes.RUNTIMES`); the first is the one
            the targets are judged on, each further one adds its own full and foveated modes
            (``full@onnxruntime``, ...), interleaved frame by frame with the first's.
        moving_gaze: also time a foveated mode whose gaze follows the ``moving`` path of
            ``fovden eval`` (:func:`fovden.evaluate.moving_gaze_path`, 30 fps), so the crop
            shapes change every frame (what re-planning costs each runtime).
        sky: fraction of every frame's rows, from the top, made escaped rays (:func:`bench_frame`),
            so that the surface-domain mask (``NetworkConfig.domain_mask``) is timed: the synthetic
            scene has no sky, and a frame of ordinary surfaces only skips the mask.
    """

    width: int = 1920
    height: int = 1080
    device: str = "cpu"
    frames: int = 10
    warmup: int = 2
    weights: str | None = None
    threads: int | None = None
    oidn: bool = True
    svgf: bool = True
    seed: int = 0
    fused: bool = True
    halo: int | None = None
    half_history: bool = True
    display: Display = field(default_factory=Display)
    runtimes: tuple[str, ...] = ("torch",)
    moving_gaze: bool = False
    sky: float = 0.0

    def __post_init__(self) -> None:
        from .runtimes import RUNTIMES

        self.display = parse_display(self.display)   # a Display or a --display spec string
        self.runtimes = tuple(self.runtimes) or ("torch",)
        bad = [r for r in self.runtimes if r not in RUNTIMES]
        if bad or len(set(self.runtimes)) != len(self.runtimes):
            raise FovdenError(f"--backend {','.join(self.runtimes)}: each of {', '.join(RUNTIMES)} at most once")
        if self.width < 16 or self.height < 16:
            raise FovdenError(f"bench frame size {self.width}x{self.height} is too small; use at least 16x16")
        if self.frames < 1 or self.warmup < 0:
            raise FovdenError(f"bench needs --frames >= 1 and --warmup >= 0 (got {self.frames}, {self.warmup})")
        if self.threads is not None and self.threads < 1:
            raise FovdenError(f"--threads must be >= 1 (got {self.threads})")
        if not 0.0 <= self.sky <= 1.0:
            raise FovdenError(f"--sky must be a fraction of the rows in [0, 1] (got {self.sky})")


#: Radiance of :func:`bench_frame`'s sky (a bright overcast sky against the scene's ~1).
SKY_RADIANCE = 4.0


def bench_frame(cfg: BenchConfig, t: int, device: torch.device) -> dict[str, torch.Tensor]:
    """Frame ``t`` of the benchmark's synthetic sequence (:func:`fovden.synthetic.synthetic_frame`,
    scene "pan"), with the top ``cfg.sky`` of its rows escaped rays: depth, albedo and normal 0,
    colour :data:`SKY_RADIANCE` (as the sequence format writes a miss)."""
    frame = synthetic_frame(cfg.width, cfg.height, t, cfg.seed, scene="pan", device=device)
    rows = int(round(cfg.sky * cfg.height))
    if rows:
        for name in ("depth", "albedo", "normal"):
            frame[name][..., :rows, :] = 0.0
        frame["color"][..., :rows, :] = SKY_RADIANCE
    return frame


@dataclass
class ModeResult:
    """Timings of one mode (a denoiser configuration) over the timed frames.

    Attributes:
        name: "full", "foveated-centre", "foveated-corner", "oidn-fast", ..., "svgf"
        median_ms, min_ms, max_ms: wall time per frame (ms) over the timed frames.
        frames: number of timed frames.
        stages_ms: median of each ``timings_ms`` stage (fovden modes only); "other" is the
            median of total minus the stages (work outside the named stages).
        whole_px: sum over layers of whole-layer pixel counts (fovden modes).
        computed_px: sum over layers of the pixels the UNets ran on (halos included).
        core_bound: :meth:`FoveationLayout.speedup_bound` (no halos), foveated modes only.
        peak_mem_mb: CUDA: peak allocated memory of this mode; CPU: process peak RSS so far.
        gaze: gaze point (pixels) of a foveated mode.
        times_ms: wall ms of each timed frame, in frame order (the fovden modes are timed
            interleaved, so index t of two of them was measured within one cycle of frames).
    """

    name: str
    median_ms: float
    min_ms: float
    max_ms: float
    frames: int
    stages_ms: dict[str, float] = field(default_factory=dict)
    whole_px: int | None = None
    computed_px: int | None = None
    core_bound: float | None = None
    peak_mem_mb: float | None = None
    gaze: tuple[float, float] | None = None
    times_ms: list[float] = field(default_factory=list)

    @property
    def halo_bound(self) -> float | None:
        """Pixel-count bound on the speed-up with halos: whole / computed pixels."""
        if self.whole_px is None or not self.computed_px:
            return None
        return self.whole_px / self.computed_px


@dataclass
class Target:
    """One of issue #6's targets and whether this run met it."""

    name: str
    value: float
    goal: str
    passed: bool


@dataclass
class BenchResult:
    """Everything one ``fovden bench`` run measured."""

    config: BenchConfig
    machine: dict[str, Any]
    weights: str
    modes: dict[str, ModeResult]
    targets: list[Target]

    def speedup(self, num: str, den: str) -> float | None:
        """``modes[num].median_ms / modes[den].median_ms`` (None if either is missing)."""
        a, b = self.modes.get(num), self.modes.get(den)
        return None if a is None or b is None else a.median_ms / b.median_ms

    def paired_speedup(self, num: str, den: str) -> float | None:
        """The median over frames t of ``modes[num].times_ms[t] / modes[den].times_ms[t]``: each ratio
        of two frames timed within one interleaved cycle (seconds apart), so a machine whose speed
        drifts over minutes (a shared VM: 2x within a session here) moves both alike; the ratio of
        medians (:meth:`speedup`) mixes frames of different phases. None if either mode is missing
        or their frame counts differ."""
        a, b = self.modes.get(num), self.modes.get(den)
        if a is None or b is None or not a.times_ms or len(a.times_ms) != len(b.times_ms):
            return None
        return statistics.median(x / y for x, y in zip(a.times_ms, b.times_ms))

    def to_dict(self) -> dict[str, Any]:
        modes = {}
        for name, m in self.modes.items():
            d = asdict(m)
            d["halo_bound"] = m.halo_bound
            modes[name] = d
        return {
            "config": asdict(self.config),
            "machine": self.machine,
            "weights": self.weights,
            "modes": modes,
            "speedups": {
                "full_over_foveated_centre": self.speedup("full", "foveated-centre"),
                "full_over_foveated_corner": self.speedup("full", "foveated-corner"),
                "oidn_fast_over_foveated_centre": self.speedup("oidn-fast", "foveated-centre"),
                "oidn_fast_over_foveated_corner": self.speedup("oidn-fast", "foveated-corner"),
                "svgf_over_foveated_centre": self.speedup("svgf", "foveated-centre"),
                "svgf_over_foveated_corner": self.speedup("svgf", "foveated-corner"),
            },
            "speedups_paired": {
                "full_over_foveated_centre": self.paired_speedup("full", "foveated-centre"),
                "full_over_foveated_corner": self.paired_speedup("full", "foveated-corner"),
            },
            "targets": [asdict(t) for t in self.targets],
        }


# ---------------------------------------------------------------------------------- timing

def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_mem_mb(device: torch.device) -> float:
    """CUDA: peak allocated since the last reset; CPU: process peak RSS (Linux ru_maxrss is KiB)."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def _time_mode(step: Callable[[dict[str, torch.Tensor]], Any], cfg: BenchConfig,
               device: torch.device) -> list[float]:
    """Run ``step`` on ``warmup + frames`` consecutive frames; wall ms of the timed ones.

    Input generation is outside the timed region; CUDA is synchronised before and after.
    """
    times = []
    for t in range(cfg.warmup + cfg.frames):
        frame = bench_frame(cfg, t, device)
        _sync(device)
        t0 = time.perf_counter()
        out = step(frame)
        _sync(device)
        ms = (time.perf_counter() - t0) * 1000.0
        if t >= cfg.warmup:
            times.append(ms)
        del frame, out
    return times


def _time_interleaved(steps: dict[str, Callable[[dict[str, torch.Tensor]], Any]], cfg: BenchConfig,
                      device: torch.device) -> dict[str, list[float]]:
    """Like :func:`_time_mode` for several modes at once, interleaved frame by frame.

    Every frame is generated once and handed to each mode in turn, the order rotating by one
    mode per frame, so a slow phase of a shared machine (this VM's frame times drift by 10-20 %
    over a minute) hits every mode alike instead of biasing the ratios between them.
    """
    names = list(steps)
    times: dict[str, list[float]] = {n: [] for n in names}
    for t in range(cfg.warmup + cfg.frames):
        frame = bench_frame(cfg, t, device)
        k = t % len(names)
        for name in names[k:] + names[:k]:
            _sync(device)
            t0 = time.perf_counter()
            out = steps[name](frame)
            _sync(device)
            ms = (time.perf_counter() - t0) * 1000.0
            if t >= cfg.warmup:
                times[name].append(ms)
            del out
        del frame
    return times


#: A mode's gaze: fixed (x, y), one per frame (warm-up included), or None (full mode).
Gaze = tuple[float, float] | list[tuple[float, float]] | None


def _fovden_modes(plan: list[tuple[str, Gaze, bool, str]], den: FoveatedDenoiser,
                  cfg: BenchConfig, device: torch.device) -> dict[str, ModeResult]:
    """Time the fovden denoiser in every mode of ``plan`` (name, gaze, full, runtime), interleaved.

    Each mode has its own :class:`FoveatedDenoiser` (sharing ``den``'s network) so each keeps
    its own history; only the stats of each output are kept, not the tensors. A gaze that is a
    list is per frame (warm-up frames included).
    """
    _reset_peak(device)
    # every layer's whole pixel count, including layers a foveated frame skips entirely
    whole = sum(math.prod(layer_size(cfg.width, cfg.height, i)) for i in range(1, den.model.n_scales + 1))
    stats: dict[str, list[tuple[dict[str, float], int, int, float | None]]] = {}
    steps = {}
    for name, gaze, full, runtime in plan:
        d = FoveatedDenoiser(model=den.model, display=den.display, device=den.device, full=full,
                             band=den.band, channels_last=den.channels_last, fused=den.fused, halo=den.halo,
                             half_history=den.half_history, sanitize=den.sanitize, runtime=runtime)
        stats[name] = []

        def step(frame, d=d, gaze=gaze, rows=stats[name]):
            g = gaze[len(rows)] if isinstance(gaze, list) else gaze
            res: DenoiseResult = d(frame, gaze=g)
            computed = sum(box_area(lr.computed) for lr in res.layers.values())
            bound = res.layout.speedup_bound() if res.layout is not None else None
            rows.append((dict(res.timings_ms), whole, computed, bound))
            return None
        steps[name] = step
    times = _time_interleaved(steps, cfg, device)
    out = {}
    for name, gaze, _, _ in plan:
        st = stats[name][cfg.warmup:]
        stages = {}
        for s in STAGES:
            vals = [row[0][s] for row in st if s in row[0]]
            if vals:
                stages[s] = statistics.median(vals)
        stages["other"] = statistics.median([row[0]["total"] - sum(row[0].get(s, 0.0) for s in STAGES) for row in st])
        stages["total"] = statistics.median([row[0]["total"] for row in st])
        tm = times[name]
        out[name] = ModeResult(name, statistics.median(tm), min(tm), max(tm), len(tm), stages,
                               whole_px=st[-1][1], computed_px=st[-1][2], core_bound=st[-1][3],
                               peak_mem_mb=_peak_mem_mb(device),
                               gaze=None if isinstance(gaze, list) else gaze, times_ms=list(tm))
    return out


def _oidn_mode(quality: str, cfg: BenchConfig, device: torch.device) -> ModeResult:
    from .baselines.oidn import OIDNDenoiser

    _reset_peak(device)
    with OIDNDenoiser(quality=quality, device=device, num_threads=cfg.threads) as oidn:
        times = _time_mode(lambda f: oidn(f["color"], f["albedo"], f["normal"]), cfg, device)
    return ModeResult(f"oidn-{quality}", statistics.median(times), min(times), max(times), len(times),
                      peak_mem_mb=_peak_mem_mb(device), times_ms=list(times))


def _svgf_mode(cfg: BenchConfig, device: torch.device) -> ModeResult:
    """SVGF on ``warmup + frames`` consecutive frames (one history), the median of the timed ones."""
    from .baselines.svgf import SVGFDenoiser

    _reset_peak(device)
    svgf = SVGFDenoiser()
    times = _time_mode(svgf, cfg, device)
    return ModeResult("svgf", statistics.median(times), min(times), max(times), len(times),
                      peak_mem_mb=_peak_mem_mb(device), times_ms=list(times))


# ---------------------------------------------------------------------------------- the run

def make_denoiser(cfg: BenchConfig, device: torch.device, log: Callable[[str], None]) -> tuple[FoveatedDenoiser, str]:
    """The denoiser to time, and a description of its weights (shipped, file, or random)."""
    from .model import MultiScaleDenoiser
    from .model.network import default_weights_path

    # sanitize=False: the frames are clean, as `fovden denoise` has them after reading (read_frame
    # sanitises), and the benchmark times what `fovden denoise` runs
    opts = dict(device=device, display=cfg.display, fused=cfg.fused, halo=cfg.halo, half_history=cfg.half_history, sanitize=False)
    if cfg.weights is not None:
        return FoveatedDenoiser(weights=cfg.weights, **opts), str(cfg.weights)
    path = default_weights_path()
    if path.is_file():
        return FoveatedDenoiser(**opts), f"shipped ({path.name})"
    log(f"note: no shipped weights at {path}; timing a randomly initialised MultiScaleDenoiser "
        "(frame time does not depend on weight values)")
    torch.manual_seed(cfg.seed)
    return FoveatedDenoiser(model=MultiScaleDenoiser(), **opts), "random init (no shipped weights)"


def machine_info(device: torch.device) -> dict[str, Any]:
    """CPU / GPU, core and thread counts, library versions and load average of this run."""
    import os

    info: dict[str, Any] = {
        "cpu": _cpu_model(),
        "logical_cpus": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "allocator": allocator_status(),
    }
    try:
        from importlib.metadata import PackageNotFoundError, version

        info["pyoidn"] = version("pyoidn")
    except PackageNotFoundError:
        info["pyoidn"] = None
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def evaluate_targets(modes: dict[str, ModeResult]) -> list[Target]:
    """Issue #6's three speed targets, for the modes that were measured."""
    out = []
    full, cen, cor, fast = (modes.get(k) for k in ("full", "foveated-centre", "foveated-corner", "oidn-fast"))
    if full and cen:
        v = full.median_ms / cen.median_ms
        out.append(Target("speedup full/foveated, gaze centre", v, f">= {TARGET_SPEEDUP_CENTRE:g}x",
                          v >= TARGET_SPEEDUP_CENTRE))
    if full and cor:
        v = full.median_ms / cor.median_ms
        out.append(Target("speedup full/foveated, gaze corner", v, f">= {TARGET_SPEEDUP_CORNER:g}x",
                          v >= TARGET_SPEEDUP_CORNER))
    if fast and cen:
        v = cen.median_ms / fast.median_ms
        out.append(Target("foveated (centre) / OIDN fast time", v, f"<= {TARGET_OIDN_FRACTION:g}",
                          v <= TARGET_OIDN_FRACTION))
    return out


def run_bench(cfg: BenchConfig, log: Callable[[str], None] = print) -> BenchResult:
    """Time full, foveated (gaze centre and corner), OIDN (fast/balanced/high) and SVGF on one device.

    Args:
        cfg: the run's settings.
        log: progress lines (one per mode).

    Returns:
        :class:`BenchResult`; nothing is written.
    """
    device = torch.device(cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise FovdenError("bench --device cuda was asked for but this PyTorch build sees no CUDA GPU")
    threads_before = torch.get_num_threads()
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    try:
        return _run_modes(cfg, device, log)
    finally:
        torch.set_num_threads(threads_before)


def bench_plan(cfg: BenchConfig) -> list[tuple[str, Gaze, bool, str]]:
    """The fovden modes to time, ``(name, gaze, full, runtime)``: full, foveated at the centre and
    the corner (and along the moving path with ``moving_gaze``) for each runtime; the first
    runtime's modes have the plain names the targets use, later ones ``name@runtime``."""
    from .evaluate import moving_gaze_path

    w, h = cfg.width, cfg.height
    base = [("full", None, True), ("foveated-centre", (w / 2.0, h / 2.0), False),
            ("foveated-corner", (0.0, 0.0), False)]
    if cfg.moving_gaze:
        base.append(("foveated-moving", moving_gaze_path(w, h, cfg.warmup + cfg.frames, 30.0), False))
    return [(name if k == 0 else f"{name}@{rt}", gaze, full, rt)
            for k, rt in enumerate(cfg.runtimes) for name, gaze, full in base]


def _runtime_versions(runtimes: tuple[str, ...]) -> dict[str, str]:
    """Each runtime's library version (what the timings were measured with)."""
    out = {}
    for rt in runtimes:
        module = {"torch": "torch", "onnxruntime": "onnxruntime"}.get(rt, "openvino")
        try:
            out[rt] = __import__(module).__version__.split("-")[0]
        except ImportError:
            out[rt] = "not installed"
    return out


def _run_modes(cfg: BenchConfig, device: torch.device, log: Callable[[str], None]) -> BenchResult:
    machine = machine_info(device)            # load average before the run
    den, weights = make_denoiser(cfg, device, log)
    if device.type != "cpu":
        machine["fused_kernels"] = "n/a (CPU only; PyTorch ops on this device)"
    elif cfg.fused:
        machine["fused_kernels"] = kernels.status()
    else:
        machine["fused_kernels"] = "off (--no-fused: PyTorch reference path)"
    if cfg.fused and not den.fused and device.type == "cpu":
        log(f"note: fused kernels {kernels.status()}; timing the PyTorch reference path")
    machine["halo"] = den.halo
    machine["history"] = str(den.history_dtype).removeprefix("torch.")
    machine["runtimes"] = _runtime_versions(cfg.runtimes)
    plan = bench_plan(cfg)
    log(f"timing {', '.join(p[0] for p in plan)} at {cfg.width}x{cfg.height}, interleaved frame by frame "
        f"({cfg.warmup} warm-up + {cfg.frames} frames each)")
    modes: dict[str, ModeResult] = _fovden_modes(plan, den, cfg, device)
    for name in modes:
        log(f"  {name}: median {modes[name].median_ms:.1f} ms")
    if cfg.oidn:
        for q in OIDN_QUALITIES:
            log(f"timing oidn-{q}")
            modes[f"oidn-{q}"] = _oidn_mode(q, cfg, device)
            log(f"  median {modes[f'oidn-{q}'].median_ms:.1f} ms")
    if cfg.svgf:
        log("timing svgf")
        modes["svgf"] = _svgf_mode(cfg, device)
        log(f"  median {modes['svgf'].median_ms:.1f} ms")
    machine["load_average_after"] = machine_info(device)["load_average"]
    return BenchResult(cfg, machine, weights, modes, evaluate_targets(modes))


# ---------------------------------------------------------------------------------- report

def _load(avg: list[float] | None) -> str:
    return "n/a" if avg is None else "/".join(f"{v:.2f}" for v in avg)


def _runtime_table(res: BenchResult) -> list[str]:
    """With several ``--backend`` runtimes: each mode's median ms per runtime and its ratio to the first's."""
    runtimes = res.config.runtimes
    if len(runtimes) < 2:
        return []
    first = runtimes[0]
    names = [n for n in res.modes if n.startswith(("full", "foveated")) and "@" not in n]
    versions = res.machine.get("runtimes", {})
    lines = ["", "UNet runtimes (`--backend`), median ms per frame, and the ratio to "
             f"{first} (the rest of the frame is the same code for all):", "",
             "| mode | " + " | ".join(f"{r} {versions.get(r, '')}".strip() for r in runtimes) + " |",
             "|---|" + "---:|" * len(runtimes)]
    for n in names:
        base = res.modes[n].median_ms
        cells = []
        for k, r in enumerate(runtimes):
            m = res.modes.get(n if k == 0 else f"{n}@{r}")
            cells.append("-" if m is None else f"{m.median_ms:.1f} ({base / m.median_ms:.2f}x)" if k else f"{base:.1f}")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def format_report(res: BenchResult) -> str:
    """Markdown tables: frame times, per-stage shares, bounds, targets."""
    m, cfg = res.modes, res.config
    lines = [f"fovden bench: {cfg.width}x{cfg.height} on {cfg.device} ({res.machine['cpu']}"
             + (f", {res.machine['gpu']}" if "gpu" in res.machine else "")
             + f"), torch {res.machine['torch']}, {res.machine['torch_threads']} threads, "
             f"weights: {res.weights}; fused CPU kernels: {res.machine.get('fused_kernels', 'n/a')}; "
             f"allocator: {res.machine.get('allocator', 'n/a')}; halo: {res.machine.get('halo', 'n/a')} px; "
             f"history: {res.machine.get('history', 'float32')}; "
             f"median of {cfg.frames} frames after {cfg.warmup} warm-up; "
             f"load average (1/5/15 min) before {_load(res.machine.get('load_average'))}, "
             f"after {_load(res.machine.get('load_average_after'))}", ""]
    lines += ["| mode | median ms | min ms | max ms | speed-up vs full | OIDN fast / mode | "
              "pixel bound (halos) | pixel bound (no halos) | peak mem MB |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    full, fast = m.get("full"), m.get("oidn-fast")
    for r in m.values():
        sp = f"{full.median_ms / r.median_ms:.2f}x" if full else "-"
        vo = f"{fast.median_ms / r.median_ms:.2f}x" if fast else "-"
        hb = f"{r.halo_bound:.2f}x" if r.halo_bound is not None else "-"
        cb = f"{r.core_bound:.2f}x" if r.core_bound is not None else "-"
        mem = f"{r.peak_mem_mb:.0f}" if r.peak_mem_mb is not None else "-"
        lines.append(f"| {r.name} | {r.median_ms:.1f} | {r.min_ms:.1f} | {r.max_ms:.1f} | {sp} | {vo} | "
                     f"{hb} | {cb} | {mem} |")
    stage_modes = [r for r in m.values() if r.stages_ms]
    if stage_modes:
        cols = list(STAGES) + ["other"]
        lines += ["", "Median ms per stage of the denoiser's own timings_ms (share of its total); "
                  "'other' = total minus the named stages:", "",
                  "| mode | " + " | ".join(cols) + " | total |", "|---|" + "---:|" * (len(cols) + 1)]
        for r in stage_modes:
            tot = r.stages_ms["total"]
            cells = [f"{r.stages_ms[c]:.1f} ({100 * r.stages_ms[c] / tot:.0f}%)" if c in r.stages_ms else "-"
                     for c in cols]
            lines.append(f"| {r.name} | " + " | ".join(cells) + f" | {tot:.1f} |")
    paired = [(n, res.paired_speedup("full", n)) for n in ("foveated-centre", "foveated-corner")]
    paired = [(n, v) for n, v in paired if v is not None]
    if paired:
        lines += ["", "Speed-up over full as the median of per-frame ratios (full and foveated frames of one "
                  "interleaved cycle, seconds apart; robust to a machine whose speed drifts): "
                  + ", ".join(f"{n} {v:.2f}x" for n, v in paired)]
    lines += _runtime_table(res)
    if res.targets:
        lines += ["", "| target (issue #6) | measured | goal | result |", "|---|---:|---|---|"]
        for t in res.targets:
            val = f"{t.value:.2f}x" if "speedup" in t.name else f"{t.value:.3f}"
            lines.append(f"| {t.name} | {val} | {t.goal} | {'PASS' if t.passed else 'MISS'} |")
    return "\n".join(lines)
