"""UNet runtimes: what runs each scale's UNet inside :class:`fovden.infer.FoveatedDenoiser` (issue 15).

Only the UNets change hands. Everything around them - reprojection, features, the pyramid, the
kernel / direct combine, the compositor, re-modulation and the history - stays on the
denoiser's backend (the fused CPU kernels or PyTorch ops, :mod:`fovden.infer`), so a runtime is
judged on the one part engines would run in their own inference library:

============== ===========================================================================
``torch``      ``model.unets[scale - 1](x)`` (the default)
``onnxruntime`` the scale's UNet exported to ONNX (:func:`fovden.export_onnx.export_unet`) and run
               by ONNX Runtime's CPU execution provider
``openvino``   the same ONNX graph compiled by OpenVINO for its CPU plugin, float32
               (``INFERENCE_PRECISION_HINT = f32``: on CPUs with AMX or AVX512-BF16 OpenVINO
               would otherwise pick bfloat16 by itself)
``openvino-bf16`` OpenVINO with ``INFERENCE_PRECISION_HINT = bf16``: bfloat16 convolutions,
               a measured option (not equal to float rounding; its quality cost is in BENCHMARKS.md)
============== ===========================================================================

Each runtime is a callable ``runtime(scale, x) -> raw``: ``x`` (N, C_in, H, W) float32, the
scale's UNet input already padded to its alignment (:meth:`MultiScaleDenoiser.run_scale`), and
``raw`` (N, C_out, H, W) float32, the UNet's raw output. The ONNX graphs have dynamic height
and width, so the foveated crops, whose shapes change with the gaze, need no re-export; what a
new shape costs each runtime (re-planning) is measured by ``fovden bench --gaze moving``.

The exported graphs are cached per network (a hash of its weights and configuration) under
``$FOVDEN_CACHE`` (default ``~/.cache/fovden``) ``/onnx/<hash>/``, so only the first use of a
checkpoint pays for the export (a few seconds a scale).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .errors import FovdenError

#: The runtimes :func:`make_runtime` knows, in the order the CLI lists them.
RUNTIMES = ("torch", "onnxruntime", "openvino", "openvino-bf16")

#: A UNet runtime: ``(scale, x (N, C_in, H, W) float32) -> raw (N, C_out, H, W) float32``.
UNetRunner = Callable[[int, torch.Tensor], torch.Tensor]


class TorchUNets:
    """The default: each scale's PyTorch UNet (``model.unets[scale - 1]``)."""

    name = "torch"

    def __init__(self, model):
        self.model = model

    def __call__(self, scale: int, x: torch.Tensor) -> torch.Tensor:
        return self.model.unets[scale - 1](x)


class OnnxRuntimeUNets:
    """Each scale's UNet in ONNX Runtime (CPU execution provider), one session a scale.

    Args:
        model: the :class:`~fovden.model.network.MultiScaleDenoiser` whose UNets to export.
        threads: intra-op threads (default ``torch.get_num_threads()``, the same as the rest
            of the frame).
    """

    name = "onnxruntime"

    def __init__(self, model, threads: int | None = None):
        try:
            import onnxruntime as ort
        except ImportError as exc:
            raise FovdenError("--backend onnxruntime needs the Python package onnxruntime: "
                              "pip install 'fovden[export]'") from exc
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads or torch.get_num_threads())
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # no spin-waiting after a run: the next stage of the frame (PyTorch / the fused kernels)
        # needs the same cores at once (measured: spinning ORT threads slowed the rest of the frame)
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.version = ort.__version__
        self.sessions = {scale: ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
                         for scale, path in exported_unets(model).items()}

    def __call__(self, scale: int, x: torch.Tensor) -> torch.Tensor:
        from .export_onnx import INPUT_NAME, OUTPUT_NAME

        out = self.sessions[scale].run([OUTPUT_NAME], {INPUT_NAME: _nchw_array(x)})[0]
        return torch.from_numpy(out)


class OpenVinoUNets:
    """Each scale's UNet compiled by OpenVINO for its CPU plugin (dynamic height and width).

    Args:
        model: as :class:`OnnxRuntimeUNets`.
        precision: ``"f32"`` or ``"bf16"``, OpenVINO's ``INFERENCE_PRECISION_HINT``.
        threads: ``INFERENCE_NUM_THREADS`` (default ``torch.get_num_threads()``).
    """

    def __init__(self, model, precision: str = "f32", threads: int | None = None):
        try:
            import openvino as ov
        except ImportError as exc:
            raise FovdenError("--backend openvino needs the Python package openvino: pip install openvino") from exc
        if precision not in ("f32", "bf16"):
            raise FovdenError(f"OpenVINO precision must be f32 or bf16, got {precision!r}")
        self.name = "openvino" if precision == "f32" else "openvino-bf16"
        self.version = ov.__version__
        core = ov.Core()
        config = {"INFERENCE_PRECISION_HINT": precision, "PERFORMANCE_HINT": "LATENCY",
                  "INFERENCE_NUM_THREADS": int(threads or torch.get_num_threads())}
        self.requests = {}
        for scale, path in exported_unets(model).items():
            compiled = core.compile_model(str(path), "CPU", config)
            self.requests[scale] = (compiled.create_infer_request(), compiled.output(0))

    def __call__(self, scale: int, x: torch.Tensor) -> torch.Tensor:
        request, output = self.requests[scale]
        result = request.infer({0: _nchw_array(x)})
        return torch.from_numpy(np.array(result[output], dtype=np.float32, copy=True))


def make_runtime(name: str, model, device: torch.device) -> TorchUNets | OnnxRuntimeUNets | OpenVinoUNets:
    """The runtime called ``name`` (:data:`RUNTIMES`) for ``model``; the ONNX ones are CPU only."""
    if name not in RUNTIMES:
        raise FovdenError(f"unknown backend {name!r}; choose one of {', '.join(RUNTIMES)}")
    if name == "torch":
        return TorchUNets(model)
    if device.type != "cpu":
        raise FovdenError(f"--backend {name} runs on the CPU only; use --device cpu or --backend torch")
    if name == "onnxruntime":
        return OnnxRuntimeUNets(model)
    return OpenVinoUNets(model, "bf16" if name == "openvino-bf16" else "f32")


def _nchw_array(x: torch.Tensor) -> np.ndarray:
    """(N, C, H, W) float32 C-contiguous numpy view (a copy only if ``x`` is channels-last or strided)."""
    return x.detach().to(torch.float32).contiguous().numpy()


# --------------------------------------------------------------------------------- export cache

def network_digest(model) -> str:
    """A short hash of the network's configuration and weights (what the exported graphs depend on)."""
    h = hashlib.sha256(json.dumps(model.config.to_dict(), sort_keys=True, default=str).encode())
    h.update(torch.__version__.encode())
    for name, tensor in model.state_dict().items():
        h.update(name.encode())
        h.update(tensor.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def cache_root() -> Path:
    """``$FOVDEN_CACHE`` or ``~/.cache/fovden``."""
    return Path(os.environ.get("FOVDEN_CACHE") or Path.home() / ".cache" / "fovden")


def exported_unets(model) -> dict[int, Path]:
    """``{scale: path of its .onnx}``, exported on first use into the cache (atomically: a folder
    is renamed into place only when every scale is written)."""
    from .export_onnx import _require_exporter, export_unet

    folder = cache_root() / "onnx" / network_digest(model)
    files = {scale: folder / f"unet_scale{scale}.onnx" for scale in range(1, model.n_scales + 1)}
    if all(p.is_file() for p in files.values()):
        return files
    _require_exporter()
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=folder.name + ".", dir=folder.parent))
    for scale, path in files.items():
        export_unet(model, scale, tmp / path.name)
    try:
        tmp.rename(folder)
    except OSError:   # another process exported the same network meanwhile: keep theirs
        for p in tmp.iterdir():
            p.unlink()
        tmp.rmdir()
    return files
