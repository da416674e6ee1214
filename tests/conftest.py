"""Shared test fixtures: tiny synthetic sequences, a randomly initialised checkpoint, the fused kernels."""

from __future__ import annotations

import shutil

import pytest
import torch


@pytest.fixture(autouse=True)
def _seeded_generators():
    """Every test starts from the same global random state (torch, numpy, random), so that a test's
    draws do not depend on which tests ran before it: a draw that fails a tolerance fails every run,
    not one run in a few hundred (a history buffer drawn from the global generator once did)."""
    import random

    import numpy as np

    random.seed(0)
    np.random.seed(0)
    torch.manual_seed(0)


@pytest.fixture
def make_sequence(tmp_path):
    """Factory: ``make_sequence(name="seq", width=48, height=32, frames=4, **kw)`` -> path of a
    :func:`fovden.synthetic.write_synthetic_sequence` sequence (``kw``: seed, reference, gaze, ...)."""
    from fovden.synthetic import write_synthetic_sequence

    def _make(name="seq", width=48, height=32, frames=4, **kw):
        return write_synthetic_sequence(tmp_path / name, width, height, frames, **kw)

    return _make


@pytest.fixture
def random_weights(tmp_path):
    """Path of a checkpoint of a randomly initialised default network."""
    from fovden.model import MultiScaleDenoiser, save_checkpoint

    torch.manual_seed(0)
    path = tmp_path / "random.pt"
    save_checkpoint(path, MultiScaleDenoiser(), meta={"note": "random init for tests"})
    return path


def perfect_result(ref):
    """A ``DenoiseResult`` equal to ``ref`` (1, 3, H, W), every layer its exact downsampling:
    what a perfect denoiser returns (fakes for the evaluation tests)."""
    import torch

    from fovden.infer import DenoiseResult, LayerResult
    from fovden.metrics import downsample_to_layer

    layers = {}
    for i in range(1, 5):
        x = downsample_to_layer(ref, i)
        whole = (0, 0, x.shape[-1], x.shape[-2])
        layers[i] = LayerResult(i, torch.log1p(x), x, whole, whole, (x.shape[-1], x.shape[-2]))
    return DenoiseResult(ref.clone(), layers, None, {"total": 1.0})


@pytest.fixture(scope="session")
def fused():
    """The compiled fused CPU kernels (fovden.kernels); skips where there is no C++ compiler."""
    from fovden import kernels

    if shutil.which("c++") is None and shutil.which("g++") is None:
        pytest.skip("no C++ compiler: inference uses the PyTorch path")
    m = kernels.load()
    assert m is not None, f"fused kernels failed to build: {kernels.status()}"
    return m


@pytest.fixture
def checkpoint_without(tmp_path):
    """Factory: ``checkpoint_without(model, field)`` -> path of ``model`` saved as a checkpoint whose
    config lacks ``field``, as written before that field existed."""
    from fovden.model import save_checkpoint

    def _write(model, field, name="old.pt"):
        path = tmp_path / name
        save_checkpoint(path, model)
        payload = torch.load(path, weights_only=False)
        del payload["config"][field]
        torch.save(payload, path)
        return path

    return _write
