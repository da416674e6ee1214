"""UNet runtimes (issue 15): ONNX Runtime and OpenVINO run the exported UNets inside
FoveatedDenoiser to the PyTorch backend's results, to float rounding."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch

from fovden.bench import BenchConfig, bench_plan
from fovden.cli import main
from fovden.errors import FovdenError
from fovden.infer import FoveatedDenoiser
from fovden.model import MultiScaleDenoiser
from fovden.runtimes import exported_unets, network_digest
from fovden.sequence import read_exr
from fovden.synthetic import synthetic_frame

HAS_ORT = importlib.util.find_spec("onnxruntime") is not None
HAS_OV = importlib.util.find_spec("openvino") is not None
HAS_EXPORTER = all(importlib.util.find_spec(m) is not None for m in ("onnx", "onnxscript"))
needs_ort = pytest.mark.skipif(not (HAS_ORT and HAS_EXPORTER), reason="onnxruntime / onnx exporter not installed")
needs_ov = pytest.mark.skipif(not (HAS_OV and HAS_EXPORTER), reason="openvino / onnx exporter not installed")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One export cache for the module (each network is exported once)."""
    mp = pytest.MonkeyPatch()
    folder = tmp_path_factory.mktemp("fovden-cache")
    mp.setenv("FOVDEN_CACHE", str(folder))
    yield folder
    mp.undo()


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(5)
    return MultiScaleDenoiser().eval()


def _frames(n=4, w=96, h=64):
    return [synthetic_frame(w, h, t, seed=2, scene="pan") for t in range(n)]


def _outputs(model, runtime, full, frames):
    den = FoveatedDenoiser(model=model, full=full, runtime=runtime)
    if runtime != "torch":   # the UNets really run there: count the calls
        calls = []
        inner = den._unets.__call__
        den._torch.unets = den._unets = lambda scale, x: calls.append(scale) or inner(scale, x)
        if den._fused_backend is not None:
            den._fused_backend.unets = den._unets
    out = [den(f, gaze=(30.0, 20.0)).radiance for f in frames]
    if runtime != "torch":
        assert len(calls) >= len(frames) * (4 if full else 1), f"{runtime}: UNets called {len(calls)} times"
    return out


def _assert_equal_to_rounding(got, ref, what):
    for t, (a, b) in enumerate(zip(got, ref)):
        assert torch.allclose(a, b, rtol=1e-3, atol=1e-4), \
            f"{what}: frame {t} differs by up to {float((a - b).abs().max()):.3g}"


@pytest.mark.parametrize("runtime", [pytest.param("onnxruntime", marks=needs_ort),
                                     pytest.param("openvino", marks=needs_ov)])
@pytest.mark.parametrize("full", [True, False], ids=["full", "foveated"])
def test_runtime_equals_the_pytorch_backend(cache, model, runtime, full):
    """4 frames (history, kernel combine, foveated crops of changing size at the coarse layers)."""
    frames = _frames()
    ref = _outputs(model, "torch", full, frames)
    _assert_equal_to_rounding(_outputs(model, runtime, full, frames), ref, f"{runtime}, full={full}")


@needs_ov
def test_openvino_bf16_runs_and_stays_near(cache, model):
    """bfloat16 is a measured option, not equal: finite, and within a loose bound of float32."""
    frames = _frames(n=2)
    ref = _outputs(model, "torch", True, frames)
    got = _outputs(model, "openvino-bf16", True, frames)
    for a, b in zip(got, ref):
        assert bool(torch.isfinite(a).all())
        rel = float(((a - b) ** 2).mean() / (b ** 2).mean())
        assert rel < 0.05, f"bf16 relative squared error {rel:.3g}"


@needs_ort
def test_export_is_cached_per_network(cache, model):
    files = exported_unets(model)
    mtimes = {s: p.stat().st_mtime_ns for s, p in files.items()}
    assert exported_unets(model) == files
    assert {s: p.stat().st_mtime_ns for s, p in files.items()} == mtimes     # not exported again
    other = MultiScaleDenoiser()
    assert network_digest(other) != network_digest(model)


@needs_ort
def test_denoise_cli_backend_onnxruntime_writes_the_torch_frames(cache, make_sequence, random_weights, tmp_path):
    seq = make_sequence(width=64, height=48, frames=3)
    for backend in ("torch", "onnxruntime"):
        assert main(["denoise", str(seq), "--out", str(tmp_path / backend), "--weights", str(random_weights),
                     "--device", "cpu", "--gaze", "20,20", "--backend", backend]) == 0
    for t in range(3):
        a, _ = read_exr(tmp_path / "torch" / f"frame_{t:04d}.exr")
        b, _ = read_exr(tmp_path / "onnxruntime" / f"frame_{t:04d}.exr")
        assert a.keys() == b.keys() and {"R", "G", "B"} <= set(a)
        for k in a:
            assert np.allclose(b[k], a[k], rtol=1e-3, atol=1e-4), f"frame {t} channel {k}"


def test_unknown_or_misplaced_backend_is_a_named_error(model, capsys):
    with pytest.raises(FovdenError, match="unknown backend"):
        FoveatedDenoiser(model=model, runtime="tensorrt")
    with pytest.raises(FovdenError, match="CPU only"):
        FoveatedDenoiser(model=model, runtime="onnxruntime", device="meta")
    with pytest.raises(SystemExit):
        main(["bench", "--backend", "torch,torch"])
    assert "distinct names" in capsys.readouterr().err


def test_bench_plan_names_each_runtime_and_the_moving_gaze():
    cfg = BenchConfig(width=64, height=48, frames=3, warmup=1, runtimes=("torch", "onnxruntime"), moving_gaze=True)
    plan = bench_plan(cfg)
    names = [p[0] for p in plan]
    assert names == ["full", "foveated-centre", "foveated-corner", "foveated-moving",
                     "full@onnxruntime", "foveated-centre@onnxruntime", "foveated-corner@onnxruntime",
                     "foveated-moving@onnxruntime"]
    moving = plan[3][1]
    assert isinstance(moving, list) and len(moving) == 4 and len(set(moving)) == 4   # a new gaze every frame
    assert {p[3] for p in plan[4:]} == {"onnxruntime"}
