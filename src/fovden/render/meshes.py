"""Generated triangle meshes (object space, roughly inside [-1, 1]^3, resting on y = -1).

Each generator returns a :class:`MeshData` with per-vertex normals and UVs, so textures and
smooth shading work like on Mitsuba's built-in shapes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MESH_KINDS = ("torus", "blob", "superellipsoid", "rock_slab")


@dataclass(eq=False)
class MeshData:
    """Triangle mesh: ``vertices`` (V, 3) float32, ``faces`` (F, 3) uint32, ``normals`` (V, 3), ``uvs`` (V, 2)."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray

    def transformed(self, m: np.ndarray) -> "MeshData":
        """This mesh under the 4x4 affine ``m`` (normals by the inverse transpose, renormalised)."""
        v = self.vertices @ m[:3, :3].T + m[:3, 3]
        n = self.normals @ np.linalg.inv(m[:3, :3])      # == (inv(M)^T n^T)^T
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        return MeshData(v.astype(np.float32), self.faces, n.astype(np.float32), self.uvs)


def vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V, 3) of the triangles ``f`` over ``v``."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _grid_faces(nu: int, nv: int) -> np.ndarray:
    """Two triangles per cell of an (nv+1) x (nu+1) vertex grid (row-major), counter-clockwise."""
    i, j = np.meshgrid(np.arange(nv), np.arange(nu), indexing="ij")
    a = i * (nu + 1) + j
    b, c, d = a + 1, a + nu + 1, a + nu + 2
    return np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3),
                           np.stack([b, c, d], -1).reshape(-1, 3)]).astype(np.uint32)


def _parametric(fn, nu: int, nv: int) -> MeshData:
    """Mesh of a parametric surface ``fn(u, v) -> (..., 3)`` over [0, 1]^2 with uv = (u, v)."""
    u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1))
    verts = fn(u, v).reshape(-1, 3)
    faces = _grid_faces(nu, nv)
    normals = vertex_normals(verts, faces)
    if np.sum(normals * (verts - verts.mean(0))) < 0:   # make normals point outwards
        faces, normals = faces[:, ::-1].copy(), -normals
    uvs = np.stack([u.ravel(), v.ravel()], -1)
    return _rest_on_floor(MeshData(verts.astype(np.float32), faces, normals.astype(np.float32),
                                   uvs.astype(np.float32)))


def _rest_on_floor(m: MeshData) -> MeshData:
    """Scale into [-1, 1]^3 (uniformly) and shift so the lowest point is at y = -1."""
    v = m.vertices - (m.vertices.max(0) + m.vertices.min(0)) / 2
    v = v / np.abs(v).max()
    v[:, 1] += -1.0 - v[:, 1].min()
    return MeshData(v.astype(np.float32), m.faces, m.normals, m.uvs)


def torus(major: float = 0.7, minor: float = 0.3, res: int = 48) -> MeshData:
    """A torus around the y axis."""
    def fn(u, v):
        a, b = 2 * np.pi * u, 2 * np.pi * v
        r = major + minor * np.cos(b)
        return np.stack([r * np.cos(a), minor * np.sin(b), -r * np.sin(a)], -1)
    return _parametric(fn, res, res // 2)


def blob(rng: np.random.Generator, res: int = 48, bumps: int = 4, amplitude: float = 0.25) -> MeshData:
    """A sphere with its radius modulated by a few random low-frequency waves."""
    freqs = rng.integers(1, 5, size=(bumps, 3))
    phases = rng.uniform(0, 2 * np.pi, size=(bumps, 3))
    amps = rng.uniform(0.3, 1.0, bumps) * amplitude / bumps

    def fn(u, v):
        th, ph = np.pi * v, 2 * np.pi * u
        d = np.stack([np.sin(th) * np.cos(ph), np.cos(th), -np.sin(th) * np.sin(ph)], -1)
        r = 1.0 + sum(a * np.prod(np.sin(f * d * 2 + p), axis=-1) for a, f, p in zip(amps, freqs, phases))
        return d * r[..., None]
    return _parametric(fn, res, res // 2)


def superellipsoid(e1: float, e2: float, res: int = 48) -> MeshData:
    """Barr's superellipsoid (Barr 1981) with exponents e1 (latitude), e2 (longitude): boxes to stars."""
    def spow(x, e):
        return np.sign(x) * np.abs(x) ** e

    def fn(u, v):
        th, ph = np.pi * (v - 0.5), 2 * np.pi * u
        return np.stack([spow(np.cos(th), e1) * spow(np.cos(ph), e2), spow(np.sin(th), e1),
                         -spow(np.cos(th), e1) * spow(np.sin(ph), e2)], -1)
    return _parametric(fn, res, res // 2)


def rock_slab(rng: np.random.Generator, res: int = 40) -> MeshData:
    """A noisy height field patch (a rock slab / terrain piece), 2 x 2 wide, up to 0.6 high."""
    from .textures import periodic_noise

    h = periodic_noise(res + 1, rng, base_cells=2, octaves=4)
    h = 0.6 * h * np.outer(np.sin(np.linspace(0, np.pi, res + 1)), np.sin(np.linspace(0, np.pi, res + 1))) ** 0.3

    def fn(u, v):
        return np.stack([2 * u - 1, h, 2 * v - 1], -1)
    return _parametric(fn, res, res)


def random_mesh(rng: np.random.Generator) -> tuple[str, MeshData]:
    """One of :data:`MESH_KINDS` with random parameters; returns ``(kind, mesh)``."""
    kind = MESH_KINDS[rng.integers(len(MESH_KINDS))]
    if kind == "torus":
        return kind, torus(0.7, float(rng.uniform(0.15, 0.35)))
    if kind == "blob":
        return kind, blob(rng)
    if kind == "superellipsoid":
        return kind, superellipsoid(float(rng.uniform(0.2, 2.0)), float(rng.uniform(0.2, 2.0)))
    return kind, rock_slab(rng)
