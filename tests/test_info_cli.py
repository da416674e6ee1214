"""``fovden info SEQ_DIR`` through fovden.cli.main."""

from __future__ import annotations

import json

import torch

from fovden.cli import main
from fovden.sequence import LAYERS, SequenceWriter, write_gaze_csv

W, H = 8, 4


def _sequence(path, frames: int = 3, reference: bool = True):
    writer = SequenceWriter(path, W, H, spp=2, reference_spp=32)
    for i in range(frames):
        layers = {n: torch.full((1, len(c), H, W), 0.25) for n, c in LAYERS.items()}
        if not reference:
            del layers["reference"]
        if i == 1:
            layers["color"][0, 0, 0, :3] = float("nan")   # 3 pixels
            if reference:
                layers["reference"][0, 2, 1, 1] = -1.0    # 1 pixel
        writer.write_frame(i, layers)
    writer.finish()


def test_info_text(tmp_path, capsys):
    _sequence(tmp_path / "s")
    write_gaze_csv(tmp_path / "s" / "gaze.csv", {0: (1.0, 2.0), 2: (3.0, 1.5)})
    assert main(["info", str(tmp_path / "s")]) == 0
    out = capsys.readouterr().out
    assert f"size       {W}x{H}" in out
    assert "frames     3 at 30 fps" in out
    assert "spp        2 (reference 32)" in out
    assert "layers     color, albedo, normal, depth, motion, reference" in out
    assert "normal.Z" in out and "reference.B" in out
    assert "gaze.csv   yes (2 frames listed)" in out
    assert "sanitised  4 pixels" in out and "color 3, reference 1" in out
    assert "  frame 1: color 3, reference 1" in out and "frame 0:" not in out


def test_info_json(tmp_path, capsys):
    _sequence(tmp_path / "s", reference=False, frames=2)
    assert main(["info", str(tmp_path / "s"), "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert (payload["width"], payload["height"], payload["frame_count"]) == (W, H, 2)
    assert payload["layers"] == ["color", "albedo", "normal", "depth", "motion"]
    assert payload["has_reference"] is False and payload["gaze_csv"] is False
    assert payload["sanitized_total"] == {"color": 3, "albedo": 0, "normal": 0, "depth": 0, "motion": 0}
    assert payload["sanitized_frames"] == {"1": {"color": 3}}

    target = tmp_path / "info.json"
    assert main(["info", str(tmp_path / "s"), "--json", str(target)]) == 0
    assert "size       8x4" in capsys.readouterr().out
    assert json.loads(target.read_text())["sanitized_pixels"] == 3


def test_info_malformed_sequence_one_line_error(tmp_path, capsys):
    _sequence(tmp_path / "s", frames=2)
    (tmp_path / "s" / "frame_0001.exr").unlink()
    assert main(["info", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("fovden info: error: ")
    assert "frame_0001.exr: frame 1 is missing" in err

    (tmp_path / "s" / "sequence.json").write_text("{ not json")
    assert main(["info", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "sequence.json: malformed JSON at line 1, column 3" in err


def test_info_not_a_directory(tmp_path, capsys):
    assert main(["info", str(tmp_path / "nope")]) == 2
    assert "nope: not a directory" in capsys.readouterr().err
