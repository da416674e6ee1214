"""Bad input never poisons a run (issue 13): sanitised channels, early header checks, one gaze
rule, named errors in the Python API and the CLI."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import torch

from fovden import kernels
from fovden.cli import main
from fovden.errors import FovdenError, SequenceError
from fovden.infer import FoveatedDenoiser, drop_non_finite
from fovden.model import MultiScaleDenoiser
from fovden.sequence import (DEPTH_INFINITE, MOTION_LIMIT, open_sequence, read_exr, sanitize_layer, write_exr,
                             write_gaze_csv)

NAN, INF = float("nan"), float("inf")
LAYER_NAMES = ("color", "albedo", "normal", "depth", "motion")


# ------------------------------------------------------------------------------ the rules

def test_sanitize_layer_rules_by_hand():
    """Each layer's rule on a 1x4 row: [valid, NaN, +Inf, special], hand-computed answers."""
    col = torch.tensor([[[[0.5, NAN, INF, -1.0]]] * 3]).reshape(1, 3, 1, 4)
    clean, n = sanitize_layer("color", col)
    assert n == 3 and torch.equal(clean, torch.tensor([0.5, 0.0, 0.0, 0.0]).expand(1, 3, 1, 4))
    clean, n = sanitize_layer("albedo", col)
    assert n == 3 and torch.equal(clean[0, 0, 0], torch.tensor([0.5, 0.0, 0.0, 0.0]))

    depth = torch.tensor([2.0, NAN, -3.0, 2 * DEPTH_INFINITE]).reshape(1, 1, 1, 4)
    clean, n = sanitize_layer("depth", depth)
    assert n == 3 and clean.flatten().tolist() == [2.0, 0.0, 0.0, 0.0]

    normal = torch.tensor([[0.0, 0.3, 0.0, 0.0], [0.0, NAN, 0.0, 0.0], [1.0, 0.9, 1.0, 1.0]]).reshape(1, 3, 1, 4)
    clean, n = sanitize_layer("normal", normal)     # the whole pixel becomes (0, 0, 0)
    assert n == 1 and clean[0, :, 0, 1].tolist() == [0.0, 0.0, 0.0] and clean[0, 2, 0, 0] == 1.0

    motion = torch.tensor([[1.5, NAN, 1e20, -1e20], [-2.0, 0.0, 0.0, 0.0]]).reshape(1, 2, 1, 4)
    clean, n = sanitize_layer("motion", motion)
    assert n == 3
    assert clean[0, :, 0, 0].tolist() == [1.5, -2.0]                       # untouched
    assert clean[0, :, 0, 1].tolist() == [MOTION_LIMIT, MOTION_LIMIT]      # non-finite: off-screen
    assert clean[0, 0, 0, 2] == MOTION_LIMIT and clean[0, 0, 0, 3] == -MOTION_LIMIT   # clamped


def test_clean_layers_are_returned_unchanged():
    x = torch.rand(1, 3, 4, 5)
    for layer in ("color", "albedo", "normal"):
        clean, n = sanitize_layer(layer, x)
        assert n == 0 and clean is x


@pytest.mark.parametrize("layer", LAYER_NAMES)
def test_the_clean_check_agrees_with_the_rules_value_by_value(layer):
    """sanitize_layer skips its masks when one reduction says a buffer is clean; a single bad value
    anywhere (each special value of every rule, and the values just inside the bounds) must still be
    found and replaced, and a buffer whose values are all inside the bounds returned as it is."""
    channels = {"color": 3, "albedo": 3, "normal": 3, "depth": 1, "motion": 2}[layer]
    big = torch.finfo(torch.float32).max
    specials = [NAN, INF, -INF, -1e-30, -1.0, DEPTH_INFINITE, 2 * DEPTH_INFINITE, MOTION_LIMIT, -MOTION_LIMIT,
                2 * MOTION_LIMIT, -2 * MOTION_LIMIT, big, -big, 0.0, -0.0]
    base = torch.rand(1, channels, 5, 7) + 0.5
    for v in specials:
        x = base.clone()
        x[0, channels - 1, 3, 4] = v
        y = x.clone()
        got, n = sanitize_layer(layer, x)
        torch.testing.assert_close(x, y, rtol=0, atol=0, equal_nan=True)   # the input is never written
        if layer in ("color", "albedo"):
            bad = not (math.isfinite(v) and v >= 0)
        elif layer == "depth":
            bad = not (math.isfinite(v) and 0 <= v < DEPTH_INFINITE)
        elif layer == "normal":
            bad = not math.isfinite(v)
        else:
            bad = not (math.isfinite(v) and abs(v) <= MOTION_LIMIT)
        assert n == int(bad), f"{layer}: value {v}"
        if not bad:
            assert got is x
        else:
            assert torch.isfinite(got).all() and torch.equal(got[0, :, :3], x[0, :, :3])


# ------------------------------------------------------------------------------ the denoiser

def _frames(width=64, height=48, n=5, seed=0):
    """In-memory frames of a scrolling textured plane (backward motion (-1, 0))."""
    g = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32),
                            indexing="ij")
    out = []
    for t in range(n):
        u = xs - t
        albedo = torch.stack([0.2 + 0.6 * ((u // 4 + ys // 4) % 2), torch.full_like(u, 0.5), 0.3 + 0.2 * torch.sin(u / 5)])
        light = 1.0 + 0.5 * torch.sin(u / 9) * torch.cos(ys / 7)
        color = albedo * light * torch.empty(3, height, width).exponential_(1.0, generator=g)
        normal = torch.zeros(3, height, width)
        normal[2] = 1.0
        motion = torch.zeros(2, height, width)
        if t:
            motion[0] = -1.0
        out.append({"color": color[None], "albedo": albedo[None], "normal": normal[None],
                    "depth": torch.full((1, 1, height, width), 2.0), "motion": motion[None]})
    return out


def _poison(frame, layer, value):
    f = {k: v.clone() for k, v in frame.items()}
    f[layer][:, :, 10:30, 20:50] = value
    return f


def _run(model, frames, fused, full, sanitize=True):
    den = FoveatedDenoiser(model=model, fused=fused, full=full, sanitize=sanitize)
    return [den(f, gaze=(40.0, 20.0)).radiance for f in frames]


@pytest.fixture(scope="module")
def kernel_model():
    torch.manual_seed(3)
    return MultiScaleDenoiser().eval()


@pytest.mark.parametrize("layer", LAYER_NAMES)
@pytest.mark.parametrize("value", [NAN, INF], ids=["nan", "inf"])
@pytest.mark.parametrize("sanitize", [True, False], ids=["sanitized", "raw"])
def test_a_bad_frame_leaves_every_frame_finite_and_both_paths_equal(kernel_model, layer, value, sanitize):
    """Frame 1 has a 20x30 block of NaN / Inf in one buffer, frames 2-4 are clean: every output
    is finite, in full and foveated mode, and the fused and PyTorch paths agree. ``raw``: the
    inputs are not sanitised (``sanitize=False``), so the bad values reach the network, and the
    finite-history rule (``fovden.infer.drop_non_finite``) alone keeps them out of later frames."""
    frames = _frames()
    frames[1] = _poison(frames[1], layer, value)
    for full in (True, False):
        ref = _run(kernel_model, frames, fused=False, full=full, sanitize=sanitize)
        assert all(bool(torch.isfinite(o).all()) for o in ref), f"{layer}={value}, full={full}: non-finite output"
        if kernels.load() is None:
            continue
        fused = _run(kernel_model, frames, fused=True, full=full, sanitize=sanitize)
        for t, (a, b) in enumerate(zip(ref, fused)):
            assert torch.allclose(a, b, rtol=1e-3, atol=1e-4), f"{layer}={value}, full={full}: frame {t} differs"


def test_drop_non_finite_selects_whole_pixels_to_zero():
    """By hand: a pixel with one NaN / Inf among radiance, depth, normal becomes all zeros (its
    history length too); finite pixels are untouched, however large."""
    planar = torch.arange(1.0, 1.0 + 8 * 6).reshape(1, 8, 2, 3)
    planar[0, 1, 0, 0] = NAN          # radiance G
    planar[0, 3, 1, 2] = INF          # depth
    planar[0, 6, 0, 1] = -INF         # normal Z
    planar[0, 0, 1, 0] = 1e30         # finite: kept
    expected = planar.clone()
    for y, x in ((0, 0), (1, 2), (0, 1)):
        expected[0, :, y, x] = 0.0
    assert torch.equal(drop_non_finite(planar), expected)


def test_history_from_a_nan_output_is_rejected_next_frame(kernel_model):
    """Raw NaN colour in frame 1: the dropped pixels' history is 'no surface', so frame 2 takes
    no history there (validity 0) and carries no length; elsewhere the history is kept."""
    frames = _frames()
    frames[1] = _poison(frames[1], "color", NAN)
    den = FoveatedDenoiser(model=kernel_model, fused=False, full=True, sanitize=False)
    den(frames[0])
    den(frames[1])
    state = den.history_state()
    assert bool(torch.isfinite(state).all())
    dropped = (state[0, 3] == 0) & (state[0, 4:7].abs().sum(0) == 0)
    assert int(dropped.sum()) > 0 and bool(dropped[10:30, 20:50].all())
    assert bool((state[0, 3][~dropped] > 0).all())


def test_a_bad_frame_does_not_change_later_frames_outside_its_reach(kernel_model):
    """The NaN block is replaced as the format's 'no surface' would be; frames after it match a
    run whose frame 1 had those values written in directly (the rule, not a side effect)."""
    frames = _frames()
    bad = list(frames)
    bad[1] = _poison(frames[1], "albedo", NAN)
    expected = list(frames)
    expected[1] = _poison(frames[1], "albedo", 0.0)
    a, b = _run(kernel_model, bad, fused=False, full=True), _run(kernel_model, expected, fused=False, full=True)
    for x, y in zip(a, b):
        assert torch.equal(x, y)


def test_api_errors_are_named(kernel_model):
    den = FoveatedDenoiser(model=kernel_model)
    frame = _frames(n=1)[0]
    with pytest.raises(FovdenError, match="gaze"):
        den(frame, gaze=(NAN, 3.0))
    with pytest.raises(FovdenError, match="gaze"):
        den(frame, gaze=(INF, 3.0))
    wrong = dict(frame, albedo=frame["albedo"][:, :2])
    with pytest.raises(FovdenError, match="albedo"):
        den(wrong)
    with pytest.raises(FovdenError, match="depth"):
        den(dict(frame, depth=frame["depth"].expand(1, 3, -1, -1)))
    with pytest.raises(FovdenError, match="motion"):
        den(dict(frame, motion=np.zeros((1, 2, 48, 64), np.float32)))


def test_motion_far_outside_the_frame_takes_no_history(kernel_model):
    """Motion of 1e20 px (clamped to MOTION_LIMIT) reprojects off-screen: the pixel is then denoised
    as on a first frame. Checked against a run where that pixel's motion points just off-screen."""
    frames = _frames(n=3)
    far, off = list(frames), list(frames)
    far[2] = _poison(frames[2], "motion", 1e20)
    off[2] = _poison(frames[2], "motion", 200.0)      # 200 px: off a 64 px wide frame too
    a = _run(kernel_model, far, fused=False, full=True)[2]
    b = _run(kernel_model, off, fused=False, full=True)[2]
    assert torch.isfinite(a).all() and torch.equal(a, b)


# ------------------------------------------------------------------------------ sequences on disk

def _rewrite_frame(seq_dir, index, edit):
    """Rewrite frame ``index`` of a sequence with ``edit(channels)`` applied (channels: name -> HW)."""
    path = seq_dir / f"frame_{index:04d}.exr"
    channels, _ = read_exr(path)
    edit(channels)
    write_exr(path, channels)


def test_info_counts_sanitised_pixels_per_layer(make_sequence, capsys):
    seq_dir = make_sequence(frames=3)

    def edit(ch):
        ch["albedo.G"][5:8, 10:20] = np.nan      # 30 pixels
        ch["depth.Z"][0, 0:4] = -1.0              # 4 pixels
        ch["motion.X"][1, 0:2] = np.inf           # 2 pixels

    _rewrite_frame(seq_dir, 1, edit)
    frame = open_sequence(seq_dir).read_frame(1)
    assert frame.sanitized == {"color": 0, "albedo": 30, "normal": 0, "depth": 4, "motion": 2, "reference": 0}
    assert all(bool(torch.isfinite(t).all()) for t in frame.layers.values())
    assert main(["info", str(seq_dir), "--json", "-"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["sanitized_frames"] == {"1": {"albedo": 30, "depth": 4, "motion": 2}}
    assert report["sanitized_total"]["albedo"] == 30 and report["sanitized_pixels"] == 36


@pytest.mark.parametrize("damage", ["zero-byte", "other-size"])
def test_a_bad_frame_in_the_middle_fails_before_any_output(make_sequence, random_weights, tmp_path, capsys, damage):
    seq_dir = make_sequence(frames=4)
    bad = seq_dir / "frame_0002.exr"
    if damage == "zero-byte":
        bad.write_bytes(b"")
    else:
        channels, _ = read_exr(bad)
        write_exr(bad, {k: v[:16, :24] for k, v in channels.items()})
    out = tmp_path / "out"
    rc = main(["denoise", str(seq_dir), "--out", str(out), "--weights", str(random_weights)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "frame 2" in err and "frame_0002.exr" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not list(out.glob("frame_*.exr")) if out.exists() else True


@pytest.mark.parametrize("edit,message", [
    (lambda m: m.pop("width"), "width"),
    (lambda m: m.update(width="wide"), "width"),
    (lambda m: m.update(frame_count=-1), "frame_count"),
    (lambda m: m.update(frames={"file": "x"}), "frames"),
    (lambda m: m.update(fps="fast"), "fps"),
    (lambda m: m.pop("format"), "format"),
])
def test_sequence_json_with_missing_keys_or_wrong_types(make_sequence, capsys, edit, message):
    seq_dir = make_sequence(frames=2)
    meta = json.loads((seq_dir / "sequence.json").read_text())
    edit(meta)
    (seq_dir / "sequence.json").write_text(json.dumps(meta))
    with pytest.raises(SequenceError, match=message):
        open_sequence(seq_dir)
    assert main(["info", str(seq_dir)]) == 2
    err = capsys.readouterr().err
    assert "sequence.json" in err and message in err and "Traceback" not in err


def test_output_folders(make_sequence, random_weights, tmp_path, capsys):
    seq_dir = make_sequence(frames=2)
    args = ["denoise", str(seq_dir), "--weights", str(random_weights), "--full", "--out"]
    # an output folder that already holds a run: reused, its frames replaced by the new run's
    out = tmp_path / "out"
    assert main(args + [str(out)]) == 0
    (out / "frame_0000.exr").write_bytes(b"stale")
    assert main(args + [str(out)]) == 0
    channels, _ = read_exr(out / "frame_0000.exr")
    assert set(channels) == {"R", "G", "B"}
    capsys.readouterr()
    # a folder holding a sequence.json is an input: refused, untouched
    other = make_sequence("other", frames=2)
    before = sorted((p.name, p.stat().st_mtime_ns) for p in other.iterdir())
    assert main(args + [str(other)]) == 2
    assert "sequence.json" in capsys.readouterr().err
    assert sorted((p.name, p.stat().st_mtime_ns) for p in other.iterdir()) == before
    # a folder that cannot be made (its parent is a file)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(args + [str(blocker / "out")]) == 2
    err = capsys.readouterr().err
    assert "cannot create" in err and "Traceback" not in err


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0,
                    reason="root writes into read-only folders; run the suite as a user to test it")
def test_read_only_output_folder(make_sequence, random_weights, tmp_path, capsys):
    seq_dir = make_sequence(frames=2)
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    try:
        rc = main(["denoise", str(seq_dir), "--out", str(out), "--weights", str(random_weights)])
    finally:
        out.chmod(0o755)
    assert rc == 2 and "not writable" in capsys.readouterr().err


def test_one_gaze_rule_for_gaze_csv_and_gaze_file(make_sequence, random_weights, tmp_path, capsys):
    """A trace longer than the sequence is usable from either file; the extra rows are ignored
    and reported, and both give the same frames."""
    trace = {t: (10.0 + 3 * t, 12.0) for t in range(7)}      # 7 rows for a 3-frame sequence
    with_csv = make_sequence("with_csv", frames=3, gaze=trace)
    plain = make_sequence("plain", frames=3)
    gaze_file = tmp_path / "trace.csv"
    write_gaze_csv(gaze_file, trace)
    w = ["--weights", str(random_weights)]
    assert main(["denoise", str(with_csv), "--out", str(tmp_path / "a")] + w) == 0
    out_a = capsys.readouterr().out
    assert main(["denoise", str(plain), "--out", str(tmp_path / "b"), "--gaze-file", str(gaze_file)] + w) == 0
    out_b = capsys.readouterr().out
    for out in (out_a, out_b):
        assert "4 rows for frames past frame 2 ignored" in out
    for t in range(3):
        a, _ = read_exr(tmp_path / "a" / f"frame_{t:04d}.exr")
        b, _ = read_exr(tmp_path / "b" / f"frame_{t:04d}.exr")
        assert all(np.array_equal(a[c], b[c]) for c in "RGB")
    assert math.isclose(open_sequence(with_csv).gaze_beyond, 4)
