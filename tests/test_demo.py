"""``fovden demo`` end to end at a tiny size: render, denoise foveated + full, video, PNG, report."""

import json

from fovden.cli import main


def test_demo_writes_video_comparison_and_report(tmp_path, random_weights, capsys):
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--width", "64", "--height", "36", "--frames", "3",
               "--reference-spp", "4", "--weights", str(random_weights), "--json", str(tmp_path / "d.json")])
    assert rc == 0
    for name in ("demo.mp4", "comparison.png", "report.md", "sequence/gaze.csv", "foveated/frame_0002.exr",
                 "full/frame_0002.exr"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    report = (out / "report.md").read_text()
    assert "| foveated |" in report and "| oidn |" in report and "| total |" in report
    summary = json.loads((tmp_path / "d.json").read_text())
    assert set(summary["quality"]) == {"noisy", "foveated", "full", "oidn"}
    assert "comparison.png" in capsys.readouterr().out
