"""A/B timing of two builds of the fused kernels, in one process, alternating call by call.

This VM's speed drifts 10-20 % within a minute, more than most kernel changes are worth, so two
builds are compared by loading both (``torch.utils.cpp_extension.load`` under distinct names) and
timing them alternately on the same frame: the two passes of a foveated frame at 1080p -
``prepare`` (warp, validity, features, pyramid) and ``composite_finish`` (composite, expm1,
re-modulation, history) - with the shipped network's layer results in between held fixed.

Usage::

    .venv/bin/python scripts/kernel_ab.py OLD.cpp NEW.cpp [--gaze corner|centre|full] [--calls 60]
    .venv/bin/python scripts/kernel_ab.py src/fovden/kernels/fused.cpp src/fovden/kernels/fused.cpp:NO_EXPM1

``SRC:DEF1,DEF2`` compiles SRC with ``-DDEF1 -DDEF2`` (to time a build with one part compiled
out). ``SRC@legacy`` / ``SRC@per-scale`` runs ``prepare`` with that demodulation whatever the
shipped network uses (e.g. ``fused.cpp@legacy fused.cpp@per-scale`` times what per-scale
demodulation costs). Builds older than the float16 history (2026-12-12, 16:00 UTC) are adapted for timing: their
``prepare`` / ``composite_finish`` get the arguments they knew, PyTorch's ``frame_depth_scale``
stands in for a missing ``depth_scale`` (as they had it), and the history is float32 for both
builds. (Their validity test then sees the stored depth / scale as depth: timing, not values.)
Prints median ms per pass and of their sum.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import statistics
import time
from pathlib import Path

import torch

from fovden import kernels, runtime
from fovden.bench import synthetic_frame
from fovden.infer import FoveatedDenoiser
from fovden.model.features import frame_depth_scale


class _OldBuild:
    """A build of an earlier interface, adapted to the current calls (timing only).

    Generations: before the float16 history (no previous depth scale in ``prepare``, no depth
    scale in ``composite_finish``), and before per-scale demodulation (no ``per_scale`` flag,
    the features of legacy networks).
    """

    def __init__(self, module, has_prev_scale: bool):
        self._m = module
        self._has_prev_scale = has_prev_scale

    def __getattr__(self, name):
        return getattr(self._m, name)

    def depth_scale(self, depth: torch.Tensor) -> float:
        if hasattr(self._m, "depth_scale"):
            return self._m.depth_scale(depth)
        return float(frame_depth_scale(depth))

    def prepare(self, *args):
        args = args[:-1]                                      # no per_scale flag
        if self._has_prev_scale:
            return self._m.prepare(*args)
        return self._m.prepare(*args[:6], *args[7:])          # no previous depth scale

    def composite_finish(self, *args):
        if self._has_prev_scale:
            return self._m.composite_finish(*args)
        return self._m.composite_finish(*args[:-1])           # no depth scale for the state


class _FixedDemodulation:
    """A build whose ``prepare`` always runs with the given ``per_scale`` flag (its last argument)."""

    def __init__(self, module, per_scale: bool):
        self._m, self._per_scale = module, per_scale

    def __getattr__(self, name):
        return getattr(self._m, name)

    def prepare(self, *args):
        return self._m.prepare(*args[:-1], self._per_scale)


def _prepare_arity(module) -> int:
    """How many arguments ``prepare`` takes (pybind11 names them arg0 ... in its docstring)."""
    doc = module.prepare.__doc__ or ""
    return 1 + max((int(m) for m in re.findall(r"arg(\d+)", doc)), default=-1)


def build(spec: str):
    """Compile ``SRC[:DEF,...]`` under a name derived from its content and defines."""
    from torch.utils.cpp_extension import load

    spec, _, mode = spec.partition("@")
    if mode not in ("", "legacy", "per-scale"):
        raise SystemExit(f"{spec}@{mode}: the mode must be legacy or per-scale")
    src, _, defs = spec.partition(":")
    flags = [f"-D{d}" for d in defs.split(",") if d]
    name = "fovden_ab_" + hashlib.sha1(Path(src).read_bytes() + defs.encode()).hexdigest()[:10]
    kernels._ensure_ninja_on_path()
    module = load(name=name, sources=[src], extra_cflags=kernels._CFLAGS + flags, extra_ldflags=["-fopenmp"])
    arity = _prepare_arity(module)
    if arity < 14:
        if mode:
            raise SystemExit(f"{src}: this build predates per-scale demodulation; drop @{mode}")
        return _OldBuild(module, has_prev_scale=arity == 13)
    return _FixedDemodulation(module, mode == "per-scale") if mode else module


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", help="first build: fused.cpp path[:DEFINES]")
    ap.add_argument("b", help="second build: fused.cpp path[:DEFINES]")
    ap.add_argument("--gaze", choices=("corner", "centre", "full"), default="corner")
    ap.add_argument("--calls", type=int, default=60, help="calls per build (default 60)")
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    args = ap.parse_args()

    runtime.keep_freed_memory()
    torch.set_num_threads(2)
    mods = [build(args.a), build(args.b)]
    w, h = args.width, args.height
    gaze = {"corner": (0.0, 0.0), "centre": (w / 2.0, h / 2.0)}.get(args.gaze)
    old = any(isinstance(m, _OldBuild) for m in mods)
    den = FoveatedDenoiser(full=args.gaze == "full", half_history=not old)
    if not den.fused:
        raise SystemExit(f"fused kernels unavailable: {kernels.status()}")
    frames = [synthetic_frame(w, h, t) for t in range(3)]
    for frame in frames[:2]:                         # a history to warp
        den(frame, gaze=gaze)
    f = den._frame_to_device(frames[2])
    layout = None if gaze is None else den.layout(w, h, gaze)
    regions = den._whole_regions(w, h) if gaze is None else den.regions(layout)
    state, state_scale = den._state, den._state_scale
    backend = den._backend(f)                        # FusedBackend (den.fused)
    feats = backend.features(f, state, state_scale, regions)
    layers = den._run_layers(backend, feats, regions, (w, h), {})
    times = {0: ([], []), 1: ([], [])}
    for i in range(args.calls):
        for k in (0, 1) if i % 2 == 0 else (1, 0):   # alternate the order too
            den._fused = mods[k]
            backend = den._backend(f)
            t0 = time.perf_counter()
            backend.features(f, state, state_scale, regions)
            t1 = time.perf_counter()
            backend.finish(layers, layout, f, feats, den.history_dtype)
            t2 = time.perf_counter()
            times[k][0].append((t1 - t0) * 1e3)
            times[k][1].append((t2 - t1) * 1e3)
    for k, spec in enumerate((args.a, args.b)):
        p, c = times[k]
        total = statistics.median(a + b for a, b in zip(p, c))
        print(f"{spec}: {args.gaze} prepare {statistics.median(p):.2f} ms, composite {statistics.median(c):.2f} ms, "
              f"sum {total:.2f} ms (median of {args.calls})")


if __name__ == "__main__":
    main()
