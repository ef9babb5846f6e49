"""LiDAR virtual images: the visible points projected into a reference camera (paper section 3.3).

Each pixel keeps the nearest (smallest camera z) of the points that fall into it, so the virtual
image overlays the reference image exactly and keypoints can take 3D points by pixel position.
Pixel ``(u, v)`` covers ``[u-0.5, u+0.5) x [v-0.5, v+0.5)`` (centres at integers): a point
projecting to ``(u, v)`` lands in ``index[floor(v + 0.5), floor(u + 0.5)]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera, Pose
from .errors import LimlocError


@dataclass(frozen=True)
class VirtualImage:
    """index: (H, W) int64 cloud index of the nearest point, -1 empty.
    depth: (H, W) float32 camera z of that point, 0 empty."""

    index: np.ndarray
    depth: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return self.index.shape

    @property
    def occupied(self) -> np.ndarray:
        """(H, W) bool."""
        return self.index >= 0


def pixel_of(uv: np.ndarray) -> np.ndarray:
    """(N, 2) float pixel coordinates (centres at integers) -> (N, 2) int64 pixel (column, row)."""
    return np.floor(np.asarray(uv, dtype=np.float64) + 0.5).astype(np.int64)


def zbuffer_pixels(pix: np.ndarray, depth: np.ndarray, ids: np.ndarray, width: int, height: int):
    """Nearest point per pixel.

    Args:
        pix: (K, 2) int64 pixel (column, row), all inside the image.
        depth: (K,) float64 depth; ids: (K,) int64 point ids.
    Returns:
        index (H, W) int64 (-1 empty), depth (H, W) float32 (0 empty). Ties in depth go to the
        smallest id, so the result does not depend on input order.
    """
    lin = pix[:, 1] * width + pix[:, 0]
    zbest = np.full(width * height, np.inf)
    np.minimum.at(zbest, lin, depth)
    win = depth == zbest[lin]
    best = np.full(width * height, np.iinfo(np.int64).max)
    np.minimum.at(best, lin[win], ids[win])
    empty = best == np.iinfo(np.int64).max
    best[empty] = -1
    zbest[empty] = 0.0
    return best.reshape(height, width), zbest.astype(np.float32).reshape(height, width)


def render_virtual_image(
    xyz: np.ndarray, point_idx: np.ndarray, camera: Camera, pose: Pose
) -> VirtualImage:
    """Project the points ``xyz[point_idx]`` into the camera and z-buffer them.

    Args:
        xyz: (N, 3) world points (the whole cloud).
        point_idx: (K,) int indices into xyz of the points to draw (e.g. Visibility.visible_idx).
        camera, pose: the camera (any COLMAP model, via Camera.project) and cam_from_world pose.
    Returns:
        VirtualImage of the camera's size; points behind the camera or outside the image are dropped.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise LimlocError(f"cloud: points must have shape (N, 3), got {xyz.shape}")
    point_idx = np.asarray(point_idx).reshape(-1)
    if point_idx.size and not np.issubdtype(point_idx.dtype, np.integer):
        raise LimlocError(f"point_idx must be integer indices, got dtype {point_idx.dtype}")
    point_idx = point_idx.astype(np.int64)
    if point_idx.size and (point_idx.min() < 0 or point_idx.max() >= len(xyz)):
        raise LimlocError(f"point_idx out of range for a cloud of {len(xyz)} points")
    w, h = camera.size
    pts = pose.transform(xyz[point_idx])
    if not np.isfinite(pts).all():
        raise LimlocError("cloud: points to render contain NaN or infinite values")
    uv, ok = camera.project(pts)
    ok &= camera.in_image(np.nan_to_num(uv, nan=-1e9))
    pix = pixel_of(uv[ok])
    index, depth = zbuffer_pixels(pix, pts[ok, 2], point_idx[ok], w, h)
    return VirtualImage(index, depth)
