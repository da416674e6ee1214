"""Process-wide settings that make per-frame inference fast on CPU.

glibc's ``malloc`` serves every block above 32 MB with a fresh ``mmap`` and unmaps it on
``free``. A 1080p frame allocates dozens of such tensors (features, UNet activations of
16-32 channels, outputs), so each frame pays a page fault and a kernel page-zeroing for every
4 KiB it touches again: measured on this project's 2-core CPU, a fresh 58 MB tensor filled
once costs 29 ms against 8 ms for re-filling a kept one, and the full 1080p network ran in
1692 ms with the default allocator against 1144 ms with the setting below. PyTorch's CPU
tuning guide makes the same point by recommending jemalloc/tcmalloc; this module gets the
effect without preloading a library, by telling glibc to serve large blocks from the heap and to
keep freed memory for reuse (``mallopt(M_MMAP_MAX, 0)``, ``mallopt(M_TRIM_THRESHOLD, max)``).
The process keeps its peak memory instead of returning it to the system: the usual trade of an
inference server. ``FOVDEN_KEEP_MEMORY=0`` turns it off.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Apply the allocator setting once per process; True if it is in effect (glibc only)."""
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if os.environ.get("FOVDEN_KEEP_MEMORY", "1").strip() in ("0", "false", "no", "off"):
        return False
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):   # not glibc (musl, macOS): nothing to do
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    ok = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))
    _applied = ok
    return ok


def allocator_status() -> str:
    """One line for reports."""
    if _applied:
        return "glibc heap, freed memory kept (fovden.runtime)"
    return "system default"
