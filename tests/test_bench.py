"""fovden bench (fovden.bench): synthetic input, the targets on known timings, a tiny smoke run."""

import json
import math

import pytest
import torch

from fovden.bench import (TARGET_OIDN_FRACTION, TARGET_SPEEDUP_CENTRE, TARGET_SPEEDUP_CORNER, BenchConfig,
                          BenchResult, ModeResult, evaluate_targets, format_report, run_bench)
from fovden.cli import main
from fovden.synthetic import synthetic_frame
from fovden.warp import backward_warp

W, H = 128, 72


def test_synthetic_frames_are_consistent_with_their_motion():
    f0, f1 = synthetic_frame(W, H, 0), synthetic_frame(W, H, 1)
    assert f1["color"].shape == (1, 3, H, W) and f1["motion"].shape == (1, 2, H, W)
    assert torch.allclose(f1["normal"].norm(dim=1), torch.ones(1, H, W), atol=1e-5)
    assert (f1["normal"][:, 2] > 0).all() and (f1["depth"] > 0).all() and (f1["color"] >= 0).all()
    assert ((f1["albedo"] >= 0) & (f1["albedo"] <= 1)).all()
    # backward motion: frame 0 sampled at p + motion(p) is frame 1 at p (away from the borders)
    warped = backward_warp(f0["albedo"], f1["motion"])
    assert torch.allclose(warped[..., 2:-2, 2:-2], f1["albedo"][..., 2:-2, 2:-2], atol=1e-3)
    assert not torch.allclose(f0["albedo"], f1["albedo"], atol=1e-3)   # it does move


def test_run_bench_smoke_reports_every_mode_and_bounds():
    res = run_bench(BenchConfig(width=W, height=H, frames=2, warmup=0), log=lambda *a: None)
    assert list(res.modes) == ["full", "foveated-centre", "foveated-corner", "oidn-fast", "oidn-balanced",
                               "oidn-high", "svgf"]
    whole = sum(math.ceil(W / 2 ** k) * math.ceil(H / 2 ** k) for k in range(4))
    for m in res.modes.values():
        assert m.frames == 2 and 0 < m.min_ms <= m.median_ms <= m.max_ms and m.peak_mem_mb > 0
    full = res.modes["full"]
    assert full.whole_px == full.computed_px == whole and full.halo_bound == 1.0 and full.core_bound is None
    for name in ("foveated-centre", "foveated-corner"):
        fov = res.modes[name]
        assert fov.whole_px == whole and 0 < fov.computed_px <= whole
        assert fov.core_bound >= fov.halo_bound >= 1.0       # halos only ever add pixels
        assert {"prepare", "layer4", "composite", "other", "total"} <= set(fov.stages_ms)
    # the corner gaze computes fewer pixels than the centre gaze
    assert res.modes["foveated-corner"].computed_px < res.modes["foveated-centre"].computed_px
    assert [t.name for t in res.targets][0].startswith("speedup") and len(res.targets) == 3
    # each target's value, verdict and report row, worked out again from the modes' medians
    med = {k: v.median_ms for k, v in res.modes.items()}
    expected = [(med["full"] / med["foveated-centre"], TARGET_SPEEDUP_CENTRE, ">="),
                (med["full"] / med["foveated-corner"], TARGET_SPEEDUP_CORNER, ">="),
                (med["foveated-centre"] / med["oidn-fast"], TARGET_OIDN_FRACTION, "<=")]
    report = format_report(res)
    for t, (value, goal, op) in zip(res.targets, expected):
        met = value >= goal if op == ">=" else value <= goal
        assert t.value == pytest.approx(value, rel=1e-12) and t.passed == met
        row = next(line for line in report.splitlines() if line.startswith(f"| {t.name} |"))
        assert row.endswith("| PASS |" if met else "| MISS |"), row
    assert "| full |" in report and "| svgf |" in report
    assert res.to_dict()["speedups"]["svgf_over_foveated_centre"] == pytest.approx(med["svgf"] / med["foveated-centre"])


def _mode(name, ms):
    return ModeResult(name, median_ms=ms, min_ms=ms, max_ms=ms, frames=1)


def test_targets_known_answers():
    # full 60 ms, centre 10 ms (6.0x: exactly the goal, met), corner 5 ms (12x < 15x: missed),
    # OIDN fast 40 ms (centre / OIDN = 0.25: exactly the goal, met)
    modes = {m.name: m for m in (_mode("full", 60.0), _mode("foveated-centre", 10.0),
                                 _mode("foveated-corner", 5.0), _mode("oidn-fast", 40.0))}
    targets = evaluate_targets(modes)
    assert [(t.value, t.passed) for t in targets] == [(6.0, True), (12.0, False), (0.25, True)]
    assert [t.goal for t in targets] == [">= 6x", ">= 15x", "<= 0.25"]
    # one slower foveated frame turns the centre and OIDN targets into misses
    modes["foveated-centre"] = _mode("foveated-centre", 10.5)
    assert [t.passed for t in evaluate_targets(modes)] == [False, False, False]
    # without OIDN there is no OIDN target
    assert [t.name for t in evaluate_targets({k: modes[k] for k in ("full", "foveated-corner")})] == [
        "speedup full/foveated, gaze corner"]


def test_paired_speedup_is_the_median_of_per_frame_ratios():
    # a machine that is 3x slower in the last two cycles: every cycle's full frame is 10x its corner
    # frame, but the corner's median (100 ms) comes from the fast phase and the full's (3000 ms) from
    # the slow one, so the ratio of medians says 30x
    full = ModeResult("full", 3000.0, 1000.0, 3300.0, 3, times_ms=[1000.0, 3300.0, 3000.0])
    corner = ModeResult("foveated-corner", 100.0, 100.0, 300.0, 3, times_ms=[100.0, 100.0, 300.0])   # ratios 10, 33, 10
    modes = {"full": full, "foveated-corner": corner}
    machine = {"cpu": "test", "torch": torch.__version__, "torch_threads": 1}
    res = BenchResult(BenchConfig(width=W, height=H), machine, "test", modes, evaluate_targets(modes))
    assert res.speedup("full", "foveated-corner") == pytest.approx(30.0)
    assert res.paired_speedup("full", "foveated-corner") == pytest.approx(10.0)
    assert res.to_dict()["speedups_paired"]["full_over_foveated_corner"] == pytest.approx(10.0)
    assert res.to_dict()["speedups_paired"]["full_over_foveated_centre"] is None   # no centre mode
    assert "foveated-corner 10.00x" in format_report(res)
    corner.times_ms = [100.0, 100.0]                   # frame counts differ: no pairing
    assert res.paired_speedup("full", "foveated-corner") is None


def test_cli_writes_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--width", str(W), "--height", str(H), "--frames", "1", "--warmup", "0",
                 "--no-oidn", "--no-svgf", "--threads", "1", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert set(data["modes"]) == {"full", "foveated-centre", "foveated-corner"}
    assert data["config"]["threads"] == 1 and data["machine"]["torch_threads"] == 1
    assert data["speedups"]["full_over_foveated_centre"] > 0
    assert data["speedups"]["oidn_fast_over_foveated_centre"] is None
    assert data["speedups"]["svgf_over_foveated_centre"] is None and data["config"]["svgf"] is False
    assert "speedup full/foveated" in capsys.readouterr().out


def test_cli_bad_size_is_a_one_line_error(capsys):
    assert main(["bench", "--width", "8", "--height", "8", "--no-oidn"]) == 2
    assert "too small" in capsys.readouterr().err


def test_cli_times_svgf_without_oidn(tmp_path):
    out = tmp_path / "bench.json"
    assert main(["bench", "--width", "64", "--height", "32", "--frames", "2", "--warmup", "1", "--no-oidn",
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert set(data["modes"]) == {"full", "foveated-centre", "foveated-corner", "svgf"}
    assert data["modes"]["svgf"]["frames"] == 2 and data["modes"]["svgf"]["median_ms"] > 0


def test_sky_rows_are_escaped_rays_and_the_fraction_is_checked():
    """--sky: the top rows of every benchmark frame are misses (depth, albedo, normal 0), so a
    network with the surface-domain mask runs it (a frame of surfaces only skips it)."""
    import torch

    from fovden.bench import SKY_RADIANCE, BenchConfig, bench_frame
    from fovden.errors import FovdenError
    from fovden.model.features import surface_domain

    cfg = BenchConfig(width=64, height=40, sky=0.25)
    f = bench_frame(cfg, 0, torch.device("cpu"))
    d = surface_domain(f["albedo"], f["depth"])
    assert bool(d[0, 0, :10].all()) and not bool(d[0, 0, 10:].any())
    assert torch.all(f["color"][..., :10, :] == SKY_RADIANCE)
    plain = bench_frame(BenchConfig(width=64, height=40), 0, torch.device("cpu"))
    assert not bool(surface_domain(plain["albedo"], plain["depth"]).any())
    with pytest.raises(FovdenError, match="--sky"):
        BenchConfig(sky=1.5)
