"""A quality floor for the shipped weights (issue 13): on a small built-in sequence they must
remove most of the noise. A floor, not a tuned figure: at most a third of the noisy input's
relMSE (the shipped v10 weights reach about a quarter; an untrained network of their
architecture about 0.36 of it, so replaced or broken weights fail)."""

from __future__ import annotations

import pytest
import torch

from fovden.infer import FoveatedDenoiser
from fovden.metrics import relmse
from fovden.model.network import default_weights_path
from fovden.sequence import open_sequence
from fovden.synthetic import write_synthetic_sequence

FLOOR = 1.0 / 3.0
LAYERS = ("color", "albedo", "normal", "depth", "motion")


@pytest.mark.skipif(not default_weights_path().is_file(), reason="no shipped weights in this checkout")
@pytest.mark.parametrize("full", [True, False], ids=["full", "foveated"])
def test_shipped_weights_remove_most_of_the_noise(tmp_path, full):
    seq = open_sequence(write_synthetic_sequence(tmp_path / "s", 96, 64, 8, seed=0, scene="square"))
    den = FoveatedDenoiser(full=full)
    out_err, noisy_err = [], []
    for frame in seq:
        out = den({k: frame.layers[k] for k in LAYERS}).radiance
        assert torch.isfinite(out).all()
        if frame.index >= 2:          # after the history has started to accumulate
            out_err.append(relmse(out, frame.reference))
            noisy_err.append(relmse(frame.color, frame.reference))
    ratio = sum(out_err) / sum(noisy_err)
    assert ratio <= FLOOR, f"shipped weights leave {ratio:.2f} of the noisy input's relMSE (floor {FLOOR:.2f})"
