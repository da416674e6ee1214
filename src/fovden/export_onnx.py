"""Export the per-scale UNets to ONNX, with a manifest that rebuilds the per-frame step (issue 15).

What is exported is only what an engine cannot write in a few lines itself: each scale's UNet
(:class:`fovden.model.unet.UNet`), as one ONNX graph per scale with dynamic batch, height and
width, from the (padded) input channels to the raw output channels. Everything around the
UNets - demodulation, the feature pyramid, the combine step (kernels or direct), the
compositor, the temporal blend, re-modulation and the history - is small per-pixel arithmetic,
and the JSON manifest (``manifest.json``) states it as formulas, for the checkpoint's own
configuration (``NetworkConfig``: prediction mode, demodulation rules, history length). The
walk-through for a user of another engine is ``docs/onnx.md``.

The export also writes **test vectors** per UNet (``vectors/``): the exact input the code fed
the UNet and its raw output, plus the scale's features, coarse input and result, and one
frame's buffers with its previous state and final radiance, all from frame 1 of a small
built-in sequence (:func:`fovden.synthetic.synthetic_frame`, scene ``"square"``, so part of
the history is valid and part disoccluded). They are raw little-endian float32 in C order
(NCHW), described (file, shape) in the manifest; numpy reads one with
``np.fromfile(path, "<f4").reshape(shape)``.

Layout: float32 NCHW everywhere, as inside the library; the ONNX graphs have the input
``input`` (N, C_in, H, W) and the output ``output`` (N, C_out, H, W) with H, W multiples of the
scale's alignment.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from . import __version__
from .errors import FovdenError
from .model import channels as ch
from .model.features import (BLANK_ALBEDO, EXPOSURE_BIN, EXPOSURE_EPS, LUMINANCE, RELSTD_EPS, RELSTD_MAX,
                             domain_pyramid, surface_domain)
from .model.filtering import (BOX_CAP, BOX_DEPTH_SIGMA, BOX_NORMAL_POWER, DOMAIN_KERNEL_EPS, JBU_FLOOR, ONE_SAMPLE_INV_N,
                              SHRINK_EPS)
from .model.network import BAND_GAIN_OFFSET, BAND_GAIN_SCALE, MultiScaleDenoiser, default_weights_path, load_checkpoint
from .warp import DEPTH_REL_TOL, NORMAL_COS_TOL

#: Manifest format name and version; bump the version when a field changes meaning.
MANIFEST_FORMAT = "fovden-onnx"
MANIFEST_VERSION = 1
#: ONNX opset of the graphs: 18 is read by ONNX Runtime >= 1.14 (and OpenVINO, TensorRT >= 8.6);
#: the UNets use only Conv, Relu, MaxPool, Resize (nearest) and Concat.
DEFAULT_OPSET = 18
#: Frame size (width, height) of the test vectors: scales 44x36, 22x18, 11x9 and 6x5, so the
#: coarse scales exercise the padding to the UNets' alignment and the odd-size pyramid rule.
VECTOR_SIZE = (44, 36)
#: Sequence seed of the test vectors' frames (``synthetic_frame(..., scene="square")``).
VECTOR_SEED = 0
#: Names of the ONNX graphs' tensors.
INPUT_NAME, OUTPUT_NAME = "input", "output"
#: What the frame-level test vectors hold, in the order written (see :func:`vectors`).
FRAME_VECTORS = ("color", "albedo", "normal", "depth", "motion",
                 "prev_radiance", "prev_depth", "prev_normal", "prev_length",
                 "history", "valid", "length", "d", "depth_scale", "radiance", "prev_acc", "acc", "exposure")
#: Vectors only a network with ``accumulate_input`` has: the previous and this frame's accumulated input.
ACC_VECTORS = ("prev_acc", "acc")


@dataclass
class ExportResult:
    """What :func:`export_onnx` wrote.

    Attributes:
        out_dir: the output folder.
        manifest: the manifest's content (also ``out_dir / "manifest.json"``).
        files: every file written, relative to ``out_dir``.
        max_abs_diff: per scale, the largest |ONNX Runtime - PyTorch| on the scale's test
            vector, where onnxruntime is installed (else empty).
    """

    out_dir: Path
    manifest: dict[str, Any]
    files: list[str] = field(default_factory=list)
    max_abs_diff: dict[int, float] = field(default_factory=dict)


def export_onnx(out_dir: str | os.PathLike, weights: str | os.PathLike | None = None,
                opset: int = DEFAULT_OPSET, vector_size: tuple[int, int] = VECTOR_SIZE,
                check: bool = True) -> ExportResult:
    """Write every scale's UNet as ONNX, the test vectors and ``manifest.json`` to ``out_dir``.

    Args:
        out_dir: output folder (created; files of an earlier export are overwritten).
        weights: a fovden checkpoint; None: the shipped weights (``fovden/weights/default.pt``).
        opset: ONNX opset of the graphs.
        vector_size: (width, height) of the test vectors' frame.
        check: run each exported graph in ONNX Runtime on its test vector (when onnxruntime is
            installed) and record the largest difference to PyTorch.

    Raises:
        FovdenError: the ONNX exporter's packages are missing, or the export failed.
        CheckpointError: ``weights`` cannot be loaded.
    """
    _require_exporter()
    path = Path(weights) if weights is not None else default_weights_path()
    model, payload = load_checkpoint(path)
    out = Path(out_dir)
    (out / "vectors").mkdir(parents=True, exist_ok=True)
    result = ExportResult(out, {})
    unet_files = {}
    for scale in range(1, model.n_scales + 1):
        name = f"unet_scale{scale}.onnx"
        export_unet(model, scale, out / name, opset)
        unet_files[scale] = name
        result.files.append(name)
    scales, frame = vectors(model, *vector_size)
    vector_info = write_vectors(out / "vectors", scales, frame)
    result.files += [v["file"] for group in vector_info.values() for v in group.values()]
    result.manifest = manifest(model, payload, path, unet_files, vector_info, opset)
    if check:
        result.max_abs_diff = check_with_onnxruntime(out, result.manifest)
        if result.max_abs_diff:
            result.manifest["onnxruntime_check"] = _check_record(result.max_abs_diff, scales)
    _write_json(out / "manifest.json", result.manifest)
    result.files.append("manifest.json")
    return result


def _require_exporter() -> None:
    """Raise a FovdenError naming the install command when torch.onnx's packages are missing."""
    missing = [m for m in ("onnx", "onnxscript") if not _importable(m)]
    if missing:
        raise FovdenError(f"fovden export onnx needs the Python packages {', '.join(missing)} "
                          "(torch.onnx's exporter): pip install 'fovden[export]'")


def _importable(module: str) -> bool:
    try:
        __import__(module)
    except ImportError:
        return False
    return True


@contextlib.contextmanager
def _quiet_exporter():
    """Silence torch.onnx's progress lines and its notes on absent torchvision operators."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def export_unet(model: MultiScaleDenoiser, scale: int, path: str | os.PathLike, opset: int = DEFAULT_OPSET) -> None:
    """Export scale ``scale``'s UNet of ``model`` to ``path`` (one self-contained .onnx file).

    The graph takes ``input`` (N, C_in, H, W) float32, the scale's input channels
    (:func:`fovden.model.channels.input_channels`) with H and W multiples of the UNet's
    alignment, and returns ``output`` (N, C_out, H, W), the raw output channels
    (``NetworkConfig.output_channels``). Batch, height and width are dynamic. The channel names
    are stored in the model's metadata (``fovden.inputs``, ``fovden.outputs``).
    """
    import onnx
    from torch.export import Dim

    c = model.config
    unet = model.unets[scale - 1].eval()
    inputs = ch.input_channels(scale < model.n_scales, c.history_length, c.input_std)
    align = unet.alignment
    example = torch.zeros(2, len(inputs), 2 * align, 3 * align)   # batch 2: not specialised to 1
    dims = {0: Dim("batch"), 2: align * Dim(f"height_div{align}"), 3: align * Dim(f"width_div{align}")}
    try:
        with _quiet_exporter(), torch.no_grad():
            torch.onnx.export(unet, (example,), str(path), input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                              dynamic_shapes={"x": dims}, opset_version=opset, dynamo=True, verbose=False,
                              external_data=False)
    except Exception as exc:   # the exporter's own errors are many types; name the scale and opset
        raise FovdenError(f"scale {scale}: torch.onnx.export failed at opset {opset} "
                          f"({exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from exc
    graph = onnx.load(str(path))
    meta = {"fovden.scale": str(scale), "fovden.inputs": ",".join(inputs),
            "fovden.outputs": ",".join(c.output_channels), "fovden.alignment": str(align),
            "fovden.prediction": c.prediction}
    del graph.metadata_props[:]
    for key, value in meta.items():
        graph.metadata_props.add(key=key, value=value)
    graph.doc_string = (f"fovden scale {scale} UNet ({c.prediction} prediction); pipeline and channel "
                        "transforms: manifest.json and docs/onnx.md")
    onnx.checker.check_model(graph)
    onnx.save(graph, str(path))


# ----------------------------------------------------------------------------- test vectors

def vectors(model: MultiScaleDenoiser, width: int, height: int, seed: int = VECTOR_SEED
            ) -> tuple[dict[int, dict[str, np.ndarray]], dict[str, np.ndarray]]:
    """Test vectors from frame 1 of the built-in ``"square"`` sequence, denoised full-frame.

    Frame 0 is denoised first (no history), frame 1 with frame 0's output as history, on the
    training path (:func:`fovden.train.unroll.denoise_step`'s steps, float32 state), so part of
    frame 1's history is valid and part disoccluded. Both frames get escaped rays along the top
    and a bright blank-albedo patch (:func:`_with_sky_and_emitter`), so that the blank-albedo rule
    and the surface-domain mask are in the vectors.

    Returns:
        ``(scales, frame)``. ``scales[i]`` holds, for scale i, float32 NCHW arrays:
        ``unet_input`` (1, C_in, H_pad, W_pad), exactly what the UNet was fed (padded),
        ``unet_output`` (1, C_out, H_pad, W_pad), its raw output, ``features`` (1, C, h, w),
        ``coarse`` (1, 3, ceil(h/2), ceil(w/2)) the coarser scale's result (not at the
        coarsest scale) and ``result`` (1, 3, h, w), the scale's log-illumination result; with
        ``domain_mask`` also ``domain`` (1, 2, h, w), the scale's surface domain.
        ``frame`` holds :data:`FRAME_VECTORS` (``prev_length`` and ``length``, the history
        length n, only for a network with ``history_length``; ``prev_acc`` and ``acc``, the
        accumulated input, only with ``accumulate_input``): frame 1's buffers (``color`` ..
        ``motion``), frame 0's output and G-buffer (``prev_*``), and what the step computed from
        them (the warped ``history``, ``valid``, ``length``, ``d``, ``depth_scale`` (1, 1, 1, 1)
        and the final ``radiance``); with ``exposure_key`` also ``exposure``, the sequence's input
        exposure k (1, 1, 1, 1), set on frame 0 (whose colour is not a vector).
    """
    from .synthetic import synthetic_frame
    from .train.unroll import FrameInputs, denoise_step

    keys = ("color", "albedo", "normal", "depth", "motion")
    frames = [FrameInputs.from_full_frame(*(f[k] for k in keys))
              for f in (_with_sky_and_emitter(synthetic_frame(width, height, t, seed, scene="square")) for t in (0, 1))]
    captured: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def hook(scale):
        def store(_module, args, output):
            captured[scale] = (args[0].detach().clone(), output.detach().clone())
        return store

    prev = state = None
    with torch.no_grad():
        for frame in frames:
            handles = [u.register_forward_hook(hook(i)) for i, u in enumerate(model.unets, start=1)]
            try:
                radiance, outs, new_state = denoise_step(model, frame, state)
            finally:
                for handle in handles:
                    handle.remove()
            prev, state = state, new_state
    n_feat = len(model.config.feature_channels)
    domains = None
    if model.config.reads_domain:
        domains = domain_pyramid(surface_domain(frames[1].albedo, frames[1].depth), model.n_scales)
    scales = {}
    for i in range(1, model.n_scales + 1):
        unet_in, unet_out = captured[i]
        h, w = outs[i - 1].result.shape[-2:]
        entry = {"unet_input": unet_in, "unet_output": unet_out,
                 "features": unet_in[:, :n_feat, :h, :w],   # the UNet input before coarse channels and padding
                 "result": outs[i - 1].result}
        if i < model.n_scales:
            entry["coarse"] = outs[i].result
        if domains is not None:
            entry["domain"] = domains[i - 1]
        scales[i] = {k: _f32(v) for k, v in entry.items()}
    frame = frames[1]
    values = {"color": frame.color, "albedo": frame.albedo, "normal": frame.normal, "depth": frame.depth,
              "motion": frame.motion, "prev_radiance": prev.radiance, "prev_depth": prev.depth,
              "prev_normal": prev.normal, "prev_length": prev.length, "history": state.history,
              "valid": state.valid, "length": state.length, "depth_scale": frame.depth_scale,
              "d": state.d if state.exposure is None else state.d * state.exposure,   # the manifest's d (no 1 / k)
              "radiance": radiance, "prev_acc": prev.acc, "acc": state.acc, "exposure": state.exposure}
    names = [k for k in FRAME_VECTORS if (model.config.history_length or k not in ("prev_length", "length"))
             and (model.config.accumulate_input or k not in ACC_VECTORS)
             and (model.config.exposure_key or k != "exposure")]
    return scales, {k: _f32(values[k]) for k in names}


def _with_sky_and_emitter(frame: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The frame with its top sixth escaped rays (depth, albedo, normal 0; radiance 3) and a bright
    patch of blank albedo (radiance 20) right of the centre: the test vectors' other two domains."""
    _, _, h, w = frame["color"].shape
    sky = max(1, h // 6)
    for name in ("depth", "albedo", "normal"):
        frame[name][..., :sky, :] = 0.0
    frame["color"][..., :sky, :] = 3.0
    y0, x0 = h // 2, (5 * w) // 8
    frame["albedo"][..., y0:y0 + max(1, h // 8), x0:x0 + max(1, w // 8)] = 0.0
    frame["color"][..., y0:y0 + max(1, h // 8), x0:x0 + max(1, w // 8)] = 20.0
    return frame


def _f32(x: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().cpu().float().numpy())


def write_vectors(folder: Path, scales: dict[int, dict[str, np.ndarray]], frame: dict[str, np.ndarray]
                  ) -> dict[str, dict[str, dict[str, Any]]]:
    """Write the vectors as raw little-endian float32 files; returns their manifest entries.

    The entries map a group (``"scale1"`` .. ``"scaleN"``, ``"frame"``) to ``{name: {"file",
    "shape"}}``, ``file`` relative to the export folder.
    """
    info: dict[str, dict[str, dict[str, Any]]] = {}
    groups = {f"scale{i}": arrays for i, arrays in scales.items()}
    groups["frame"] = frame
    for group, arrays in groups.items():
        info[group] = {}
        for name, arr in arrays.items():
            rel = f"vectors/{group}_{name}.f32"
            arr.astype("<f4").tofile(folder.parent / rel)
            info[group][name] = {"file": rel, "shape": list(arr.shape)}
    return info


def read_vector(out_dir: str | os.PathLike, entry: dict[str, Any]) -> np.ndarray:
    """A test vector from its manifest entry (``{"file", "shape"}``) as a float32 array."""
    return np.fromfile(Path(out_dir) / entry["file"], dtype="<f4").reshape(entry["shape"])


def check_with_onnxruntime(out_dir: str | os.PathLike, manifest: dict[str, Any]) -> dict[int, float]:
    """Run each exported UNet in ONNX Runtime on its test vector; ``{scale: max |ORT - PyTorch|}``.

    Empty where onnxruntime is not installed.
    """
    try:
        import onnxruntime as ort
    except ImportError:
        return {}
    out_dir = Path(out_dir)
    diffs = {}
    for entry in manifest["scales"]:
        vec = manifest["test_vectors"][f"scale{entry['scale']}"]
        session = ort.InferenceSession(str(out_dir / entry["file"]), providers=["CPUExecutionProvider"])
        got = session.run([OUTPUT_NAME], {INPUT_NAME: read_vector(out_dir, vec["unet_input"])})[0]
        diffs[entry["scale"]] = float(np.abs(got - read_vector(out_dir, vec["unet_output"])).max())
    return diffs


def _check_record(diffs: dict[int, float], scales: dict[int, dict[str, np.ndarray]]) -> dict[str, Any]:
    import onnxruntime as ort

    return {"onnxruntime": ort.__version__, "provider": "CPUExecutionProvider",
            "max_abs_diff": {f"scale{i}": d for i, d in diffs.items()},
            "output_max_abs": {f"scale{i}": float(np.abs(scales[i]["unet_output"]).max()) for i in diffs}}


def _write_json(path: Path, payload: Any) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- the manifest

def manifest(model: MultiScaleDenoiser, payload: dict[str, Any], weights: Path, unet_files: dict[int, str],
             vector_info: dict[str, Any], opset: int) -> dict[str, Any]:
    """The manifest: everything but the UNets, as formulas for ``model``'s configuration.

    Notation of the formulas: per-pixel arithmetic on NCHW float32 arrays; ``x[c]`` is channel
    ``c`` by name; ``down``, ``down_i``, ``up``, ``low_pass``, ``warp`` and ``warp_nearest`` are
    defined under ``operators``; ``max(x, 0)`` is elementwise.
    """
    c = model.config
    n = model.n_scales
    return {
        "format": MANIFEST_FORMAT,
        "format_version": MANIFEST_VERSION,
        "fovden_version": __version__,
        "docs": "docs/onnx.md",
        "weights": {"file": weights.name, "sha256": _sha256(weights),
                    "step": (payload.get("meta") or {}).get("step")},
        "network_config": c.to_dict(),
        "prediction": c.prediction,
        "n_scales": n,
        "opset": opset,
        "tensor_layout": "float32, NCHW, batch first; pixel (x, y) covers [x, x+1) x [y, y+1), x right, "
                         "y down, origin top-left; scale i (1 = full resolution) has size "
                         "ceil(H / 2^(i-1)) x ceil(W / 2^(i-1))",
        "constants": _constants(c),
        "frame_inputs": _frame_inputs(),
        "operators": _operators(),
        "definitions": _definitions(c),
        "feature_channels": [{"index": k, "name": name, "transform": _feature_transform(name, c)}
                             for k, name in enumerate(c.feature_channels)],
        "coarse_channels": [{"name": name, "transform": f"up(result_(i+1))[{name[-1]}] (log domain)"}
                            for name in c.coarse_channels],
        "output_channels": _output_channels(c),
        "scales": [_scale_entry(model, i, unet_files[i]) for i in range(1, n + 1)],
        "combine": _combine(c),
        "final": {
            "radiance": "max(expm1(result_1), 0) * d" + (" / k" if c.exposure_key else ""),
            "layer_radiance": "layer i alone: max(expm1(result_i), 0) * down_i(d)" + (" / k" if c.exposure_key else ""),
        },
        "history_state": _history_state(c),
        "crops": {"alignment": model.alignment, "halo": model.halo,
                  "rule": "a crop of scale i at offsets that are multiples of `alignment`, with `halo` "
                          "context pixels at that scale on every side, reproduces the full-frame result "
                          "inside (foveated inference, docs/method.md)"},
        "test_vectors": vector_info,
        "test_vectors_about": {
            "source": f"frame 1 of fovden.synthetic.synthetic_frame(W, H, t, seed={VECTOR_SEED}, scene='square'), "
                      "after frame 0 (float32 state, the training path)",
            "encoding": "raw little-endian float32, C order, shape as listed (NCHW); "
                        "numpy: np.fromfile(file, '<f4').reshape(shape)",
            "scale": "unet_input / unet_output: what the UNet was fed (padded to its alignment) and "
                     "returned; features, coarse (scales 1..N-1), result: the scale step's input and output",
            "frame": "the frame's buffers, the previous output and G-buffer, and what the step computes "
                     "from them: history, valid, length (n), d, depth_scale and the final radiance",
            "tolerance": "float32 rounding: |ONNX - vector| <= 1e-4 * max|vector| for the UNets",
        },
    }


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _constants(c) -> dict[str, Any]:
    out = {"demod_eps": c.demod_eps, "depth_rel_tol": DEPTH_REL_TOL, "normal_cos_tol": NORMAL_COS_TOL}
    if c.unmodulated_blank_albedo:
        out["blank_albedo"] = BLANK_ALBEDO
    if c.history_length:
        out["history_length_max"] = ch.HISTORY_LENGTH_MAX
        if c.accumulate_input:   # acc = lerp(warp(prev_acc), color, max(alpha_min, 1 / n)), docs/onnx.md step 2
            out["accumulate_alpha_min"] = c.accumulate_alpha_min
        if c.input_std:          # the moments and accum.relstd, docs/onnx.md step 2
            out.update(luminance=list(LUMINANCE), relstd_eps=RELSTD_EPS, relstd_max=RELSTD_MAX)
    if c.exposure_key:
        out.update(exposure_key=c.exposure_key, exposure_bin=EXPOSURE_BIN, exposure_eps=EXPOSURE_EPS,
                   luminance=list(LUMINANCE))
    if c.prediction == "kernel":
        out.update(kernel_size=c.kernel_size, history_kernel_size=c.history_kernel_size, masked_kernel_eps=1e-6)
        if c.domain_mask:
            out.update(domain_mask=True, domain_kernel_eps=DOMAIN_KERNEL_EPS, blank_albedo=BLANK_ALBEDO)
        if c.shrinks or c.shrink_box:   # the band shrinkage, docs/onnx.md step 4
            out.update(shrink_detail=c.shrink_detail, shrink_coarse=c.shrink_coarse, shrink_box=c.shrink_box,
                       shrink_n_max=c.shrink_n_max, shrink_eps=SHRINK_EPS, one_sample_inv_n=ONE_SAMPLE_INV_N,
                       luminance=list(LUMINANCE))
            if c.shrink_box:
                out.update(box_depth_sigma=BOX_DEPTH_SIGMA, box_normal_power=BOX_NORMAL_POWER, box_cap=BOX_CAP)
        if c.coarse_geometry:   # joint bilateral upsampling of the coarser result, docs/onnx.md step 4
            out.update(coarse_geometry=True, box_depth_sigma=BOX_DEPTH_SIGMA, box_normal_power=BOX_NORMAL_POWER,
                       box_cap=BOX_CAP, jbu_floor=JBU_FLOOR)
            if c.coarse_support:   # the compositor's support gain, docs/onnx.md step 4
                out["coarse_support"] = c.coarse_support
    if c.composite_escaped_input:   # the foveated composite's escaped pixels, docs/onnx.md "Foveated output"
        out["composite_escaped_input"] = True
    if c.escaped_input:   # every output's escaped pixels, docs/onnx.md step 5
        out["escaped_input"] = True
    if c.blank_input:   # every output's blank-albedo pixels, docs/onnx.md step 5
        out.update(blank_input=True, blank_albedo=BLANK_ALBEDO)
    if c.composite_geometry:   # the foveated composite's geometry-aware steps, docs/onnx.md "Foveated output"
        out.update(composite_geometry=c.composite_geometry, box_depth_sigma=BOX_DEPTH_SIGMA,
                   box_normal_power=BOX_NORMAL_POWER, jbu_floor=JBU_FLOOR)
    return out


def _frame_inputs() -> dict[str, str]:
    return {
        "color": "(1, 3, H, W) noisy radiance, linear scene-referred HDR, >= 0",
        "albedo": "(1, 3, H, W) first-hit albedo in [0, 1], 0 where the ray escaped",
        "normal": "(1, 3, H, W) camera-space unit normal, OpenGL axes (+X right, +Y up, +Z towards the "
                  "viewer), 0 where the ray escaped",
        "depth": "(1, 1, H, W) linear view depth, 0 where the ray escaped",
        "motion": "(1, 2, H, W) backward motion in pixels: the surface at pixel centre p = (x + 0.5, y + 0.5) "
                  "was at p + motion in the previous frame (x right, y down)",
    }


def _operators() -> dict[str, str]:
    return {
        "down": "2x2 box average, (h, w) -> (ceil(h/2), ceil(w/2)): an odd last row / column is "
                "replicated first; down(x)[Y, X] = mean of x[2Y + a, 2X + b], a, b in {0, 1}",
        "down_i": "down applied i - 1 times (down_1 = identity); always on the linear values, before log1p",
        "up": "bilinear 2x upsampling, align_corners=False, cropped to the finer scale's size: output "
              "row y reads source row s = max((y + 0.5) / 2 - 0.5, 0), i.e. rows k-1, k with weights "
              "0.25, 0.75 for y = 2k and rows k, k+1 with weights 0.75, 0.25 for y = 2k+1, indices "
              "clamped to [0, h-1] (edge replicated); the same along x, applied separably",
        "low_pass": "low_pass(x) = up(down(x)) cropped to x's size (Vogels et al. 2018, Sec. 5)",
        "warp": "warp(P)[x, y] = bilinear sample of the previous frame's P at pixel-index position "
                "(x + motion.X, y + motion.Y) (its continuous position p + motion minus the half-pixel "
                "centre offset), coordinates clamped to [0, W-1] x [0, H-1] before taking the 4 taps "
                "(torch grid_sample, bilinear, padding_mode='border', align_corners=False)",
        "warp_nearest": "as warp but the nearest pixel: index round-half-to-even of the clamped position "
                        "(grid_sample mode='nearest')",
        "in_bounds": "1 where 0 <= x + 0.5 + motion.X <= W and 0 <= y + 0.5 + motion.Y <= H, else 0",
        "box<k>": "k x k box mean at each pixel, stride 1, coordinates clamped to the scale (replicate "
                  "borders), per channel",
        "maxpool<k>": "k x k maximum at each pixel, stride 1, replicate borders, per channel",
        "sigmoid": "1 / (1 + exp(-x))",
        "softmax": "over the channels of one kernel at each pixel: exp(l_j - max_k l_k) / sum_m exp(l_m - max_k l_k)",
    }


def _definitions(c) -> dict[str, str]:
    blank = (f"albedo' = 1 where depth > 0 and max(albedo.R, albedo.G, albedo.B) < {BLANK_ALBEDO} "
             "(a hit with blank albedo is not demodulated), else albedo" if c.unmodulated_blank_albedo
             else "albedo' = albedo")
    out = {
        "albedo_prime": blank,
        "d": f"demodulation factor, per RGB channel: albedo' + {c.demod_eps} where depth > 0, "
             f"{1 + c.demod_eps} where depth <= 0 (escaped ray); full resolution",
        "depth_scale": "mean of depth over the pixels of the WHOLE frame with depth > 0 (1 if there is none); "
                       "never per crop",
        "history": "warp(prev_radiance), where prev_radiance is the previous frame's final radiance "
                   "(linear, not demodulated); 0 on the first frame",
        "valid": "in_bounds * ((prev_hit * hit * (|wd - depth| < depth_rel_tol * depth) * "
                 "(dot(wn, normal) > normal_cos_tol)) OR (not hit AND not prev_hit)), with wd = warp(prev_depth), "
                 "wn = warp(prev_normal) (the bilinear mix, not renormalised), hit = depth > 0, "
                 "prev_hit = wd > 0; 0 everywhere on the first frame",
    }
    if c.exposure_key:
        out["k"] = (f"the sequence's input exposure (Intel Open Image Denoise's autoexposure): k = {c.exposure_key} / "
                    f"2^mean(log2 L_b) over the {EXPOSURE_BIN} x {EXPOSURE_BIN}-pixel bins b of the sequence's FIRST "
                    f"frame (the last row / column of bins partial: their own mean) whose mean luminance L_b "
                    f"({LUMINANCE[0]} R + {LUMINANCE[1]} G + {LUMINANCE[2]} B of color) exceeds {EXPOSURE_EPS}; "
                    "k = 1 if none does; fixed until the history is dropped (a cut), then set again")
        out["exposed"] = ("the network and every step below see k * color, k * history and k * warp(prev_acc) in "
                          "place of color, history and warp(prev_acc); what is kept between frames (the final "
                          "radiance, acc) is divided by k again, in the scene's units")
    if c.history_length:
        out["n"] = (f"history length: n = min(warp_nearest(prev_n) + 1, {ch.HISTORY_LENGTH_MAX}) where "
                    "valid = 1, else 1; n = 1 everywhere on the first frame; kept at full resolution")
    if c.accumulate_input:
        out["acc"] = (f"acc.RGB = lerp(warp(prev_acc.RGB), color, max({c.accumulate_alpha_min}, 1 / n)), "
                      "lerp(a, b, t) = a + t (b - a); acc = color on the first frame; kept at full resolution")
    if c.input_std:
        out["acc_rms"] = (f"acc.rms = sqrt(lerp(warp(prev_acc.rms)^2, l^2, max({c.accumulate_alpha_min}, 1 / n))), "
                          f"l = {LUMINANCE[0]} color.R + {LUMINANCE[1]} color.G + {LUMINANCE[2]} color.B; "
                          "acc.rms = |l| on the first frame; kept with acc.RGB as its 4th channel")
        out["relstd"] = (f"min(sqrt(max(acc.rms^2 - L^2, 0)) / (max(L, 0) + {RELSTD_EPS}), {RELSTD_MAX}), "
                         "L the same luminance of acc.RGB; full resolution (features.relative_std)")
    return out


def _feature_transform(name: str, c) -> str:
    """The formula of feature channel ``name`` at scale i for config ``c``."""
    comp = name.split(".")[-1]
    if name.startswith(("illum.", "history.")) and comp in "RGB":
        src = ("acc" if c.accumulate_input else "color") if name.startswith("illum.") else "history"
        if c.demodulate_per_scale:
            return f"log1p(max(down_i({src}.{comp}) / down_i(d.{comp}), 0))"
        return f"log1p(max(down_i({src}.{comp} / d.{comp}), 0))"
    return {
        "normal.X": "down_i(normal.X)",
        "normal.Y": "down_i(normal.Y)",
        "depth.Z": "down_i(depth / depth_scale)",
        "history.valid": "down_i(valid)",
        "history.length": "down_i(1 / n)",
        "accum.relstd": "down_i(relstd)",
    }[name]


def _output_channels(c) -> list[dict[str, str]]:
    if c.prediction == "direct":
        meaning = {"out.R": "f.R before the residual (log-illumination)", "out.G": "f.G before the residual",
                   "out.B": "f.B before the residual", "compositor.a": "logit of a (sigmoid)",
                   "temporal.alpha": "logit of alpha (sigmoid)"}
        if not c.residual_input:
            meaning.update({k: f"f.{k[-1]} (log-illumination)" for k in ("out.R", "out.G", "out.B")})
        return [{"index": k, "name": name, "meaning": meaning[name]} for k, name in enumerate(c.output_channels)]
    out = []
    for k, name in enumerate(c.output_channels):
        kind, *rest = name.split(".")
        if kind in ("kernel", "hkernel"):
            dy, dx = rest
            what = "noisy illumination L_in" if kind == "kernel" else "warped history L_hist"
            meaning = f"logit of the weight of {what} at (x {int(dx):+d}, y {int(dy):+d})"
        elif name == "compositor.b":
            meaning = f"logit of the detail band gain b = sigmoid({BAND_GAIN_SCALE:g} logit + {BAND_GAIN_OFFSET:g})"
        else:
            meaning = "logit of a (sigmoid)" if kind == "compositor" else "logit of alpha (sigmoid)"
        out.append({"index": k, "name": name, "meaning": meaning})
    return out


def _scale_entry(model: MultiScaleDenoiser, scale: int, file: str) -> dict[str, Any]:
    c = model.config
    unet = model.unets[scale - 1]
    return {
        "scale": scale,
        "file": file,
        "input": INPUT_NAME,
        "output": OUTPUT_NAME,
        "input_channels": list(ch.input_channels(scale < model.n_scales, c.history_length, c.input_std)),
        "output_channel_count": len(c.output_channels),   # names: the top-level output_channels
        "alignment": unet.alignment,
        "padding": f"pad the input (features, then coarse) at the bottom and right to multiples of "
                   f"{unet.alignment} by repeating the last row / column (replicate), run, and crop the "
                   "output back to the scale's h x w",
        "widths": list(c.widths_of(scale)),
        "convs_per_level": c.convs_of(scale),
        "receptive_radius": unet.receptive_radius,
    }


def _combine(c) -> dict[str, Any]:
    """The per-scale combine step: from the raw UNet output to the scale's result."""
    out = _combine_steps(c)
    if c.energy_window:
        k, r = c.energy_window, c.energy_ratio_max
        kc = c.energy_window_coarsest or k
        out["steps"] += [
            "energy renormalisation (docs/method.md), on the result_i above:",
            "x = max(expm1(result_i), 0)",
            "t = up(max(expm1(result_(i+1)), 0))                 (scales 1..N-1: the coarser result "
            "upsampled in the LINEAR domain)",
            "t = max(expm1(features[illum.RGB]), 0)              (coarsest scale N: its own input)",
            "u = low_pass(x)                                      (scales 1..N-1: x blurred as t is)",
            "u = x                                                (coarsest scale N)",
            f"y = x * clamp((box<k>(t) + 1e-6) / (box<k>(u) + 1e-6), {1 / r:g}, {r:g})   (per channel; "
            f"k = {k} at scales 1..N-1, {kc} at the coarsest scale N)",
            "result_i = log1p(min(y, max(x, maxpool<k>(t))))",
        ]
    return out


def _combine_steps(c) -> dict[str, Any]:
    if c.prediction == "direct":
        f = "raw[out.RGB] + features[illum.RGB]" if c.residual_input else "raw[out.RGB]"
        return {
            "domain": "log-illumination",
            "steps": [
                f"f = {f}",
                "a = sigmoid(raw[compositor.a])                    (scales 1..N-1)",
                "c = f - a * low_pass(f) + a * coarse_up            (scales 1..N-1; Vogels et al. 2018, Sec. 5)",
                "c = f                                              (coarsest scale N: no compositor)",
                "alpha = sigmoid(raw[temporal.alpha]) * features[history.valid]",
                "result_i = c + alpha * (features[history.RGB] - c)   (Hasselgren et al. 2020)",
            ],
            "coarse_up": "up(result_(i+1)), the UNet's coarse.R/G/B input",
        }
    k, kh = c.kernel_size, c.history_kernel_size
    if c.domain_mask:   # filtering.apply_domain_kernel, MultiScaleDenoiser._domain_terms
        spatial = [
            "D_i = surface domain at scale i: [escaped, blank] = [depth <= 0, depth > 0 and max(albedo) < "
            f"{BLANK_ALBEDO:g}] of the frame's OWN albedo (before the blank-albedo rule), 2x2-averaged like the features",
            "s(p, q) = 1 - 0.5 * (|de| + |db| + |de + db|),  (de, db) = D_i(p) - D_i(q)",
            f"w = softmax(raw[kernel.*])                         ({k * k} taps)",
            f"F = sum_j w_j s(p_j, p) L_in(p_j) / max(sum_j w_j s(p_j, p), 1e-12),  p_j = (x + dx_j, y + dy_j) "
            f"clamped ({k}x{k}, replicate borders; Bako et al. 2017, within the pixel's surface domain)",
            "a = sigmoid(raw[compositor.a]) * s(up(D_(i+1)), D_i)   (scales 1..N-1; up = bilinear 2x, as coarse_up)",
        ]
        history = (f"H = sum_j wh_j s(p_j, p) v(p_j) L_hist(p_j) / max(sum_j wh_j s(p_j, p) v(p_j), 1e-6),  p_j = "
                   f"(x + dx_j, y + dy_j) clamped ({kh}x{kh}; Hasselgren et al. 2020)")
    else:
        spatial = [
            f"w = softmax(raw[kernel.*])                         ({k * k} taps)",
            f"F = sum_j w_j * L_in(x + dx_j, y + dy_j)           ({k}x{k}, coordinates clamped to the scale: "
            "replicate borders; Bako et al. 2017)",
            "a = sigmoid(raw[compositor.a])                      (scales 1..N-1)",
        ]
        history = (f"H = sum_j wh_j * v(p_j) * L_hist(p_j) / max(sum_j wh_j * v(p_j), 1e-6),  p_j = (x + dx_j, y + dy_j) "
                   f"clamped ({kh}x{kh}; Hasselgren et al. 2020)")
    band = []
    if c.band_gain:
        band.append(f"b = sigmoid({BAND_GAIN_SCALE:g} * raw[compositor.b] + {BAND_GAIN_OFFSET:g})             "
                    "(scales 1..N-1: the detail band gain)")
    variance = [   # MultiScaleDenoiser._noise_variance, filtering.input_variance
        "lum(x) = luminance . x (constants.luminance), per pixel",
        "inv_n = features[history.length], rs = features[accum.relstd], l = lum(L_in)",
        "var_in = (rs * l)^2 * clamp(inv_n, 1 / shrink_n_max, 1) * 4^-(i - 1)   where inv_n < one_sample_inv_n, "
        "else sum_j w'_j (l(p_j) - l)^2 - (lum(F) - l)^2 clamped >= 0 (the variance of l under F's kernel, "
        "about the centre's l: 0 on a flat window)",
        "var_F = var_in * sum_j w'_j^2,  w'_j the normalised weights F was computed with",
    ]
    if c.shrinks:   # MultiScaleDenoiser._shrink_gains, filtering.band_shrinkage
        noise = ([f"{v}   (scales 1..N-1: the band shrinkage)" for v in variance] if not c.shrink_box else
                 ["var_F: as computed before the box step, of the kernel's own F   (scales 1..N-1: the band shrinkage)"])
        band += [
            *noise,
            "dl = lum(F - low_pass(F)),  el = lum(low_pass(F) - max(expm1(coarse_up), 0))",
            "g_b = dl^2 / (dl^2 + shrink_detail * var_F + shrink_eps)   (1 if shrink_detail = 0)",
            "g_a = el^2 / (el^2 + shrink_coarse * var_F + shrink_eps)   (1 if shrink_coarse = 0)",
            "a = 1 - (1 - sigmoid(raw[compositor.a])) * g_a  [ * s(up(D_(i+1)), D_i) with the domain mask ]",
            "b = b * g_b   (b = g_b without the detail band gain)",
        ]
    if band:
        band.append("C = max(F - a * low_pass(F) + a * max(expm1(coarse_up), 0) - (1 - b) * (F - low_pass(F)), 0)"
                    "   (scales 1..N-1; Vogels et al. 2018, the detail band scaled by b)")
    else:
        band.append("C = max(F - a * low_pass(F) + a * max(expm1(coarse_up), 0), 0)   (scales 1..N-1; Vogels et al. 2018)")
    return {
        "domain": "linear demodulated illumination; result_i back in log1p",
        "steps": [
            "L_in = max(expm1(features[illum.RGB]), 0)",
            *spatial,
            *_geometry_steps(c),
            *_box_steps(c, variance),
            *band,
            "C = F                                               (coarsest scale N)",
            "v = features[history.valid]",
            "L_hist = max(expm1(features[history.RGB]), 0)",
            f"wh = softmax(raw[hkernel.*])                       ({kh * kh} taps)",
            history,
            "alpha = sigmoid(raw[temporal.alpha]) * v",
            "result_i = log1p(C + alpha * (H - C))",
        ],
        "coarse_up": "up(result_(i+1)), the UNet's coarse.R/G/B input (upsampled in the log domain)",
        "kernel_taps": f"kernel.<dy>.<dx> (and hkernel.<dy>.<dx>): row-major, dy then dx, each from -r to r "
                       f"(r = {k // 2}, {kh // 2}); channel j of a kernel is tap (dy, dx) = (j // k - r, j % k - r)",
    }


def _geometry_steps(c) -> list[str]:
    """With ``coarse_geometry``: the coarser result's joint bilateral upsampling, read by the compositor
    and the band shrinkage within a cap (filtering.joint_bilateral_upsample2x, MultiScaleDenoiser._geometry_cap)."""
    if not c.coarse_geometry:
        return []
    dom = " * s(D_(i+1)(tap j), D_i(p))" if c.domain_mask else ""
    return [
        "J = joint bilateral upsampling of max(expm1(result_(i+1)), 0)   (scales 1..N-1), where:",
        "  c_j = max(expm1(result_(i+1)), 0) at the 4 taps j of up (per axis: src = max((x + 0.5) / 2 - 0.5, 0), "
        "taps floor(src) and min(floor(src) + 1, n - 1), weights 1 - frac(src) and frac(src); b_j their products)",
        "  (nx_j, ny_j, z_j) = 2x2 means of features_i[normal.X, normal.Y, depth.Z] at tap j (scale i's own "
        "features, replicate-padded to even sizes)",
        "  gx = minmod(z(x + 1) - z(x), z(x) - z(x - 1)),  gy likewise   (minmod: the argument of smaller "
        "magnitude, 0 where the signs differ; replicate borders)",
        f"  s_j = clamp(n_j . n(p), 0, 1)^{BOX_NORMAL_POWER} * exp(-|z_j - (z(p) + gx * ox_j + gy * oy_j)| / "
        f"(box_depth_sigma * max(|z(p)|, 1e-4))){dom},  (ox_j, oy_j) = (2 tx_j + 0.5 - x, 2 ty_j + 0.5 - y), "
        "(tx_j, ty_j) tap j's coarse pixel",
        "  J = sum_j b_j (s_j + jbu_floor) c_j / sum_j b_j (s_j + jbu_floor)",
        "F_kernel = F as the kernel gives it (before the box step below)",
        "G = min(J, max(max(expm1(coarse_up), 0), box_cap * F_kernel))   (per channel; scales 1..N-1: the band "
        "shrinkage's el and the compositor's C read G in place of max(expm1(coarse_up), 0); the box's U does not)",
        *_support_steps(c),
    ]


def _support_steps(c) -> list[str]:
    """With ``coarse_support``: the compositor's support gain (filtering.support_gain)."""
    if not c.coarse_support:
        return []
    surf = "clamp(1 - D_i.escaped - D_i.blank, 0, 1)" if c.domain_mask else "1"
    return [
        "S = sum_j b_j s_j   (J's taps, without jbu_floor: the share of the bilinear weight on the pixel's surface)",
        f"g_s = 1 - surf * (1 - clamp(S, 0, 1)^coarse_support),  surf = {surf}   (scales 1..N-1)",
        "a = a * g_s   (the compositor's a below, after every other gain)",
    ]


def _box_steps(c, variance: list[str]) -> list[str]:
    """With ``shrink_box``: F shrunk towards the input's edge-stopped box mean at every scale
    (MultiScaleDenoiser._shrink_box, filtering.edge_stopped_box_mean), var_F of F before it."""
    if not c.shrink_box:
        return []
    k = c.kernel_size
    dom = " * s(p_j, p)" if c.domain_mask else ""
    return [
        *(f"{v}   (every scale: of F as the kernel gives it)" for v in variance),
        "n = (nx, ny, sqrt(max(1 - nx^2 - ny^2, 0))),  (nx, ny) = features[normal.X/Y],  z = features[depth.Z]",
        f"e_j = clamp(n(p_j) . n(p), 0, 1)^{BOX_NORMAL_POWER} * exp(-|z(p_j) - z(p)| / (box_depth_sigma * "
        f"max(|z(p)|, 1e-4) * max(|dx_j|, |dy_j|, 1))){dom}   (F's {k}x{k} taps)",
        "T = sum_j e_j L_in(p_j) / max(sum_j e_j, 1e-12)     (the input's edge-stopped box mean)",
        "U = box_cap * max(expm1(coarse_up), 0)   (scales 1..N-1);  U = box_cap * L_in   (scale N)",
        "T = min(T, max(F, U))                               (per channel: the box's cap)",
        "tl = lum(F - T),  g_t = tl^2 / (tl^2 + shrink_box * var_F + shrink_eps)",
        "F = T + g_t * (F - T)                               (every scale; the steps below read this F, "
        "and var_F as computed above)",
    ]


def _history_state(c) -> dict[str, Any]:
    keep = ["radiance (3): the final radiance", "depth (1)", "normal (3)"]
    if c.history_length:
        keep.append("n (1): the history length")
    return {
        "keep": keep,
        "first_frame": "no state: history = 0, valid = 0" + (", n = 1" if c.history_length else ""),
        "reset": "drop the state on a cut or a change of size",
        "precision": "float32 in training; fovden's inference keeps it in float16 (depth stored as "
                     "depth / depth_scale, radiance saturating at 65504): validation metrics moved by <= 6e-6 relative",
    }
