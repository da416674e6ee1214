"""Tiny procedural sequences with exact motion, for tests and smoke runs (no renderer needed).

A textured background plane (depth 5) slides by ``bg_velocity`` pixels per frame and a
square with a hemispherical bump (depth 3) slides by ``fg_velocity``, so there are
disocclusions at the square's trailing edge. Radiance is ``albedo * shading`` with smooth
analytic shading; ``color`` carries heavy multiplicative noise of mean 1 (like 1 spp),
``reference`` a light one (like many spp), both unbiased. Motion is exact and backward.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from ..sequence import SequenceWriter


def _texture(u: torch.Tensor, v: torch.Tensor, phase: float) -> torch.Tensor:
    """(3, H, W) albedo in [0.1, 0.9] from world coordinates u, v (pixels)."""
    chans = [0.5 + 0.4 * torch.sin(u * (0.21 + 0.05 * c) + phase + c) * torch.cos(v * (0.17 + 0.04 * c) - c)
             for c in range(3)]
    return torch.stack(chans)


def synthetic_frame(t: int, width: int, height: int, seed: int = 0, bg_velocity=(1.0, 0.5),
                    fg_velocity=(-1.5, 0.0), spp: int = 1, reference_spp: int = 64) -> dict[str, torch.Tensor]:
    """Layers of frame ``t`` as (1, C, H, W) float32 tensors (sequence-format conventions)."""
    g = torch.Generator().manual_seed(seed * 100003 + t)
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
    # unbiased multiplicative noise: Gamma(k, 1/k) has mean 1 and variance 1/k
    noise = torch.distributions.Gamma(torch.full_like(clean, float(spp)), torch.full_like(clean, float(spp)))
    ref_noise = torch.distributions.Gamma(torch.full_like(clean, float(reference_spp)),
                                          torch.full_like(clean, float(reference_spp)))
    torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=g)))
    color = clean * noise.sample()
    reference = clean * ref_noise.sample()
    return {k: v[None].float() for k, v in dict(color=color, albedo=albedo, normal=normal, depth=depth,
                                                  motion=motion, reference=reference).items()}


def write_synthetic_sequence(path: str | os.PathLike, width: int = 32, height: int = 32, frames: int = 8,
                             seed: int = 0, reference: bool = True, **kwargs) -> Path:
    """Write a synthetic sequence directory (see the module docstring) and return its path.

    Frame 0's motion is zero, as the format requires. ``reference=False`` omits the layer.
    """
    writer = SequenceWriter(path, width, height, spp=1, reference_spp=64, scene=f"synthetic-{seed}")
    state = torch.random.get_rng_state()
    try:
        for t in range(frames):
            layers = synthetic_frame(t, width, height, seed, **kwargs)
            if t == 0:
                layers["motion"] = torch.zeros_like(layers["motion"])
            if not reference:
                del layers["reference"]
            writer.write_frame(t, layers)
    finally:
        torch.random.set_rng_state(state)
    writer.finish(frames)
    return Path(path)


__all__ = ["synthetic_frame", "write_synthetic_sequence"]
