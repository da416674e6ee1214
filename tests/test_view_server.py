"""``fovden view``'s server without a browser: sessions, reconnects, the external gaze endpoint, a
played trace, the recording and its replay through ``fovden denoise``, a port in use, Ctrl-C.

The server runs as a real ``fovden view`` process; a Python WebSocket client (``websockets``,
which ``uvicorn[standard]`` brings) plays the page. :class:`ViewerProcess` is shared with
``tests/test_view_browser.py``.
"""

from __future__ import annotations

import asyncio
import json
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("starlette", reason="fovden view needs the 'view' extra (pip install -e '.[view]')")
pytest.importorskip("uvicorn", reason="fovden view needs the 'view' extra (pip install -e '.[view]')")

from fovden.cli import main  # noqa: E402
from fovden.sequence import read_exr, write_gaze_csv  # noqa: E402


class ViewerProcess:
    """``fovden view SEQ --port 0 ARGS...`` in a subprocess; :attr:`url` once it listens."""

    def __init__(self, seq: Path, *args: str, timeout: float = 120.0):
        cmd = [sys.executable, "-m", "fovden.cli", "view", str(seq), "--port", "0", "--device", "cpu", *args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.lines: list[str] = []
        self._queue: queue.Queue = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()
        deadline = time.monotonic() + timeout
        self.url = None
        while self.url is None:
            try:
                line = self._queue.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                self.proc.kill()
                raise AssertionError(f"fovden view did not start in {timeout:.0f} s: {self.output}")
            if line is None:
                raise AssertionError(f"fovden view exited with {self.proc.wait()}: {self.output}")
            m = re.search(r"(http://[^ ]+/)", line)
            if m:
                self.url = m.group(1)
        self.port = int(self.url.rsplit(":", 1)[1].strip("/"))

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)
            self._queue.put(line)
        self._queue.put(None)

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def get(self, path: str) -> tuple[int, str]:
        try:
            with urllib.request.urlopen(self.url.rstrip("/") + path, timeout=30) as r:
                return r.status, r.read().decode()
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read().decode()

    def post(self, path: str, payload) -> tuple[int, dict]:
        body = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
        req = urllib.request.Request(self.url.rstrip("/") + path, data=body, method="POST",
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=30) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read())

    def interrupt(self, timeout: float = 30.0) -> int:
        """Ctrl-C: SIGINT, then the exit status."""
        self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise AssertionError(f"fovden view did not stop on SIGINT within {timeout:.0f} s: {self.output}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def read_rgb(path: Path) -> np.ndarray:
    chans, _ = read_exr(path)
    return np.stack([chans[c] for c in "RGB"])


def assert_replays(seq: Path, record: Path, dump: Path, passes, tmp_path: Path, weights=None) -> None:
    """``fovden denoise SEQ --gaze-file RECORD --gaze-pass p`` equals the server's foveated float
    frames of pass p (``--dump-frames``), to float rounding."""
    for p in passes:
        out = tmp_path / f"replay-pass{p}"
        args = ["denoise", str(seq), "--out", str(out), "--gaze-file", str(record), "--gaze-pass", str(p),
                "--device", "cpu"] + (["--weights", str(weights)] if weights else [])
        assert main(args) == 0
        frames = sorted((dump / f"pass{p}" / "foveated").glob("frame_*.exr"))
        assert frames, f"no dumped frames for pass {p}"
        for f in frames:
            np.testing.assert_allclose(read_rgb(out / f.name), read_rgb(f), rtol=1e-5, atol=1e-6,
                                       err_msg=f"pass {p} {f.name}")


# ----------------------------------------------------------------------------------- client

class Client:
    """The page's side of ``WS /ws``, in Python."""

    def __init__(self, ws):
        self.ws = ws

    @classmethod
    async def connect(cls, port: int, **query):
        import websockets

        q = "&".join(f"{k}={v}" for k, v in query.items())
        c = cls(await websockets.connect(f"ws://127.0.0.1:{port}/ws?{q}", max_size=None))
        c.hello = json.loads(await c.ws.recv())
        return c

    async def send(self, **msg) -> None:
        await self.ws.send(json.dumps(msg))

    async def frame(self, timeout: float = 60.0) -> dict:
        """The next frame's header (acknowledged, as the page does)."""
        from fovden.viewer.session import unpack_frame

        while True:
            msg = await asyncio.wait_for(self.ws.recv(), timeout)
            if isinstance(msg, str):
                data = json.loads(msg)
                assert data.get("type") != "error", data
                continue
            header, images = unpack_frame(msg)
            assert len(images) == len(header["views"]) and all(b[:2] == b"\xff\xd8" for b in images)  # JPEG
            await self.send(type="ack", seq=header["seq"])
            return header

    async def step(self, n: int = 1) -> list[dict]:
        out = []
        for _ in range(n):
            await self.send(type="step")
            out.append(await self.frame())
        return out


def test_port_in_use_is_one_line_error(make_sequence, capsys):
    seq = make_sequence(width=32, height=32, frames=2)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main(["view", str(seq), "--port", str(port)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "in use" in err and f"port {port}" in err


def test_sessions_reconnect_external_gaze_trace_record_and_ctrl_c(make_sequence, random_weights, tmp_path):
    pytest.importorskip("websockets")
    seq = make_sequence(width=64, height=40, frames=4)
    trace = tmp_path / "trace.csv"
    trace.write_text("pass,frame,x,y\n" + "".join(f"0,{k},{10.0 + 5 * k},{12.5}\n" for k in range(4)))
    rec, dump = tmp_path / "rec.csv", tmp_path / "dump"
    server = ViewerProcess(seq, "--weights", str(random_weights), "--gaze-file", str(trace), "--record", str(rec),
                           "--dump-frames", str(dump), "--cache-dir", str(tmp_path / "cache"))
    try:
        sid = asyncio.run(_drive(server))
        status, text = server.get("/")
        assert status == 200 and "viewer.js" in text
        info = json.loads(server.get("/api/info")[1])
        assert info["width"] == 64 and [s["number"] for s in info["sessions"]] == [1, 2]
        status, csv_text = server.get(f"/api/sessions/{sid}/gaze.csv")
        assert status == 200 and csv_text == rec.read_text()
        assert server.get("/api/sessions/nope/gaze.csv")[0] == 404
        assert rec.with_name("rec-2.csv").read_text().splitlines()[1:] == ["0,0,10.0,12.5", "0,1,15.0,12.5"]
    finally:
        rc = server.interrupt()
    assert rc == 0 and "stopped (2 session(s)" in server.output and "Traceback" not in server.output, server.output
    # the recording replays: pass 0 was the trace, pass 1 the pointer / the external gaze
    rows = rec.read_text().splitlines()
    assert rows[0] == "pass,frame,x,y" and rows[1:5] == [f"0,{k},{10.0 + 5 * k!r},12.5" for k in range(4)]
    assert rows[5:8] == ["1,0,20.0,30.0", "1,1,20.0,30.0", "1,2,20.0,30.0"]
    assert rows[8:] == ["1,3,48.0,10.0"]
    assert_replays(seq, rec, dump / "s1", [0, 1], tmp_path, weights=random_weights)


async def _drive(server: ViewerProcess) -> str:
    """Two pages, steps, a reconnect and an external gaze; returns page 1's session id."""
    a = await Client.connect(server.port, paused=1)
    assert a.hello["number"] == 1 and a.hello["source"] == "trace" and not a.hello["resumed"]
    assert a.hello["methods"][:3] == ["noisy", "foveated", "full"] and "reference" in a.hello["methods"]
    frames = await a.step(4)                          # pass 0: the trace
    assert [(f["pass"], f["frame"]) for f in frames] == [(0, k) for k in range(4)]
    assert [f["gaze"] for f in frames] == [[10.0 + 5 * k, 12.5] for k in range(4)]
    await a.send(type="source", value="pointer")
    await a.send(type="gaze", x=20.0, y=30.0, t=123.5)
    frames = await a.step(3)                          # pass 1, frames 0-2: the pointer
    assert [(f["pass"], f["frame"], f["source"]) for f in frames] == [(1, k, "pointer") for k in range(3)]
    assert frames[0]["gaze"] == [20.0, 30.0] and frames[0]["gaze_t"] == 123.5 and frames[0]["gaze_new"]
    assert not frames[1]["gaze_new"]
    await a.send(type="view", a="noisy", b="reference")     # paused: the same frame again, two images
    again = await a.frame()
    assert again["rerender"] and again["frame"] == 2 and again["views"] == ["noisy", "reference"]
    b = await Client.connect(server.port, paused=1)         # a second page: its own session and state
    assert b.hello["number"] == 2
    assert [(f["pass"], f["frame"]) for f in await b.step(2)] == [(0, 0), (0, 1)]
    await b.ws.close()
    sid = a.hello["session"]
    await a.ws.close()                                # a disconnect, then the same page reconnects
    a = await Client.connect(server.port, session=sid)
    assert a.hello["resumed"] and a.hello["number"] == 1 and (a.hello["pass"], a.hello["next_frame"]) == (1, 3)
    shown = await a.frame()                           # where it stood
    assert shown["rerender"] and shown["frame"] == 2
    await a.send(type="source", value="external")     # an eye tracker drives the gaze
    status, reply = server.post("/api/gaze", {"x": 0.75, "y": 0.75, "normalized": True, "origin": "bottom-left"})
    assert status == 200 and reply["x"] == 48.0 and reply["y"] == 10.0
    assert server.post("/api/gaze", {"x": "left"})[0] == 400
    assert server.post("/api/gaze", b"not json")[0] == 400
    (f,) = await a.step(1)
    assert (f["pass"], f["frame"], f["source"], f["gaze"]) == (1, 3, "external", [48.0, 10.0])
    await a.ws.close()
    return sid


def test_gaze_trace_reading_and_denoise_gaze_pass(make_sequence, random_weights, tmp_path, capsys):
    from fovden.sequence import read_gaze_trace

    path = tmp_path / "t.csv"
    path.write_text("pass,frame,x,y\n0,0,1.5,2\n0,1,3,4\n1,0,5,6\n")
    assert read_gaze_trace(path) == {0: {0: (1.5, 2.0), 1: (3.0, 4.0)}, 1: {0: (5.0, 6.0)}}
    write_gaze_csv(tmp_path / "plain.csv", {0: (1.0, 2.0)})
    assert read_gaze_trace(tmp_path / "plain.csv") == {0: {0: (1.0, 2.0)}}
    (tmp_path / "twice.csv").write_text("pass,frame,x,y\n0,0,1,2\n0,0,1,2\n")
    seq = make_sequence(width=32, height=32, frames=2)
    w = str(random_weights)
    assert main(["denoise", str(seq), "--out", str(tmp_path / "o"), "--weights", w, "--gaze-file", str(path),
                 "--gaze-pass", "2"]) == 2
    assert "no rows for pass 2 (passes: 0, 1)" in capsys.readouterr().err
    assert main(["denoise", str(seq), "--out", str(tmp_path / "o"), "--weights", w, "--gaze-file",
                 str(tmp_path / "twice.csv")]) == 2
    assert "line 3: frame 0 of pass 0 is listed twice" in capsys.readouterr().err
    assert main(["denoise", str(seq), "--out", str(tmp_path / "o"), "--weights", w, "--gaze-pass", "1"]) == 2
    assert "--gaze-file" in capsys.readouterr().err
    assert main(["denoise", str(seq), "--out", str(tmp_path / "o"), "--weights", w, "--gaze-file", str(path),
                 "--gaze-pass", "1"]) == 0
    assert "(pass 1 of 2)" in capsys.readouterr().out


def test_parse_gaze_payload():
    from fovden.viewer.gaze import parse_gaze_payload

    assert parse_gaze_payload({"x": 10, "y": 20}, 100, 50) == ((10.0, 20.0), None)
    assert parse_gaze_payload({"x": 0.5, "y": 0.2, "normalized": True, "t": 7}, 100, 50) == ((50.0, 10.0), 7.0)
    assert parse_gaze_payload({"x": 0.5, "y": 0.2, "normalized": True, "origin": "bottom-left"}, 100, 50)[0] == (50.0, 40.0)
    assert parse_gaze_payload({"x": 10, "y": 20, "origin": "bottom-left"}, 100, 50)[0] == (10.0, 30.0)
    for bad in ({"x": 1}, {"x": float("nan"), "y": 1}, {"x": True, "y": 1}, [1, 2],
                {"x": 1, "y": 1, "origin": "centre"}, {"x": 1, "y": 1, "normalized": "yes"}):
        with pytest.raises(ValueError):
            parse_gaze_payload(bad, 100, 50)


def test_session_without_full_denoiser_and_cache_outside_the_input(make_sequence, random_weights, tmp_path):
    import torch

    from fovden.errors import FovdenError
    from fovden.infer import FoveatedDenoiser
    from fovden.sequence import open_sequence
    from fovden.viewer.frames import OIDNCache
    from fovden.viewer.session import Shared, ViewerOptions, ViewerSession, unpack_frame

    seq = open_sequence(make_sequence(width=32, height=32, frames=2))
    with pytest.raises(FovdenError, match="inside the input sequence"):
        OIDNCache(seq, seq.info.path / "cache")
    model = FoveatedDenoiser(weights=random_weights, sanitize=False).model
    shared = Shared(seq, model, torch.device("cpu"), OIDNCache(seq, tmp_path / "cache"), ViewerOptions(full=False))
    try:
        s = ViewerSession(shared, 1, paused=True)
        assert "full" not in shared.methods and s.full is None
        assert s.handle({"type": "view", "a": "full", "b": None}).startswith("view: choose from")
        assert s.handle({"type": "speed", "value": 3}).startswith("speed: choose from")
        header, images = unpack_frame(s.encode(s.advance(), ("noisy", "foveated"), 1, False))
        assert header["views"] == ["noisy", "foveated"] and len(images) == 2 and "full" not in header["ms"]
        assert header["gaze"] == [16.0, 16.0] and header["source"] == "none"   # no gaze yet: the centre
    finally:
        shared.close()
