"""The selection rule (fovden.train.selection, scripts/rank_weights.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from fovden.errors import FovdenError
from fovden.train.selection import gather, rank, table

ROOT = Path(__file__).resolve().parents[1]


def _seq(scene, w, h, jod, relmse, peak=0.9, energy=1.0):
    return {"scene": scene, "width": w, "height": h,
            "metrics": {"full": {"fvvdp_jod": jod, "relmse": relmse}},
            "light": {"full": {"peak_ratio": peak, "energy_ratio": energy}}}


def _write(tmp_path, name, *seqs) -> str:
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps({"sequences": list(seqs)}))
    return str(path)


def test_mean_jod_over_both_sizes_decides_then_relmse_breaks_a_tie(tmp_path):
    # a wins at 384x216 and loses more at 1920x1080 (kernel-real-v7's case): b ranks first
    a = gather("a", [_write(tmp_path, "a384", _seq("d", 384, 216, 5.3, 0.4)),
                     _write(tmp_path, "a1080", _seq("d", 1920, 1080, 5.0, 0.2))])
    b = gather("b", [_write(tmp_path, "b", _seq("d", 384, 216, 5.2, 0.5), _seq("d", 1920, 1080, 5.2, 0.3))])
    assert [c.name for c in rank([a, b])] == ["b", "a"]
    # within 0.005 JOD of the best: a tie, and the lower relMSE goes first
    c = gather("c", [_write(tmp_path, "c", _seq("d", 384, 216, 5.198, 0.1), _seq("d", 1920, 1080, 5.198, 0.1))])
    assert [x.name for x in rank([b, c])] == ["c", "b"]
    d = gather("d", [_write(tmp_path, "d", _seq("d", 384, 216, 5.19, 0.1), _seq("d", 1920, 1080, 5.19, 0.1))])
    assert [x.name for x in rank([d, b])] == ["b", "d"]


def test_created_light_and_lost_energy_are_flagged_not_ranked(tmp_path):
    good = gather("good", [_write(tmp_path, "g", _seq("d", 384, 216, 5.0, 0.3, peak=1.7, energy=0.99))])
    bright = gather("bright", [_write(tmp_path, "b", _seq("d", 384, 216, 5.1, 0.3, peak=7.2, energy=0.90))])
    ordered = rank([good, bright])
    assert ordered[0].name == "bright" and ordered[0].rank == 1
    assert any("peak 7.20" in f for f in ordered[0].flags) and any("energy 0.900" in f for f in ordered[0].flags)
    assert ordered[1].flags == []
    text = table(ordered)
    assert "| 1 | bright |" in text and "JOD d 384x216" in text and "| 2 | good |" in text


def test_bad_inputs_name_the_file_and_what_to_do(tmp_path):
    a = gather("a", [_write(tmp_path, "a", _seq("d", 384, 216, 5.0, 0.3))])
    b = gather("b", [_write(tmp_path, "b", _seq("s", 384, 216, 5.0, 0.3))])
    with pytest.raises(FovdenError, match="different sequences"):
        rank([a, b])
    no_jod = _seq("d", 384, 216, 5.0, 0.3)
    del no_jod["metrics"]["full"]["fvvdp_jod"]
    with pytest.raises(FovdenError, match=r"nojod\.json.*fvvdp_jod.*fovden eval"):
        gather("x", [_write(tmp_path, "nojod", no_jod)])
    twice = _write(tmp_path, "t", _seq("d", 384, 216, 5.0, 0.3))
    with pytest.raises(FovdenError, match="appears twice"):
        gather("x", [twice, twice])
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(FovdenError, match="junk.json"):
        gather("x", [tmp_path / "junk.json"])


def test_rank_weights_script(tmp_path):
    a = _write(tmp_path, "a", _seq("d", 384, 216, 5.0, 0.3))
    b = _write(tmp_path, "b", _seq("d", 384, 216, 5.5, 0.3))
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "rank_weights.py"), f"a={a}", f"b={b}"],
                         capture_output=True, text=True)
    assert run.returncode == 0 and run.stdout.index("| 1 | b |") < run.stdout.index("| 2 | a |")
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "rank_weights.py"), "a"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "NAME=EVAL.json" in bad.stderr and "Traceback" not in bad.stderr


def test_each_exposure_is_a_sequence_of_its_own(tmp_path):
    # the same scene measured at --exposure 1 (no field: older files), 0.125 and 8: three keys, and
    # the mean JOD is over all three (a candidate that only holds up at x1 can lose)
    def at(s, exposure):
        return dict(s, exposure=exposure)
    a = gather("a", [_write(tmp_path, "a1", _seq("d", 384, 216, 5.4, 0.3)),
                     _write(tmp_path, "a8", at(_seq("d", 384, 216, 5.0, 0.3), 8.0)),
                     _write(tmp_path, "a18", at(_seq("d", 384, 216, 5.0, 0.3), 0.125))])
    b = gather("b", [_write(tmp_path, "b1", at(_seq("d", 384, 216, 5.3, 0.3), 1.0)),
                     _write(tmp_path, "b8", at(_seq("d", 384, 216, 5.3, 0.3), 8.0)),
                     _write(tmp_path, "b18", at(_seq("d", 384, 216, 5.1, 0.3), 0.125))])
    assert set(a.sequences) == set(b.sequences) == {"d 384x216", "d 384x216 x8", "d 384x216 x0.125"}
    assert [c.name for c in rank([a, b])] == ["b", "a"]
    assert "JOD d 384x216 x8" in table(rank([a, b]))
