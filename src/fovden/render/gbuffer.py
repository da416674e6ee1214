"""Noise-free G-buffer and backward motion vectors from one primary ray per pixel centre.

The primary rays come from Mitsuba's ``aov`` integrator with a ``stratified`` sampler of one
un-jittered sample per pixel (its sample sits exactly at the pixel centre) and a box pixel filter
of radius 0.5, so each pixel holds the value of exactly one ray through (i + 0.5, j + 0.5). The
AOVs used are ``albedo`` (BSDF diffuse reflectance at the hit's UV), ``sh_normal`` and
``position`` (world space), ``shape_index`` (Dr.Jit's registry id of the hit shape) and
``depth`` (distance along the ray; 0 where the ray escapes).

Conversions done here, in numpy (all arrays HWC float32, pixel (0, 0) top-left):

* normal: world -> camera space, OpenGL convention (+X right, +Y up, +Z towards the viewer),
  flipped to face the camera; 0 where the ray escapes.
* depth: linear depth along the view axis, ``-z_camera`` of the hit, 0 where the ray escapes.
* albedo: per-shape overrides for BSDFs without a diffuse part (format doc), 0 where escaped.
* motion (backward, pixels): the hit point p_t of the object k is carried to the previous frame
  by that object's rigid motion, ``p_{t-1} = M_k(t-1) M_k(t)^-1 p_t``, and projected by the previous
  camera; escaped rays project their direction (rotation only: a point at infinity).
  ``motion = project_{t-1}(p_{t-1}) - (x + 0.5, y + 0.5)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .animation import GL_TO_MITSUBA, PinholeCamera

AOVS = "albedo:albedo,nrm:sh_normal,pos:position,sid:shape_index,dist:depth"


@dataclass
class RawGBuffer:
    """What the AOV pass returns, world space, (H, W, C) float32 (``shape_id`` int64, ``hit`` bool)."""

    albedo: np.ndarray
    normal_world: np.ndarray
    position: np.ndarray
    shape_id: np.ndarray
    hit: np.ndarray


def film_dict(width: int, height: int) -> dict:
    """``hdrfilm`` with a box filter of radius 0.5 (each sample lands in exactly one pixel)."""
    return {"type": "hdrfilm", "width": int(width), "height": int(height), "rfilter": {"type": "box"},
            "pixel_format": "rgb", "component_format": "float32", "sample_border": False}


def sensor_dict(camera: PinholeCamera, sampler: dict) -> dict:
    """A Mitsuba ``perspective`` sensor for ``camera`` (its OpenGL pose converted to Mitsuba's axes)."""
    import mitsuba as mi

    to_world = camera.camera_to_world @ GL_TO_MITSUBA
    return {"type": "perspective", "fov": float(camera.fov_x_deg), "fov_axis": "x",
            "near_clip": 1e-3, "far_clip": 1e5,
            "to_world": mi.ScalarTransform4f(to_world.tolist()),
            "film": film_dict(camera.width, camera.height), "sampler": sampler}


def gbuffer_sensor(camera: PinholeCamera):
    """The pixel-centre sensor: ``stratified`` sampler, 1 spp, ``jitter = false``."""
    import mitsuba as mi

    return mi.load_dict(sensor_dict(camera, {"type": "stratified", "sample_count": 1, "jitter": False}))


def aov_integrator():
    import mitsuba as mi

    return mi.load_dict({"type": "aov", "aovs": AOVS})


def render_raw(scene, sensor, integrator) -> RawGBuffer:
    """Run the AOV pass. ``integrator`` from :func:`aov_integrator`, ``sensor`` from :func:`gbuffer_sensor`."""
    import mitsuba as mi

    img = np.array(mi.render(scene, sensor=sensor, integrator=integrator, spp=1, seed=0), dtype=np.float32)
    hit = img[..., 10] > 0
    return RawGBuffer(albedo=img[..., 0:3], normal_world=img[..., 3:6], position=img[..., 6:9],
                      shape_id=np.rint(img[..., 9]).astype(np.int64), hit=hit)


def shape_ids(scene, raw: RawGBuffer | None = None, camera: PinholeCamera | None = None) -> dict[str, int]:
    """Map each shape's name (its dict key / XML id) to the id the ``shape_index`` AOV reports.

    JIT variants: the AOV is the shape's Dr.Jit registry id, read from ``scene.shapes_dr()``.
    Scalar variants have no such array; there one pixel-centre ray per distinct id of ``raw`` is
    traced with ``scene.ray_intersect`` to see which shape it hits.
    """
    import drjit as dr
    import mitsuba as mi

    shapes = scene.shapes()
    if mi.variant().startswith(("llvm", "cuda")):
        ids = np.array(dr.reinterpret_array(mi.UInt32, scene.shapes_dr()), dtype=np.int64)
        return {s.id(): int(i) for s, i in zip(shapes, ids)}
    if raw is None or camera is None:
        raise ValueError("scalar variants need the raw G-buffer and camera to identify shapes")
    out: dict[str, int] = {}
    dirs = camera.pixel_directions()
    o = camera.origin
    for sid in np.unique(raw.shape_id[raw.hit]):
        j, i = np.argwhere(raw.hit & (raw.shape_id == sid))[0]
        ray = mi.Ray3f(mi.Point3f(*map(float, o)), mi.Vector3f(*map(float, dirs[j, i])))
        si = scene.ray_intersect(ray)
        if si.is_valid() and si.shape is not None:
            out[si.shape.id()] = int(sid)
    return out


def _lookup(ids: np.ndarray, table: dict[int, np.ndarray], default: np.ndarray) -> np.ndarray:
    """Per-pixel values (H, W, C) of ``table[id]`` (``default`` for ids not in the table)."""
    keys = np.array(sorted(table), dtype=np.int64)
    out = np.broadcast_to(default, ids.shape + default.shape[-1:]).astype(np.float64).copy()
    if len(keys) == 0:
        return out
    vals = np.stack([np.asarray(table[k], dtype=np.float64) for k in keys])
    pos = np.clip(np.searchsorted(keys, ids), 0, len(keys) - 1)
    found = keys[pos] == ids
    out[found] = vals[pos[found]]
    return out


def finish_gbuffer(raw: RawGBuffer, camera: PinholeCamera,
                   albedo_overrides: dict[int, tuple[float, float, float]]) -> dict[str, np.ndarray]:
    """Format-doc ``albedo`` (H, W, 3), ``normal`` (H, W, 3, camera space, OpenGL, facing the camera)
    and ``depth`` (H, W, 1, linear view depth) from the raw AOVs; all 0 where the ray escapes."""
    hit = raw.hit[..., None]
    albedo = raw.albedo.astype(np.float64)
    if albedo_overrides:
        override = _lookup(raw.shape_id, {k: np.asarray(v, float) for k, v in albedo_overrides.items()},
                           np.full(3, np.nan))
        has = np.isfinite(override[..., 0:1])
        albedo = np.where(has, override, albedo)
    albedo = np.where(hit, np.clip(albedo, 0.0, 1.0), 0.0)

    n_cam = camera.to_camera(raw.normal_world.astype(np.float64), w=0.0)
    p_cam = camera.to_camera(raw.position.astype(np.float64), w=1.0)
    facing = np.sum(n_cam * p_cam, axis=-1, keepdims=True) > 0   # normal points away from the viewer
    n_cam = np.where(facing, -n_cam, n_cam)
    n_cam /= np.maximum(np.linalg.norm(n_cam, axis=-1, keepdims=True), 1e-12)
    normal = np.where(hit, n_cam, 0.0)
    depth = np.where(hit, -p_cam[..., 2:3], 0.0)
    return {"albedo": albedo.astype(np.float32), "normal": normal.astype(np.float32),
            "depth": depth.astype(np.float32)}


def motion_vectors(raw: RawGBuffer, camera: PinholeCamera, prev_camera: PinholeCamera,
                   relative_motion: dict[int, np.ndarray]) -> np.ndarray:
    """Backward motion (H, W, 2) float32 in pixels (x right, y down); see the module docstring.

    Args:
        raw: this frame's AOVs.
        camera, prev_camera: this and the previous frame's cameras (same size).
        relative_motion: shape id -> 4x4 ``M(t-1) @ inv(M(t))`` for shapes that moved; others are static.

    Pixels whose previous position is behind the previous camera get motion 0 (no history).
    """
    h, w = raw.hit.shape
    p = raw.position.astype(np.float64)
    if relative_motion:
        ids = raw.shape_id
        for sid, m in relative_motion.items():
            sel = raw.hit & (ids == sid)
            if sel.any():
                p[sel] = p[sel] @ m[:3, :3].T + m[:3, 3]
    uv_hit, ok_hit = prev_camera.project(p, w=1.0)
    uv_sky, ok_sky = prev_camera.project(camera.pixel_directions(), w=0.0)
    uv = np.where(raw.hit[..., None], uv_hit, uv_sky)
    ok = np.where(raw.hit, ok_hit, ok_sky)
    ys, xs = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    motion = uv - np.stack([xs, ys], axis=-1)
    motion = np.where(ok[..., None] & np.isfinite(motion), motion, 0.0)
    return motion.astype(np.float32)
