"""The compositor's geometry-aware coarse term (NetworkConfig.coarse_geometry): the coarser result is
upsampled with each tap weighted by its geometric similarity to the fine pixel (joint bilateral
upsampling), and the compositor and the band shrinkage read it within a cap."""

import torch

from fovden.infer import FoveatedDenoiser
from fovden.model import MultiScaleDenoiser, NetworkConfig
from fovden.model.filtering import BOX_CAP, depth_gradient, joint_bilateral_upsample2x
from fovden.pyramid import downsample2x, upsample2x

from test_shrink import _frame, assert_crops_match_full


def _plane(h, w, slope_x=0.0, z0=2.0):
    """(1, 2, h, w) normals facing the camera and (1, 1, h, w) depth z0 + slope_x * x."""
    normal = torch.zeros(1, 2, h, w)
    depth = z0 + slope_x * torch.arange(w, dtype=torch.float32).view(1, 1, 1, w).expand(1, 1, h, w)
    return normal, depth.contiguous()


def test_on_one_plane_it_is_the_bilinear_upsampling():
    """A coarse result over a single plane, facing the camera or slanted, is upsampled as upsample2x does
    (every tap predicts the pixel's depth from its plane)."""
    torch.manual_seed(0)
    for slope, (h, w) in ((0.0, (16, 24)), (0.05, (15, 23))):
        normal, depth = _plane(h, w, slope)
        coarse = torch.rand(1, 3, (h + 1) // 2, (w + 1) // 2) * 4.0
        up = joint_bilateral_upsample2x(coarse, normal, depth)
        plain = upsample2x(coarse, size=(h, w))
        n = w - 2 * (w % 2)       # an odd width's last columns read a replicated, off-plane coarse depth
        assert torch.allclose(up[..., :n], plain[..., :n], rtol=1e-5, atol=1e-6), f"slope {slope}"


def test_depth_gradient_does_not_reach_across_a_step():
    depth = torch.tensor([[1.0, 1.1, 1.2, 5.0, 5.0, 5.0]]).view(1, 1, 1, 6)
    gx, gy = depth_gradient(depth)
    assert torch.allclose(gx[0, 0, 0], torch.tensor([0.0, 0.1, 0.1, 0.0, 0.0, 0.0]), atol=1e-6)
    assert torch.equal(gy, torch.zeros_like(gy))


def test_an_occlusion_edge_keeps_the_lit_wall_out_of_the_near_surface():
    """A near dark surface (rows 0-4, depth 1) in front of a lit wall (rows 5-, depth 1.6, another
    normal): the fine pixels beside the edge take the coarse pixels of their own surface, where
    bilinear upsampling mixes the other one in."""
    h, w = 16, 8
    normal = torch.zeros(1, 2, h, w)
    normal[:, 0, 5:] = 0.6                                    # the wall turned 37 degrees about y
    depth = torch.ones(1, 1, h, w)
    depth[..., 5:, :] = 1.6
    fine = torch.full((1, 3, h, w), 0.1)
    fine[..., 5:, :] = 10.0
    coarse = downsample2x(fine)                               # coarse row 2 (fine rows 4-5) straddles the edge
    up = joint_bilateral_upsample2x(coarse, normal, depth)
    plain = upsample2x(coarse, size=(h, w))
    assert float(plain[0, 0, 3, 4]) > 1.0                     # bilinear: 0.25 of the straddling pixel
    assert abs(float(up[0, 0, 3, 4]) - 0.1) < 0.01
    assert abs(float(up[0, 0, 4, 4]) - 0.1) < 0.05            # its own 2x2 block is mixed
    assert abs(float(up[0, 0, 6, 4]) - 10.0) < 0.1            # and the wall keeps the wall's value


def test_a_domain_edge_is_kept_apart():
    """Two surfaces on one plane (same depth and normal) of different domains (a blank-albedo half
    beside a surface): with the domains each takes its own coarse pixels only."""
    h, w = 8, 16
    normal, depth = _plane(h, w)
    domain = torch.zeros(1, 2, h, w)
    domain[:, 1, :, 8:] = 1.0
    fine = torch.where(domain[:, 1:2] > 0, torch.tensor(5.0), torch.tensor(0.5)).expand(1, 3, h, w)
    coarse = downsample2x(fine)
    mixed = joint_bilateral_upsample2x(coarse, normal, depth)
    kept = joint_bilateral_upsample2x(coarse, normal, depth, domain)
    assert float(mixed[0, 0, 4, 8]) < 4.0                     # the plane alone mixes them
    assert abs(float(kept[0, 0, 4, 8]) - 5.0) < 0.05 and abs(float(kept[0, 0, 4, 7]) - 0.5) < 0.05


def test_off_by_default_for_old_checkpoints_and_kernel_prediction_only(checkpoint_without):
    import pytest
    from fovden.errors import CheckpointError
    from fovden.model.network import load_checkpoint

    assert not NetworkConfig().coarse_geometry
    path = checkpoint_without(MultiScaleDenoiser(NetworkConfig(widths=(4, 4))), "coarse_geometry")
    assert load_checkpoint(path)[0].config.coarse_geometry is False
    with pytest.raises(CheckpointError, match="kernel prediction"):
        NetworkConfig(prediction="direct", coarse_geometry=True)


def test_the_geometry_term_lifts_at_most_to_twice_the_kernel_result():
    """G = min(J, max(up, BOX_CAP * F_kernel)): darkening is free, a lift above the plain upsampling
    stops at twice the kernel's own result."""
    def row(*v):
        return torch.tensor(v).view(1, 1, 1, -1).expand(1, 3, 1, len(v))
    g = MultiScaleDenoiser._geometry_cap(row(0.3, 5.0, 5.0, 9.0), row(1.0, 1.0, 1.0, 4.0), row(0.2, 1.0, 3.0, 0.1))
    assert BOX_CAP == 2.0
    assert torch.allclose(g[0, 0, 0], torch.tensor([0.3, 2.0, 5.0, 4.0]))


def assert_switch_agrees_everywhere(cfg: NetworkConfig, switch: str, off_value) -> None:
    """With ``cfg`` (its ``switch`` on), the reference and fused paths and training's unroll compute the same
    frames, setting ``switch`` to ``off_value`` changes them, and a foveated layer's crop equals the full
    run inside it."""
    from fovden.train.unroll import FrameInputs, unroll

    model = MultiScaleDenoiser(cfg).eval()
    off = MultiScaleDenoiser(NetworkConfig.from_dict({**cfg.to_dict(), switch: off_value})).eval()
    off.load_state_dict(model.state_dict())
    frames = [_frame(64, 96, seed=t, shift=1.0 if t else 0.0) for t in range(3)]
    ref = FoveatedDenoiser(model=model, full=True, channels_last=False, half_history=False, fused=False)
    fast = FoveatedDenoiser(model=model, full=True, half_history=False)
    plain = FoveatedDenoiser(model=off, full=True, half_history=False)
    with torch.no_grad():
        records = unroll(model, [FrameInputs.from_full_frame(**f) for f in frames])
        for t, (f, rec) in enumerate(zip(frames, records)):
            a, b, c = ref(f).radiance, fast(f).radiance, plain(f).radiance
            assert torch.allclose(a, rec.radiance, rtol=1e-4, atol=1e-5), f"frame {t}: training differs"
            assert torch.allclose(b, a, rtol=1e-4, atol=1e-4), f"frame {t}: the fused path differs"
            assert not torch.allclose(a, c, rtol=1e-3, atol=1e-3), f"frame {t}: the switch changes nothing"
    assert_crops_match_full(model)


def test_inference_paths_training_and_the_foveated_crops_agree():
    torch.manual_seed(0)
    assert_switch_agrees_everywhere(NetworkConfig(accumulate_input=True, input_std=True, band_gain=True,
                                                  shrink_detail=2.0, shrink_coarse=4.0, shrink_box=32.0,
                                                  widths=(8, 8), coarse_geometry=True), "coarse_geometry", False)


def jbu_features(h: int, w: int) -> torch.Tensor:
    """(1, 12, h, w) channels-last network features for the upsampling's tests: a random frame's normal.X/Y
    and depth.Z in channels 3-5, and a near block (depth 0.4) whose borders are occlusion edges."""
    frame = _frame(h, w, seed=h, shift=0.0)
    feats = torch.zeros(1, 12, h, w)
    feats[:, 3:5] = frame["normal"][:, :2]
    feats[:, 5:6] = frame["depth"]
    feats[:, 5:6, 5:9, 3:12] = 0.4
    return feats.contiguous(memory_format=torch.channels_last)


def test_the_fused_upsampling_equals_the_reference():
    """kernels.joint_bilateral_up = log1p(filtering.joint_bilateral_upsample2x) to float rounding: odd and
    even sizes, channels-last features, with and without the domains (given or 2x2-averaged)."""
    import pytest
    from fovden import kernels
    from fovden.model.filtering import BOX_DEPTH_SIGMA, JBU_FLOOR

    module = kernels.load()
    if module is None:
        pytest.skip("fused kernels unavailable")
    g = torch.Generator().manual_seed(3)
    for h, w in ((17, 23), (16, 24)):
        feats = jbu_features(h, w)
        coarse = torch.log1p(torch.rand(1, 3, (h + 1) // 2, (w + 1) // 2, generator=g) * 5.0)
        u = torch.rand(1, 1, h, w, generator=g)               # one class a pixel: escaped, blank or surface
        domain = torch.cat(((u < 0.2).float(), ((u >= 0.2) & (u < 0.4)).float()), dim=1)
        for dom, cdom in ((None, None), (domain, None), (domain, downsample2x(domain))):
            ref = joint_bilateral_upsample2x(torch.expm1(coarse), feats[:, 3:5], feats[:, 5:6], dom, cdom)
            got = module.joint_bilateral_up(coarse, feats, dom, cdom, BOX_DEPTH_SIGMA, JBU_FLOOR)
            assert torch.allclose(torch.expm1(got), ref, rtol=2e-5, atol=1e-6), (h, w, dom is None, cdom is None)
