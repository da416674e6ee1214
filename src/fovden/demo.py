"""``fovden demo``: render a built-in scene, denoise it foveated and full, write things to look at.

Steps (issue #5): render the textured Cornell box with an orbiting camera at 1 spp plus a
reference (:mod:`fovden.render`), give it a moving gaze path (``gaze.csv``), denoise it
with the shipped weights in foveated and full mode (:mod:`fovden.denoise`), then write

* ``demo.mp4``: a 2x2 grid, noisy input | foveated output with the gaze marker and its path /
  full output | layer map, each panel captioned, with a caption bar under it; the sequence is
  played forward and back (``DemoConfig.video_loops`` times) so it lasts several seconds;
* ``comparison.png``: one frame, noisy | foveated | full | OIDN high | reference (+ zoom on the gaze);
* ``report.md``: median timings (foveated vs full) and quality against the reference.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from pathlib import Path

import numpy as np


XY = tuple[float, float]


@dataclass
class DemoConfig:
    """Size of the demo. The default renders and denoises in a few minutes on a 2-core CPU.

    384x216 is the paper's 1920x1080 layout scaled by 0.2, so the layer rings look as they
    would on the 1080p display of the foveation model.
    """

    width: int = 384
    height: int = 216
    frames: int = 48
    spp: int = 1
    reference_spp: int = 64
    camera_speed: float = 2.0     # px/frame of the orbiting camera
    still_frame: int | None = None  # frame of comparison.png (default: the last)
    video_loops: int = 2          # demo.mp4 plays the frames forward and back this many times


def gaze_path(frames: int, width: int, height: int) -> dict[int, XY]:
    """A smooth Lissajous gaze path over the frame (one figure of eight over the sequence,
    0.3 W by 0.25 H about the centre): the layers sweep across the image."""
    path = {}
    for t in range(frames):
        a = 2 * math.pi * t / max(1, frames)
        path[t] = (width * (0.5 + 0.3 * math.sin(a)), height * (0.5 + 0.25 * math.sin(2 * a)))
    return path


def render_demo_sequence(out: Path, cfg: DemoConfig, progress: bool = True) -> Path:
    """Render (or resume) the demo's input sequence into ``out`` and add its gaze path."""
    from .render.renderer import RenderConfig, render_sequence
    from .render.scenes import cornell_scene
    from .sequence import write_gaze_csv

    spec = cornell_scene(cfg.width, camera_motion="orbit", camera_speed=cfg.camera_speed, object_speed=1.0,
                         textured=True)
    rc = RenderConfig(width=cfg.width, height=cfg.height, frames=cfg.frames, spp=cfg.spp,
                      reference_spp=cfg.reference_spp)
    _drop_stale(out, cfg)
    render_sequence(spec, out, rc, seed=2021, progress=progress)
    write_gaze_csv(out / "gaze.csv", gaze_path(cfg.frames, cfg.width, cfg.height))
    return out


def _drop_stale(out: Path, cfg: DemoConfig) -> None:
    """Delete a previous demo render in ``out`` made with other settings (it is the demo's own output)."""
    import json
    import shutil

    meta = out / "sequence.json"
    frames = sorted(out.glob("frame_*.exr")) if out.is_dir() else []
    if not frames:
        return
    try:
        m = json.loads(meta.read_text()) if meta.is_file() else {}
    except ValueError:
        m = {}
    from .sequence import read_exr_header

    try:
        size = read_exr_header(frames[0])["display_size"]
    except Exception:  # unreadable leftovers: render again
        size = None
    same = size == (cfg.width, cfg.height) and (m.get("width"), m.get("height"), m.get("frame_count"), m.get("reference_spp"), m.get("spp")) == (
        cfg.width, cfg.height, cfg.frames, cfg.reference_spp, cfg.spp)
    if not same:
        shutil.rmtree(out)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    """Burn a small caption into the top-left corner of an (H, W, 3) uint8 image."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    h, w = img.shape[:2]
    fig = Figure(figsize=(w / 100, h / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.imshow(img)
    ax.axis("off")
    ax.text(4, 4, text, color="white", fontsize=max(6, h / 30), va="top",
            bbox={"facecolor": "black", "alpha": 0.6, "pad": 2, "lw": 0})
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


#: The caption bar under demo.mp4's grid.
VIDEO_CAPTION = ("Path-traced at 1 sample per pixel, denoised by fovden around the gaze (red ring, moving "
                 "along the white dots). Layer 1 (full resolution) is computed only near the gaze, coarser layers further "
                 "out, as the eye's acuity falls off (Guenther et al. 2012); the full run computes every layer "
                 "everywhere.")


def _gaze_trail(img: np.ndarray, path: list[XY], t: int) -> np.ndarray:
    """Draw the gaze path as small white dots (every frame's gaze) on an (H, W, 3) uint8 image,
    and a red ring around the current gaze ``path[t]`` (visible at video size)."""
    out = img.copy()
    h, w = out.shape[:2]
    for x, y in path:
        xi, yi = int(x), int(y)
        out[max(0, yi - 1):min(h, yi + 1), max(0, xi - 1):min(w, xi + 1)] = (255, 255, 255)
    r = max(5, h // 30)
    ys, xs = np.ogrid[:h, :w]
    d2 = (xs - path[t][0]) ** 2 + (ys - path[t][1]) ** 2
    out[(d2 <= (r + 1) ** 2) & (d2 > (r - 2) ** 2)] = (255, 255, 255)
    out[(d2 <= r ** 2) & (d2 > (r - 1) ** 2)] = (255, 0, 0)
    out[d2 <= 4] = (255, 0, 0)
    return out


def _video_grid(t: int, frames: int, panels: dict[str, np.ndarray]) -> np.ndarray:
    """2x2 grid of the four captioned (H, W, 3) uint8 panels and a caption bar below: one video frame."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    tiles = [_label(img, text) for text, img in panels.items()]
    h, w = tiles[0].shape[:2]
    grid = np.concatenate([np.concatenate(tiles[0:2], 1), np.concatenate(tiles[2:4], 1)], 0)
    bar_h = max(40, h // 4)
    fig = Figure(figsize=(2 * w / 100, bar_h / 100), dpi=100, facecolor="black")
    canvas = FigureCanvasAgg(fig)
    fig.text(0.01, 0.5, f"frame {t + 1}/{frames}.  " + VIDEO_CAPTION, color="white", fontsize=max(6, h / 30),
             va="center", ha="left", wrap=True)
    canvas.draw()
    bar = np.asarray(canvas.buffer_rgba())[..., :3]
    return np.concatenate([grid, bar[:, : grid.shape[1]]], 0)


def _write_video(path: Path, frames: list[np.ndarray], fps: float, loops: int) -> Path:
    """The frames forward then backward (the ends not repeated), ``loops`` times, as an MP4."""
    from .video import VideoWriter

    order = list(range(len(frames))) + list(range(len(frames) - 2, 0, -1))
    video = VideoWriter(path, fps=fps)
    for _ in range(max(1, loops)):
        for k in order:
            video.append(frames[k])
    return video.close()


def _zoom(img: np.ndarray, centre: XY) -> np.ndarray:
    """Nearest-neighbour 2x zoom of the half-size window around ``centre`` (same size as ``img``)."""
    h, w = img.shape[:2]
    ch, cw = h // 2, w // 2
    x0 = int(min(max(0, centre[0] - cw / 2), w - cw))
    y0 = int(min(max(0, centre[1] - ch / 2), h - ch))
    zoom = img[y0:y0 + ch, x0:x0 + cw].repeat(2, 0).repeat(2, 1)
    return np.pad(zoom, ((0, h - zoom.shape[0]), (0, w - zoom.shape[1]), (0, 0)), mode="edge")


def run_demo(out_dir: str | Path = "demo_out", *, cfg: DemoConfig | None = None, weights: str | Path | None = None,
             device: str = "cpu", progress: bool = True, log=print) -> dict:
    """Run the whole demo into ``out_dir``; returns a summary dict (paths, timings, quality)."""
    import torch

    from .denoise import denoise_sequence
    from .foveation import make_layout
    from .evaluate import make_denoisers
    from .metrics import psnr, relmse
    from .sequence import open_sequence, read_exr
    from .tonemap import to_srgb8, tonemap
    from .video import layer_map, overlay

    cfg = cfg or DemoConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log(f"[demo] 1/4 rendering {cfg.frames} frames {cfg.width}x{cfg.height} (1 spp + {cfg.reference_spp} spp reference)")
    seq_dir = render_demo_sequence(out / "sequence", cfg, progress)
    den_full, den_fov = make_denoisers(weights, device)   # one network, loaded once
    log("[demo] 2/4 denoising, foveated (gaze from gaze.csv)")
    fov = denoise_sequence(seq_dir, out / "foveated", denoiser=den_fov, progress=progress, log=lambda *a: None)
    log("[demo] 3/4 denoising, full (no foveation)")
    full = denoise_sequence(seq_dir, out / "full", denoiser=den_full, progress=progress, log=lambda *a: None)

    log("[demo] 4/4 video, comparison image and report")
    seq = open_sequence(seq_dir)
    gaze = seq.gaze_for_frames((cfg.width / 2, cfg.height / 2))

    def load(folder: Path, t: int) -> torch.Tensor:
        ch, _ = read_exr(folder / f"frame_{t:04d}.exr")
        return torch.from_numpy(np.stack([ch["R"], ch["G"], ch["B"]]))[None]

    from .baselines.oidn import OIDNDenoiser

    oidn = OIDNDenoiser(quality="high")
    quality = {"noisy": [], "foveated": [], "full": [], "oidn": []}
    still = cfg.still_frame if cfg.still_frame is not None else len(seq) - 1
    path = [gaze[t] for t in range(len(seq))]
    grid_frames = []
    for t in range(len(seq)):
        frame = seq.read_frame(t, layers=("color", "albedo", "normal", "reference"))
        ref = frame.reference
        images = {"noisy": frame.color, "foveated": load(out / "foveated", t), "full": load(out / "full", t),
                  "oidn": oidn(frame.color, frame.albedo, frame.normal)}
        for k, img in images.items():
            quality[k].append((relmse(img, ref), psnr(tonemap(img), tonemap(ref))))
        layout = make_layout(cfg.width, cfg.height, gaze[t], den_fov.display)
        grid_frames.append(_video_grid(t, len(seq), {
            f"noisy input, {cfg.spp} spp": to_srgb8(images["noisy"]),
            "fovden foveated (red ring: gaze)": _gaze_trail(to_srgb8(images["foveated"]), path, t),
            "fovden full (every layer whole)": to_srgb8(images["full"]),
            "layer map (1 = full resolution)": _gaze_trail(layer_map(layout), path, t)}))
        if t == still:
            row = [_label(to_srgb8(images["noisy"]), "noisy 1 spp"),
                   _label(overlay(to_srgb8(images["foveated"]), layout, layers=False), "foveated"),
                   _label(to_srgb8(images["full"]), "full (no foveation)"),
                   _label(to_srgb8(images["oidn"]), "OIDN 2 high"),
                   _label(to_srgb8(ref), f"reference {cfg.reference_spp} spp")]
            zoom = [_label(_zoom(to_srgb8(x), gaze[t]), f"2x zoom at the gaze: {k}")
                    for k, x in (("noisy", images["noisy"]), ("foveated", images["foveated"]),
                                 ("full", images["full"]), ("oidn", images["oidn"]), ("reference", ref))]
            comp = np.concatenate([np.concatenate(row, 1), np.concatenate(zoom, 1)], 0)
            import imageio.v2 as imageio

            tmp = out / "comparison.tmp.png"
            imageio.imwrite(tmp, comp)
            tmp.replace(out / "comparison.png")
    oidn.close()
    _write_video(out / "demo.mp4", grid_frames, seq.info.fps, cfg.video_loops)

    summary = {
        "out_dir": str(out), "frames": len(seq), "size": [cfg.width, cfg.height],
        "timings_ms": {"foveated": fov.median_ms, "full": full.median_ms},
        "quality": {k: {"relmse": statistics.mean(v[0] for v in vals), "psnr_db": statistics.mean(v[1] for v in vals)}
                    for k, vals in quality.items()},
        "files": {"video": str(out / "demo.mp4"), "comparison": str(out / "comparison.png"),
                  "report": str(out / "report.md"), "sequence": str(seq_dir)},
    }
    _write_report(out / "report.md", summary, cfg)
    for key, path in summary["files"].items():
        log(f"[demo] {key:10s} {path}")
    return summary


def _write_report(path: Path, s: dict, cfg: DemoConfig) -> None:
    """The demo's short Markdown report (timings and quality against the reference)."""
    tf, tu = s["timings_ms"]["foveated"], s["timings_ms"]["full"]
    lines = [
        "# fovden demo report", "",
        f"Scene: textured Cornell box, orbiting camera, {s['frames']} frames at {cfg.width}x{cfg.height}, "
        f"{cfg.spp} spp input, {cfg.reference_spp} spp reference, moving gaze (gaze.csv).", "",
        "## Median time per frame (ms, this machine, includes nothing but the denoising step)", "",
        "| stage | foveated | full |", "|---|---:|---:|",
    ]
    for k in ["total", "prepare", "layer4", "layer3", "layer2", "layer1", "composite"]:
        lines.append(f"| {k} | {tf.get(k, float('nan')):.1f} | {tu.get(k, float('nan')):.1f} |")
    speed = tu.get("total", float("nan")) / tf.get("total", float("nan"))
    lines += ["", f"Foveated vs full: {speed:.2f}x at this small size (fixed costs dominate here; "
              "the 1080p numbers are in BENCHMARKS.md, `fovden bench`).", "",
              "## Quality against the reference (mean over frames)", "",
              "| image | relMSE | PSNR (dB, tone-mapped) |", "|---|---:|---:|"]
    for k, q in s["quality"].items():
        lines.append(f"| {k} | {q['relmse']:.4f} | {q['psnr_db']:.2f} |")
    lines += ["", "Foveated quality is measured over the whole frame, so it includes the periphery that "
              "is deliberately reconstructed from coarser layers. OIDN: Intel Open Image Denoise 2, "
              "quality high, albedo + normal, cleanAux (per frame, no temporal input)."]
    tmp = path.with_suffix(".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
