"""``--display SPEC`` / :func:`fovden.foveation.parse_display`: the forms, errors, the HMD conversion,
and that the commands use the display and print the layout it gives."""

import json
import math

import pytest

from fovden import foveation as fov
from fovden.cli import main
from fovden.errors import FovdenError


# ---- parsing ----------------------------------------------------------------------------------
def test_preset_paper_is_the_default_display():
    assert fov.parse_display("paper") == fov.Display() == fov.parse_display(None)
    assert fov.parse_display(" Paper ") == fov.Display()
    d = fov.Display(width_cm=30)
    assert fov.parse_display(d) is d


def test_flat_forms():
    assert fov.parse_display("51,30") == fov.Display(width_cm=51, distance_cm=30, width_px=1920, height_px=1080)
    assert fov.parse_display("60, 50, 2560x1440") == fov.Display(width_cm=60, distance_cm=50, width_px=2560,
                                                                 height_px=1440)
    d = fov.parse_display("51,59,3840")                   # height: 9/16 of the width
    assert (d.width_px, d.height_px) == (3840, 2160)


def test_hmd_conversion_by_hand():
    # 90 deg across, 1440 px: the flat image at D = 100 cm is 2 * 100 * tan(45 deg) = 200 cm wide
    d = fov.parse_display("hmd:90,1440x1600")
    assert d.width_cm == pytest.approx(200.0) and d.distance_cm == fov.HMD_DISTANCE_CM
    assert (d.width_px, d.height_px) == (1440, 1600)
    # w* = 2 atan((1 / px_per_cm) / D) = 2 atan((200 / 1440) / 100) = 2 atan(1 / 720)
    assert d.w_star == pytest.approx(math.degrees(2 * math.atan(1 / 720)), rel=1e-12)
    # r_1 = D tan(e_1) px_per_cm, e_1 = (2 w* - w0) / m
    e1 = (2 * d.w_star - 1 / 48) / 0.022
    assert fov.radii_display_px(d)[0] == pytest.approx(100 * math.tan(math.radians(e1)) * 7.2, rel=1e-12)
    # the layout does not depend on the nominal distance: the same FOV at 59 cm gives the same radii
    same = fov.Display(width_cm=2 * 59 * math.tan(math.radians(45)), distance_cm=59, width_px=1440, height_px=1600)
    assert fov.radii_display_px(same) == pytest.approx(fov.radii_display_px(d), rel=1e-9)


@pytest.mark.parametrize("spec, words", [
    ("tv", "preset name"),
    ("51", "preset name"),
    ("51,59,1920,2", "preset name"),
    ("51,0", "DISTANCE_CM must be a positive number"),
    ("abc,59", "WIDTH_CM must be a positive number"),
    ("51,59,nan", "pixels must be"),
    ("51,59,1920x", "pixels must be"),
    ("51,59,0x10", "pixels must be"),
    ("hmd:90", "hmd:FOV_X_DEG,WIDTH_PX"),
    ("hmd:180,1440", "below 180"),
    ("hmd:-5,1440", "FOV_X_DEG must be a positive number"),
])
def test_bad_specs_are_one_line_errors(spec, words):
    with pytest.raises(FovdenError) as err:
        fov.parse_display(spec)
    msg = str(err.value)
    assert words in msg and "--display" in msg and "\n" not in msg


def test_bad_spec_on_the_cli_is_one_line(make_sequence, tmp_path, capsys):
    seq = make_sequence(frames=1)
    assert main(["denoise", str(seq), "--out", str(tmp_path / "o"), "--display", "51,-2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "DISTANCE_CM" in err[0]


# ---- the layout it gives ----------------------------------------------------------------------
def test_closer_display_gives_larger_radii(random_weights):
    from fovden.infer import FoveatedDenoiser

    default = FoveatedDenoiser(weights=random_weights).layout(384, 216, (192.0, 108.0))
    closer = FoveatedDenoiser(weights=random_weights, display="51,30").layout(384, 216, (192.0, 108.0))
    assert all(c > d > 0 for c, d in zip(closer.radii, default.radii))
    obj = FoveatedDenoiser(weights=random_weights, display=fov.parse_display("51,30"))
    assert obj.layout(384, 216, (192.0, 108.0)).radii == closer.radii


def test_display_layout_summary():
    s = fov.display_layout(fov.Display(), [(384, 216), (384, 216), (96, 54)])
    assert s["w_star_deg"] == pytest.approx(fov.Display().w_star)
    assert [f["width"] for f in s["frames"]] == [96, 384]
    assert s["frames"][1]["radii_frame_px"] == pytest.approx([0.2 * r for r in s["radii_display_px"]])
    line = fov.format_display_layout(s, "paper")
    assert line.startswith("display paper: 51 cm wide at 59 cm, 1920x1080 px; w* = 0.05159 deg")
    assert "\n" not in line


# ---- commands ---------------------------------------------------------------------------------
def test_denoise_with_display_prints_the_layout(make_sequence, random_weights, tmp_path, capsys):
    seq = make_sequence(width=48, height=32, frames=2)
    rc = main(["denoise", str(seq), "--out", str(tmp_path / "out"), "--weights", str(random_weights),
               "--display", "51,30", "--json", str(tmp_path / "r.json")])
    assert rc == 0
    out = capsys.readouterr().out
    radii = fov.radii_frame_px(fov.parse_display("51,30"), 48)
    line = next(ln for ln in out.splitlines() if ln.startswith("display 51,30:"))
    assert "51 cm wide at 30 cm" in line and f"{radii[0]:.1f}, {radii[1]:.1f}, {radii[2]:.1f} px at 48x32" in line
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["display_layout"]["distance_cm"] == 30
    assert report["display_layout"]["frames"][0]["radii_frame_px"] == pytest.approx(radii)


def test_denoise_json_stdout_stays_json(make_sequence, random_weights, tmp_path, capsys):
    seq = make_sequence(width=48, height=32, frames=1)
    assert main(["denoise", str(seq), "--out", str(tmp_path / "out"), "--weights", str(random_weights),
                 "--display", "hmd:90,1440x1600", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["display_layout"]["spec"] == "hmd:90,1440x1600"
    assert report["display_layout"]["width_cm"] == pytest.approx(200.0)


def test_foveation_command_takes_display_and_flags_override(capsys):
    assert main(["foveation", "--width", "64", "--height", "36", "--display", "51,30", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["display"]["distance_cm"] == 30 and r["display"]["width_cm"] == 51
    assert main(["foveation", "--width", "64", "--height", "36", "--display", "51,30", "--distance-cm", "40",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["display"]["distance_cm"] == 40


def test_bench_config_takes_a_spec():
    from fovden.bench import BenchConfig

    assert BenchConfig(display="51,30").display == fov.Display(width_cm=51, distance_cm=30)
    assert BenchConfig().display == fov.Display()


def test_eval_with_display_prints_and_uses_it(make_sequence, random_weights, tmp_path, capsys):
    seq = make_sequence(width=48, height=32, frames=2)
    js = tmp_path / "eval.json"
    assert main(["eval", str(seq), "--weights", str(random_weights), "--no-fvvdp", "--no-svgf",
                 "--display", "51,30", "--json", str(js)]) == 0
    assert capsys.readouterr().out.startswith("display 51,30: 51 cm wide at 30 cm")
    data = json.loads(js.read_text())
    assert data["display"]["distance_cm"] == 30 and data["display_layout"]["frames"][0]["width"] == 48


def test_bench_with_display_prints_and_uses_it(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--width", "64", "--height", "32", "--frames", "1", "--warmup", "0", "--no-oidn",
                 "--no-svgf", "--display", "hmd:90,1440", "--json", str(out)]) == 0
    assert capsys.readouterr().out.startswith("display hmd:90,1440: 200 cm wide at 100 cm, 1440x810 px")
    data = json.loads(out.read_text())
    assert data["config"]["display"]["width_cm"] == pytest.approx(200.0)
    assert data["display_layout"]["frames"][0]["radii_frame_px"] == pytest.approx(
        fov.radii_frame_px(fov.parse_display("hmd:90,1440"), 64))


def test_viewer_sessions_use_the_display(make_sequence, random_weights, tmp_path):
    pytest.importorskip("starlette", reason="fovden view needs the 'view' extra (pip install -e '.[view]')")
    import torch

    from fovden.infer import FoveatedDenoiser
    from fovden.sequence import open_sequence
    from fovden.viewer.frames import OIDNCache
    from fovden.viewer.session import Shared, ViewerOptions, ViewerSession

    seq = open_sequence(make_sequence(width=32, height=32, frames=1))
    model = FoveatedDenoiser(weights=random_weights, sanitize=False).model
    display = fov.parse_display("51,30")
    shared = Shared(seq, model, torch.device("cpu"), OIDNCache(seq, tmp_path / "cache"), ViewerOptions(display=display))
    try:
        s = ViewerSession(shared, 1, paused=True)
        assert s.foveated.display == display and s.full.display == display
    finally:
        shared.close()
