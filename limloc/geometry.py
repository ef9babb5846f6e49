"""Geometry helpers: two-view epipolar verification from known poses, and the local origin that
keeps computations on far-from-origin data (projected or ECEF frames) at full precision."""

from __future__ import annotations

import numpy as np

from .camera import Camera, Pose
from .rows import bounds


def skew(v: np.ndarray) -> np.ndarray:
    """(3,) -> (3, 3) cross-product matrix."""
    x, y, z = v
    return np.array([[0, -z, y], [z, 0, -x], [-y, x, 0.0]])


def relative_pose(pose0: Pose, pose1: Pose) -> Pose:
    """cam1_from_cam0 for two cam_from_world poses."""
    return pose1 @ pose0.inverse()


def epipolar_errors_px(
    kp0: np.ndarray, kp1: np.ndarray, cam0: Camera, cam1: Camera, pose0: Pose, pose1: Pose
) -> np.ndarray:
    """Per-match epipolar error in pixels under the known relative pose.

    Sampson distance on normalised rays, scaled by the mean focal length. When the two centres
    coincide (pure rotation) the epipolar constraint is void, so the error is the transfer
    distance ``|x1 - R x0|`` instead, which is the right test for that case.

    Args:
        kp0, kp1: (K, 2) matched keypoints (pixel centres at integers) in image 0 and 1.
    Returns:
        (K,) float64 errors in pixels.
    """
    x0 = cam0.unproject(kp0)
    x1 = cam1.unproject(kp1)
    rel = relative_pose(pose0, pose1)
    focal = 0.25 * (sum(cam0.focal_lengths) + sum(cam1.focal_lengths))
    if np.linalg.norm(rel.t) < 1e-9:
        y = x0 @ rel.R.T
        y = y[:, :2] / y[:, 2:3]
        return np.linalg.norm(y - x1[:, :2], axis=1) * focal
    E = skew(rel.t / np.linalg.norm(rel.t)) @ rel.R
    Ex0 = x0 @ E.T
    Etx1 = x1 @ E
    num = np.einsum("ij,ij->i", x1, Ex0) ** 2
    den = Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300)) * focal


# A local origin sits on this grid: data within half a cell of the frame's origin keeps origin 0
# (and its arithmetic unchanged); data in a projected or ECEF frame, hundreds of km out, is
# computed relative to a nearby grid point, so float64 keeps sub-micrometre resolution.
LOCAL_ORIGIN_GRID_M = 1000.0


def local_origin(xyz: np.ndarray) -> np.ndarray:
    """(3,) float64 grid point (LOCAL_ORIGIN_GRID_M) nearest the points' bounding-box centre.

    Args:
        xyz: (N, 3) points (N may be 0: origin 0).
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if len(xyz) == 0:
        return np.zeros(3)
    lo, hi = bounds(xyz)
    centre = (lo + hi) / 2.0
    return np.round(centre / LOCAL_ORIGIN_GRID_M) * LOCAL_ORIGIN_GRID_M + 0.0  # no -0.0


def pose_in_local(pose: Pose, origin: np.ndarray) -> Pose:
    """cam_from_world -> cam_from_local for local = world - origin (x_cam = R (local + o) + t)."""
    return Pose(pose.R, pose.t + pose.R @ np.asarray(origin, dtype=np.float64))


def pose_in_world(pose: Pose, origin: np.ndarray) -> Pose:
    """The inverse of :func:`pose_in_local`."""
    return Pose(pose.R, pose.t - pose.R @ np.asarray(origin, dtype=np.float64))
