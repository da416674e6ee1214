"""Procedural, tileable albedo textures generated with numpy (linear RGB in [0, 1]).

Every generator returns an ``(S, S, 3)`` float32 array that tiles seamlessly under Mitsuba's
``wrap_mode = repeat``; :class:`TextureSpec` adds a UV scale so the same pattern appears at
many frequencies across a scene (albedo varying at every scale is what teaches a denoiser to
keep texture detail).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PATTERNS = ("checker", "noise", "stripes", "grid")


@dataclass(eq=False)
class TextureSpec:
    """A bitmap texture: ``image`` (S, S, 3) float32 linear RGB, repeated ``scale`` times per UV unit."""

    image: np.ndarray
    scale: float = 1.0
    pattern: str = "custom"

    def mean(self) -> np.ndarray:
        """Mean albedo (3,), for summaries."""
        return self.image.reshape(-1, 3).mean(0)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per-pixel blend of colours ``a``, ``b`` (3,) by weight ``t`` (S, S) -> (S, S, 3)."""
    return (a[None, None] * (1.0 - t[..., None]) + b[None, None] * t[..., None]).astype(np.float32)


def checker(size: int, checks: int, a, b) -> np.ndarray:
    """Checkerboard of ``checks`` x ``checks`` squares (``checks`` even, so it tiles)."""
    checks = max(2, checks + checks % 2)
    idx = (np.arange(size) * checks) // size
    t = ((idx[:, None] + idx[None, :]) % 2).astype(np.float32)
    return _mix(np.asarray(a, float), np.asarray(b, float), t)


def periodic_noise(size: int, rng: np.random.Generator, base_cells: int = 4, octaves: int = 4,
                   gain: float = 0.5) -> np.ndarray:
    """Tileable fractal value noise in [0, 1], (size, size): bilinear lattices wrapped at the border."""
    out = np.zeros((size, size))
    amp, total = 1.0, 0.0
    coords = np.arange(size) / size
    for o in range(octaves):
        cells = base_cells * 2 ** o
        lattice = rng.random((cells, cells))
        x = coords * cells
        i0 = np.floor(x).astype(int) % cells
        i1 = (i0 + 1) % cells
        f = x - np.floor(x)
        f = f * f * (3 - 2 * f)                          # smoothstep fade
        top = lattice[i0][:, i0] * (1 - f)[None] + lattice[i0][:, i1] * f[None]
        bot = lattice[i1][:, i0] * (1 - f)[None] + lattice[i1][:, i1] * f[None]
        out += amp * (top * (1 - f)[:, None] + bot * f[:, None])
        total += amp
        amp *= gain
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-6)


def stripes(size: int, kx: int, ky: int, sharpness: float, a, b) -> np.ndarray:
    """Stripes along the integer wave vector (kx, ky) per tile (tileable); ``sharpness`` > 1 hardens edges."""
    y, x = np.meshgrid(np.arange(size) / size, np.arange(size) / size, indexing="ij")
    s = 0.5 + 0.5 * np.sin(2 * np.pi * (kx * x + ky * y))
    t = np.clip((s - 0.5) * sharpness + 0.5, 0.0, 1.0)
    return _mix(np.asarray(a, float), np.asarray(b, float), t)


def grid(size: int, lines: int, width: float, a, b) -> np.ndarray:
    """Thin lines (colour ``b``) on a background ``a``: ``lines`` per tile, ``width`` as a cell fraction."""
    f = (np.arange(size) * lines / size) % 1.0
    on = (f < width)
    t = (on[:, None] | on[None, :]).astype(np.float32)
    return _mix(np.asarray(a, float), np.asarray(b, float), t)


def random_color(rng: np.random.Generator, lo: float = 0.05, hi: float = 0.9) -> np.ndarray:
    """A random linear RGB albedo with each channel in [lo, hi] (saturation varies)."""
    base = rng.uniform(lo, hi)
    tint = rng.uniform(lo, hi, 3)
    mix = rng.uniform(0.0, 1.0)
    return np.clip(base * (1 - mix) + tint * mix, lo, hi)


def random_texture(rng: np.random.Generator, size: int = 128) -> TextureSpec:
    """A random pattern from :data:`PATTERNS` with two random colours and a UV scale in [1, 16]."""
    pattern = PATTERNS[rng.integers(len(PATTERNS))]
    a, b = random_color(rng), random_color(rng)
    if pattern == "checker":
        img = checker(size, int(rng.choice([2, 4, 8])), a, b)
    elif pattern == "noise":
        t = periodic_noise(size, rng, base_cells=int(rng.choice([2, 4, 8])), octaves=int(rng.integers(2, 6)))
        img = _mix(a, b, t.astype(np.float32))
    elif pattern == "stripes":
        kx, ky = int(rng.integers(0, 5)), int(rng.integers(0, 5))
        if kx == ky == 0:
            kx = 2
        img = stripes(size, kx, ky, float(rng.uniform(1.0, 8.0)), a, b)
    else:
        img = grid(size, int(rng.choice([2, 4, 8])), float(rng.uniform(0.05, 0.2)), a, b)
    scale = float(2.0 ** rng.uniform(0.0, 4.0))
    return TextureSpec(img, scale, pattern)
