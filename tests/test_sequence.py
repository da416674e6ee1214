"""Sequence I/O (fovden.sequence): round trips, validation errors, sanitising, gaze.csv, data windows."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from fovden.errors import SequenceError
from fovden.sequence import (
    LAYERS, Frame, SequenceWriter, channel_names, gaze_for_frames, open_sequence, read_exr,
    read_gaze_csv, write_exr, write_gaze_csv, write_rgb_exr,
)

W, H = 8, 6


def _layers(seed: int, reference: bool = True) -> dict[str, torch.Tensor]:
    """Valid random layers: finite, non-negative radiance (float32 values that half cannot hold)."""
    g = torch.Generator().manual_seed(seed)
    out = {name: torch.rand(1, len(ch), H, W, generator=g) * 7.3 for name, ch in LAYERS.items()}
    out["motion"] = out["motion"] - 3.6  # motion may be negative
    if not reference:
        del out["reference"]
    return out


def _write(path, frames: int = 3, reference: bool = True, **kw):
    writer = SequenceWriter(path, W, H, spp=4, reference_spp=64, fps=24.0, scene="test", **kw)
    written = [_layers(i, reference) for i in range(frames)]
    for i, layers in enumerate(written):
        writer.write_frame(i, layers, camera_to_world=np.eye(4) + i)
    writer.finish()
    return written


def _meta(path) -> dict:
    return json.loads((path / "sequence.json").read_text())


def _set_meta(path, **changes):
    meta = _meta(path)
    meta.update(changes)
    (path / "sequence.json").write_text(json.dumps(meta))


def test_round_trip_bit_identical_at_stored_precision(tmp_path):
    written = _write(tmp_path / "seq")
    seq = open_sequence(tmp_path / "seq")
    assert (seq.info.width, seq.info.height, len(seq)) == (W, H, 3)
    assert (seq.info.fps, seq.info.spp, seq.info.reference_spp, seq.info.scene) == (24.0, 4, 64, "test")
    assert seq.has_reference and seq.gaze is None
    assert seq.info.camera_to_world[2] == (np.eye(4) + 2).tolist()
    for frame, src in zip(seq, written):
        assert isinstance(frame, Frame) and frame.sanitized == dict.fromkeys(LAYERS, 0)
        for name, t in src.items():
            got = frame.layers[name]
            assert got.dtype == torch.float32 and got.shape == (1, len(LAYERS[name]), H, W)
            # albedo and normal are stored HALF, the rest FLOAT.
            expect = t.half().float() if name in ("albedo", "normal") else t
            assert torch.equal(got, expect), name
    assert not torch.equal(seq.read_frame(0).albedo, written[0]["albedo"])  # half really was used

    # Re-writing what was read gives the same bits again (half channels included).
    again = SequenceWriter(tmp_path / "copy", W, H)
    again.write_frame(0, seq.read_frame(0).layers)
    again.finish()
    a, _ = read_exr(tmp_path / "seq" / "frame_0000.exr")
    b, hb = read_exr(tmp_path / "copy" / "frame_0000.exr")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    assert hb["channel_types"]["albedo.R"] == "HALF" and hb["channel_types"]["color.R"] == "FLOAT"
    assert hb["channel_types"]["depth.Z"] == "FLOAT" and hb["channel_types"]["normal.Z"] == "HALF"


def test_numpy_hwc_input_and_layer_subset(tmp_path):
    layers = {k: v[0].permute(1, 2, 0).numpy() for k, v in _layers(5, reference=False).items()}
    w = SequenceWriter(tmp_path / "s", W, H)
    w.write_frame(0, layers)
    w.finish()
    seq = open_sequence(tmp_path / "s")
    assert not seq.has_reference
    frame = seq.read_frame(0, layers=["depth"])
    assert list(frame.layers) == ["depth"] and frame.reference is None
    assert np.array_equal(frame.depth[0, 0].numpy(), layers["depth"][:, :, 0])


def test_writer_checks_shapes(tmp_path):
    w = SequenceWriter(tmp_path / "s", W, H)
    bad = _layers(0)
    bad["depth"] = torch.zeros(1, 1, H, W + 1)
    with pytest.raises(ValueError, match="depth"):
        w.write_frame(0, bad)
    bad = _layers(0)
    del bad["normal"]
    with pytest.raises(ValueError, match="normal"):
        w.write_frame(0, bad)
    assert not w.frame_exists(0) and os.listdir(tmp_path / "s") == []


def test_resume_and_finish_counts_frames(tmp_path):
    w = SequenceWriter(tmp_path / "s", W, H)
    w.write_frame(0, _layers(0))
    w2 = SequenceWriter(tmp_path / "s", W, H)  # a resumed run
    assert w2.frame_exists(0) and not w2.frame_exists(1)
    w2.write_frame(1, _layers(1))
    assert _meta(w2.finish().parent)["frame_count"] == 2
    with pytest.raises(SequenceError, match="frame_0002.exr"):
        w2.finish(frame_count=3)


def test_missing_sequence_json(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SequenceError, match=r"empty/sequence\.json: missing"):
        open_sequence(tmp_path / "empty")


def test_bad_json_names_line_and_column(tmp_path):
    _write(tmp_path / "s", frames=1)
    (tmp_path / "s" / "sequence.json").write_text('{\n  "format": "fovden-sequence",\n  "version": 1,,\n}')
    with pytest.raises(SequenceError, match=r"sequence\.json: malformed JSON at line 3, column 16"):
        open_sequence(tmp_path / "s")


def test_unknown_version(tmp_path):
    _write(tmp_path / "s", frames=1)
    _set_meta(tmp_path / "s", version=2)
    with pytest.raises(SequenceError, match=r"sequence\.json: unsupported 'version' 2; this fovden reads version 1"):
        open_sequence(tmp_path / "s")


def test_wrong_format(tmp_path):
    _write(tmp_path / "s", frames=1)
    _set_meta(tmp_path / "s", format="other")
    with pytest.raises(SequenceError, match=r"sequence\.json: 'format' is 'other', expected 'fovden-sequence'"):
        open_sequence(tmp_path / "s")


@pytest.mark.parametrize("key,value", [("width", None), ("height", "32"), ("frame_count", 0), ("width", 1.5)])
def test_invalid_size_keys(tmp_path, key, value):
    _write(tmp_path / "s", frames=1)
    meta = _meta(tmp_path / "s")
    if value is None:
        del meta[key]
    else:
        meta[key] = value
    (tmp_path / "s" / "sequence.json").write_text(json.dumps(meta))
    with pytest.raises(SequenceError, match=rf"sequence\.json: .*'{key}'"):
        open_sequence(tmp_path / "s")


def test_missing_frame(tmp_path):
    _write(tmp_path / "s", frames=3)
    (tmp_path / "s" / "frame_0001.exr").unlink()
    with pytest.raises(SequenceError, match=r"frame_0001\.exr: frame 1 is missing"):
        open_sequence(tmp_path / "s")


def test_wrong_size(tmp_path):
    _write(tmp_path / "s", frames=2)
    channels, _ = read_exr(tmp_path / "s" / "frame_0001.exr")
    write_exr(tmp_path / "s" / "frame_0001.exr", {k: v[:, :-1] for k, v in channels.items()})
    seq = open_sequence(tmp_path / "s")  # frame 0 is fine
    with pytest.raises(SequenceError, match=rf"frame_0001\.exr: frame is {W - 1}x{H} pixels but sequence\.json says {W}x{H}"):
        seq.validate()


def test_missing_channel(tmp_path):
    _write(tmp_path / "s", frames=1)
    path = tmp_path / "s" / "frame_0000.exr"
    channels, _ = read_exr(path)
    del channels["normal.Z"]
    write_exr(path, channels)
    with pytest.raises(SequenceError, match=r"frame_0000\.exr: missing channel normal\.Z .*the file has: albedo\.B"):
        open_sequence(tmp_path / "s")


def test_corrupt_exr(tmp_path):
    _write(tmp_path / "s", frames=2)
    path = tmp_path / "s" / "frame_0001.exr"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    seq = open_sequence(tmp_path / "s")
    with pytest.raises(SequenceError, match=r"frame_0001\.exr: .*(truncated|not a readable OpenEXR)"):
        seq.read_frame(1)
    path.write_bytes(b"not an exr at all")
    with pytest.raises(SequenceError, match=r"frame_0001\.exr: not a readable OpenEXR file"):
        seq.read_frame(1)


def test_nonfinite_and_negative_radiance_sanitised_and_counted(tmp_path):
    layers = _layers(0)
    c, r = layers["color"], layers["reference"]
    c[0, 0, 0, 0] = float("nan")
    c[0, 1, 0, 0] = float("inf")       # same pixel (0, 0): counts once
    c[0, 2, 3, 4] = -0.5
    r[0, 1, 5, 7] = float("-inf")
    layers["depth"][0, 0, 1, 1] = -2.0  # negative depth: an escaped ray (sanitize_layer)
    w = SequenceWriter(tmp_path / "s", W, H)
    w.write_frame(0, layers)
    w.write_frame(1, _layers(1))
    w.finish()
    seq = open_sequence(tmp_path / "s")
    frame = seq.read_frame(0)
    assert frame.sanitized == {"color": 2, "albedo": 0, "normal": 0, "depth": 1, "motion": 0, "reference": 1}
    assert frame.color[0, :, 0, 0].tolist() == [0.0, 0.0, c[0, 2, 0, 0].item()]
    assert frame.color[0, 2, 3, 4].item() == 0.0 and frame.reference[0, 1, 5, 7].item() == 0.0
    assert torch.isfinite(frame.color).all() and (frame.color >= 0).all()
    assert frame.depth[0, 0, 1, 1].item() == 0.0
    report = seq.validate()
    assert report.sanitized == {0: {"color": 2, "depth": 1, "reference": 1}}
    assert report.sanitized_total == {"color": 2, "albedo": 0, "normal": 0, "depth": 1, "motion": 0, "reference": 1}
    assert report.sanitized_pixels == 4


def test_gaze_csv_round_trip(tmp_path):
    gaze = {0: (1.25, 2.5), 3: (7.1, 0.30000000000000004), 2: (-1.0, 5.0)}
    write_gaze_csv(tmp_path / "gaze.csv", gaze)
    assert (tmp_path / "gaze.csv").read_text().splitlines()[:2] == ["frame,x,y", "0,1.25,2.5"]
    assert read_gaze_csv(tmp_path / "gaze.csv") == gaze
    assert gaze_for_frames({2: (1.0, 2.0), 4: (3.0, 4.0)}, 6, (9.0, 9.0)) == [
        (9.0, 9.0), (9.0, 9.0), (1.0, 2.0), (1.0, 2.0), (3.0, 4.0), (3.0, 4.0)]
    _write(tmp_path / "s", frames=4)
    write_gaze_csv(tmp_path / "s" / "gaze.csv", gaze)
    seq = open_sequence(tmp_path / "s")
    assert seq.gaze == gaze and seq.gaze_for_frames((0.0, 0.0))[1] == (1.25, 2.5)


@pytest.mark.parametrize("text,message", [
    ("frame,x\n0,1\n", r"line 1: header must be 'frame,x,y'"),
    ("frame,x,y\n0,1,2\n1,abc,2\n", r"line 3: expected an integer frame"),
    ("frame,x,y\n0,1,2\n\n0,3,4\n", r"line 4: frame 0 is listed twice"),
    ("frame,x,y\n0,1,2,3\n", r"line 2: expected 3 values"),
    ("frame,x,y\n0,nan,2\n", r"line 2: .*finite"),
])
def test_bad_gaze_csv(tmp_path, text, message):
    (tmp_path / "gaze.csv").write_text(text)
    with pytest.raises(SequenceError, match=r"gaze\.csv: " + message):
        read_gaze_csv(tmp_path / "gaze.csv")


def test_gaze_beyond_last_frame_is_ignored(tmp_path):
    """One rule for gaze.csv and --gaze-file: rows past the last frame are ignored and counted."""
    _write(tmp_path / "s", frames=2)
    write_gaze_csv(tmp_path / "s" / "gaze.csv", {1: (3.0, 4.0), 5: (1.0, 1.0)})
    seq = open_sequence(tmp_path / "s")
    assert seq.gaze_beyond == 1
    assert seq.gaze_for_frames((9.0, 9.0)) == [(9.0, 9.0), (3.0, 4.0)]


def test_writer_refuses_protected_input_dir(tmp_path):
    _write(tmp_path / "in", frames=1)
    before = sorted(os.listdir(tmp_path / "in"))
    with pytest.raises(SequenceError, match=r"refusing to write into the input sequence directory"):
        SequenceWriter(tmp_path / "in" / ".." / "in", W, H, protect=[tmp_path / "in"])
    assert sorted(os.listdir(tmp_path / "in")) == before
    SequenceWriter(tmp_path / "out", W, H, protect=[tmp_path / "in"])  # elsewhere is fine


def test_data_window_round_trip(tmp_path):
    rgb = torch.rand(1, 3, 4, 5) * 3.0
    path = tmp_path / "crop.exr"
    write_rgb_exr(path, rgb, data_window=(10, 7, 15, 11), display_size=(32, 24))
    channels, header = read_exr(path)
    assert header["data_window"] == (10, 7, 15, 11) and header["display_size"] == (32, 24)
    assert sorted(channels) == ["B", "G", "R"]
    got = np.stack([channels[c] for c in "RGB"])
    assert np.array_equal(got, rgb[0].numpy())
    write_rgb_exr(path, rgb, half=True)  # default window, half storage: the file is replaced
    channels, header = read_exr(path)
    assert header["data_window"] == (0, 0, 5, 4) and header["channel_types"]["R"] == "HALF"
    assert np.array_equal(channels["G"], rgb[0, 1].half().float().numpy())
    assert os.listdir(tmp_path) == ["crop.exr"]  # no temporary files left behind
    with pytest.raises(ValueError, match="data window"):
        write_rgb_exr(path, rgb, data_window=(0, 0, 4, 4))


def test_channel_names():
    assert channel_names("motion") == ["motion.X", "motion.Y"]
