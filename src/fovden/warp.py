"""Reprojection: backward warping by screen-space motion vectors, and history validity.

Convention (``docs/sequence-format.md``): ``motion`` is **backward** and in pixels. The
surface seen at the centre of pixel (x, y), i.e. at continuous position (x + 0.5, y + 0.5),
was at (x + 0.5 + motion.X, y + 0.5 + motion.Y) in the previous frame; x right, y down.
Backward warping therefore *gathers* the previous frame at that position, bilinearly
(``grid_sample`` with ``align_corners=False``, whose normalised coordinate -1 is the left
edge of pixel 0 and +1 the right edge of pixel W-1).

Every function is a pure, differentiable tensor function on float32 NCHW tensors and runs
on any device.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: History is rejected where the relative depth change exceeds this (|d_prev - d| / d).
DEPTH_REL_TOL = 0.1
#: ... or where the cosine between previous and current camera-space normals is below this.
#: Camera-space normals rotate with the camera, so this is loose (about 37 degrees).
NORMAL_COS_TOL = 0.8


def _sample_grid(motion: torch.Tensor) -> torch.Tensor:
    """Normalised ``grid_sample`` grid (N, H, W, 2) for the previous-frame positions.

    Args:
        motion: (N, 2, H, W) backward motion in pixels.
    """
    n, _, h, w = motion.shape
    ys, xs = torch.meshgrid(
        torch.arange(h, device=motion.device, dtype=motion.dtype),
        torch.arange(w, device=motion.device, dtype=motion.dtype),
        indexing="ij",
    )
    px = xs + 0.5 + motion[:, 0]  # (N, H, W) continuous x in the previous frame
    py = ys + 0.5 + motion[:, 1]
    gx = px * (2.0 / w) - 1.0
    gy = py * (2.0 / h) - 1.0
    return torch.stack((gx, gy), dim=-1)


def backward_warp(image: torch.Tensor, motion: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """Gather the previous frame's ``image`` at each pixel's previous position.

    Args:
        image: (N, C, H, W) previous-frame quantity (any channels, any colour space).
        motion: (N, 2, H, W) backward motion in pixels of the *current* frame.
        mode: ``"bilinear"`` (default) or ``"nearest"``.

    Returns:
        (N, C, H, W) warped image; samples that fall off-screen take the nearest border
        value (``padding_mode="border"``) and are flagged by :func:`in_bounds_mask`.
    """
    if image.shape[-2:] != motion.shape[-2:] or motion.shape[1] != 2:
        raise ValueError(f"backward_warp: image {tuple(image.shape)} and motion {tuple(motion.shape)} do not match")
    grid = _sample_grid(motion.to(image.dtype))
    return F.grid_sample(image, grid, mode=mode, padding_mode="border", align_corners=False)


def in_bounds_mask(motion: torch.Tensor) -> torch.Tensor:
    """(N, 1, H, W) float mask: 1 where the previous position lies inside the previous frame."""
    n, _, h, w = motion.shape
    ys, xs = torch.meshgrid(
        torch.arange(h, device=motion.device, dtype=motion.dtype),
        torch.arange(w, device=motion.device, dtype=motion.dtype),
        indexing="ij",
    )
    px = xs + 0.5 + motion[:, 0]
    py = ys + 0.5 + motion[:, 1]
    ok = (px >= 0) & (px <= w) & (py >= 0) & (py <= h)
    return ok.unsqueeze(1).to(motion.dtype)


def validity_mask(
    motion: torch.Tensor,
    depth: torch.Tensor,
    normal: torch.Tensor,
    prev_depth: torch.Tensor,
    prev_normal: torch.Tensor,
    depth_tol: float = DEPTH_REL_TOL,
    normal_cos: float = NORMAL_COS_TOL,
) -> torch.Tensor:
    """Where the warped history can be trusted: on screen, and the same surface as before.

    A pixel is valid when its previous position is on screen and the previous G-buffer
    warped there agrees with the current one (the usual geometric disocclusion test of
    temporal reprojection, e.g. SVGF, Schied et al. 2017, Sec. 4.1): relative depth change
    below ``depth_tol`` and normals within ``acos(normal_cos)``. Pixels whose ray escaped
    (depth 0) are valid only if the previous sample escaped too. Bilinear warping mixes
    depths across silhouettes, so edges of moved objects are rejected as well.

    Args:
        motion: (N, 2, H, W) backward motion in pixels.
        depth, prev_depth: (N, 1, H, W) linear view depth, 0 = escaped.
        normal, prev_normal: (N, 3, H, W) camera-space unit normals, 0 = escaped.

    Returns:
        (N, 1, H, W) float32 mask in {0, 1} (not differentiable; it is a decision).
    """
    with torch.no_grad():
        warped_depth = backward_warp(prev_depth, motion)
        warped_normal = backward_warp(prev_normal, motion)
        escaped = depth <= 0
        # bilinear depth is exactly 0 only if all taps escaped; any mix counts as a hit-vs-miss change
        prev_escaped = warped_depth <= 0
        rel = (warped_depth - depth).abs() / depth.clamp_min(1e-6)
        cos = (warped_normal * normal).sum(1, keepdim=True) / (
            warped_normal.norm(dim=1, keepdim=True) * normal.norm(dim=1, keepdim=True)
        ).clamp_min(1e-6)
        surface_ok = (~escaped) & (~prev_escaped) & (rel < depth_tol) & (cos > normal_cos)
        sky_ok = escaped & (warped_depth <= 0)
        valid = (surface_ok | sky_ok).to(depth.dtype) * in_bounds_mask(motion)
    return valid
