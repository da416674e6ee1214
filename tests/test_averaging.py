"""Checkpoint averaging (fovden.train.averaging, scripts/average_weights.py)."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fovden.errors import FovdenError
from fovden.model import MultiScaleDenoiser, NetworkConfig
from fovden.model.network import load_checkpoint, save_checkpoint
from fovden.train.averaging import average_checkpoints, parse_source, write_average

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(widths=(4, 6), n_scales=2)


def _ckpt(tmp_path, name, seed, **cfg):
    torch.manual_seed(seed)
    model = MultiScaleDenoiser(NetworkConfig(**{**SMALL, **cfg}))
    path = tmp_path / name
    save_checkpoint(path, model, meta={"step": seed})
    return path, model


def test_weighted_average_is_the_convex_combination(tmp_path):
    a, ma = _ckpt(tmp_path, "a.pt", 1)
    b, mb = _ckpt(tmp_path, "b.pt", 2)
    model, meta = average_checkpoints([(a, 3.0), (b, 1.0)])   # weights normalised: 0.75 / 0.25
    sa, sb = ma.state_dict(), mb.state_dict()
    for k, v in model.state_dict().items():
        assert torch.allclose(v, 0.75 * sa[k] + 0.25 * sb[k], atol=1e-6), k
    assert [s["weight"] for s in meta["averaged_from"]] == [0.75, 0.25]
    assert [s["step"] for s in meta["averaged_from"]] == [1, 2]


def test_one_source_gives_its_own_weights_and_the_file_loads(tmp_path):
    a, ma = _ckpt(tmp_path, "a.pt", 1)
    out = write_average([(a, 1.0)], tmp_path / "out.pt", note="copy")
    model, payload = load_checkpoint(out)
    assert all(torch.equal(v, ma.state_dict()[k]) for k, v in model.state_dict().items())
    assert payload["meta"]["note"] == "copy" and payload["meta"]["averaged_from"][0]["path"] == str(a)


def test_other_networks_bad_weights_and_overwriting_are_refused(tmp_path):
    a, _ = _ckpt(tmp_path, "a.pt", 1)
    c, _ = _ckpt(tmp_path, "c.pt", 3, widths=(4, 8))
    with pytest.raises(FovdenError, match="c.pt: another network.*widths"):
        average_checkpoints([(a, 1.0), (c, 1.0)])
    with pytest.raises(FovdenError, match="> 0"):
        average_checkpoints([(a, 0.0)])
    before = a.read_bytes()
    with pytest.raises(FovdenError, match="one of the sources"):
        write_average([(a, 1.0)], a)
    assert a.read_bytes() == before


def test_parse_source():
    assert parse_source("x/step100.pt") == ("x/step100.pt", 1.0)
    assert parse_source("x/step100.pt:0.25") == ("x/step100.pt", 0.25)
    with pytest.raises(FovdenError, match="PATH:WEIGHT"):
        parse_source("x/step100.pt:half")


def test_script_reports_a_bad_file_without_a_traceback(tmp_path):
    a, _ = _ckpt(tmp_path, "a.pt", 1)
    missing = tmp_path / "missing.pt"
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "average_weights.py"), "--out",
                          str(tmp_path / "o.pt"), str(a), str(missing)], capture_output=True, text=True)
    assert res.returncode == 2 and "missing.pt" in res.stderr and "Traceback" not in res.stderr
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "average_weights.py"), "--out",
                          str(tmp_path / "o.pt"), f"{a}:1", f"{a}:3"], capture_output=True, text=True)
    assert res.returncode == 0 and (tmp_path / "o.pt").is_file()
