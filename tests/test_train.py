"""Training (fovden.train): augmentation, data errors, losses, the recurrent unroll, the trainer."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import csv
import math

import pytest
import torch

from fovden.cli import main as cli_main
from fovden.errors import FovdenError, SequenceError
from fovden.model import MultiScaleDenoiser, NetworkConfig
from fovden.model import channels as ch
from fovden.train.data import (Augmentation, SequenceClips, find_sequences, permute_colour_channels, scale_exposure,
                               thin_samples)
from fovden.train.losses import (LossConfig, box_mean, denominator_scale, leave_one_out_mean, lowpass_l2,
                                 reference_floor, relative_l2, temporal_l2)
from fovden.train.synthetic import write_synthetic_sequence
from fovden.train.trainer import DistContext, TrainConfig, epoch_indices, train, train_step, validation_loss
from fovden.train.unroll import FrameInputs, denoise_step, unroll
from fovden.warp import backward_warp, validity_mask

TINY = NetworkConfig(widths=(8, 12), convs_per_level=1)
ALL_AUGS = [Augmentation(flip=f, rot=r) for f in (False, True) for r in range(4)]


# ----------------------------------------------------------------------------- augmentation

@pytest.mark.parametrize("aug", ALL_AUGS, ids=str)
def test_augmented_motion_still_warps_previous_onto_current(aug):
    h, w, (mx, my) = 20, 26, (2, -1)             # non-square, so a missed H/W swap shows
    prev = torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(0))
    cur = torch.roll(prev, shifts=(-my, -mx), dims=(-2, -1))   # cur(p) = prev(p + m)
    motion = torch.tensor([float(mx), float(my)]).view(1, 2, 1, 1).expand(1, 2, h, w)
    warped = backward_warp(aug.image(prev), aug.motion(motion))
    target = aug.image(cur)
    inner = (slice(None), slice(None), slice(3, -3), slice(3, -3))
    assert torch.allclose(warped[inner], target[inner], atol=1e-5)


def _sphere_normals(h: int, w: int) -> torch.Tensor:
    """Normals of a large sphere centred on the image, camera space (+Y up, image y down)."""
    ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    r = 2.0 * max(h, w)
    nx, ny = (xs - w / 2) / r, -(ys - h / 2) / r
    return torch.stack((nx, ny, torch.sqrt(1 - nx**2 - ny**2)))[None]


@pytest.mark.parametrize("aug", ALL_AUGS, ids=str)
def test_augmented_normals_are_the_normals_of_the_augmented_image(aug):
    n = _sphere_normals(10, 16)
    out = aug.normal(n)
    assert torch.allclose(out, _sphere_normals(*out.shape[-2:]), atol=1e-6)


def test_dataset_clips_are_augmented_consistently(tmp_path):
    write_synthetic_sequence(tmp_path / "s", 32, 24, frames=6, seed=1)
    ds = SequenceClips([tmp_path / "s"], frames=3, crop=20, random=True)
    torch.manual_seed(0)
    for _ in range(8):                                  # 8 random draws of crop + augmentation
        clip = ds[0]
        assert clip["color"].shape == (3, 3, 20, 20) and clip["depth_scale"].shape == (3, 1, 1, 1)
        for t in (1, 2):
            a = {k: clip[k][t:t + 1] for k in ("albedo", "motion", "depth", "normal")}
            p = {k: clip[k][t - 1:t] for k in ("albedo", "depth", "normal")}
            valid = validity_mask(a["motion"], a["depth"], a["normal"], p["depth"], p["normal"])
            err = ((backward_warp(p["albedo"], a["motion"]) - a["albedo"]).abs() * valid).sum() / (3 * valid.sum())
            assert valid.mean() > 0.4 and err < 0.02, (t, float(err))
    assert torch.allclose(clip["depth_scale"].flatten(), torch.full((3,), clip["depth_scale"].flatten()[0]), rtol=0.2)


def test_depth_scale_comes_from_the_whole_frame(tmp_path):
    write_synthetic_sequence(tmp_path / "s", 32, 32, frames=3)
    ds = SequenceClips([tmp_path / "s"], frames=2, crop=8, random=False)
    full = SequenceClips([tmp_path / "s"], frames=2, crop=0, random=False)
    assert torch.allclose(ds[0]["depth_scale"], full[0]["depth_scale"])
    centre_only = ds[0]["depth"][0][ds[0]["depth"][0] > 0].mean()       # the crop sees the near square
    assert not torch.isclose(ds[0]["depth_scale"][0].flatten()[0], centre_only)


def test_thinned_samples_are_unbiased_sparse_and_shared_by_the_channels():
    """Russian roulette: E[color * B / p] = color, a fraction 1 - p of the pixels lose their sample
    (all three channels together), the rest are 1/p times brighter; p = 1 is the identity."""
    g = torch.Generator().manual_seed(0)
    color = torch.rand(4, 3, 64, 64, generator=g) * 2 + 0.1
    thinned = thin_samples(color, 0.25, generator=g)
    zero = thinned == 0
    assert torch.equal(zero[:, 0], zero[:, 1]) and torch.equal(zero[:, 0], zero[:, 2])
    assert zero[:, 0].float().mean().item() == pytest.approx(0.75, abs=0.01)
    assert torch.allclose(thinned[~zero], (color * 4)[~zero])
    draws = torch.stack([thin_samples(color[:1], 0.5, generator=g) for _ in range(400)])
    rel = (draws.mean(0) - color[:1]) / color[:1]          # 400 draws at p = 0.5: std 5 % per pixel
    assert rel.abs().max().item() < 0.3 and rel.abs().mean().item() < 0.05
    assert draws.mean().item() == pytest.approx(color[:1].mean().item(), rel=0.01)
    assert thin_samples(color, 1.0) is color
    with pytest.raises(ValueError, match="keep probability"):
        thin_samples(color, 0.0)


def test_dataset_thins_only_training_clips_and_only_the_colour(tmp_path):
    write_synthetic_sequence(tmp_path / "s", 32, 32, frames=4, seed=2)
    plain = SequenceClips([tmp_path / "s"], frames=3, crop=0, random=False)
    kept = SequenceClips([tmp_path / "s"], frames=3, crop=0, random=False, thin=(1.0, 0.3))
    assert torch.equal(plain[0]["color"], kept[0]["color"])                 # validation: never thinned
    thin = SequenceClips([tmp_path / "s"], frames=3, crop=0, random=True, thin=(1.0, 0.3))
    torch.manual_seed(1)
    clip = thin[0]
    zeros = (clip["color"] == 0).all(dim=1).float().mean().item()
    assert 0.05 < zeros < 0.75                                            # keep p in [0.3, 1)
    assert (clip["reference"] > 0).all() and (clip["albedo"] > 0).any()
    off = SequenceClips([tmp_path / "s"], frames=3, crop=0, random=True, thin=(0.0, 0.3))
    torch.manual_seed(1)
    assert (off[0]["color"] == 0).all(dim=1).float().mean().item() < 0.01
    with pytest.raises(ValueError, match="thin"):
        SequenceClips([tmp_path / "s"], frames=3, crop=0, thin=(0.5, 0.0))


def test_thin_input_flag_reaches_the_run_and_its_record(tmp_path, capsys):
    from fovden.train.validate import thin_text

    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=4, seed=0)
    base = ["train", "--data", str(tmp_path / "data"), "--steps", "1", "--batch-size", "1", "--crop", "32",
            "--frames", "3", "--lr", "1e-9", "--warmup", "1", "--threads", "1", "--val-every", "0",
            "--no-progress"]
    assert cli_main(base + ["--out", str(tmp_path / "on"), "--thin-input", "0.5", "--thin-keep-min", "0.4"]) == 0
    cfg = torch.load(tmp_path / "on" / "checkpoint.pt", weights_only=False)["meta"]["train_config"]
    assert cfg["thin_input"] == 0.5 and cfg["thin_keep_min"] == 0.4
    assert "0.5 of the clips' colour thinned" in thin_text(cfg) and "U(0.4, 1)" in thin_text(cfg)
    assert thin_text({}) == "" and thin_text({"thin_input": 0.0}) == ""
    capsys.readouterr()
    assert cli_main(base + ["--out", str(tmp_path / "bad"), "--thin-keep-min", "0"]) != 0
    err = capsys.readouterr().err
    assert "--thin-keep-min" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_exposure_scales_colour_and_reference_by_one_factor_and_nothing_else(tmp_path):
    write_synthetic_sequence(tmp_path / "s", 32, 32, frames=4, seed=3)
    plain = SequenceClips([tmp_path / "s"], frames=3, crop=0, random=False)[0]
    scaled = scale_exposure(plain, 4.0)
    assert torch.allclose(scaled["color"], plain["color"] * 4) and torch.allclose(scaled["reference"], plain["reference"] * 4)
    for k in ("albedo", "normal", "depth", "motion", "depth_scale"):
        assert torch.equal(scaled[k], plain[k]), k
    with pytest.raises(ValueError, match="exposure factor"):
        scale_exposure(plain, 0.0)
    # in the data set: training clips only, one factor per clip within 2^[-E, E], the same for colour
    # and reference (the ratio of a flip-free pixel pair is the factor), validation clips untouched
    ds = SequenceClips([tmp_path / "s"], frames=3, crop=0, random=True, exposure_stops=2.0)
    torch.manual_seed(4)
    factors = []
    for _ in range(12):
        clip = ds[0]
        f_c = clip["color"].sum() / plain["color"].sum()       # flips / turns keep the sums
        f_r = clip["reference"].sum() / plain["reference"].sum()
        assert f_c.item() == pytest.approx(f_r.item(), rel=1e-4)
        assert clip["albedo"].sum().item() == pytest.approx(plain["albedo"].sum().item(), rel=1e-5)
        factors.append(f_c.item())
    assert 0.25 * 0.999 <= min(factors) and max(factors) <= 4.0 * 1.001
    assert max(factors) / min(factors) > 2.0                  # it does vary from clip to clip
    val = SequenceClips([tmp_path / "s"], frames=3, crop=0, random=False, exposure_stops=2.0)
    assert torch.equal(val[0]["color"], plain["color"])
    with pytest.raises(ValueError, match="stops"):
        SequenceClips([tmp_path / "s"], frames=3, crop=0, exposure_stops=-1.0)


def test_colour_permutation_moves_the_channels_of_colour_albedo_and_reference_together(tmp_path):
    write_synthetic_sequence(tmp_path / "s", 32, 32, frames=4, seed=5)
    plain = SequenceClips([tmp_path / "s"], frames=3, crop=0, random=False)[0]
    out = permute_colour_channels(plain, [2, 0, 1])
    for k in ("color", "albedo", "reference"):
        assert torch.equal(out[k][:, 0], plain[k][:, 2]) and torch.equal(out[k][:, 1], plain[k][:, 0])
        assert torch.equal(out[k][:, 2], plain[k][:, 1])
    for k in ("normal", "depth", "motion"):
        assert torch.equal(out[k], plain[k]), k
    with pytest.raises(ValueError, match="permutation"):
        permute_colour_channels(plain, [0, 0, 1])
    # in the data set: the three layers share the draw (their per-channel sums move together)
    ds = SequenceClips([tmp_path / "s"], frames=3, crop=0, random=True, permute_colour=True)
    torch.manual_seed(6)
    orders = set()
    for _ in range(20):
        clip = ds[0]
        order = []
        for k in ("color", "albedo", "reference"):
            sums, ref = clip[k].sum(dim=(0, 2, 3)), plain[k].sum(dim=(0, 2, 3))
            order.append(tuple(int(torch.argmin((ref - v).abs())) for v in sums))
        assert order[0] == order[1] == order[2]
        orders.add(order[0])
    assert len(orders) >= 3


def test_augment_flags_reach_the_run_and_its_record(tmp_path, capsys):
    from fovden.train.validate import augment_text

    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=4, seed=0)
    base = ["train", "--data", str(tmp_path / "data"), "--steps", "1", "--batch-size", "1", "--crop", "32",
            "--frames", "3", "--lr", "1e-9", "--warmup", "1", "--threads", "1", "--val-every", "0",
            "--no-progress"]
    assert cli_main(base + ["--out", str(tmp_path / "on"), "--augment-exposure", "3", "--augment-color"]) == 0
    cfg = torch.load(tmp_path / "on" / "checkpoint.pt", weights_only=False)["meta"]["train_config"]
    assert cfg["augment_exposure"] == 3.0 and cfg["augment_colour"] is True
    assert "2^U(-3, 3)" in augment_text(cfg) and "permuted" in augment_text(cfg)
    assert augment_text({}) == "" and augment_text({"augment_exposure": 0.0, "augment_colour": False}) == ""
    capsys.readouterr()
    assert cli_main(base + ["--out", str(tmp_path / "bad"), "--augment-exposure", "-2"]) != 0
    err = capsys.readouterr().err
    assert "--augment-exposure" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


# ----------------------------------------------------------------------------- data errors

def test_data_errors_are_clear(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SequenceError, match="no sequences found"):
        find_sequences(tmp_path / "empty")
    write_synthetic_sequence(tmp_path / "noref", 32, 32, frames=3, reference=False)
    with pytest.raises(SequenceError, match="no reference"):
        SequenceClips([tmp_path / "noref"], frames=2, crop=16)
    write_synthetic_sequence(tmp_path / "small", 32, 32, frames=3)
    with pytest.raises(SequenceError, match="smaller than the crop"):
        SequenceClips([tmp_path / "small"], frames=2, crop=64)
    with pytest.raises(SequenceError, match="fewer than the clip length"):
        SequenceClips([tmp_path / "small"], frames=6, crop=16)
    assert find_sequences(tmp_path / "small") == [tmp_path / "small"]


def test_find_sequences_searches_scene_folders_and_joined_paths(tmp_path):
    a = write_synthetic_sequence(tmp_path / "real" / "kitchen" / "seq_0001", 16, 16, frames=2)
    b = write_synthetic_sequence(tmp_path / "real" / "attic" / "seq_0002", 16, 16, frames=2)
    c = write_synthetic_sequence(tmp_path / "proc" / "seq_0003", 16, 16, frames=2)
    assert find_sequences(tmp_path / "real") == sorted([Path(a), Path(b)])
    assert find_sequences(f"{tmp_path / 'real'}:{tmp_path / 'proc'}") == sorted([Path(a), Path(b)]) + [Path(c)]
    (tmp_path / "deep" / "1" / "2" / "3").mkdir(parents=True)
    write_synthetic_sequence(tmp_path / "deep" / "1" / "2" / "3" / "4", 16, 16, frames=2)
    with pytest.raises(SequenceError, match="no sequences found"):
        find_sequences(tmp_path / "deep")                      # deeper than SEARCH_DEPTH


def test_cli_reports_an_empty_data_folder_in_one_line(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    rc = cli_main(["train", "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "run"), "--steps", "1"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "no sequences found" in err and len(err.splitlines()) == 1


# ----------------------------------------------------------------------------- losses

def test_relative_l2_by_hand_and_its_gradient():
    x = torch.tensor([1.0]).view(1, 1, 1, 1).requires_grad_()
    r = torch.tensor([3.0]).view(1, 1, 1, 1)
    loss = relative_l2(x, r)
    loss.backward()
    assert math.isclose(float(loss.detach()), 4 / 1.01, rel_tol=1e-6)
    assert math.isclose(float(x.grad), 2 * (1 - 3) / 1.01, rel_tol=1e-6)   # denominator is not differentiated


def test_relative_l2_is_unbiased_with_noisy_targets():
    """The expected gradient with a zero-mean noisy target equals the one with the clean target."""
    torch.manual_seed(0)
    x = torch.full((1, 3, 64, 64), 0.8, requires_grad=True)
    clean = torch.full((1, 3, 64, 64), 1.0)
    grads = []
    for target in (clean, clean * torch.distributions.Gamma(4.0, 4.0).sample((1, 3, 64, 64)).squeeze(-1)):
        x.grad = None
        relative_l2(x, target).backward()
        grads.append(float(x.grad.sum()))
    assert math.isclose(grads[0], grads[1], rel_tol=0.03)


def test_box_mean_and_the_reference_floor_bound_a_firefly():
    """box_mean by hand; with the floor a firefly's loss is bounded by its neighbourhood's light."""
    x = torch.zeros(1, 1, 4, 4)
    x[0, 0, 1, 1] = 9.0
    m = box_mean(x, 3)
    assert m[0, 0, 1, 1].item() == pytest.approx(1.0)          # the firefly's 3x3 window: 9 / 9
    assert m[0, 0, 0, 0].item() == pytest.approx(1.0) and m[0, 0, 3, 3].item() == 0.0
    corner = torch.zeros(1, 1, 4, 4)
    corner[0, 0, 0, 0] = 9.0                                   # replicate padding repeats it at 4 taps
    assert box_mean(corner, 3)[0, 0, 0, 0].item() == pytest.approx(4.0)
    assert torch.equal(box_mean(x, 1), x)
    # a dark output under a 16-spp-like firefly: Eq. 1 gives r^2 / eps, the floor r^2 / (box^2 + eps)
    out = torch.full((1, 3, 8, 8), 0.05)
    ref = torch.full((1, 3, 8, 8), 0.05)
    ref[..., 4, 4] = 20.0
    plain = relative_l2(out, ref)
    floored = relative_l2(out, ref, scale=torch.maximum(out, box_mean(ref, 8)))
    assert plain.item() > 10 * floored.item()
    expected = ((20.0 - 0.05) ** 2 / ((0.05 + 19.95 / 64) ** 2 + 0.01)) / 64   # one pixel of 64, the box of 8x8
    assert floored.item() == pytest.approx(expected, rel=1e-4)


def _floor_weighted_mean(ref: torch.Tensor, config: LossConfig) -> float:
    """The constant output minimising Eq. 1 with the floor's weights held fixed (a dark output,
    so the floor sets every weight): sum(w r) / sum(w), w = 1 / (floor^2 + eps)."""
    w = 1.0 / (reference_floor(ref, config) ** 2 + config.eps)
    return float((w * ref).sum() / w.sum())


def test_leave_one_out_floor_is_unbiased_where_the_box_floor_pulls_dark():
    """Sparse 16-spp-like references (0 or 10, mean 1): with the centre in the box a bright sample
    raises its own denominator and the minimiser is dark; without it the minimiser is the mean."""
    gen = torch.Generator().manual_seed(3)
    ref = 10.0 * (torch.rand(1, 1, 512, 512, generator=gen) < 0.1).float()
    mean = float(ref.mean())
    box = _floor_weighted_mean(ref, LossConfig(reference_floor=4))
    loo = _floor_weighted_mean(ref, LossConfig(reference_floor=4, floor_exclude_centre=True))
    assert box < 0.5 * mean                      # the bias the leave-one-out floor removes (about 0.04x)
    assert abs(loo / mean - 1.0) < 0.06          # unbiased up to Monte-Carlo error (+-3 % over seeds)
    x = torch.arange(16.0).reshape(1, 1, 4, 4)
    by_hand = (box_mean(x, 3) * 9 - x) / 8
    assert torch.allclose(leave_one_out_mean(x, 3), by_hand)


def test_reference_only_denominator_weighs_a_speckle_like_a_hole():
    """With the output in the denominator a bright speckle costs at most 1 a pixel, a hole of the
    same size up to r^2 / eps; with --loss-floor-only both cost the same, relative to the light
    around them, and the weight does not depend on the output."""
    ref = torch.full((1, 3, 16, 16), 1.0)
    speckle, hole = ref.clone(), ref.clone()
    speckle[..., 8, 8] = 21.0                    # +20
    hole[..., 8, 8] = 0.0                        # -1: a far smaller error
    def loss(x, config):
        return float(relative_l2(x, ref, scale=denominator_scale(x, ref, config), eps=config.eps))
    output_denominator = LossConfig(reference_floor=8, floor_exclude_centre=True)
    floor_only = LossConfig(reference_floor=8, floor_exclude_centre=True, floor_only=True)
    assert loss(speckle, output_denominator) < 2 * loss(hole, output_denominator)   # 20x the error, ~same cost
    assert loss(speckle, floor_only) == pytest.approx(400 * loss(hole, floor_only), rel=1e-4)
    assert torch.equal(denominator_scale(speckle, ref, floor_only), denominator_scale(hole, ref, floor_only))
    assert denominator_scale(speckle, ref, LossConfig()) is None                    # Eq. 1: sg(x)
    with pytest.raises(ValueError, match="reference_floor"):
        LossConfig(floor_only=True)


def test_lowpass_term_sees_a_blotch_and_lost_energy_but_not_pixel_grain():
    """Eq. 3: output grain that averages out in 4 x 4 boxes costs nothing there, while a smooth
    blotch of 1/40 the per-pixel error and a frame 5 % too dark cost clearly more than 0."""
    g = torch.Generator().manual_seed(0)
    ref = 0.5 + 0.1 * torch.rand(1, 3, 64, 64, generator=g)
    sign = (torch.arange(64)[:, None] + torch.arange(64)[None, :]) % 2 * 2 - 1       # checkerboard
    grain = ref + 0.25 * sign.float()                                                 # zero mean in 2 x 2
    y, x = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
    blotch = ref * (1 + 0.08 * torch.exp(-((x - 32) ** 2 + (y - 32) ** 2) / 200.0))
    dark = 0.95 * ref
    on = LossConfig(lowpass_weight=1.0, lowpass_levels=(2, 3))
    assert relative_l2(grain, ref).item() > 40 * relative_l2(blotch, ref).item()     # per pixel: grain dominates
    assert lowpass_l2(grain, ref, on).item() < 1e-10
    assert lowpass_l2(blotch, ref, on).item() > 1e-4
    assert lowpass_l2(dark, ref, on).item() == pytest.approx(2 * 0.05**2 * 0.5**2 / (0.5**2 * 0.95**2 + 0.01), rel=0.1)
    assert lowpass_l2(blotch, ref, LossConfig()).item() == 0.0                          # off by default
    # a level that would leave less than 2 x 2 pixels is skipped; bad values are refused
    assert lowpass_l2(dark[..., :8, :8], ref[..., :8, :8], LossConfig(lowpass_weight=1.0, lowpass_levels=(3,))).item() == 0.0
    with pytest.raises(ValueError, match="lowpass"):
        LossConfig(lowpass_weight=-1.0)
    with pytest.raises(ValueError, match="lowpass"):
        LossConfig(lowpass_weight=1.0, lowpass_levels=(0,))


def test_lowpass_term_joins_the_training_loss(tmp_path, capsys):
    """--loss-lowpass-weight reaches the run's loss config and raises the loss; bad values get one line."""
    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=4, seed=0)
    base = ["train", "--data", str(tmp_path / "data"), "--steps", "1", "--batch-size", "1", "--crop", "32",
            "--frames", "3", "--lr", "1e-9", "--warmup", "1", "--threads", "1", "--val-every", "0", "--seed", "3",
            "--no-progress"]
    assert cli_main(base + ["--out", str(tmp_path / "off")]) == 0
    assert cli_main(base + ["--out", str(tmp_path / "on"), "--loss-lowpass-weight", "2",
                            "--loss-lowpass-levels", "1", "2"]) == 0
    rows = [list(csv.DictReader(open(tmp_path / run / "log.csv"))) for run in ("off", "on")]
    assert float(rows[1][0]["spatial"]) > float(rows[0][0]["spatial"])
    assert float(rows[1][0]["temporal"]) == pytest.approx(float(rows[0][0]["temporal"]), rel=1e-5)
    saved = torch.load(tmp_path / "on" / "checkpoint.pt", weights_only=False)
    assert saved["meta"]["train_config"]["loss"]["lowpass_weight"] == 2.0
    capsys.readouterr()
    assert cli_main(base + ["--out", str(tmp_path / "bad"), "--loss-lowpass-levels", "0"]) != 0
    err = capsys.readouterr().err
    assert "--loss-lowpass-levels" in err and "Traceback" not in err


def test_temporal_loss_is_zero_for_motion_consistent_output_and_positive_for_flicker():
    h, w = 16, 16
    motion = torch.zeros(1, 2, h, w)
    motion[:, 0] = -1.0
    prev = torch.rand(1, 3, h, w) + 0.5
    cur = backward_warp(prev, motion)
    valid = torch.ones(1, 1, h, w)
    assert float(temporal_l2(cur, prev, cur, prev, motion, valid)) < 1e-10
    flicker = cur * 1.3
    assert float(temporal_l2(flicker, prev, cur, prev, motion, valid)) > 0.01
    assert float(temporal_l2(flicker, prev, cur, prev, motion, torch.zeros_like(valid))) == 0.0


# ----------------------------------------------------------------------------- the recurrent unroll

def _frames(tmp_path, n=3, size=32):
    from fovden.sequence import open_sequence

    seq = open_sequence(write_synthetic_sequence(tmp_path / "u", size, size, frames=n))
    out = []
    for i in range(n):
        f = seq.read_frame(i)
        out.append(FrameInputs.from_full_frame(f.color, f.albedo, f.normal, f.depth, f.motion, f.reference))
    return out


def test_unroll_feeds_each_frame_the_warped_previous_output(tmp_path):
    torch.manual_seed(0)
    model = MultiScaleDenoiser(TINY)
    seen = []
    model.register_forward_pre_hook(lambda m, args: seen.append(args[0][0].detach().clone()))
    frames = _frames(tmp_path)
    records = unroll(model, frames)
    assert torch.all(seen[0][:, ch.HISTORY] == 0) and torch.all(seen[0][:, ch.VALID] == 0)
    assert torch.all(records[0].state.length == 1) and torch.all(seen[0][:, ch.LENGTH] == 1)   # 1 / n, n = 1
    for t in (1, 2):
        want_hist = backward_warp(records[t - 1].radiance, frames[t].motion)
        want_valid = validity_mask(frames[t].motion, frames[t].depth, frames[t].normal,
                                   frames[t - 1].depth, frames[t - 1].normal)
        assert torch.allclose(records[t].state.history, want_hist)
        assert torch.equal(records[t].state.valid, want_valid) and want_valid.mean() > 0.5
        d = records[t].state.d
        assert torch.allclose(seen[t][:, ch.HISTORY], torch.log1p(want_hist / d), atol=1e-6)
        assert torch.equal(seen[t][:, ch.VALID], want_valid)
        # the history length: the previous n at the nearest pixel + 1 where valid, else 1
        want_n = torch.where(want_valid > 0, backward_warp(records[t - 1].state.length, frames[t].motion,
                                                           mode="nearest") + 1, torch.ones_like(want_valid))
        assert torch.equal(records[t].state.length, want_n) and float(want_n.max()) == t + 1
        assert torch.equal(seen[t][:, ch.LENGTH], 1 / want_n)
    # the output of frame 2 depends on frame 1's output through the history
    rad1 = records[1].radiance
    grad = torch.autograd.grad(records[2].radiance.sum(), rad1, retain_graph=True)[0]
    assert float(grad.abs().sum()) > 0
    # and denoise_step with a different previous state gives a different output
    other = records[1].state.detached()
    other.radiance = other.radiance * 2
    assert not torch.allclose(denoise_step(model, frames[2], other)[0], records[2].radiance)


# ----------------------------------------------------------------------------- trainer

def test_epoch_indices_shard_like_a_distributed_sampler():
    shards = [epoch_indices(10, 3, 0, r, 2, 2) for r in range(2)]
    assert all(len(s) == 4 for s in shards) and not set(shards[0]) & set(shards[1])
    assert epoch_indices(10, 3, 0, 0, 2, 2) == shards[0] and epoch_indices(10, 4, 0, 0, 2, 2) != shards[0]
    assert len(epoch_indices(1, 0, 0, 1, 2, 3)) == 3        # tiny data sets repeat


def _config(tmp_path, **kw) -> TrainConfig:
    base = dict(data=str(tmp_path / "data"), out=str(tmp_path / "run"), steps=4, batch_size=1, crop=32, frames=4,
                lr=3e-3, warmup_steps=2, ckpt_every=2, log_every=1, val_every=0, val_crop=0, threads=1, network=TINY)
    base.update(kw)
    return TrainConfig(**base)


def _log(tmp_path) -> list[dict]:
    with open(tmp_path / "run" / "log.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("prediction", ["direct", "kernel"])
def test_tiny_overfit_lowers_the_loss_clearly(tmp_path, prediction):
    """Direct prediction starts at the noisy input; kernel prediction starts as a 5x5 box
    filter (uniform softmax), already far below it, and must still improve on it."""
    # without the input exposure: the thresholds below were measured without it
    net = dataclasses.replace(TINY, prediction=prediction, output_channels=None, exposure_key=0.0)
    data = write_synthetic_sequence(tmp_path / "data", 32, 32, frames=6, seed=0)
    clips = SequenceClips([data], frames=3, crop=0, random=False)
    torch.manual_seed(0)   # the initial network of the run below (seed 0: torch.manual_seed(0 * 7919 + rank 0))
    before = validation_loss(MultiScaleDenoiser(net), clips, LossConfig(), torch.device("cpu"))
    identity = float(relative_l2(clips[0]["color"], clips[0]["reference"]))   # the loss of returning the input
    steps = 24 if prediction == "direct" else 48
    config = _config(tmp_path, steps=steps, frames=3, lr=1e-2, warmup_steps=3, ckpt_every=steps, val=str(data),
                     loss=LossConfig(symmetric_steps=0), network=net)
    after = train(config, progress=False).val_loss
    if prediction == "direct":   # measured: 2.69 -> 0.849 (identity 15.7); a random init's loss varies
        # 1.8 - 6.8 with the seed, the trained one 0.70 - 1.05, so the ratio has a margin of ~1.3x
        assert after < 0.4 * before and after < 0.1 * identity, (before, after, identity)
    else:   # measured: 0.120 -> 0.106 (identity 15.7)
        assert before < 0.02 * identity and after < 0.93 * before, (before, after, identity)


def test_checkpoint_resume_and_run_folder(tmp_path):
    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=6, seed=0)
    write_synthetic_sequence(tmp_path / "val" / "v", 32, 32, frames=5, seed=5)
    train(_config(tmp_path, steps=2, val=str(tmp_path / "val")), progress=False)
    run = tmp_path / "run"
    assert (run / "checkpoint.pt").is_file() and (run / "config.json").is_file()
    with pytest.raises(FovdenError, match="--resume"):
        train(_config(tmp_path, steps=3), progress=False)
    payload = torch.load(run / "checkpoint.pt", weights_only=False)
    assert payload["step"] == 2 and "optimizer" in payload and "rng" in payload and "scheduler" in payload
    result = train(_config(tmp_path, steps=3, val=str(tmp_path / "val")), resume=True, progress=False)
    assert result.step == 3 and result.val_loss is not None and math.isfinite(result.val_loss)
    steps = [int(r["step"]) for r in _log(tmp_path) if r["loss"]]
    assert steps == [1, 2, 3]
    assert torch.load(run / "checkpoint.pt", weights_only=False)["step"] == 3


def test_keep_every_saves_loadable_step_snapshots(tmp_path):
    """--keep-every 2: steps 2 and 4 kept as RUN/step2.pt, step4.pt (weights of that step), step 3 not."""
    from fovden.model import load_checkpoint

    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=6, seed=0)
    result = train(_config(tmp_path, steps=4, keep_every=2), progress=False)
    run = tmp_path / "run"
    assert sorted(p.name for p in run.glob("step*.pt")) == ["step2.pt", "step4.pt"]
    model, payload = load_checkpoint(run / "step4.pt")
    assert payload["meta"]["step"] == 4 and "optimizer" not in payload
    final = result.model.state_dict()
    assert all(torch.equal(v, final[k]) for k, v in model.state_dict().items())
    early, _ = load_checkpoint(run / "step2.pt")
    assert any(not torch.equal(v, final[k]) for k, v in early.state_dict().items())
    with pytest.raises(FovdenError, match="--keep-every"):
        _config(tmp_path, keep_every=-1).check()


class _NaNLoss(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(()))

    def forward(self, clip):
        v = self.w * float("nan")
        return v, v.detach(), v.detach()


def test_non_finite_loss_names_the_step(tmp_path):
    module = _NaNLoss()
    opt = torch.optim.Adam(module.parameters())
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    scaler = torch.amp.GradScaler("cpu", enabled=False)
    ctx = DistContext(0, 1, 0, torch.device("cpu"))
    with pytest.raises(FovdenError, match="step 5: the loss is not finite"):
        train_step(module, {"x": torch.zeros(1)}, opt, sched, scaler, ctx, _config(tmp_path), 4, list(module.parameters()))


def test_validation_table_on_a_synthetic_sequence(tmp_path):
    from fovden.train.validate import evaluate, markdown_table

    write_synthetic_sequence(tmp_path / "val" / "v", 32, 32, frames=3, seed=2)
    torch.manual_seed(0)
    table = evaluate(find_sequences(tmp_path / "val"), MultiScaleDenoiser(TINY).eval(), progress=False)
    noisy, oidn = table.mean("noisy", "relmse"), table.mean("oidn", "relmse")
    assert oidn < noisy and table.mean("oidn", "psnr") > table.mean("noisy", "psnr")
    assert all(math.isfinite(table.mean(m, k)) for m in ("noisy", "ours", "oidn") for k in ("relmse", "ssim", "temporal"))
    assert "OIDN" in markdown_table(table)


def test_freeze_scales_keeps_those_unets_fixed_and_trains_the_rest(tmp_path):
    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=6, seed=0)
    before = {k: v.clone() for k, v in train(_config(tmp_path, steps=2), progress=False).model.state_dict().items()}
    after = train(_config(tmp_path, steps=4, lr=1e-2, freeze_scales=(1,)), resume=True, progress=False).model.state_dict()
    frozen = [k for k in after if k.startswith("unets.0.")]
    trained = [k for k in after if k.startswith("unets.1.")]
    assert frozen and trained
    assert all(torch.equal(before[k], after[k]) for k in frozen)
    assert any(not torch.equal(before[k], after[k]) for k in trained)
    with pytest.raises(FovdenError, match="scale 5 does not exist"):
        train(_config(tmp_path, out=str(tmp_path / "b"), steps=1, freeze_scales=(5,)), progress=False)


def test_detach_coarse_cuts_only_the_gradient_between_scales(tmp_path):
    torch.manual_seed(0)
    model = MultiScaleDenoiser(TINY)
    frame = _frames(tmp_path)[0]
    attached = denoise_step(model, frame, None)[0]
    detached = denoise_step(model, frame, None, detach_coarse=True)[0]
    assert torch.equal(attached, detached)                     # same values
    coarse = list(model.unets[1].parameters())
    grads = torch.autograd.grad(attached.sum(), coarse, allow_unused=True)
    assert any(g is not None and float(g.abs().sum()) > 0 for g in grads)
    assert not detached.requires_grad or all(
        g is None for g in torch.autograd.grad(detached.sum(), coarse, allow_unused=True))
    # the coarse scale still learns from its own output
    outs = denoise_step(model, frame, None, detach_coarse=True)[1]
    own = torch.autograd.grad(outs[1].result.sum(), coarse, allow_unused=True)
    assert any(g is not None and float(g.abs().sum()) > 0 for g in own)


def test_init_starts_a_new_run_from_given_weights(tmp_path):
    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=6, seed=0)
    first = train(_config(tmp_path, steps=2), progress=False)
    ckpt = tmp_path / "run" / "checkpoint.pt"
    # zero optimizer steps would be an error; one step at a tiny lr stays close to the start
    second = train(_config(tmp_path, out=str(tmp_path / "b"), steps=1, lr=1e-9, warmup_steps=1, init=str(ckpt)),
                   progress=False)
    for k, v in first.model.state_dict().items():
        assert torch.allclose(second.model.state_dict()[k], v, atol=1e-6), k
    rows = list(csv.DictReader(open(tmp_path / "b" / "log.csv", newline="")))
    assert int(rows[-1]["step"]) == 1                           # a fresh schedule: counted from 0
    with pytest.raises(FovdenError, match="weights file not found"):
        train(_config(tmp_path, out=str(tmp_path / "c"), steps=1, init=str(tmp_path / "none.pt")), progress=False)


def test_demodulation_overrides_init_weights_and_guards_resume(tmp_path):
    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=6, seed=0)
    legacy = train(_config(tmp_path, steps=1, network=NetworkConfig(widths=(8, 12), convs_per_level=1,
                                                                    demodulate_per_scale=False)), progress=False)
    assert not legacy.model.config.demodulate_per_scale
    ckpt = str(tmp_path / "run" / "checkpoint.pt")
    moved = train(_config(tmp_path, out=str(tmp_path / "b"), steps=1, init=ckpt, demodulation="per-scale",
                          network=NetworkConfig()), progress=False)     # the default network: take --init's
    assert moved.model.config.demodulate_per_scale and moved.model.config.widths == (8, 12)
    with pytest.raises(FovdenError, match="cannot resume"):
        train(_config(tmp_path, steps=2, demodulation="per-scale", network=NetworkConfig()), resume=True,
              progress=False)


def test_stop_rule_stops_without_gain_and_keeps_the_best(tmp_path):
    from fovden.model import load_checkpoint

    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=4, seed=0)
    # a "gain" must halve the loss: after the first validation none comes, so patience 2 stops at step 6
    config = _config(tmp_path, steps=40, frames=2, val=str(tmp_path / "data"), val_every=2, val_clips=1,
                     stop_patience=2, stop_min_delta=0.5, ckpt_every=100)
    result = train(config, progress=False)
    assert result.step == 6
    best, payload = load_checkpoint(tmp_path / "run" / "best.pt")
    assert payload["meta"]["step"] == 2
    meta = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)["meta"]["stop_state"]
    assert meta["best_step"] == 2 and meta["since_best"] == 2 and meta["stopped_at"] == 6
    with pytest.raises(FovdenError, match="stop-patience"):
        _config(tmp_path, val=None, stop_patience=2).check()


def _warm_start_one_step(tmp_path, ckpt, *flags):
    """``fovden train --init ckpt FLAGS`` for one step at lr 1e-9 into tmp_path / "b" (still the start)."""
    rc = cli_main(["train", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "b"), "--steps", "1",
                   "--batch-size", "1", "--crop", "32", "--frames", "3", "--lr", "1e-9", "--warmup", "1",
                   "--threads", "1", "--val-every", "0", "--init", ckpt, *flags, "--no-progress"])
    assert rc == 0


def test_history_length_warm_start_from_weights_without_it(tmp_path):
    """--init W --history-length: W's weights, the new channel's zero, the same outputs at the start."""
    from fovden.model import load_checkpoint
    from fovden.model.network import with_history_length

    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=6, seed=0)
    old_net = dataclasses.replace(TINY, history_length=False, feature_channels=None)
    first = train(_config(tmp_path, steps=1, network=old_net), progress=False)
    assert not first.model.config.history_length
    ckpt = str(tmp_path / "run" / "checkpoint.pt")
    _warm_start_one_step(tmp_path, ckpt, "--history-length")
    warm, _ = load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    assert warm.config.history_length and warm.config.widths == (8, 12)
    want = with_history_length(load_checkpoint(ckpt)[0]).state_dict()
    for k, v in warm.state_dict().items():                       # one step at lr 1e-9: still the start
        assert torch.allclose(v, want[k], atol=1e-6), k
    frames = _frames(tmp_path, n=3)
    with torch.no_grad():
        a, b = unroll(first.model.eval(), frames), unroll(warm.eval(), frames)
    for t, (x, y) in enumerate(zip(a, b)):
        assert torch.allclose(x.radiance, y.radiance, rtol=1e-4, atol=1e-5), f"frame {t}"
    # resuming with the other setting, or dropping the channel from weights that read it, is an error
    with pytest.raises(FovdenError, match="cannot resume"):
        train(_config(tmp_path, out=str(tmp_path / "b"), steps=2, history_length=False, network=NetworkConfig()),
              resume=True, progress=False)
    with pytest.raises(FovdenError, match="cannot drop"):
        train(_config(tmp_path, out=str(tmp_path / "c"), steps=1, init=str(tmp_path / "b" / "checkpoint.pt"),
                      history_length=False, network=NetworkConfig()), progress=False)


def test_validation_clips_may_be_shorter_than_the_training_unroll(tmp_path):
    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=4, seed=0)
    write_synthetic_sequence(tmp_path / "sel", 32, 32, frames=2, seed=1)
    with pytest.raises(SequenceError, match="fewer than the clip length"):
        train(_config(tmp_path, steps=1, frames=3, val=str(tmp_path / "sel")), progress=False)
    result = train(_config(tmp_path, steps=1, frames=3, val=str(tmp_path / "sel"), val_frames=2,
                           out=str(tmp_path / "run2")), progress=False)
    assert result.val_loss is not None and math.isfinite(result.val_loss)


def test_training_record_names_the_loss_the_run_used():
    """TRAINING.md's loss paragraph follows the run's loss config (fovden.train.validate)."""
    from fovden.train.validate import loss_text

    def text(**loss):
        return loss_text({"train_config": {"loss": loss}})
    assert "(x - r)^2 / (sg(x)^2 + 0.01)" in text() and "(x - r)^2 / (sg(x)^2 + 0.01)" in loss_text({})
    assert "max(sg(x), sg(m))" in text(reference_floor=4) and "4x4 box mean" in text(reference_floor=4)
    only = text(reference_floor=8, floor_exclude_centre=True, floor_only=True)
    assert "sg(m)^2" in only and "leave-one-out 8x8 mean" in only and "max(" not in only
    assert "low-pass" not in only
    low = text(lowpass_weight=3.0, lowpass_levels=[2, 3, 4, 5])
    assert "3 x the same relative L2" in low and "1/4, 1/8, 1/16, 1/32" in low


def test_accumulate_input_over_init_weights_trains_and_infers_like_the_unroll(tmp_path):
    """--init W --accumulate-input: W's weights unchanged (the same shapes), the network now filters
    the accumulated input; training's unroll and full inference agree on it; resuming with the
    other setting and a network without the history length are errors."""
    from fovden.infer import FoveatedDenoiser
    from fovden.model import load_checkpoint
    from fovden.model.features import accumulate_input

    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=6, seed=0)
    first = train(_config(tmp_path, steps=1), progress=False)
    assert not first.model.config.accumulate_input
    ckpt = str(tmp_path / "run" / "checkpoint.pt")
    _warm_start_one_step(tmp_path, ckpt, "--accumulate-input")
    acc_net, _ = load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    assert acc_net.config.accumulate_input and acc_net.config.accumulate_alpha_min == 0.2
    frames = _frames(tmp_path, n=4)
    with torch.no_grad():
        plain, acc = unroll(first.model.eval(), frames), unroll(acc_net.eval(), frames)
    assert plain[-1].state.acc is None
    # the state carries the accumulated input: frame 0 is its own input, later frames a blend
    # (with the input exposure the kept value is (k * colour) / k: the colour to float rounding)
    assert torch.allclose(acc[0].state.acc, frames[0].color, rtol=1e-6, atol=0)
    want = accumulate_input(frames[1].color, None, acc[1].state.length, 0.2)
    assert torch.equal(want, frames[1].color)                    # no previous: the input itself
    assert float(acc[-1].state.length.max()) == 4
    assert not torch.allclose(acc[-1].state.acc, frames[-1].color)
    assert not torch.allclose(acc[-1].radiance, plain[-1].radiance)   # the network sees another input
    den = FoveatedDenoiser(model=acc_net, full=True, channels_last=False, half_history=False, fused=False)
    keys = ("color", "albedo", "normal", "depth", "motion")
    for t, f in enumerate(frames):
        out = den({k: getattr(f, k) for k in keys}).radiance
        assert torch.allclose(out, acc[t].radiance, rtol=1e-4, atol=1e-5), f"frame {t}"
        assert torch.allclose(den.accumulated_input, acc[t].state.acc, rtol=1e-5, atol=1e-6), f"frame {t}"
    with pytest.raises(FovdenError, match="cannot resume"):
        train(_config(tmp_path, out=str(tmp_path / "b"), steps=2, accumulate_input=False, network=NetworkConfig()),
              resume=True, progress=False)
    with pytest.raises(FovdenError, match="needs history_length"):
        NetworkConfig(accumulate_input=True, history_length=False)


def test_energy_window_over_init_weights_keeps_them_and_guards_resume(tmp_path):
    """--init W --energy-window K: W's weights unchanged (no new weights), the option on, in the
    run's record; resuming with another window is an error."""
    from fovden.model import load_checkpoint

    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=6, seed=0)
    first = train(_config(tmp_path, steps=1), progress=False)
    assert first.model.config.energy_window == 0
    ckpt = str(tmp_path / "run" / "checkpoint.pt")
    _warm_start_one_step(tmp_path, ckpt, "--energy-window", "5", "--energy-window-coarsest", "9")
    warm, payload = load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    assert warm.config.energy_window == 5 and warm.config.energy_window_coarsest == 9
    start = load_checkpoint(ckpt)[0].state_dict()
    for k, v in warm.state_dict().items():                       # one step at lr 1e-9: still the start
        assert torch.allclose(v, start[k], atol=1e-6), k
    frames = _frames(tmp_path, n=3)
    with torch.no_grad():
        a, b = unroll(first.model.eval(), frames), unroll(warm.eval(), frames)
    assert not torch.allclose(a[-1].radiance, b[-1].radiance)   # the option changes the output
    with pytest.raises(FovdenError, match="cannot resume"):
        train(_config(tmp_path, out=str(tmp_path / "b"), steps=2, energy_window=0, network=NetworkConfig()),
              resume=True, progress=False)
    with pytest.raises(FovdenError, match="energy_window must be"):
        train(_config(tmp_path, out=str(tmp_path / "c"), steps=1, init=ckpt, energy_window=4), progress=False)


def test_band_gain_warm_start_from_weights_without_it_and_resume_guard(tmp_path):
    """--init W --band-gain: W's weights and a zero compositor.b head row (b = 0.953), so the run starts
    from W's outputs with 5 % of the finer scales' detail band off; resuming without the flag's setting, or dropping the gain from weights that have
    it, is an error."""
    from fovden.model import load_checkpoint

    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=6, seed=0)
    first = train(_config(tmp_path, steps=1), progress=False)
    assert not first.model.config.band_gain
    ckpt = str(tmp_path / "run" / "checkpoint.pt")
    _warm_start_one_step(tmp_path, ckpt, "--band-gain")
    warm, _ = load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    assert warm.config.band_gain and warm.config.output_channels[-1] == "compositor.b"
    start = load_checkpoint(ckpt)[0].state_dict()
    for k, v in warm.state_dict().items():                       # one step at lr 1e-9: still the start
        if k.endswith(("head.weight", "head.bias")):
            assert torch.allclose(v[:-1], start[k], atol=1e-6) and v[-1].abs().max() < 1e-6, k
        else:
            assert torch.allclose(v, start[k], atol=1e-6), k
    frames = _frames(tmp_path, n=3)
    with torch.no_grad():
        a, b = unroll(first.model.eval(), frames), unroll(warm.eval(), frames)
    diff = (a[-1].radiance - b[-1].radiance).abs().mean()
    assert 0 < float(diff) < 0.05 * float(a[-1].radiance.abs().mean())
    with pytest.raises(FovdenError, match="cannot resume"):
        train(_config(tmp_path, out=str(tmp_path / "b"), steps=2, band_gain=False, network=NetworkConfig()),
              resume=True, progress=False)
    with pytest.raises(FovdenError, match="cannot drop"):
        train(_config(tmp_path, out=str(tmp_path / "c"), steps=1, init=str(tmp_path / "b" / "checkpoint.pt"),
                      band_gain=False, network=NetworkConfig()), progress=False)


def test_input_std_warm_start_from_weights_without_it_and_guards(tmp_path):
    """--init W --input-std: W's weights, a zero accum.relstd column, the same outputs at the start;
    resuming with the other setting, dropping it from weights that have it, or asking for it without
    the accumulated input is an error."""
    from fovden.model import load_checkpoint

    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=6, seed=0)
    net = dataclasses.replace(TINY, accumulate_input=True)
    first = train(_config(tmp_path, steps=1, network=net), progress=False)
    assert first.model.config.accumulate_input and not first.model.config.input_std
    ckpt = str(tmp_path / "run" / "checkpoint.pt")
    _warm_start_one_step(tmp_path, ckpt, "--input-std")
    warm, _ = load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    assert warm.config.input_std and warm.config.feature_channels[-1] == "accum.relstd"
    frames = _frames(tmp_path, n=3)
    with torch.no_grad():
        a, b = unroll(first.model.eval(), frames), unroll(warm.eval(), frames)
    assert b[-1].state.acc.shape[1] == 4
    assert torch.allclose(a[-1].radiance, b[-1].radiance, rtol=1e-4, atol=1e-5)   # lr 1e-9: still the start
    with pytest.raises(FovdenError, match="cannot resume"):
        train(_config(tmp_path, out=str(tmp_path / "b"), steps=2, input_std=False, network=NetworkConfig()),
              resume=True, progress=False)
    with pytest.raises(FovdenError, match="cannot drop"):
        train(_config(tmp_path, out=str(tmp_path / "c"), steps=1, init=str(tmp_path / "b" / "checkpoint.pt"),
                      input_std=False, network=NetworkConfig()), progress=False)
    with pytest.raises(FovdenError, match="accumulate"):
        train(_config(tmp_path, out=str(tmp_path / "d"), steps=1, input_std=True), progress=False)


def test_domain_mask_over_init_weights_without_it_keeps_them_and_guards_resume(tmp_path):
    """--init W --domain-mask: W's weights unchanged (the mask has none), the option on in the run's
    checkpoint, and training's unroll then reads the frame's surface domain; resuming with the other
    setting is an error."""
    from fovden.model import load_checkpoint

    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=6, seed=0)
    old_net = dataclasses.replace(TINY, domain_mask=False)
    first = train(_config(tmp_path, steps=1, network=old_net), progress=False)
    assert not first.model.config.domain_mask
    ckpt = str(tmp_path / "run" / "checkpoint.pt")
    _warm_start_one_step(tmp_path, ckpt, "--domain-mask")
    warm, _ = load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    assert warm.config.domain_mask
    start = load_checkpoint(ckpt)[0].state_dict()
    for k, v in warm.state_dict().items():
        assert torch.allclose(v, start[k], atol=1e-6), k
    frames = _frames(tmp_path, n=2)
    for f in frames:                          # sky in one corner: a second surface domain
        f.depth[..., :10, :10] = 0.0
        f.albedo[..., :10, :10] = 0.0
    with torch.no_grad():
        a, b = unroll(first.model.eval(), frames), unroll(warm.eval(), frames)
    assert not torch.allclose(a[-1].radiance, b[-1].radiance, atol=1e-4)   # the mask is applied
    with pytest.raises(FovdenError, match="cannot resume"):
        train(_config(tmp_path, out=str(tmp_path / "b"), steps=2, domain_mask=False, network=TINY),
              resume=True, progress=False)


def test_exposure_key_over_init_weights_without_it_keeps_them_and_guards_resume(tmp_path):
    """--init W --exposure-key K: W's weights unchanged (the exposure has none), the key in the run's
    checkpoint, and training's unroll then scales each clip by its input exposure; resuming with
    another key is an error."""
    from fovden.model import load_checkpoint

    write_synthetic_sequence(tmp_path / "data", 32, 32, frames=6, seed=0)
    old_net = dataclasses.replace(TINY, exposure_key=0.0)
    first = train(_config(tmp_path, steps=1, network=old_net), progress=False)
    assert first.model.config.exposure_key == 0.0
    ckpt = str(tmp_path / "run" / "checkpoint.pt")
    _warm_start_one_step(tmp_path, ckpt, "--exposure-key", "0.18")
    warm, _ = load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    assert warm.config.exposure_key == 0.18
    start = load_checkpoint(ckpt)[0].state_dict()
    for k, v in warm.state_dict().items():
        assert torch.allclose(v, start[k], atol=1e-6), k
    frames = _frames(tmp_path, n=2)
    with torch.no_grad():
        a, b = unroll(first.model.eval(), frames), unroll(warm.eval(), frames)
    assert b[-1].state.exposure is not None and a[-1].state.exposure is None
    assert not torch.allclose(a[-1].radiance, b[-1].radiance, atol=1e-4)   # the exposure is applied
    with pytest.raises(FovdenError, match="cannot resume"):
        train(_config(tmp_path, out=str(tmp_path / "b"), steps=2, exposure_key=0.0, network=TINY),
              resume=True, progress=False)
