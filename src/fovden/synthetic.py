"""Procedural frames and sequences with exact motion, for benchmarks, tests and smoke runs.

One generator, :func:`synthetic_frame` ``(width, height, t, seed, scene=...)``, with two scenes:

* ``"pan"`` (the default; what ``fovden bench`` and its studies time): a textured surface at
  depth 2..3, lit by a smooth gradient, panning 1.5 px/frame right and 0.5 px/frame down, with
  normals tilted gently towards the camera. ``color`` is the lit albedo times heavy-tailed
  (exponential) 1-spp-like noise with sparse fireflies. No ``reference`` layer; no
  disocclusions. Cheap enough to generate at 1080p for every timed frame.
* ``"square"`` (what :func:`write_synthetic_sequence` writes by default, for tests and training
  smoke runs): a textured background plane (depth 5) slides by ``bg_velocity`` px/frame and a
  square with a hemispherical bump (depth 3) by ``fg_velocity``, so there are disocclusions at
  the square's trailing edge. Radiance is ``albedo * shading`` with smooth analytic shading;
  ``color`` carries heavy multiplicative noise of mean 1 (like ``spp`` = 1), ``reference`` a
  light one (like ``reference_spp`` = 64), both unbiased.

Both follow the sequence format's conventions (``docs/sequence-format.md``): layers are
``(1, C, H, W)`` float32, linear HDR radiance, albedo in [0, 1], unit camera-space normals
(OpenGL, +Z towards the viewer), view depth > 0, and *backward* motion in pixels: the surface
seen at pixel p in frame t was at ``p + motion(p)`` in frame t - 1. Pixel centres are at
``(i + 0.5, j + 0.5)``, x right, y down.

Randomness comes only from ``torch.Generator`` objects seeded from ``(seed, t)``, so a frame is
the same whenever it is generated, and the global RNG (``torch.manual_seed``) is never touched.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import torch

from .errors import FovdenError

Layers = dict[str, torch.Tensor]

#: Seeds of frame t: ``seed * FRAME_SEED_STRIDE + t``, distinct for every (seed, t < stride).
FRAME_SEED_STRIDE = 100003


def synthetic_frame(width: int, height: int, t: int, seed: int = 0, *, scene: str = "pan",
                    device: torch.device | str = "cpu", **options) -> Layers:
    """Frame ``t`` of the synthetic sequence ``(scene, seed)`` at ``width`` x ``height``.

    Args:
        width, height: frame size in pixels.
        t: frame index (0 = first); the content moves with t.
        seed: which sequence (texture phase and noise).
        scene: ``"pan"`` or ``"square"`` (see the module docstring).
        device: where the returned tensors live.
        options: the scene's own settings (``"square"``: ``bg_velocity``, ``fg_velocity``,
            ``spp``, ``reference_spp``).

    Returns:
        ``color``, ``albedo``, ``normal``, ``depth``, ``motion`` (and for ``"square"``
        ``reference``) as contiguous ``(1, C, H, W)`` float32 tensors on ``device``.
    """
    if scene not in SCENES:
        raise FovdenError(f"unknown synthetic scene {scene!r}; choose from {', '.join(SCENES)}")
    if width < 1 or height < 1:
        raise FovdenError(f"synthetic frame size must be positive, got {width}x{height}")
    layers = SCENES[scene](width, height, t, seed, **options)
    return {k: v.to(device).contiguous() for k, v in layers.items()}


def write_synthetic_sequence(path: str | os.PathLike, width: int = 32, height: int = 32, frames: int = 8,
                             seed: int = 0, *, scene: str = "square", reference: bool = True,
                             gaze=None, **options) -> Path:
    """Write frames 0 .. ``frames - 1`` of :func:`synthetic_frame` as a sequence directory.

    Frame 0's motion is zero, as the format requires. ``reference=False`` omits the layer;
    ``gaze`` (a mapping frame -> ``(x, y)``, as :func:`fovden.sequence.write_gaze_csv` takes)
    also writes ``gaze.csv``. ``options`` go to the scene. Returns ``path``.
    """
    from .sequence import SequenceWriter, write_gaze_csv

    writer = SequenceWriter(path, width, height, spp=options.get("spp", 1),
                            reference_spp=options.get("reference_spp", 64) if reference else None,
                            scene=f"synthetic-{scene}-{seed}")
    for t in range(frames):
        layers = synthetic_frame(width, height, t, seed, scene=scene, **options)
        if t == 0:
            layers["motion"] = torch.zeros_like(layers["motion"])
        if not reference:
            layers.pop("reference", None)
        elif "reference" not in layers:
            raise FovdenError(f"synthetic scene {scene!r} has no reference layer; pass reference=False")
        writer.write_frame(t, layers)
    writer.finish(frames)
    if gaze is not None:
        write_gaze_csv(Path(path) / "gaze.csv", gaze)
    return Path(path)


# --------------------------------------------------------------------------------- the scenes

def _pan(width: int, height: int, t: int, seed: int) -> Layers:
    """The ``"pan"`` scene (module docstring), on the CPU."""
    vx, vy = 1.5, 0.5
    g = torch.Generator().manual_seed(seed * FRAME_SEED_STRIDE + t)
    ys = torch.arange(height, dtype=torch.float32)[:, None] + 0.5 - vy * t   # surface coordinates
    xs = torch.arange(width, dtype=torch.float32)[None, :] + 0.5 - vx * t
    albedo = torch.stack([0.5 + 0.45 * torch.sin(xs / 23.0) * torch.cos(ys / 31.0),
                          0.5 + 0.45 * torch.sin((xs + ys) / 41.0),
                          0.5 + 0.45 * torch.cos(xs / 57.0 - ys / 17.0)])[None]     # (1, 3, H, W)
    light = (1.0 + 0.8 * torch.sin(xs / 97.0) * torch.sin(ys / 71.0))[None, None]   # (1, 1, H, W)
    noise = torch.empty(1, 3, height, width).exponential_(1.0, generator=g)
    fireflies = (torch.rand(1, 1, height, width, generator=g) < 1e-3).float() * 50.0
    color = albedo * light * (noise + fireflies)
    tilt_x = 0.2 * torch.sin(xs / 61.0).expand(height, width)
    tilt_y = 0.2 * torch.cos(ys / 43.0).expand(height, width)
    normal = torch.nn.functional.normalize(torch.stack([tilt_x, tilt_y, torch.ones(height, width)])[None], dim=1)
    depth = (2.5 + 0.5 * torch.sin(xs / 131.0) * torch.cos(ys / 89.0))[None, None]
    motion = torch.empty(1, 2, height, width)
    motion[:, 0], motion[:, 1] = -vx, -vy     # backward: the surface at p was at p - v last frame
    return {"color": color, "albedo": albedo, "normal": normal, "depth": depth, "motion": motion}


def _texture(u: torch.Tensor, v: torch.Tensor, phase: float) -> torch.Tensor:
    """(3, H, W) albedo in [0.1, 0.9] from world coordinates u, v (pixels)."""
    chans = [0.5 + 0.4 * torch.sin(u * (0.21 + 0.05 * c) + phase + c) * torch.cos(v * (0.17 + 0.04 * c) - c)
             for c in range(3)]
    return torch.stack(chans)


def _gamma_noise(k: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Samples of Gamma(k, rate k), mean 1 and variance 1/k, for the concentrations ``k`` given.

    What ``torch.distributions.Gamma(k, k).sample()`` computes (its clamp to the smallest
    positive float included), drawn from ``generator``: ``Distribution.sample`` offers no
    generator argument, ``torch._standard_gamma`` does.
    """
    value = torch._standard_gamma(k, generator=generator) / k
    return value.clamp_(min=torch.finfo(value.dtype).tiny)


def _square(width: int, height: int, t: int, seed: int, bg_velocity=(1.0, 0.5), fg_velocity=(-1.5, 0.0),
            spp: int = 1, reference_spp: int = 64) -> Layers:
    """The ``"square"`` scene (module docstring), on the CPU."""
    g = torch.Generator().manual_seed(seed * FRAME_SEED_STRIDE + t)
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float32) + 0.5,
                            torch.arange(width, dtype=torch.float32) + 0.5, indexing="ij")
    phase = 0.7 * seed
    # background: world position seen at pixel p is p - t * v  (so backward motion is -v)
    bu, bv = xs - t * bg_velocity[0], ys - t * bg_velocity[1]
    albedo = _texture(bu, bv, phase)
    normal = torch.stack((torch.zeros_like(xs), torch.zeros_like(xs), torch.ones_like(xs)))
    depth = torch.full_like(xs, 5.0)[None]
    motion = torch.stack((torch.full_like(xs, -bg_velocity[0]), torch.full_like(xs, -bg_velocity[1])))
    # foreground square with a bump, side ~ 0.4 of the frame
    side = 0.4 * min(width, height)
    cx = 0.5 * width + t * fg_velocity[0]
    cy = 0.5 * height + t * fg_velocity[1]
    dx, dy = (xs - cx) / (side / 2), (ys - cy) / (side / 2)
    inside = (dx.abs() < 1) & (dy.abs() < 1)
    r2 = (dx**2 + dy**2).clamp(max=1.0)
    nz = torch.sqrt(1.0 - r2)
    bump = torch.stack((dx * (r2 < 1), -dy * (r2 < 1), torch.where(r2 < 1, nz, torch.ones_like(nz))))
    bump = bump / bump.norm(dim=0, keepdim=True)
    fg_albedo = _texture(xs - t * fg_velocity[0], ys - t * fg_velocity[1], phase + 2.0) * 0.8
    albedo = torch.where(inside, fg_albedo, albedo)
    normal = torch.where(inside, bump, normal)
    depth = torch.where(inside, torch.full_like(depth, 3.0), depth)
    motion = torch.where(inside, torch.stack((torch.full_like(xs, -fg_velocity[0]),
                                              torch.full_like(xs, -fg_velocity[1]))), motion)
    light = torch.tensor([0.3, 0.5, 0.8]).view(3, 1, 1)
    shading = 0.2 + 2.5 * (normal * light).sum(0, keepdim=True).clamp_min(0.0)
    shading = shading * (1.0 + 0.5 * torch.sin(0.05 * (xs + ys) + 0.3 * t))   # slow lighting change
    clean = albedo * shading
    # unbiased multiplicative noise: Gamma(k, 1/k) has mean 1 and variance 1/k. The noise has its
    # own generator, seeded from the frame's (the numbers of the global-RNG version it replaces).
    noise_gen = torch.Generator().manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=g)))
    color = clean * _gamma_noise(torch.full_like(clean, float(spp)), noise_gen)
    reference = clean * _gamma_noise(torch.full_like(clean, float(reference_spp)), noise_gen)
    return {k: v[None].float() for k, v in dict(color=color, albedo=albedo, normal=normal, depth=depth,
                                                  motion=motion, reference=reference).items()}


#: Scene name -> generator ``(width, height, t, seed, **options) -> layers`` on the CPU.
SCENES: dict[str, Callable[..., Layers]] = {"pan": _pan, "square": _square}

__all__ = ["SCENES", "synthetic_frame", "write_synthetic_sequence"]
