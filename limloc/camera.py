"""Camera models and poses: the one place where conventions live.

Conventions (pinned by tests/test_conventions.py):

* Poses are ``cam_from_world`` everywhere in the code (COLMAP's world-to-camera):
  ``x_cam = R @ x_world + t``. Files store ``world_from_cam``; conversion happens in
  :mod:`limloc.dataset` only.
* Camera parameters are in COLMAP's order and COLMAP's pixel convention (the
  principal point is measured from the image's top-left *corner*).
* Pixel coordinates in our arrays (keypoints, virtual images) put pixel *centres* at
  integer coordinates: pixel ``(u, v)`` covers ``[u-0.5, u+0.5) x [v-0.5, v+0.5)``.
  ``Camera.project`` returns such coordinates; ``COLMAP_PIXEL_OFFSET`` (+0.5) is added
  only where COLMAP wants its own convention (pycolmap calls, model files).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from .errors import LimlocError

if TYPE_CHECKING:  # imported where used: a build's worker processes never need it
    import pycolmap

# Our pixel centre u maps to COLMAP's u + 0.5.
COLMAP_PIXEL_OFFSET = 0.5

# Largest image side COLMAP can store (int32).
MAX_SIZE = 2**31 - 1
# Camera depth in metres a projected point must exceed (in front of the camera).
MIN_DEPTH = 1e-9

# COLMAP model name -> number of parameters.
CAMERA_MODELS: dict[str, int] = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 4,
    "RADIAL": 5,
    "OPENCV": 8,
    "OPENCV_FISHEYE": 8,
    "FULL_OPENCV": 12,
    "FOV": 5,
    "SIMPLE_RADIAL_FISHEYE": 4,
    "RADIAL_FISHEYE": 5,
    "THIN_PRISM_FISHEYE": 12,
}
# Models whose first parameter is one focal length, then cx, cy (the rest: fx, fy, cx, cy, ...).
SINGLE_FOCAL_MODELS = ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE")


@dataclass(frozen=True)
class Camera:
    """A camera model by COLMAP name with COLMAP-ordered parameters."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def __post_init__(self):
        if self.model not in CAMERA_MODELS:
            raise LimlocError(
                f"unknown camera model {self.model!r} (expected one of {', '.join(CAMERA_MODELS)})"
            )
        n = CAMERA_MODELS[self.model]
        if len(self.params) != n:
            raise LimlocError(f"camera model {self.model} needs {n} params, got {len(self.params)}")
        try:
            params = tuple(float(p) for p in self.params)
        except (TypeError, ValueError, OverflowError) as e:
            raise LimlocError(f"camera params must be numbers ({e})") from e
        if not all(math.isfinite(p) for p in params):
            raise LimlocError(f"camera params must be finite, got {list(params)}")
        try:
            width, height = int(self.width), int(self.height)
        except (TypeError, ValueError, OverflowError) as e:
            raise LimlocError(f"camera size must be integers ({e})") from e
        if not (0 < width <= MAX_SIZE and 0 < height <= MAX_SIZE):
            raise LimlocError(f"camera size must be in 1..{MAX_SIZE}, got {width}x{height}")
        object.__setattr__(self, "params", params)
        object.__setattr__(self, "width", width)
        object.__setattr__(self, "height", height)
        if self.focal_lengths[0] <= 0 or self.focal_lengths[1] <= 0:
            raise LimlocError(f"camera focal length must be positive, got {self.focal_lengths}")

    @property
    def focal_lengths(self) -> tuple[float, float]:
        p = self.params
        if self.model in SINGLE_FOCAL_MODELS:
            return (p[0], p[0])
        return (p[0], p[1])

    @property
    def size(self) -> tuple[int, int]:
        """(W, H)."""
        return (self.width, self.height)

    @cached_property
    def colmap(self) -> pycolmap.Camera:
        import pycolmap

        return pycolmap.Camera(
            model=self.model, width=self.width, height=self.height, params=list(self.params)
        )

    @property
    def is_pinhole(self) -> bool:
        return self.model in ("SIMPLE_PINHOLE", "PINHOLE")

    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix in *our* pixel convention (centres at integers)."""
        fx, fy = self.focal_lengths
        cx, cy = self.params[1:3] if self.model in SINGLE_FOCAL_MODELS else self.params[2:4]
        return np.array(
            [[fx, 0, cx - COLMAP_PIXEL_OFFSET], [0, fy, cy - COLMAP_PIXEL_OFFSET], [0, 0, 1.0]]
        )

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project camera-frame points to pixels.

        Args:
            points_cam: (N, 3) points in the camera frame.
        Returns:
            uv: (N, 2) float64 pixel coordinates, centres at integers (NaN where invalid).
            valid: (N,) bool, in front of the camera (z > 0) and finite.
        """
        pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        front = pts[:, 2] > MIN_DEPTH
        if self.is_pinhole:
            # Every point through the formula, then NaN behind the camera: no masked copies.
            uv = np.stack(self.pinhole_uv(pts[:, 0], pts[:, 1], pts[:, 2]), axis=1)
            if not front.all():
                uv[~front] = np.nan
        else:
            uv = np.full((len(pts), 2), np.nan)
            if front.any():
                uv[front] = self.colmap.img_from_cam(pts[front]) - COLMAP_PIXEL_OFFSET
        return uv, projected_valid(pts[:, 2], uv)

    def pinhole_uv(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) pixel columns (centres at integers) of (N,) camera-frame coordinate columns, for a
        pinhole model: ``f x / z + c`` in that order of operations, the one pinhole formula
        (:meth:`project` and the frustum cull compute the same bits for the same point). No check
        of z: points behind the camera give meaningless values."""
        K = self.K()
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            u = K[0, 0] * x
            u /= z
            u += K[0, 2]
            v = K[1, 1] * y
            v /= z
            v += K[1, 2]
        return u, v

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """Rays through pixels.

        Args:
            uv: (N, 2) pixel coordinates, centres at integers.
        Returns:
            (N, 3) camera-frame directions with z = 1.
        """
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if self.is_pinhole:
            K = self.K()
            xy = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]], axis=1)
        else:
            xy = self.colmap.cam_from_img(uv + COLMAP_PIXEL_OFFSET)
        return np.concatenate([xy, np.ones((len(xy), 1))], axis=1)

    def in_image(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: pixel coordinates (centres at integers) inside the image (+margin px); False
        for NaN or infinite ones (every comparison with NaN is False)."""
        u, v = uv[:, 0], uv[:, 1]
        return (
            (u >= -0.5 - margin)
            & (u < self.width - 0.5 + margin)
            & (v >= -0.5 - margin)
            & (v < self.height - 0.5 + margin)
        )

    def to_json(self) -> dict:
        return {"model": self.model, "width": self.width, "height": self.height, "params": list(self.params)}

    @staticmethod
    def from_colmap(cam: pycolmap.Camera) -> "Camera":
        return Camera(cam.model.name, int(cam.width), int(cam.height), tuple(float(p) for p in cam.params))


def projected_valid(z: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N,) bool: the points of camera depths z (N,) whose pixels uv (N, 2) :meth:`Camera.project`
    calls valid: in front of the camera (z > MIN_DEPTH) and finite."""
    return (z > MIN_DEPTH) & np.isfinite(uv[:, 0]) & np.isfinite(uv[:, 1])


# Points per step of Pose.transform.
TRANSFORM_CHUNK = 1 << 15


def rigid_row(cols, R: np.ndarray, t: np.ndarray, k: int) -> np.ndarray:
    """Row k of ``R @ p + t`` for points given as their three coordinate columns (each (N,)
    float64): ``((x R[k, 0] + y R[k, 1]) + z R[k, 2]) + t[k]`` in that order. The one arithmetic
    of a rigid transform: :meth:`Pose.transform` and the frustum cull compute the same bits for
    the same point."""
    r = cols[0] * R[k, 0]
    r += cols[1] * R[k, 1]
    r += cols[2] * R[k, 2]
    r += t[k]
    return r


def matvec3(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(3,) ``A @ v`` for a (3, 3) A, summed as :func:`rigid_row` sums: ``(a0 v0 + a1 v1) + a2 v2``.

    Not ``@``: BLAS and numpy's own loops round differently with the arrays' memory layout (a
    pose read from a file holds a strided view of its matrix, its copy in a build's worker a
    contiguous array: ``-R.T @ t`` came out one ulp apart), and a pose's inverse feeds the refined
    points, whose 1 nm rounding turned that ulp into a different map.
    """
    A, v = np.asarray(A, np.float64), np.asarray(v, np.float64)
    return (A[:, 0] * v[0] + A[:, 1] * v[1]) + A[:, 2] * v[2]


def matmul3(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(3, 3) ``A @ B`` in :func:`matvec3`'s arithmetic, element by element."""
    A, B = np.asarray(A, np.float64), np.asarray(B, np.float64)
    return (A[:, 0, None] * B[0] + A[:, 1, None] * B[1]) + A[:, 2, None] * B[2]


@dataclass(frozen=True)
class Pose:
    """A rigid transform ``cam_from_world``: ``x_cam = R @ x_world + t``."""

    R: np.ndarray = field(repr=False)
    t: np.ndarray = field(repr=False)

    def __post_init__(self):
        R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        t = np.asarray(self.t, dtype=np.float64).reshape(3)
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    @staticmethod
    def identity() -> "Pose":
        return Pose(np.eye(3), np.zeros(3))

    @staticmethod
    def from_matrix(T: np.ndarray) -> "Pose":
        T = np.asarray(T, dtype=np.float64)
        return Pose(T[:3, :3], T[:3, 3])

    @staticmethod
    def from_world_from_cam(T: np.ndarray) -> "Pose":
        """The file convention (camera-to-world) to ours."""
        return Pose.from_matrix(T).inverse()

    def matrix(self) -> np.ndarray:
        """(4, 4) cam_from_world."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    def world_from_cam(self) -> np.ndarray:
        """(4, 4) camera-to-world, the file convention."""
        return self.inverse().matrix()

    def inverse(self) -> "Pose":
        return Pose(self.R.T, -matvec3(self.R.T, self.t))

    def __matmul__(self, other: "Pose") -> "Pose":
        return Pose(matmul3(self.R, other.R), matvec3(self.R, other.t) + self.t)

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return -matvec3(self.R.T, self.t)

    @property
    def viewing_direction(self) -> np.ndarray:
        """(3,) optical axis (+z of the camera) in world coordinates."""
        return self.R[2].copy()

    def transform(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 3) camera-frame points (:func:`rigid_row`'s arithmetic)."""
        p = np.asarray(points_world, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {p.shape}")
        out = np.empty((len(p), 3))
        # In steps whose temporaries stay in the CPU cache; elementwise, so no BLAS threads.
        for s in range(0, len(p), TRANSFORM_CHUNK):
            c = p[s:s + TRANSFORM_CHUNK]
            cols = (c[:, 0], c[:, 1], c[:, 2])
            for k in range(3):
                out[s:s + TRANSFORM_CHUNK, k] = rigid_row(cols, self.R, self.t, k)
        return out

    def to_rigid3d(self) -> pycolmap.Rigid3d:
        import pycolmap

        return pycolmap.Rigid3d(self.matrix()[:3, :])

    @staticmethod
    def from_rigid3d(r: pycolmap.Rigid3d) -> "Pose":
        return Pose.from_matrix(np.asarray(r.matrix()))

    def qvec_wxyz(self) -> np.ndarray:
        """(4,) rotation quaternion (w, x, y, z), hloc's results order."""
        q = np.asarray(self.to_rigid3d().rotation.quat)  # pycolmap: (x, y, z, w)
        return np.array([q[3], q[0], q[1], q[2]])

    @staticmethod
    def from_qvec_wxyz(q_wxyz, t) -> "Pose":
        """From a (4,) quaternion (w, x, y, z), normalised here, and a (3,) translation."""
        import pycolmap

        w, x, y, z = (float(v) for v in q_wxyz)
        q = np.array([x, y, z, w])
        R = pycolmap.Rotation3d(q / np.linalg.norm(q)).matrix()
        return Pose(np.asarray(R), np.asarray(t, np.float64))


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle of R_est @ R_gt^T in degrees."""
    c = (np.trace(R_est @ R_gt.T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def pose_error(est: Pose, gt: Pose) -> tuple[float, float]:
    """(translation error of the camera centre in metres, rotation error in degrees)."""
    return float(np.linalg.norm(est.center - gt.center)), rotation_error_deg(est.R, gt.R)
