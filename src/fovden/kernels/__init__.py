"""Fused CPU kernels for inference's per-frame fixed work, built on first use.

:mod:`fovden.infer` spends most of a foveated frame outside the UNets on full-resolution
chains of PyTorch ops (reprojection, features, pyramid, compositing, re-modulation, and with
kernel prediction each scale's combine after its UNet: softmax kernels, compositor, temporal
blend), each a separate pass over ~2 M pixels. ``fused.cpp`` does each chain in one threaded pass
(``at::parallel_for``, PyTorch's own thread pool). It is compiled with
:func:`torch.utils.cpp_extension.load` the first time it is needed (about 30-60 s, cached under
``~/.cache/torch_extensions``; ``scripts/setup.sh`` builds it once).

The kernels compute what the PyTorch reference path computes, to float rounding
(``tests/test_fused.py``). The reference path stays the one training uses, and inference
falls back to it when the extension cannot be built (no compiler), on CUDA, or when
``FOVDEN_FUSED=0`` is set (``fovden bench`` uses that to measure both).
"""

from __future__ import annotations

import hashlib
import os
import platform
import shutil
import sys
import threading
from pathlib import Path

_SOURCE = Path(__file__).with_name("fused.cpp")
#: Bump with any change of fused.cpp's interface (part of the build's cache key).
_VERSION = 73
#: Compiled for the CPU it runs on (``-march=native``: AVX2/AVX-512 gathers and selects); the
#: CPU model is part of the cache key so a shared home directory never runs another CPU's build.
_CFLAGS = ["-O3", "-march=native", "-ffp-contract=off", "-fno-trapping-math", "-fno-math-errno", "-fopenmp"]
_lock = threading.Lock()
_module = None
_error: str | None = None


def enabled() -> bool:
    """False when the environment variable ``FOVDEN_FUSED`` is ``0`` (use the reference path)."""
    return os.environ.get("FOVDEN_FUSED", "1").strip() not in ("0", "false", "no", "off")


def _cpu_id() -> str:
    """A short hash of this CPU's model and flags (part of the build's cache key)."""
    text = platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            lines = [ln for ln in fh if ln.startswith(("model name", "flags"))]
        text += "".join(sorted(set(lines)))
    except OSError:
        text += platform.processor()
    return hashlib.sha1(text.encode()).hexdigest()[:10]


def _build_name() -> str:
    return f"fovden_fused_v{_VERSION}_{_cpu_id()}"


def _ensure_ninja_on_path() -> None:
    """torch's builder runs ``ninja``; the venv's (PyPI package ``ninja``) may not be on PATH."""
    bindir = os.path.dirname(sys.executable)
    if shutil.which("ninja") is None and os.path.exists(os.path.join(bindir, "ninja")):
        os.environ["PATH"] = bindir + os.pathsep + os.environ.get("PATH", "")


def load(verbose: bool = False):
    """The compiled extension module, or None if it is disabled or cannot be built.

    A build failure is reported once on stderr (with the compiler's reason) and inference
    continues on the reference path.
    """
    global _module, _error
    if not enabled():
        return None
    if _module is not None or _error is not None:
        return _module
    with _lock:
        if _module is None and _error is None:
            try:
                from torch.utils.cpp_extension import load as _load
                _ensure_ninja_on_path()
                _module = _load(name=_build_name(), sources=[str(_SOURCE)], verbose=verbose,
                                extra_cflags=_CFLAGS, extra_ldflags=["-fopenmp"])
            except Exception as exc:  # compiler missing or failing: the reference path still works
                _error = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc).strip() else ''}"
                print(f"[fovden] fused CPU kernels unavailable ({_error}); using the PyTorch path",
                      file=sys.stderr)
    return _module


def status() -> str:
    """One line for reports: whether the fused kernels are in use, and why not."""
    if not enabled():
        return "off (FOVDEN_FUSED=0)"
    if load() is not None:
        return "on"
    return f"unavailable ({_error})"
