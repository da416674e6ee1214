"""Measure ``fovden view``: frame rate, denoise ms and gaze-to-frame latency at given sizes.

``python -m fovden.viewer.measure [--sizes 384x216,960x540,1920x1080] [--frames 30] [--device cpu] [--no-full]``
writes a synthetic sequence of each size (the ``pan`` scene of :mod:`fovden.synthetic`), starts a
real ``fovden view`` process on it and plays the page's part over the WebSocket: playback at
``max`` speed, the gaze a new pointer sample at the frame centre (+-0.25 px, so every sample is
new) sent as each frame arrives. Reported per size (medians over the frames after a warm-up):
frames per second received, the server's foveated and full denoise ms, and the latency from a
gaze sample's sending to the arrival of the first frame that used it (the browser's decode and
paint, a few ms, come on top). Both denoisers advance every frame, as in the viewer, so the
frame rate includes the full network's time; ``--no-full`` measures ``fovden view --no-full``,
the foveated denoiser alone. Needs the ``view`` extra (``websockets`` comes with
``uvicorn[standard]``). For numbers worth writing down, run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _start(seq: Path, device: str, full: bool) -> tuple[subprocess.Popen, int]:
    cmd = [sys.executable, "-m", "fovden.cli", "view", str(seq), "--port", "0", "--device", device]
    cmd += [] if full else ["--no-full"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    for line in proc.stdout:
        m = re.search(r"http://[^ ]+:(\d+)/", line)
        if m:
            return proc, int(m.group(1))
    raise RuntimeError(f"fovden view exited with {proc.wait()}")


async def _play(port: int, frames: int, warmup: int, width: int, height: int) -> dict:
    import websockets

    from .session import unpack_frame

    async with websockets.connect(f"ws://127.0.0.1:{port}/ws?paused=1", max_size=None) as ws:
        json.loads(await ws.recv())
        sent: dict[int, float] = {}
        n = 0

        async def gaze() -> None:
            nonlocal n
            n += 1
            sent[n] = time.perf_counter() * 1e3
            await ws.send(json.dumps({"type": "gaze", "x": width / 2 + (0.25 if n % 2 else -0.25), "y": height / 2,
                                      "t": float(n)}))

        await ws.send(json.dumps({"type": "source", "value": "pointer"}))
        await ws.send(json.dumps({"type": "speed", "value": 0.0}))
        await gaze()
        await ws.send(json.dumps({"type": "play"}))
        arrivals, fov, full, latency = [], [], [], []
        while len(arrivals) < warmup + frames:
            msg = await ws.recv()
            if isinstance(msg, str):
                continue
            now = time.perf_counter() * 1e3
            header, _ = unpack_frame(msg)
            await ws.send(json.dumps({"type": "ack", "seq": header["seq"]}))
            await gaze()
            arrivals.append(now)
            if len(arrivals) > warmup:
                fov.append(header["ms"]["foveated"])
                full.append(header["ms"].get("full", float("nan")))
                if header["gaze_new"] and header["gaze_t"] is not None:
                    latency.append(now - sent[int(header["gaze_t"])])
        await ws.send(json.dumps({"type": "pause"}))
    span = arrivals[-1] - arrivals[warmup]
    return {"fps": 1e3 * (frames - 1) / span if span > 0 else float("nan"),
            "foveated_ms": statistics.median(fov), "full_ms": statistics.median(full),
            "latency_ms": statistics.median(latency) if latency else float("nan")}


def measure(width: int, height: int, frames: int = 30, warmup: int = 3, device: str = "cpu", full: bool = True) -> dict:
    """One size's figures (module docstring)."""
    from ..synthetic import write_synthetic_sequence

    with tempfile.TemporaryDirectory() as tmp:
        seq = write_synthetic_sequence(Path(tmp) / "seq", width, height, min(frames + warmup, 24), scene="pan",
                                       reference=False)
        proc, port = _start(seq, device, full)
        try:
            return dict(asyncio.run(_play(port, frames, warmup, width, height)), width=width, height=height)
        finally:
            proc.terminate()
            proc.wait(timeout=60)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fovden.viewer.measure", description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="384x216,960x540,1920x1080", help="WxH,WxH,...")
    p.add_argument("--frames", type=int, default=30, help="frames timed per size (after 3 warm-up frames)")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--no-full", action="store_true", help="measure `fovden view --no-full` (foveated denoiser only)")
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = p.parse_args(argv)
    rows = []
    print("| size | frames/s | foveated ms | full ms | gaze-to-frame ms |\n|---|---:|---:|---:|---:|")
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.lower().split("x"))
        r = measure(w, h, args.frames, device=args.device, full=not args.no_full)
        rows.append(r)
        print(f"| {w}x{h} | {r['fps']:.1f} | {r['foveated_ms']:.1f} | {r['full_ms']:.1f} | {r['latency_ms']:.0f} |",
              flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":   # pragma: no cover
    sys.exit(main())
