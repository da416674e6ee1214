"""Frames for the viewer: cached reads of the input sequence, and the OIDN cache.

Tensors are float32 ``(1, C, H, W)``, linear HDR radiance, as :mod:`fovden.sequence` reads them.
The OIDN results live in a cache folder outside the input sequence (by default the user's cache
folder, ``$XDG_CACHE_HOME/fovden`` or ``~/.cache/fovden``), never inside it: inputs are never
written to.
"""

from __future__ import annotations

import hashlib
import os
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

from ..errors import FovdenError
from ..sequence import REQUIRED_LAYERS, Frame, Sequence, default_frame_name, read_exr, write_rgb_exr

#: Decoded frames kept in memory, all sessions together (bytes); a small sequence stays whole.
FRAME_CACHE_BYTES = 1 << 30


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/fovden``, or ``~/.cache/fovden``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "fovden"


class FrameStore:
    """Thread-safe LRU of :meth:`Sequence.read_frame` results (every layer the sequence has)."""

    def __init__(self, seq: Sequence, budget_bytes: int = FRAME_CACHE_BYTES):
        self.seq = seq
        self.layers = [n for n in seq.layers if n in REQUIRED_LAYERS or (n == "reference" and seq.has_reference)]
        self.budget = budget_bytes
        self._frames: OrderedDict[int, Frame] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def read(self, index: int) -> Frame:
        with self._lock:
            frame = self._frames.get(index)
            if frame is not None:
                self._frames.move_to_end(index)
                return frame
        frame = self.seq.read_frame(index, layers=self.layers)
        size = sum(t.numel() * t.element_size() for t in frame.layers.values())
        with self._lock:
            if index not in self._frames:
                self._frames[index] = frame
                self._bytes += size
            while self._bytes > self.budget and len(self._frames) > 1:
                _, old = self._frames.popitem(last=False)
                self._bytes -= sum(t.numel() * t.element_size() for t in old.layers.values())
        return frame


def _inside(child: Path, parent: Path) -> bool:
    try:
        child.resolve().relative_to(parent.resolve())
        return True
    except ValueError:
        return False


class OIDNCache:
    """Intel Open Image Denoise results of a sequence, computed on first use, kept on disk.

    The folder is ``cache_dir/oidn/<key>/frame_NNNN.exr`` (``R, G, B`` linear HDR); ``key``
    hashes the sequence's resolved path, its ``sequence.json`` and frame files' sizes and
    modification times and the OIDN quality, so an edited sequence gets new results.

    Args:
        seq: the input sequence.
        cache_dir: the cache root; must not lie inside the sequence folder.
        quality: OIDN quality (``fast`` / ``balanced`` / ``high``).
        device: where OIDN runs (``cpu`` or ``cuda``).
    """

    def __init__(self, seq: Sequence, cache_dir: str | Path, quality: str = "high", device: str = "cpu"):
        self.seq, self.quality, self.device = seq, quality, str(device)
        cache_dir = Path(cache_dir)
        if _inside(cache_dir, seq.info.path):
            raise FovdenError(f"--cache-dir {cache_dir} is inside the input sequence {seq.info.path}; "
                              "choose a folder outside it (inputs are never written to)")
        h = hashlib.sha256()
        h.update(str(seq.info.path.resolve()).encode())
        for p in [seq.info.path / "sequence.json", *seq.paths]:
            st = Path(p).stat()
            h.update(f"|{Path(p).name}:{st.st_size}:{st.st_mtime_ns}".encode())
        h.update(f"|oidn-{quality}".encode())
        self.folder = cache_dir / "oidn" / h.hexdigest()[:16]
        self._denoiser = None
        self._lock = threading.Lock()
        self.unavailable: str | None = None
        try:
            import pyoidn  # noqa: F401
        except ImportError:
            self.unavailable = "pyoidn is not installed (pip install 'fovden[eval]')"

    def path(self, index: int) -> Path:
        return self.folder / default_frame_name(index)

    def get(self, index: int, frame: Frame) -> torch.Tensor:
        """Frame ``index``'s OIDN result, (1, 3, H, W) linear HDR: read from the cache, or
        computed from ``frame`` and written there (atomic) on first use."""
        if self.unavailable:
            raise FovdenError(f"OIDN is unavailable: {self.unavailable}")
        path = self.path(index)
        if path.is_file():
            chans, _ = read_exr(path)
            return torch.from_numpy(np.stack([chans[c] for c in "RGB"])[None])
        with self._lock:
            if self._denoiser is None:
                from ..baselines.oidn import OIDNDenoiser

                self.folder.mkdir(parents=True, exist_ok=True)
                (self.folder / "source.txt").write_text(f"{self.seq.info.path.resolve()}\nquality {self.quality}\n")
                self._denoiser = OIDNDenoiser(self.quality, device=self.device)
            out = self._denoiser(frame.color.to(self.device), frame.albedo.to(self.device),
                                 frame.normal.to(self.device)).cpu()
        write_rgb_exr(path, out)
        return out

    def close(self) -> None:
        if self._denoiser is not None:
            self._denoiser.close()
            self._denoiser = None


__all__ = ["FrameStore", "OIDNCache", "default_cache_dir", "FRAME_CACHE_BYTES"]
