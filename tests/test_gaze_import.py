"""``fovden gaze import``: Pupil Labs surface and world exports (origin bottom-left, so y flips),
a generic x,y trace in pixels and normalised, gaps filled from the nearest valid sample, --start.

Every expected value is worked out by hand from the small files below (frame 64 x 40 pixels).
"""

from __future__ import annotations

import pytest

from fovden.cli import main
from fovden.errors import FovdenError
from fovden.gaze_import import import_gaze
from fovden.sequence import read_gaze_csv

W, H = 64, 40

# 100 Hz-ish Pupil Player surface export; samples 2 (low confidence) and 4 (off the surface) are gaps.
SURFACE = """world_index,world_timestamp,gaze_timestamp,x_norm,y_norm,x_scaled,y_scaled,on_surf,confidence
0,1000.0,1000.00,0.25,0.75,16.0,30.0,True,0.99
0,1000.0,1000.05,0.30,0.70,19.2,28.0,True,0.95
1,1000.1,1000.10,0.90,0.10,57.6,4.0,True,0.20
1,1000.1,1000.14,0.50,0.50,32.0,20.0,True,0.90
2,1000.2,1000.20,0.10,0.10,6.4,4.0,False,0.99
2,1000.2,1000.23,0.60,0.40,38.4,16.0,True,0.97
3,1000.3,1000.30,1.00,0.00,64.0,0.0,True,0.97
"""

WORLD = """gaze_timestamp,world_index,confidence,norm_pos_x,norm_pos_y,base_data
5.0,0,0.9,0.5,0.25,a
5.5,0,0.3,0.1,0.1,b
6.0,1,0.8,0.75,1.0,c
"""


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


def _approx(gaze):
    return {k: pytest.approx(v) for k, v in gaze.items()}


def test_pupil_surface_export_flips_y_and_fills_gaps(tmp_path):
    r = import_gaze(_write(tmp_path, "gaze_positions_on_surface_Screen.csv", SURFACE), "pupil", W, H, fps=10)
    # frame k at t = 1000.0 + k / 10; (x_norm * 64, (1 - y_norm) * 40)
    assert r.gaze == _approx({0: (16.0, 10.0),     # sample 0
                              1: (32.0, 20.0),     # nearest (1000.10) has confidence 0.2: nearest valid is 1000.14
                              2: (38.4, 24.0),     # nearest (1000.20) is off the surface: 1000.23
                              3: (64.0, 40.0)})    # (1, 0) normalised, bottom-left: the bottom-right corner
    assert r.filled == 2
    assert r.trace.invalid == {"below confidence 0.6": 1, "off the surface": 1, "missing x or y": 0}
    assert "4 frames at 10 fps from 7 samples" in r.summary("f") and "2 frames filled" in r.summary("f")


def test_pupil_world_export_and_min_confidence(tmp_path):
    path = _write(tmp_path, "gaze_positions.csv", WORLD)
    r = import_gaze(path, "pupil", W, H, fps=2)
    # frame 1 (t = 5.5) falls on the low-confidence sample; 5.0 and 6.0 are as near: the earlier wins
    assert r.gaze == _approx({0: (32.0, 30.0), 1: (32.0, 30.0), 2: (48.0, 0.0)}) and r.filled == 1
    assert r.trace.layout == "Pupil Labs world export"
    r = import_gaze(path, "pupil", W, H, fps=2, min_confidence=0.2)
    assert r.gaze[1] == pytest.approx((6.4, 36.0)) and r.filled == 0


def test_start_shift_and_frames_past_the_end(tmp_path):
    path = _write(tmp_path, "s.csv", SURFACE)
    r = import_gaze(path, "pupil", W, H, fps=10, start=0.05, frames=5)
    # frame k at 1000.05 + k / 10: samples 1000.05, .14, .23, .30; frame 4 (1000.45) is 0.15 s past the end
    assert r.gaze == _approx({0: (19.2, 12.0), 1: (32.0, 20.0), 2: (38.4, 24.0), 3: (64.0, 40.0), 4: (64.0, 40.0)})
    assert r.filled == 1


def test_xy_pixels_custom_columns_ms_and_a_blank_cell(tmp_path):
    path = _write(tmp_path, "xy.csv", "time_ms,gx,gy\n0,10,20\n40,11,21\n80,,\n120,13,23\n")
    r = import_gaze(path, "xy", W, H, fps=25, columns=("time_ms", "gx", "gy"), time_unit="ms")
    # frame 2 (80 ms) is the blank row: 40 ms and 120 ms are as near, the earlier wins
    assert r.gaze == _approx({0: (10.0, 20.0), 1: (11.0, 21.0), 2: (11.0, 21.0), 3: (13.0, 23.0)})
    assert r.filled == 1 and r.trace.invalid == {"missing x or y": 1}


def test_xy_normalised_bottom_left_tab_separated(tmp_path):
    text = "Recording timestamp\tGaze X\tGaze Y\n1000000\t0.5\t0.25\n1500000\t0.25\t1.0\n"
    path = _write(tmp_path, "tobii.tsv", text)
    r = import_gaze(path, "xy", W, H, fps=2, columns=("Recording timestamp", "Gaze X", "Gaze Y"),
                    time_unit="us", normalized=True, origin="bottom-left")
    assert r.gaze == _approx({0: (32.0, 30.0), 1: (16.0, 0.0)})
    top = import_gaze(path, "xy", W, H, fps=2, columns=("Recording timestamp", "Gaze X", "Gaze Y"),
                      time_unit="us", normalized=True)   # Tobii's normalised display coordinates: top-left
    assert top.gaze == _approx({0: (32.0, 10.0), 1: (16.0, 40.0)})


def test_errors_name_the_file_and_what_is_wrong(tmp_path):
    xy = _write(tmp_path, "xy.csv", "time,x,y\n0,1,2\n")
    with pytest.raises(FovdenError, match="no column 't'; the header has 'time', 'x', 'y'"):
        import_gaze(xy, "xy", W, H, fps=30)
    with pytest.raises(FovdenError, match="not a Pupil Labs gaze export"):
        import_gaze(xy, "pupil", W, H, fps=30)
    blinks = _write(tmp_path, "b.csv", "t,x,y\n0,,\n1,nan,2\n")
    with pytest.raises(FovdenError, match="no valid sample among 2"):
        import_gaze(blinks, "xy", W, H, fps=30)
    bad_t = _write(tmp_path, "bt.csv", "t,x,y\n0,1,2\nsoon,1,2\n")
    with pytest.raises(FovdenError, match="data row 2: the time 'soon' is not a number"):
        import_gaze(bad_t, "xy", W, H, fps=30)
    with pytest.raises(FovdenError, match="--fps"):
        import_gaze(_write(tmp_path, "ok.csv", "t,x,y\n0,1,2\n"), "xy", W, H, fps=0)


def test_cli_writes_gaze_csv(tmp_path, capsys):
    src = _write(tmp_path, "gaze_positions_on_surface_Screen.csv", SURFACE)
    out = tmp_path / "seq" / "gaze.csv"
    assert main(["gaze", "import", str(src), "--format", "pupil", "--width", str(W), "--height", str(H),
                 "--fps", "10", "--out", str(out)]) == 0
    assert read_gaze_csv(out) == _approx({0: (16.0, 10.0), 1: (32.0, 20.0), 2: (38.4, 24.0), 3: (64.0, 40.0)})
    printed = capsys.readouterr().out
    assert "2 frames filled from the nearest valid sample" in printed and str(out) in printed
    assert main(["gaze", "import", str(src), "--format", "xy", "--width", "64", "--height", "40", "--fps", "10",
                 "--out", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("fovden gaze: error:") and "no column 't'" in err
