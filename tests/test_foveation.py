"""Tests of the foveation model (fovden.foveation) and ``fovden foveation``.

Expected numbers are worked out here from the formulas written out by hand
(Guenther et al. 2012 / paper Eq. 1), never by calling the functions under test.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from fovden import foveation as fov
from fovden.cli import main
from fovden.errors import FovdenError


def hand_model(width_cm, distance_cm, width_px, w0=1 / 48, m=0.022, w_star=None):
    """w*, e_1..e_3 (deg) and r_1..r_3 (display px), written out from the formulas."""
    cm_per_px = width_cm / width_px
    if w_star is None:  # 2 pixels centred on the screen centre: 1 pixel each side
        w_star = 2 * math.atan(cm_per_px / distance_cm) * 180 / math.pi
    e = [(2 * w_star - w0) / m, (4 * w_star - w0) / m, (8 * w_star - w0) / m]  # s_2, s_3, s_4
    r = [distance_cm * math.tan(x * math.pi / 180) / cm_per_px for x in e]
    return w_star, e, r


# ---- display, Eq. 1 and radii ---------------------------------------------------------------
def test_default_display_w_star_matches_paper():
    w_star, _, _ = hand_model(51, 59, 1920)
    assert fov.Display().w_star == pytest.approx(w_star, rel=1e-12)
    assert abs(fov.Display().w_star - 0.0516) < 5e-5  # the paper's stated parameter


@pytest.mark.parametrize("w_star", [None, 0.0516])
def test_default_display_eq1_and_radii(w_star):
    display = fov.Display(w_star_deg=w_star)
    _, e, r = hand_model(51, 59, 1920, w_star=w_star)
    assert fov.eccentricities_deg(display) == pytest.approx(e, rel=1e-12)
    assert fov.radii_display_px(display) == pytest.approx(r, rel=1e-12)
    # the layers nest and the radii are a sensible fraction of the screen
    assert 0 < r[0] < r[1] < r[2] < 1920


def test_other_display_is_consistent():
    display = fov.Display(width_cm=60, distance_cm=50, width_px=2560, height_px=1440)
    w_star, e, r = hand_model(60, 50, 2560)
    assert display.px_per_cm == pytest.approx(2560 / 60)
    assert display.w_star == pytest.approx(w_star, rel=1e-12)
    assert fov.eccentricities_deg(display) == pytest.approx(e, rel=1e-12)
    assert fov.radii_display_px(display) == pytest.approx(r, rel=1e-12)
    # a different display gives different numbers than the default one
    assert abs(display.w_star - fov.Display().w_star) > 1e-3


def test_small_frame_is_scaled_by_width_ratio():
    _, _, r = hand_model(51, 59, 1920)
    assert fov.radii_frame_px(fov.Display(), 384) == pytest.approx([0.2 * x for x in r], rel=1e-12)
    layout = fov.make_layout(384, 216, (192, 108))
    assert list(layout.radii) == pytest.approx([0.2 * x for x in r], rel=1e-12)
    assert list(layout.bands) == pytest.approx([0.25 * 0.2 * x for x in r], rel=1e-12)


def test_layer_scale_and_size():
    assert [fov.layer_scale(i) for i in (1, 2, 3, 4)] == [1, 2, 4, 8]
    assert fov.layer_size(1920, 1080, 4) == (240, 135)
    assert fov.layer_size(385, 217, 2) == (193, 109)
    assert fov.layer_size(385, 217, 3) == (97, 55)


def test_bad_display_is_a_user_error():
    with pytest.raises(FovdenError, match="distance"):
        fov.Display(distance_cm=0)
    with pytest.raises(FovdenError, match="90"):  # layer 3 would need e >= 90 deg
        fov.radii_display_px(fov.Display(w_star_deg=1.0))


# ---- smoothstep and weights -----------------------------------------------------------------
def test_smoothstep_hermite():
    assert fov.smoothstep(2.0, 4.0, 1.0) == 0.0
    assert fov.smoothstep(2.0, 4.0, 5.0) == 1.0
    assert fov.smoothstep(2.0, 4.0, 3.0) == pytest.approx(0.5)
    assert fov.smoothstep(2.0, 4.0, 2.5) == pytest.approx(3 / 16 - 2 / 64)  # t = 1/4
    x = torch.tensor([1.0, 2.5, 3.0, 5.0])
    assert torch.allclose(fov.smoothstep(2.0, 4.0, x), torch.tensor([0.0, 0.15625, 0.5, 1.0]))
    assert fov.smoothstep(3.0, 3.0, 2.9) == 0.0 and fov.smoothstep(3.0, 3.0, 3.0) == 1.0


def test_weights_in_unit_interval_and_zero_beyond_radius():
    layout = fov.FoveationLayout(64, 40, gaze=(20.3, 15.8), radii=(6.0, 12.0, 25.0), band=4.0)
    ys, xs = torch.meshgrid(torch.arange(40) + 0.5, torch.arange(64) + 0.5, indexing="ij")
    d = torch.hypot(xs - 20.3, ys - 15.8)
    for i, r in enumerate(layout.radii, start=1):
        w = layout.weight(i)[0, 0]
        assert w.shape == (40, 64) and w.dtype == torch.float32
        assert float(w.min()) >= 0.0 and float(w.max()) <= 1.0
        assert torch.all(w[d >= r] == 0.0)
        assert torch.all(w[d <= r - 4.0] == 1.0)
        ring = (d > r - 4.0) & (d < r)
        assert torch.all((w[ring] > 0) & (w[ring] < 1))
    assert torch.all(layout.weight(4) == 1.0)
    window = layout.weight(2, box=(10, 5, 30, 25))
    assert torch.equal(window, layout.weight(2)[..., 5:25, 10:30])


def test_band_clamped_to_radius():
    layout = fov.FoveationLayout(32, 32, gaze=(16, 16), radii=(3.0, 6.0, 12.0), band=5.0)
    assert layout.bands == (3.0, 5.0, 5.0)


def hand_weights(layout, height, width):
    """Composite contributions c_1..c_N, float64 numpy, written out from the formulas.

    w_i = 1 - (3 t^2 - 2 t^3), t = clamp((d - (r_i - b_i)) / b_i, 0, 1) (a hard step d < r_i for
    b_i = 0), d = distance of the pixel centre to the gaze; the lerp chain out = L_N,
    out = lerp(out, L_i, w_i) for i = N-1 .. 1 unrolls to c_i = w_i prod_{j<i} (1 - w_j),
    c_N = prod_{j<N} (1 - w_j).
    """
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64) + 0.5
    d = np.hypot(xs - layout.gaze[0], ys - layout.gaze[1])
    ws = []
    for r, b in zip(layout.radii, layout.bands):
        if b > 0:
            t = np.clip((d - (r - b)) / b, 0.0, 1.0)
            ws.append(1.0 - (3 * t**2 - 2 * t**3))
        else:
            ws.append((d < r).astype(np.float64))
    c, remaining = [], np.ones_like(d)
    for w in ws:
        c.append(remaining * w)
        remaining = remaining * (1.0 - w)
    return c + [remaining]


@pytest.mark.parametrize("gaze", [(48.0, 27.0), (0.0, 0.0), (95.9, 53.2), (-30.0, -20.0), (400.0, 27.0)])
def test_composite_weights_match_the_formulas(gaze):
    layout = fov.make_layout(96, 54, gaze)
    c = layout.composite_weights()
    expected = hand_weights(layout, 54, 96)
    assert len(c) == 4
    for ci, ei in zip(c, expected):
        assert ci.shape == (1, 1, 54, 96)
        assert np.allclose(ci[0, 0].numpy(), ei, atol=1e-6)
    assert np.allclose(sum(expected), 1.0)
    # the reference composite of random layers is the hand-weighted sum of the layers
    rng = np.random.default_rng(0)
    layers = [rng.random((2, 3, 54, 96)) for _ in range(4)]
    out = fov.composite([torch.from_numpy(x).float() for x in layers], layout).numpy()
    assert np.allclose(out, sum(e * x for e, x in zip(expected, layers)), atol=1e-5)


def test_composite_weights_known_values():
    # radii 4, 8, 16 px with 4 px bands: layer 1 fades over d in [0, 4], layer 2 over [4, 8],
    # layer 3 over [12, 16]. On row 4 the pixel centres lie d = |x - 10| px from the gaze.
    layout = fov.FoveationLayout(40, 8, gaze=(10.5, 4.5), radii=(4.0, 8.0, 16.0), band=4.0)
    c = [ci[0, 0, 4] for ci in layout.composite_weights()]
    s_quarter, s_three_quarters = 3 / 16 - 2 / 64, 27 / 16 - 54 / 64  # smoothstep at t = 1/4, 3/4
    hi, lo = 1 - s_quarter, 1 - s_three_quarters                     # 0.84375, 0.15625
    expected = {10: [1, 0, 0, 0],                 # d = 0: pure layer 1
                11: [hi, lo, 0, 0],               # d = 1: w_1 = 1 - smoothstep(1/4)
                13: [lo, hi, 0, 0],               # d = 3: w_1 = 1 - smoothstep(3/4)
                15: [0, hi, lo, 0],               # d = 5: layer 2's fade, t = 1/4
                23: [0, 0, hi, lo],               # d = 13: layer 3's fade, t = 1/4
                25: [0, 0, lo, hi],               # d = 15: t = 3/4
                30: [0, 0, 0, 1]}                 # d = 20: beyond r_3, the base layer alone
    for x, want in expected.items():
        assert [float(ci[x]) for ci in c] == pytest.approx(want, abs=1e-6), x


def test_composite_is_pure_layer1_at_gaze_and_base_far_away():
    layout = fov.FoveationLayout(80, 20, gaze=(10.0, 10.0), radii=(4.0, 8.0, 16.0))
    layers = [torch.full((1, 1, 20, 80), float(i)) for i in (1, 2, 3, 4)]
    out = fov.composite(layers, layout)
    assert out[0, 0, 10, 10] == 1.0  # pixel centre 0.5 px from the gaze
    assert torch.all(out[0, 0, :, 30:] == 4.0)  # beyond r_3 = 16 px
    with pytest.raises(ValueError):
        fov.composite(layers[:3], layout)


# ---- core boxes -----------------------------------------------------------------------------
def test_core_box_hand_worked():
    layout = fov.FoveationLayout(200, 100, gaze=(100.5, 50.5), radii=(10.2, 20.0, 80.0))
    # layer 1: x in (90.3, 110.7), y in (40.3, 60.7)
    assert layout.core_box(1) == (90, 40, 111, 61)
    # layer 2: centre (50.25, 25.25), radius 10 -> x in (40.25, 60.25), y in (15.25, 35.25)
    assert layout.core_box(2) == (40, 15, 61, 36)
    assert layout.core_box(2, align=8) == (40, 8, 64, 40)
    assert layout.core_box(2, margin=1) == (39, 14, 62, 37)
    # layer 3 (50x25): centre (25.125, 12.625), radius 20 -> clipped to x in [5, 46), y whole
    assert layout.core_box(3) == (5, 0, 46, 25)
    assert layout.core_box(3, align=16) == (0, 0, 48, 25)  # aligned, then clipped to the layer
    assert layout.core_box(4) == (0, 0, 25, 13)
    assert layout.coverage(2) == pytest.approx(21 * 21 / (100 * 50))
    assert layout.core_box_frame(2) == (80, 30, 122, 72)


def test_core_box_holds_a_disc_that_covers_no_pixel_centre():
    # the disc (radius 0.5 around (-0.3, 25.5)) reaches into column 0 but not to its centre
    # x = 0.5 (0.8 px away): no weight is nonzero, yet the box keeps the pixel the disc overlaps.
    # x in [0, 0.2); y: dx = 0.3, half-height sqrt(0.25 - 0.09) = 0.4 -> (25.1, 25.9)
    layout = fov.FoveationLayout(50, 50, gaze=(-0.3, 25.5), radii=(0.5, 10.0, 20.0), band=0)
    assert torch.all(layout.weight(1) == 0.0)
    assert layout.core_box(1) == (0, 25, 1, 26) and layout.coverage(1) == pytest.approx(1 / 2500)


def test_core_box_misses_frame():
    # the disc's bounding box overlaps the corner but the disc itself does not (8*sqrt(2) > 10)
    layout = fov.FoveationLayout(50, 50, gaze=(-8.0, -8.0), radii=(10.0, 10.0, 10.0), band=0)
    assert layout.core_box(1) is None and layout.coverage(1) == 0.0
    assert torch.all(layout.weight(1) == 0.0)
    far = fov.make_layout(96, 54, (5000.0, 5000.0))
    assert [far.core_box(i) for i in (1, 2, 3)] == [None, None, None]
    assert far.core_box(4) == (0, 0, 12, 7)


@pytest.mark.parametrize("gaze", [(48.0, 27.0), (0.0, 0.0), (90.3, 3.7), (-10.0, 60.0), (-60.0, 27.0)])
@pytest.mark.parametrize("align", [1, 4])
def test_core_box_contains_nonzero_weights(gaze, align):
    layout = fov.make_layout(96, 54, gaze, display=fov.Display(width_px=480, height_px=270))
    for i in (1, 2, 3):
        s = fov.layer_scale(i)
        wi, hi = layout.layer_size(i)
        ys, xs = torch.nonzero(layout.weight(i)[0, 0] > 0, as_tuple=True)
        box = layout.core_box(i, align)
        # by hand: the open disc (centre gaze / s, radius r_i / s) misses the layer's rectangle
        # iff the rectangle's nearest point to the centre is at least r_i / s away
        cx, cy, r = layout.gaze[0] / s, layout.gaze[1] / s, layout.radii[i - 1] / s
        misses = math.hypot(max(0.0, -cx, cx - wi), max(0.0, -cy, cy - hi)) >= r
        assert (box is None) == misses
        if len(xs) == 0:
            continue
        x0, y0, x1, y1 = box
        assert 0 <= x0 < x1 <= wi and 0 <= y0 < y1 <= hi  # clipped
        assert x0 % align == 0 and y0 % align == 0  # aligned (or clipped at the far edge)
        assert (x1 % align == 0 or x1 == wi) and (y1 % align == 0 or y1 == hi)
        lx, ly = xs // s, ys // s  # layer-i pixel under each full-resolution pixel
        assert int(lx.min()) >= x0 and int(lx.max()) < x1
        assert int(ly.min()) >= y0 and int(ly.max()) < y1
        if align == 1:  # tight: at most one pixel more than the nonzero pixels' footprint
            assert x0 >= int(lx.min()) - 1 and x1 <= int(lx.max()) + 2
            assert y0 >= int(ly.min()) - 1 and y1 <= int(ly.max()) + 2


# ---- CLI --------------------------------------------------------------------------------------
def test_cli_json_and_png(tmp_path, capsys):
    out_json, out_png = tmp_path / "fov.json", tmp_path / "map.png"
    rc = main(["foveation", "--width", "64", "--height", "36", "--gaze", "10,5", "--align", "4",
               "--json", str(out_json), "--png", str(out_png)])
    assert rc == 0
    assert "speed-up bound" in capsys.readouterr().out
    report = json.loads(out_json.read_text())
    w_star, e, r = hand_model(51, 59, 1920)
    assert report["display"]["w_star_deg"] == pytest.approx(w_star)
    layers = report["layers"]
    assert [L["eccentricity_deg"] for L in layers[:3]] == pytest.approx(e)
    assert [L["radius_frame_px"] for L in layers[:3]] == pytest.approx([x * 64 / 1920 for x in r])
    assert [L["size"] for L in layers] == [[64, 36], [32, 18], [16, 9], [8, 5]]
    full = sum(a * b for a, b in (L["size"] for L in layers))
    assert report["speedup_bound"] == pytest.approx(full / sum(L["core_pixels"] for L in layers))
    import imageio.v3 as iio

    img = iio.imread(out_png)
    assert img.shape[:2] == (36, 64) and img.dtype == np.uint8


def test_cli_background_exr_sets_frame_size(tmp_path, capsys):
    import imageio.v3 as iio
    import OpenEXR

    exr = tmp_path / "frame.exr"
    rgb = np.linspace(0, 4, 24 * 40 * 3, dtype=np.float32).reshape(24, 40, 3)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {c: np.ascontiguousarray(rgb[..., k]) for k, c in enumerate("RGB")}) as f:
        f.write(str(exr))
    png = tmp_path / "map.png"
    assert main(["foveation", "--background", str(exr), "--gaze", "corner", "--json", "--png", str(png)]) == 0
    report = json.loads(capsys.readouterr().out)  # --json alone: stdout holds only JSON
    assert report["frame"]["width"] == 40 and report["frame"]["height"] == 24
    assert iio.imread(png).shape[:2] == (24, 40)


def test_cli_user_error_is_one_line(capsys):
    assert main(["foveation", "--distance-cm", "-3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--distance-cm" in err[0]
