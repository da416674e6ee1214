"""``fovden eval``: per-layer tests on known inputs, a perfect denoiser, the CLI end to end, errors."""

import json
import math

import pytest
import torch

from fovden.cli import main
from fovden.evaluate import (EvalConfig, blend_band_mask, check_layer_target, evaluate_sequence, layer_ratio,
                             per_layer_tests, to_json, write_report)
from fovden.foveation import FoveationLayout
from fovden.metrics import downsample_to_layer
from conftest import perfect_result
from fovden.sequence import open_sequence


def _ref(h=32, w=48):
    torch.manual_seed(1)
    return torch.rand(1, 3, h, w) + 0.1


def test_per_layer_tests_on_known_inputs():
    ref = _ref(31, 45)  # odd sizes: layer i is ceil(size / 2^(i-1))
    exact = {i: downsample_to_layer(ref, i) for i in range(1, 5)}
    assert [tuple(exact[i].shape[-2:]) for i in range(1, 5)] == [(31, 45), (16, 23), (8, 12), (4, 6)]
    res = per_layer_tests(exact, ref, ref)
    assert all(v == {"test1": 0.0, "test2": 0.0} for v in res.values())
    # layer outputs 10% too bright, layer 1 exact: test 1 = mean((0.1 r)^2 / (r^2 + 0.01)), test 2 = 0
    res = per_layer_tests({i: 1.1 * x for i, x in exact.items()}, ref, ref)
    for i, x in exact.items():
        expected = float(((0.1 * x.double()) ** 2 / (x.double() ** 2 + 0.01)).mean())
        assert res[i]["test1"] == pytest.approx(expected, rel=1e-5) and res[i]["test2"] == 0.0
    # test 2 downsamples layer 1's output: a constant offset survives box filtering unchanged
    res = per_layer_tests(exact, ref + 0.2, ref)
    for i, x in exact.items():
        assert res[i]["test2"] == pytest.approx(float((0.04 / (x.double() ** 2 + 0.01)).mean()), rel=1e-5)
    with pytest.raises(ValueError, match="layer 2"):
        per_layer_tests({2: exact[1]}, ref, ref)  # a crop/whole-frame mix-up is caught


def test_target_check_and_ratio():
    assert layer_ratio(0.0, 0.0) == 1.0 and math.isinf(layer_ratio(1.0, 0.0))
    per_layer = {1: {"test1": 1.0, "test2": 1.0}, 2: {"test1": 1.5, "test2": 1.0}, 3: {"test1": 1.6, "test2": 1.0}}
    misses = check_layer_target(per_layer)
    assert [m["layer"] for m in misses] == [3] and misses[0]["ratio"] == pytest.approx(1.6)


def test_blend_band_mask_is_the_fade_annulus():
    layout = FoveationLayout(96, 64, (16.0, 32.5), radii=(16.0, 40.0, 200.0), band=4.0)
    band = blend_band_mask(layout)[0, 0]                   # row 32's centres are at y = 32.5
    assert band.shape == (64, 96)
    assert not band[32, 16] and band[32, 16 + 14]          # d = 14.5 lies in (12, 16)
    assert not band[32, 16 + 8] and band[32, 16 + 37]      # d = 8.5: pure layer 1; 37.5 in (36, 40)
    assert not band[32, 16 + 17] and not band[32, 95]      # d = 17.5: pure layer 2; d = 79.5: layer 3


class PerfectDenoiser:
    """Fake denoiser whose every layer equals the downsampled reference of the current frame."""

    def __init__(self, seq_path):
        seq = open_sequence(seq_path)
        self.refs = [seq.read_frame(t).reference for t in range(len(seq))]
        self.t = 0

    def reset(self):
        self.t = 0

    def __call__(self, frame, gaze=None):
        assert "reference" not in frame  # the denoisers only see the inputs
        ref = self.refs[self.t]
        self.t += 1
        return perfect_result(ref)


def test_perfect_denoiser_scores_perfectly(make_sequence, tmp_path):
    seq = make_sequence(width=48, height=32, frames=3, gaze={0: (10.0, 10.0), 2: (30.0, 20.0)})
    res = evaluate_sequence(seq, full=PerfectDenoiser(seq), foveated=PerfectDenoiser(seq), oidn=None,
                            config=EvalConfig(fvvdp=True), progress=False, log=lambda *a: None)
    assert res["gaze_moving"] and res["frames"] == 3 and not res["target_misses"]
    assert all(v["test1"] == 0.0 and v["test2"] == 0.0 for v in res["per_layer"].values())
    for m in ("full", "foveated"):
        row = res["metrics"][m]
        assert row["relmse"] == 0.0 and math.isinf(row["psnr"]) and row["ssim"] == pytest.approx(1.0)
        assert row["flip"] == 0.0 and row["temporal"] == 0.0 and row["temporal_band"] == 0.0
        assert row["fvvdp_jod"] == pytest.approx(10.0, abs=1e-3)
    noisy = res["metrics"]["noisy"]
    assert noisy["relmse"] > 0.1 and noisy["temporal"] > 0 and noisy["fvvdp_jod"] < 9.5
    assert "oidn" not in res["metrics"] and "svgf" not in res["metrics"]
    # light bounds: the reference itself has the reference's energy and is never further from it
    # than the noisy input; the noisy input never exceeds its own window maximum / 1.25
    light = res["light"]
    assert set(light) == {"noisy", "full", "foveated"}
    for m in ("full", "foveated"):
        assert light[m]["energy_ratio"] == pytest.approx(1.0) and light[m]["energy_pass"]
        assert light[m]["energy_excess_max"] <= 0 and light[m]["energy_excess_pass"] and light[m]["frames"] == 3
    assert light["noisy"]["energy_excess_max"] == 0.0 and light["noisy"]["peak_ratio"] <= 0.8
    payload = json.dumps(to_json({"sequences": [res]}), allow_nan=False)  # strict JSON: inf PSNR -> null
    assert '"psnr": null' in payload and '"strip":' not in payload


def test_eval_cli_end_to_end(make_sequence, random_weights, tmp_path, capsys):
    seq = make_sequence(width=48, height=32, frames=3, gaze={0: (5.0, 5.0), 2: (40.0, 20.0)})
    out, js = tmp_path / "report", tmp_path / "eval.json"
    rc = main(["eval", str(seq), "--weights", str(random_weights), "--report", str(out), "--json", str(js)])
    assert rc == 0
    text = capsys.readouterr().out
    data = json.loads(js.read_text())
    t = data["target"]        # the printed verdict is the JSON's, with its rule and miss count
    if t["holds"]:
        assert f"target holds: {t['rule']}" in text and not t["misses"]
    else:
        assert f"target MISSED: {t['rule']}; {len(t['misses'])} miss(es)" in text
    assert ("target holds" in text) != ("target MISSED" in text)
    r = data["sequences"][0]
    assert set(r["metrics"]) == {"noisy", "oidn", "svgf", "full", "foveated"} and r["gaze_moving"]
    assert set(r["light"]) == set(r["metrics"]) and r["median_ms"]["svgf"] > 0
    for v in r["light"].values():
        assert v["frames"] == 3 and isinstance(v["peak_pass"], bool) and v["energy_ratio"] > 0
    assert set(r["per_layer"]) == {"1", "2", "3", "4"}
    # test 1 and test 2 coincide at layer 1 (the same image against the same reference)
    assert r["per_layer"]["1"]["test1"] == pytest.approx(r["per_layer"]["1"]["test2"])
    for m in r["metrics"].values():
        assert 0 <= m["ssim"] <= 1 and m["fvvdp_jod"] is not None and m["temporal_band"] is not None
    assert r["metrics"]["oidn"]["relmse"] < r["metrics"]["noisy"]["relmse"]
    assert r["metrics"]["svgf"]["relmse"] < r["metrics"]["noisy"]["relmse"]
    assert r["fvvdp"]["display"] == "standard_fhd" and data["target"]["ratio_max"] == 1.5
    md = (out / "report.md").read_text()
    assert "fig3_layers.png" in md and "standard_fhd" in md and "| fovden foveated |" in md
    assert "| SVGF |" in md and "peak ratio (<= 1)" in md and "noisy | OIDN | SVGF | full | foveated" in md
    assert "PASS" in md or "MISS" in md
    for png in ("fig3_layers.png", "comparison.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_for_two_scenes_has_mean(make_sequence, tmp_path):
    seqs = [make_sequence(name=n, width=48, height=32, frames=2) for n in ("a", "b")]
    results = [evaluate_sequence(s, full=PerfectDenoiser(s), foveated=PerfectDenoiser(s), oidn=None,
                                 config=EvalConfig(fvvdp=False), progress=False, log=lambda *a: None)
               for s in seqs]
    from fovden.evaluate import _mean_over_scenes  # the summary `evaluate` builds

    summary = {"weights": "fake", "device": "cpu", "display": {"width_cm": 51.0, "distance_cm": 59.0},
               "sequences": results, "mean": _mean_over_scenes(results),
               "target": {"rule": "r", "holds": True, "misses": []}}
    paths = write_report(summary, tmp_path / "rep")
    md = paths["report"].read_text()
    assert "## Mean over scenes" in md and "not run" in md and (tmp_path / "rep" / "comparison_1.png").is_file()


def test_sequence_without_reference_is_a_one_line_error(make_sequence, random_weights, capsys):
    seq = make_sequence(width=48, height=32, frames=2, reference=False)
    assert main(["eval", str(seq), "--weights", str(random_weights), "--no-fvvdp"]) == 2
    err = capsys.readouterr().err
    assert "no reference" in err and str(seq) in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_eval_cli_no_svgf_skips_the_baseline(make_sequence, random_weights, tmp_path):
    seq = make_sequence(width=48, height=32, frames=2)
    js = tmp_path / "eval.json"
    assert main(["eval", str(seq), "--weights", str(random_weights), "--no-fvvdp", "--no-svgf", "--json", str(js)]) == 0
    data = json.loads(js.read_text())
    r = data["sequences"][0]
    assert "svgf" not in r["metrics"] and "svgf" not in r["light"] and "oidn" in r["light"]
    assert data["config"]["svgf"] is False and data["mean"]["light"]["oidn"]["scenes"] == 1


class RecordingDenoiser(PerfectDenoiser):
    """A perfect denoiser (the unscaled reference from disk) that keeps the colour it was given."""

    def __init__(self, seq_path):
        super().__init__(seq_path)
        self.colors = []

    def __call__(self, frame, gaze=None):
        self.colors.append(frame["color"].clone())
        return super().__call__(frame, gaze)


def test_exposure_scales_colour_and_reference_before_every_method(make_sequence):
    seq = make_sequence(width=48, height=32, frames=2)
    runs = {}
    for s in (1.0, 4.0):
        den = RecordingDenoiser(seq)
        runs[s] = (den, evaluate_sequence(seq, full=den, foveated=PerfectDenoiser(seq), oidn=None,
                                          config=EvalConfig(fvvdp=False, exposure=s), progress=False,
                                          log=lambda *a: None))
    (d1, r1), (d4, r4) = runs[1.0], runs[4.0]
    assert r1["exposure"] == 1.0 and r4["exposure"] == 4.0
    for c1, c4 in zip(d1.colors, d4.colors):            # the denoiser saw 4x the colour
        torch.testing.assert_close(c4, 4.0 * c1)
    # the reference was scaled too: the unscaled "perfect" output now has a quarter of its light,
    # while the noisy input (scaled with it) keeps its energy ratio
    assert r1["light"]["full"]["energy_ratio"] == pytest.approx(1.0)
    assert r4["light"]["full"]["energy_ratio"] == pytest.approx(0.25, rel=1e-4)
    assert r4["light"]["noisy"]["energy_ratio"] == pytest.approx(r1["light"]["noisy"]["energy_ratio"], rel=1e-4)
    with pytest.raises(ValueError, match="exposure"):
        EvalConfig(exposure=0.0)


def test_eval_cli_rejects_a_bad_exposure(make_sequence, random_weights, capsys):
    seq = make_sequence(width=48, height=32, frames=2)
    with pytest.raises(SystemExit) as e:
        main(["eval", str(seq), "--weights", str(random_weights), "--no-fvvdp", "--exposure", "-2"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--exposure" in err and "finite number > 0" in err and "Traceback" not in err
