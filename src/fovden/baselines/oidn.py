"""Intel Open Image Denoise (OIDN 2, through ``pyoidn``) as a per-frame baseline.

Configuration (OIDN API reference, "RT" filter): ``hdr=True`` (our colour is linear HDR
radiance), ``cleanAux=True`` (our albedo and normals come from the noise-free G-buffer, so
OIDN must not prefilter them), images ``color``, ``albedo``, ``normal`` and ``output`` in
``FLOAT3`` layout, and ``quality`` one of ``fast`` / ``balanced`` / ``high``.

The device and the filter are created once; the (H, W, 3) host (or CUDA) buffers are
allocated and bound to the filter once per frame size and reused for every frame of that
size, so a frame costs one copy in, ``execute`` and one copy out - what an engine would pay.
"""

from __future__ import annotations

import torch

from ..errors import FovdenError

__all__ = ["OIDNDenoiser", "QUALITIES"]

#: Quality names accepted by :class:`OIDNDenoiser`, mapped to ``OIDN_QUALITY_*`` lazily.
QUALITIES = ("fast", "balanced", "high")


class OIDNDenoiser:
    """Stateful OIDN RT denoiser for a stream of frames.

    Args:
        quality: ``"fast"``, ``"balanced"`` or ``"high"`` (OIDN's ``quality`` parameter).
        device: ``"cpu"`` or ``"cuda"`` / ``"cuda:N"`` (the CUDA path binds OIDN to the
            current torch CUDA stream; unverified on this project's CPU-only machine).
        num_threads: OIDN CPU worker threads (device parameter ``numThreads``); ``None``
            lets OIDN use every core.

    Call it with ``(color, albedo, normal)``, each a (1, 3, H, W) float32 tensor:
    ``color`` linear HDR radiance (negative / NaN values are set to 0), ``albedo`` in
    [0, 1] (clamped), ``normal`` unit normals in any consistent space (camera-space is
    fine), in [-1, 1]. Returns the denoised (1, 3, H, W) float32 radiance on ``color``'s
    device. Use as a context manager or call :meth:`close`.
    """

    def __init__(self, quality: str = "high", device: str | torch.device = "cpu", num_threads: int | None = None):
        import pyoidn

        if quality not in QUALITIES:
            raise FovdenError(f"unknown OIDN quality {quality!r}: choose one of {', '.join(QUALITIES)}")
        self.quality = quality
        self.device = torch.device(device)
        self._oidn = pyoidn
        self._dev = self._make_device(num_threads)
        self._filter = pyoidn.Filter(self._dev, pyoidn.OIDN_FILTER_TYPE_RT)
        self._check("creating the RT filter")
        self._filter.set_bool("hdr", True)
        self._filter.set_bool("cleanAux", True)
        self._filter.set_quality({"fast": pyoidn.OIDN_QUALITY_FAST, "balanced": pyoidn.OIDN_QUALITY_BALANCED,
                                  "high": pyoidn.OIDN_QUALITY_HIGH}[quality])
        self._check("configuring the RT filter")
        self._size: tuple[int, int] | None = None
        self._bufs: dict[str, torch.Tensor] = {}

    def _make_device(self, num_threads: int | None):
        oidn = self._oidn
        if self.device.type == "cpu":
            if not oidn.Device.is_cpu_available():
                raise FovdenError("Open Image Denoise has no CPU device on this machine (needs SSE4.1 or NEON)")
            dev = oidn.Device(oidn.OIDN_DEVICE_TYPE_CPU)
        elif self.device.type == "cuda":
            index = self.device.index if self.device.index is not None else torch.cuda.current_device()
            if not oidn.Device.is_cuda_available(index):
                raise FovdenError(f"Open Image Denoise has no CUDA device {index} in this build; use --device cpu")
            dev = oidn.Device.from_torch(torch.device("cuda", index))
        else:
            raise FovdenError(f"Open Image Denoise cannot run on device {self.device}; use cpu or cuda")
        if num_threads is not None:
            dev.set_int("numThreads", int(num_threads))
        dev.commit()
        err = dev.get_error()
        if err is not None:
            dev.release()
            raise RuntimeError(f"OIDN device creation failed: {err}")
        return dev

    def _check(self, what: str) -> None:
        err = self._dev.get_error()
        if err is not None:
            raise RuntimeError(f"OIDN failed while {what}: {err}")

    def _bind(self, h: int, w: int) -> None:
        """Allocate (H, W, 3) buffers for a new frame size and bind them to the filter."""
        fmt = self._oidn.OIDN_FORMAT_FLOAT3
        self._bufs = {name: torch.empty((h, w, 3), dtype=torch.float32, device=self.device)
                      for name in ("color", "albedo", "normal", "output")}
        for name, buf in self._bufs.items():
            self._filter.set_image(name, buf, fmt, w, h)
        self._filter.commit()
        self._check(f"binding {w}x{h} images")
        self._size = (h, w)

    @staticmethod
    def _hwc(x: torch.Tensor, name: str, shape) -> torch.Tensor:
        if x.dim() != 4 or x.shape[0] != 1 or x.shape[1] != 3 or (shape is not None and x.shape != shape):
            raise ValueError(f"OIDNDenoiser: {name} must be (1, 3, H, W) like color, got {tuple(x.shape)}")
        return x[0].permute(1, 2, 0)  # (H, W, 3) view

    def __call__(self, color: torch.Tensor, albedo: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
        if self._filter is None:
            raise RuntimeError("OIDNDenoiser: used after close()")
        h, w = color.shape[-2:]
        if self._size != (h, w):
            self._bind(h, w)
        b = self._bufs
        with torch.no_grad():
            b["color"].copy_(torch.nan_to_num(self._hwc(color, "color", None), nan=0.0).clamp_min(0.0))
            b["albedo"].copy_(self._hwc(albedo, "albedo", color.shape).clamp(0.0, 1.0))
            b["normal"].copy_(self._hwc(normal, "normal", color.shape).clamp(-1.0, 1.0))
            if self.device.type == "cuda":
                torch.cuda.current_stream(self.device).synchronize()
            self._filter.execute()
            self._check("denoising")
            out = b["output"].permute(2, 0, 1).unsqueeze(0).clone()  # (1, 3, H, W)
        return out.to(color.device)

    def close(self) -> None:
        """Release the filter and the device (buffers are released after the filter)."""
        if self._filter is not None:
            self._filter.release()
            self._filter = None
            self._dev.release()
        self._bufs = {}
        self._size = None

    def __enter__(self) -> "OIDNDenoiser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # pragma: no cover - best effort at interpreter shutdown
        try:
            self.close()
        except Exception:
            pass
