"""``fovden denoise``: outputs, gaze sources, layers with data windows, errors."""

import json

import numpy as np

from fovden.cli import main
from fovden.sequence import read_exr, read_exr_header


def test_denoise_writes_frames_layers_png_and_video(make_sequence, random_weights, tmp_path, capsys):
    seq = make_sequence(width=64, height=40, frames=3)
    out = tmp_path / "out"
    rc = main(["denoise", str(seq), "--out", str(out), "--weights", str(random_weights), "--png",
               "--save-layers", "--video", str(tmp_path / "v.mp4"), "--gaze", "20,20",
               "--json", str(tmp_path / "r.json")])
    assert rc == 0
    for t in range(3):
        chans, hdr = read_exr(out / f"frame_{t:04d}.exr")
        assert sorted(chans) == ["B", "G", "R"] and chans["R"].shape == (40, 64)
        assert np.isfinite(chans["R"]).all()
        assert (out / f"frame_{t:04d}.png").is_file()
        for i in range(1, 5):
            h = read_exr_header(out / f"layer{i}" / f"frame_{t:04d}.exr")
            s = 2 ** (i - 1)
            assert h["display_size"] == (-(-64 // s), -(-40 // s))
    assert (tmp_path / "v.mp4").stat().st_size > 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["mode"] == "foveated" and report["frames"] == 3 and "layer1" in report["median_ms"]
    assert "median ms per frame" in capsys.readouterr().out


def test_full_mode_layers_are_whole_frames(make_sequence, random_weights, tmp_path):
    seq = make_sequence(width=48, height=32, frames=2)
    out = tmp_path / "full"
    assert main(["denoise", str(seq), "--out", str(out), "--weights", str(random_weights), "--full",
                 "--save-layers"]) == 0
    h = read_exr_header(out / "layer2" / "frame_0001.exr")
    assert h["data_window"] == (0, 0, 24, 16) and h["display_size"] == (24, 16)


def test_gaze_sources(make_sequence, random_weights, tmp_path, capsys):
    seq = make_sequence(width=48, height=32, frames=3, gaze={0: (5.0, 5.0), 2: (40.0, 20.0)})
    assert main(["denoise", str(seq), "--out", str(tmp_path / "a"), "--weights", str(random_weights)]) == 0
    assert "gaze.csv" in capsys.readouterr().out
    seq2 = make_sequence(name="nogaze", width=48, height=32, frames=2)
    assert main(["denoise", str(seq2), "--out", str(tmp_path / "b"), "--weights", str(random_weights)]) == 0
    assert "frame centre" in capsys.readouterr().out


def test_refuses_to_write_into_input_and_reports_bad_sequence(make_sequence, random_weights, tmp_path, capsys):
    seq = make_sequence(frames=2)
    assert main(["denoise", str(seq), "--out", str(seq), "--weights", str(random_weights)]) == 2
    assert "never overwritten" in capsys.readouterr().err
    (seq / "frame_0001.exr").unlink()
    assert main(["denoise", str(seq), "--out", str(tmp_path / "x"), "--weights", str(random_weights)]) == 2
    err = capsys.readouterr().err
    assert "frame_0001.exr" in err and "Traceback" not in err


def test_input_scale_fixes_the_exposure_and_bad_values_are_one_line_errors(make_sequence, random_weights, tmp_path,
                                                                          capsys):
    """--input-scale S: the network sees S * colour (as Intel Open Image Denoise's inputScale) instead
    of its autoexposure; the output stays in the scene's units."""
    seq = make_sequence(width=48, height=32, frames=2)
    for name, extra in (("auto", []), ("s1", ["--input-scale", "1"]), ("s50", ["--input-scale", "50"])):
        assert main(["denoise", str(seq), "--out", str(tmp_path / name), "--weights", str(random_weights),
                     "--full"] + extra) == 0
    a, b, c = (read_exr(tmp_path / n / "frame_0001.exr")[0]["R"] for n in ("auto", "s1", "s50"))
    assert np.isfinite(c).all() and not np.allclose(a, b) and not np.allclose(b, c)
    assert 0.2 < float(c.mean() / b.mean()) < 5          # scene units either way
    capsys.readouterr()
    assert main(["denoise", str(seq), "--out", str(tmp_path / "bad"), "--weights", str(random_weights),
                 "--input-scale", "-2"]) == 2
    err = capsys.readouterr().err.strip()
    assert "input scale -2.0" in err and "\n" not in err
