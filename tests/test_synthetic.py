"""Tests of the synthetic sequences (fovden.synthetic): one generator, two scenes, exact motion."""

from __future__ import annotations

import pytest
import torch

from fovden.errors import FovdenError
from fovden.sequence import open_sequence, read_gaze_csv
from fovden.synthetic import SCENES, synthetic_frame, write_synthetic_sequence
from fovden.warp import backward_warp

W, H = 40, 24   # not square, so a swapped width/height shows


@pytest.mark.parametrize("scene", sorted(SCENES))
def test_one_argument_order_for_every_scene(scene):
    f = synthetic_frame(W, H, 2, 1, scene=scene)
    for k, c in (("color", 3), ("albedo", 3), ("normal", 3), ("depth", 1), ("motion", 2)):
        assert f[k].shape == (1, c, H, W) and f[k].dtype == torch.float32 and f[k].is_contiguous(), k
    assert torch.allclose(f["normal"].norm(dim=1), torch.ones(1, H, W), atol=1e-5)
    assert (f["depth"] > 0).all() and (f["color"] >= 0).all()
    again = synthetic_frame(W, H, 2, 1, scene=scene)
    assert all(torch.equal(f[k], again[k]) for k in f)                       # a frame is reproducible
    assert not torch.equal(f["color"], synthetic_frame(W, H, 2, 2, scene=scene)["color"])   # seeds differ


def test_square_scene_motion_is_its_velocities():
    f = synthetic_frame(W, H, 3, scene="square")                            # bg (1, 0.5), fg (-1.5, 0) px/frame
    near = f["depth"][0, 0] < 4                                              # the square, depth 3
    assert 0 < float(near.float().mean()) < 0.5
    m = f["motion"][0]
    assert torch.all(m[0][near] == 1.5) and torch.all(m[1][near] == 0.0)    # backward: -velocity
    assert torch.all(m[0][~near] == -1.0) and torch.all(m[1][~near] == -0.5)


def test_square_scene_previous_frame_warps_onto_the_current_one():
    # whole-pixel velocities: bilinear warping is exact, so the comparison can be tight
    opts = dict(scene="square", bg_velocity=(2.0, 1.0), fg_velocity=(-1.0, 0.0))
    prev, cur = synthetic_frame(W, H, 2, **opts), synthetic_frame(W, H, 3, **opts)
    warped = backward_warp(prev["albedo"], cur["motion"])
    same = backward_warp(prev["depth"], cur["motion"])[0, 0] == cur["depth"][0, 0]   # not disoccluded
    same[:2], same[-2:], same[:, :2], same[:, -2:] = False, False, False, False   # on screen a frame ago
    assert float(same.float().mean()) > 0.5
    assert torch.allclose(warped[0][:, same], cur["albedo"][0][:, same], atol=1e-5)


def test_square_scene_noise_is_unbiased_and_reference_is_less_noisy():
    f = synthetic_frame(256, 256, 0, scene="square")
    clean = synthetic_frame(256, 256, 0, scene="square", spp=10**6, reference_spp=10**6)["color"]
    ratio, ref_ratio = f["color"] / clean, f["reference"] / clean
    assert float(ratio.mean()) == pytest.approx(1.0, abs=0.01)             # Gamma(1, 1): mean 1, variance 1
    assert float(ratio.var()) == pytest.approx(1.0, rel=0.05)
    assert float(ref_ratio.var()) == pytest.approx(1 / 64, rel=0.05)        # Gamma(64, 64): variance 1/64


def test_unknown_scene_and_bad_size_are_user_errors():
    with pytest.raises(FovdenError, match="unknown synthetic scene"):
        synthetic_frame(W, H, 0, scene="nope")
    with pytest.raises(FovdenError, match="positive"):
        synthetic_frame(0, H, 0)


def test_written_sequence_holds_the_frames(tmp_path):
    path = write_synthetic_sequence(tmp_path / "s", W, H, 3, seed=4, gaze={0: (5.0, 6.0), 2: (30.0, 10.0)})
    seq = open_sequence(path)
    assert (seq.width, seq.height, len(seq)) == (W, H, 3) and seq.has_reference
    frame = seq.read_frame(2)
    expected = synthetic_frame(W, H, 2, 4, scene="square")
    for k in ("albedo", "depth", "motion", "reference"):
        assert torch.allclose(frame.layers[k], expected[k], rtol=1e-3, atol=1e-3), k
    assert torch.equal(seq.read_frame(0).motion, torch.zeros(1, 2, H, W))   # frame 0: no motion
    assert read_gaze_csv(path / "gaze.csv") == {0: (5.0, 6.0), 2: (30.0, 10.0)}


def test_written_sequence_without_reference(tmp_path):
    seq = open_sequence(write_synthetic_sequence(tmp_path / "n", W, H, 2, reference=False))
    assert not seq.has_reference
    with pytest.raises(FovdenError, match="no reference"):
        write_synthetic_sequence(tmp_path / "p", W, H, 2, scene="pan")
    assert not open_sequence(write_synthetic_sequence(tmp_path / "q", W, H, 2, scene="pan",
                                                      reference=False)).has_reference


@pytest.mark.parametrize("scene", sorted(SCENES))
def test_generating_frames_leaves_the_global_rng_alone(scene):
    torch.manual_seed(1234)
    before = torch.get_rng_state()
    synthetic_frame(W, H, 1, 3, scene=scene)
    assert torch.equal(torch.get_rng_state(), before)
    # ... so the caller's random stream goes on as if no frame had been generated
    expected = torch.rand(4, generator=torch.Generator().manual_seed(1234))
    assert torch.equal(torch.rand(4), expected)


def test_writing_a_sequence_leaves_the_global_rng_alone(tmp_path):
    torch.manual_seed(99)
    before = torch.get_rng_state()
    write_synthetic_sequence(tmp_path / "s", W, H, 3)
    assert torch.equal(torch.get_rng_state(), before)


def test_frames_do_not_depend_on_the_global_rng():
    torch.manual_seed(0)
    a = synthetic_frame(W, H, 1, scene="square")
    torch.manual_seed(12345)
    b = synthetic_frame(W, H, 1, scene="square")
    assert all(torch.equal(a[k], b[k]) for k in a)
