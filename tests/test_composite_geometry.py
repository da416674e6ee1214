"""The foveated composite's geometry-aware steps (NetworkConfig.composite_geometry): the coarser composite
is upsampled with joint bilateral weights on each scale's normal and depth, and each layer is blended in
at its own resolution."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fovden.errors import CheckpointError
from fovden.foveation import make_layout
from fovden.infer import FoveatedDenoiser, LayerResult, composite_guides, geometry_composite, jbu_log_torch
from fovden.model import MultiScaleDenoiser, NetworkConfig
from fovden.model.network import load_checkpoint, save_checkpoint

from test_shrink import _frame

ROOT = Path(__file__).resolve().parents[1]
GAZE = (150.3, 100.7)


def _config(**kw) -> NetworkConfig:
    return NetworkConfig(accumulate_input=True, input_std=True, band_gain=True, shrink_detail=2.0,
                         shrink_coarse=4.0, shrink_box=32.0, widths=(8, 8), coarse_geometry=True, **kw)


def _layer(scale: int, value: torch.Tensor, box) -> LayerResult:
    return LayerResult(scale, value, None, box, box, (value.shape[-1], value.shape[-2]))


def test_layer_weight_is_the_frame_weight_at_the_layer_pixel_centres():
    layout = make_layout(384, 216, GAZE)
    box = (0, 0, 384, 216)
    assert torch.equal(layout.layer_weight(1, box), layout.weight(1, box=box))
    for i in (2, 3):
        s = 2 ** (i - 1)
        w, h = layout.layer_size(i)
        lw = layout.layer_weight(i, (0, 0, w, h))
        # a layer pixel's centre is the corner shared by frame pixels (s/2 - 1, s/2): the mean of the
        # frame weight at the 4 frame pixels around it is close to it
        y, x = int(GAZE[1] / s), int(GAZE[0] / s) + 3
        fr = layout.weight(i)[0, 0, y * s + s // 2 - 1:y * s + s // 2 + 1, x * s + s // 2 - 1:x * s + s // 2 + 1]
        assert abs(float(lw[0, 0, y, x]) - float(fr.mean())) < 0.05
        x0, y0, x1, y1 = layout.core_box(i)
        outside = torch.ones_like(lw, dtype=torch.bool)
        outside[..., y0:y1, x0:x1] = False
        assert float(lw[outside].abs().max()) == 0.0, f"layer {i} weighs a pixel outside its core box"


def test_a_constant_composite_stays_constant():
    """Every layer at the same value: each step's upsampling and blend keep it (convex weights)."""
    layout = make_layout(96, 64, (40.0, 30.0))
    frame = _frame(64, 96, seed=1, shift=0.0)
    guides = composite_guides(frame["albedo"], frame["normal"], frame["depth"], 1.5, 4, 3)
    layers = {}
    for i in (1, 2, 3, 4):
        box = layout.core_box(i)
        layers[i] = _layer(i, torch.full((1, 3, box[3] - box[1], box[2] - box[0]), 0.7), box)
    out, b = geometry_composite(layers, layout, guides, 3, jbu_log_torch)
    assert b == 1 and out.shape == (1, 3, 64, 96)
    assert torch.allclose(out, torch.full_like(out, 0.7), atol=1e-5)


def test_a_silhouette_in_the_periphery_keeps_the_lit_wall_off_the_near_object():
    """A dark near box (depth 1) in front of a lit wall (depth 3, another normal), seen from far in the
    periphery: layer 4 alone decides it. The bilinear steps spread the wall over the box's border pixels;
    the geometry-aware ones keep each side's own value."""
    h, w = 64, 96
    normal = torch.zeros(1, 3, h, w)
    normal[:, 2] = 1.0
    depth = torch.full((1, 1, h, w), 3.0)
    normal[:, 0] = 0.6
    normal[:, 2] = 0.8                                        # the wall turned 37 degrees about y
    near = (slice(None), slice(None), slice(20, 44), slice(33, 65))
    depth[near] = 1.0
    normal[:, 0][near[2:]] = 0.0
    normal[:, 2][near[2:]] = 1.0
    fine = torch.full((1, 3, h, w), 4.0)                      # log-illumination: lit wall
    fine[near] = 0.05                                         # the dark box
    from fovden.pyramid import build_pyramid
    lin = build_pyramid(torch.expm1(fine), 4)
    layout = make_layout(w, h, (-500.0, -500.0))              # gaze far outside: layers 1-3 absent
    layers = {4: _layer(4, torch.log1p(lin[3]), (0, 0) + layout.layer_size(4))}
    guides = composite_guides(torch.full((1, 3, h, w), 0.5), normal, depth, 1.0, 4, 3)
    out, _ = geometry_composite(layers, layout, guides, 3, jbu_log_torch)
    plain = torch.nn.functional.interpolate(layers[4].log_illum, scale_factor=8.0, mode="bilinear",
                                            align_corners=False)[..., :h, :w]
    border = (slice(None), slice(None), slice(21, 43), slice(34, 36))   # the box's left edge, inside it
    assert float(plain[border].mean()) > 1.0                  # bilinear: the wall bleeds in
    assert float(out[border].max()) < 0.5                     # geometry-aware: the box stays dark
    wall = (slice(None), slice(None), slice(21, 43), slice(30, 33))     # just left of the box
    assert float(out[wall].min()) > 3.5 > float(plain[wall].min())


@pytest.mark.parametrize("steps", [1, 2, 3])
def test_fused_equals_the_reference_and_the_switch_changes_the_output(steps):
    torch.manual_seed(0)
    model = MultiScaleDenoiser(_config(composite_geometry=steps)).eval()
    off = MultiScaleDenoiser(_config()).eval()
    off.load_state_dict(model.state_dict())
    frames = [_frame(216, 384, seed=t, shift=1.0 if t else 0.0) for t in range(3)]
    ref = FoveatedDenoiser(model=model, channels_last=False, half_history=False, fused=False)
    fast = FoveatedDenoiser(model=model, half_history=False)
    plain = FoveatedDenoiser(model=off, half_history=False)
    full = FoveatedDenoiser(model=model, full=True, half_history=False)
    full_off = FoveatedDenoiser(model=off, full=True, half_history=False)
    with torch.no_grad():
        for t, f in enumerate(frames):
            a, b, c = ref(f, gaze=GAZE).radiance, fast(f, gaze=GAZE).radiance, plain(f, gaze=GAZE).radiance
            assert torch.allclose(b, a, rtol=1e-4, atol=1e-4), f"frame {t}: the fused path differs"
            assert not torch.allclose(a, c, rtol=1e-3, atol=1e-3), f"frame {t}: the switch changes nothing"
            # full mode is layer 1 alone: untouched
            assert torch.equal(full(f).radiance, full_off(f).radiance)
            if t == 0:   # where layer 1's weight is 1 (around the gaze) the output is layer 1's either way
                assert torch.allclose(a[..., 95:106, 145:156], c[..., 95:106, 145:156], rtol=1e-5, atol=1e-6)


def test_config_bounds_old_checkpoints_and_configure_weights(tmp_path, checkpoint_without):
    assert NetworkConfig().composite_geometry == 0
    with pytest.raises(CheckpointError, match="composite_geometry"):
        NetworkConfig(composite_geometry=4)
    path = checkpoint_without(MultiScaleDenoiser(NetworkConfig(widths=(4, 4))), "composite_geometry")
    assert load_checkpoint(path)[0].config.composite_geometry == 0
    src = tmp_path / "src.pt"
    save_checkpoint(src, MultiScaleDenoiser(_config()), meta={"name": "a"})
    out = tmp_path / "out.pt"
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "configure_weights.py"), str(src), "--out", str(out),
                          "--set", "composite_geometry=2"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert load_checkpoint(out)[0].config.composite_geometry == 2
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "configure_weights.py"), str(src), "--out",
                          str(tmp_path / "bad.pt"), "--set", "composite_geometry=7"], capture_output=True, text=True)
    assert bad.returncode != 0 and "composite_geometry" in bad.stderr and "Traceback" not in bad.stderr


def test_the_sky_and_a_wall_beside_it_keep_their_own_values():
    """Escaped pixels (depth 0: a bright sky) beside a dark wall, layer 4 alone: the domain term keeps the
    wall's taps out of the sky and the sky's out of the wall, where bilinear upsampling mixes them."""
    h, w = 64, 96
    normal = torch.zeros(1, 3, h, w)
    normal[:, 2] = 1.0
    depth = torch.full((1, 1, h, w), 2.0)
    depth[..., :, :44] = 0.0                                   # the sky: left of column 44
    normal[..., :, :44] = 0.0
    fine = torch.where(depth > 0, torch.tensor(0.05), torch.tensor(3.0)).expand(1, 3, h, w).contiguous()
    from fovden.pyramid import build_pyramid
    lin = build_pyramid(torch.expm1(fine), 4)
    layout = make_layout(w, h, (-500.0, -500.0))
    layers = {4: _layer(4, torch.log1p(lin[3]), (0, 0) + layout.layer_size(4))}
    albedo = torch.full((1, 3, h, w), 0.5)
    out, b = geometry_composite(layers, layout, composite_guides(albedo, normal, depth, 2.0, 4, 1), 1, jbu_log_torch)
    up = torch.nn.functional.interpolate(out, scale_factor=4.0, mode="bilinear", align_corners=False)
    plain = torch.nn.functional.interpolate(layers[4].log_illum, scale_factor=8.0, mode="bilinear",
                                            align_corners=False)
    assert b == 3
    wall = (..., slice(8, 56), slice(47, 53))
    assert float(plain[wall].max()) > 0.5 and float(up[wall].max()) < 0.06      # no sky on the wall
    # the edge itself: the columns at neither side's value (within 10 % of the step): 6 against 11
    def blurred(x):
        row = x[0, 0, 20]
        return int(((row > 0.05 + 0.1 * 2.95) & (row < 3.0 - 0.1 * 2.95)).sum())
    assert blurred(up) <= 0.6 * blurred(plain), (blurred(up), blurred(plain))


def test_the_fused_escaped_rule_equals_the_reference():
    """joint_bilateral_up(..., escaped_bilinear=True) with a surface domain = the PyTorch reference, escaped
    pixels included; the rule changes the escaped pixels only."""
    from fovden import kernels
    from fovden.model.filtering import BOX_DEPTH_SIGMA, JBU_FLOOR, joint_bilateral_upsample2x
    from fovden.model.features import surface_domain

    module = kernels.load()
    if module is None:
        pytest.skip("fused kernels unavailable")
    g = torch.Generator().manual_seed(4)
    for h, w in ((17, 23), (32, 48)):
        frame = _frame(h, w, seed=h, shift=0.0)                 # escaped top-left block
        guide = torch.cat((frame["normal"][:, :2], frame["depth"], surface_domain(frame["albedo"], frame["depth"])), 1)
        coarse = torch.log1p(torch.rand(1, 3, (h + 1) // 2, (w + 1) // 2, generator=g) * 5.0)
        for rule in (False, True):
            ref = joint_bilateral_upsample2x(torch.expm1(coarse), guide[:, 0:2], guide[:, 2:3], guide[:, 3:5],
                                             escaped_bilinear=rule)
            got = module.joint_bilateral_up(coarse, guide, guide[:, 3:5], None, BOX_DEPTH_SIGMA, JBU_FLOOR, 0, rule)
            assert torch.allclose(torch.expm1(got), ref, rtol=2e-5, atol=1e-6), (h, w, rule)
        off = joint_bilateral_upsample2x(torch.expm1(coarse), guide[:, 0:2], guide[:, 2:3], guide[:, 3:5])
        changed = (ref - off).abs().amax(1, keepdim=True) > 1e-6
        assert bool(changed.any()) and not bool((changed & (frame["depth"] > 0)).any())


def test_the_fused_guides_equal_the_reference():
    """kernels.composite_guide(level i) = composite_guides' scale i: odd and even sizes (the pyramid
    replicates an odd last row / column at every level), escaped and blank pixels."""
    from fovden import kernels
    from fovden.model.features import BLANK_ALBEDO

    module = kernels.load()
    if module is None:
        pytest.skip("fused kernels unavailable")
    for h, w in ((64, 96), (37, 53), (216, 384)):
        frame = _frame(h, w, seed=w, shift=0.0)
        albedo = frame["albedo"].clone()
        albedo[..., h // 2:h // 2 + 5, :] = 0.001                 # a blank strip
        ref = composite_guides(albedo, frame["normal"], frame["depth"], 1.3, 4, 3)
        for i, g in ref.items():
            got = module.composite_guide(albedo, frame["normal"], frame["depth"], 1.3, i, BLANK_ALBEDO)
            assert got.shape == g.shape and torch.allclose(got, g, rtol=1e-5, atol=1e-6), (h, w, i)
        # prepare's guides (kernels v63): the same values, from the pyramid's rows, with any boxes
        boxes = [[0, 0, 8, 8], [2, 2, 6, 6], [0, 0, 0, 0], [0, 0, (w + 7) // 8, (h + 7) // 8]]
        outs = module.prepare(frame["color"], albedo, frame["normal"], frame["depth"], frame["motion"], None, 1.0,
                              1.3, 0.01, 0.1, 0.9, boxes, True, 0, True, None, None, 0.0, False,
                              BLANK_ALBEDO, True, True, 1.0, [1, 2, 3])
        for i, got in zip((1, 2, 3), outs[-3:]):
            assert got.shape == ref[i].shape and torch.allclose(got, ref[i], rtol=1e-5, atol=1e-6), (h, w, i, "prepare")


def test_escaped_pixels_under_the_finer_layers_are_their_input():
    """composite_escaped_input: in the periphery an escaped pixel's output is its noisy input (the
    environment along its ray), on both paths; surfaces, the full mode and the fovea are untouched."""
    torch.manual_seed(1)
    model = MultiScaleDenoiser(_config(composite_geometry=1, composite_escaped_input=True)).eval()
    off = MultiScaleDenoiser(_config(composite_geometry=1)).eval()
    off.load_state_dict(model.state_dict())
    frames = [_frame(216, 384, seed=10 + t, shift=1.0 if t else 0.0) for t in range(2)]
    gaze = (300.0, 180.0)                                     # the escaped block (top-left) in the periphery
    dens = [FoveatedDenoiser(model=m, fused=fu, half_history=False, channels_last=False)
            for m in (model, off) for fu in (False, True)]
    with torch.no_grad():
        for t, f in enumerate(frames):
            a, b, c, d = (den(f, gaze=gaze).radiance for den in dens)
            esc = (f["depth"] <= 0).expand_as(a)
            assert torch.allclose(a[esc], f["color"][esc], rtol=1e-5, atol=1e-6), f"frame {t}"
            assert torch.allclose(b, a, rtol=1e-4, atol=1e-4), f"frame {t}: the fused path differs"
            if t == 0:   # later frames' history differs, as the output does
                assert torch.equal(a[~esc], c[~esc]) or torch.allclose(a[~esc], c[~esc], rtol=1e-6, atol=1e-7)
            assert not torch.allclose(a[esc], c[esc], rtol=1e-3, atol=1e-3)
    full = FoveatedDenoiser(model=model, full=True, half_history=False)
    full_off = FoveatedDenoiser(model=off, full=True, half_history=False)
    with torch.no_grad():
        assert torch.equal(full(frames[0]).radiance, full_off(frames[0]).radiance)


def test_escaped_input_everywhere_on_both_paths():
    """escaped_input: every escaped pixel of the full and the foveated output (fovea included) is its
    input, on both paths; the other pixels of the full output are untouched."""
    torch.manual_seed(2)
    model = MultiScaleDenoiser(_config(composite_geometry=1, escaped_input=True)).eval()
    off = MultiScaleDenoiser(_config(composite_geometry=1)).eval()
    off.load_state_dict(model.state_dict())
    f = _frame(216, 384, seed=20, shift=0.0)
    esc = (f["depth"] <= 0).expand(1, 3, 216, 384)
    with torch.no_grad():
        for full in (True, False):
            gaze = (30.0, 20.0)                                   # the escaped block inside the fovea
            kw = dict(full=True) if full else {}
            a, b = (FoveatedDenoiser(model=model, fused=fu, half_history=False, channels_last=False, **kw)(f, gaze=gaze)
                    .radiance for fu in (False, True))
            c = FoveatedDenoiser(model=off, fused=False, half_history=False, channels_last=False, **kw)(f, gaze=gaze).radiance
            assert torch.allclose(a[esc], f["color"][esc], rtol=1e-5, atol=1e-6), f"full={full}"
            assert torch.allclose(b, a, rtol=1e-4, atol=1e-4), f"full={full}: the fused path differs"
            assert not torch.allclose(a[esc], c[esc], rtol=1e-3, atol=1e-3)
            if full:
                assert torch.equal(a[~esc], c[~esc])
