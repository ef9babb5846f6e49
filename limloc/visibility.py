"""Which cloud points a reference camera sees: frustum culling, then hidden point removal.

Modes (``VisibilityConfig.mode``):

* ``shell-hpr`` (default, the paper's section 3.2): camera-frame points are compressed radially
  into a spherical shell ``[s_min, s_max]`` (directions and the order of distances kept), then
  Katz et al. 2007 hidden point removal (HPR) runs with radius ``R = s_max * 10**hpr_exponent``.
* ``hpr``: Katz HPR on the uncompressed points with ``R = max distance * 10**hpr_exponent``.
* ``none``: every point in the frustum (the paper's No-HPR ablation).
* ``zbuffer``: points splatted into pixel blocks; a point is kept when its depth is within
  ``max(zbuffer_abs_tol, zbuffer_rel_tol * depth)`` of its block's nearest depth.

Shell compression maps distance ``d`` to ``a*d + b`` with ``a = (s_max - s_min)/(Pmax - Pmin)`` and
``b = s_min - a*Pmin``. The spherical flip of a compressed point with radius ``R`` is ``a`` times
the flip of the original point with radius ``R0 = (2R - b)/(2a)``, and convex hull vertex sets are
invariant under uniform scaling, so shell-HPR equals plain HPR with radius ``R0``
(tests/test_visibility.py pins this). The shell's real role is a per-camera radius that scales
with the depth range of the frustum rather than with its farthest point.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from .camera import Camera, Pose
from .cloud import validate_xyz
from .errors import LimlocError

MODES = ("shell-hpr", "hpr", "none", "zbuffer")


@dataclass(frozen=True)
class VisibilityConfig:
    """Visibility parameters.

    mode: one of MODES.
    s_min, s_max: inner and outer shell radii (shell-hpr); only their ratio matters.
    hpr_exponent: k in R = s_max * 10**k (shell-hpr) or R = max distance * 10**k (hpr); k >= 0.
    frustum_margin_px: points projecting up to this many pixels outside the image are kept
        (they take part in HPR so that image-border points have neighbours on the hull).
    near, far: camera-z clipping in metres (far None = unbounded).
    zbuffer_block_px: block size in pixels of the zbuffer mode.
    zbuffer_abs_tol, zbuffer_rel_tol: zbuffer depth tolerance max(abs, rel * nearest depth).
    """

    mode: str = "shell-hpr"
    s_min: float = 1.0
    s_max: float = 2.0
    # On 7-Scenes (1 cm cloud, benchmarks/visibility_sweep.py) k=4.25 keeps recall above 0.7 at
    # precision ~0.2 above no HPR; k=4 trades 10 points of recall for 0.6 of precision.
    hpr_exponent: float = 4.25
    frustum_margin_px: float = 4.0
    near: float = 1e-3
    far: float | None = None
    zbuffer_block_px: int = 2
    zbuffer_abs_tol: float = 0.03
    zbuffer_rel_tol: float = 0.02

    def __post_init__(self):
        if self.mode not in MODES:
            raise LimlocError(f"visibility mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        _check_shell(self.s_min, self.s_max)
        if not np.isfinite(self.hpr_exponent) or self.hpr_exponent < 0:
            raise LimlocError(f"hpr_exponent must be finite and >= 0, got {self.hpr_exponent}")
        if not np.isfinite(self.frustum_margin_px) or self.frustum_margin_px < 0:
            raise LimlocError(f"frustum_margin_px must be >= 0, got {self.frustum_margin_px}")
        _check_clip(self.near, self.far)
        if int(self.zbuffer_block_px) != self.zbuffer_block_px or self.zbuffer_block_px < 1:
            raise LimlocError(f"zbuffer_block_px must be a positive integer, got {self.zbuffer_block_px}")
        for name in ("zbuffer_abs_tol", "zbuffer_rel_tol"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise LimlocError(f"{name} must be finite and >= 0, got {v}")


@dataclass(frozen=True)
class Visibility:
    """Result of :func:`compute_visibility` for one camera.

    frustum_idx: (M,) int64 cloud indices of the points in the frustum.
    visible: (M,) bool, per frustum point.
    shelled: (M, 3) float32 shell-compressed camera-frame points (shell-hpr only, else None).
    timings: seconds per step ("cull", "shell", "hpr", "zbuffer", "total").
    """

    frustum_idx: np.ndarray
    visible: np.ndarray
    shelled: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def visible_idx(self) -> np.ndarray:
        """(K,) int64 cloud indices of the visible points."""
        return self.frustum_idx[self.visible]


def _check_shell(s_min: float, s_max: float) -> None:
    if not (np.isfinite(s_min) and np.isfinite(s_max)) or s_min <= 0 or s_max <= s_min:
        raise LimlocError(f"shell radii need 0 < s_min < s_max, got s_min={s_min}, s_max={s_max}")


def _check_clip(near: float, far: float | None) -> None:
    if not np.isfinite(near) or near <= 0:
        raise LimlocError(f"near must be finite and > 0, got {near}")
    if far is not None and (not np.isfinite(far) or far <= near):
        raise LimlocError(f"far must be finite and > near ({near}), got {far}")


def frustum_cull(
    xyz: np.ndarray,
    camera: Camera,
    pose: Pose,
    margin_px: float = 0.0,
    near: float = 1e-3,
    far: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Points that project into the image (any camera model, via Camera.project).

    Args:
        xyz: (N, 3) world points.
        camera, pose: the camera and its cam_from_world pose.
        margin_px: keep points up to this many pixels outside the image.
        near, far: camera-z clipping in metres (far None = unbounded).
    Returns:
        idx: (M,) int64 indices into xyz, ascending.
        points_cam: (M, 3) float64 camera-frame points.
    """
    xyz = validate_xyz(xyz, "cloud")
    _check_clip(near, far)
    if not np.isfinite(margin_px) or margin_px < 0:
        raise LimlocError(f"frustum margin must be >= 0 px, got {margin_px}")
    pts = pose.transform(xyz)
    keep = pts[:, 2] > near
    if far is not None:
        keep &= pts[:, 2] < far
    idx = np.flatnonzero(keep)
    pts = pts[idx]
    uv, ok = camera.project(pts)
    ok &= camera.in_image(np.nan_to_num(uv, nan=-1e9), margin_px)
    return idx[ok].astype(np.int64), pts[ok]


def shell_compress(points_cam: np.ndarray, s_min: float, s_max: float) -> np.ndarray:
    """Radially remap distances from [Pmin, Pmax] to the shell [s_min, s_max] (paper eq. 3-4).

    Pmin/Pmax are the min/max distance over the points with non-zero distance. Directions are
    kept; points at the origin stay there; if all distances are equal every point lands on s_min.

    Args:
        points_cam: (M, 3) camera-frame points.
    Returns:
        (M, 3) float64 compressed points.
    """
    _check_shell(s_min, s_max)
    p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    d = np.linalg.norm(p, axis=1)
    out = np.zeros_like(p)
    ok = d > 0
    if not ok.any():
        return out
    dmin, dmax = d[ok].min(), d[ok].max()
    span = dmax - dmin
    a = (s_max - s_min) / span if span > 0 else 0.0
    comp = (d[ok] - dmin) * a + s_min
    out[ok] = p[ok] * (comp / d[ok])[:, None]
    return out


def katz_hpr(points: np.ndarray, radius: float) -> np.ndarray:
    """Katz et al. 2007 hidden point removal from a viewpoint at the origin.

    Spherical flip ``p_hat = p + 2 (R - |p|) p / |p|``; a point is visible when its flipped version
    is a vertex of the convex hull of the flipped points and the origin.

    Defined edge cases: points at the origin (no direction) are not visible. Flat input is solved
    in its own dimension (points on a plane through the origin: 2D hull in that plane; points on
    one line through the origin: the nearest on each side). Where Qhull fails even with joggling
    ("QJ"), every usable point is reported visible.

    Args:
        points: (M, 3) viewpoint-centred points.
        radius: flip radius R, at least the largest distance.
    Returns:
        (M,) bool visible.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(p).all():
        raise LimlocError("hpr: points contain NaN or infinite values")
    d = np.linalg.norm(p, axis=1)
    visible = np.zeros(len(p), dtype=bool)
    ok = np.flatnonzero(d > 0)
    if len(ok) == 0:
        return visible
    # Relative slack: shell compression puts the farthest point at s_max up to round-off.
    if not np.isfinite(radius) or radius < d.max() * (1 - 1e-9):
        raise LimlocError(f"hpr radius must be >= the largest distance {d.max():.6g}, got {radius}")
    # Flip divided by R: a uniform scale that leaves hull vertices unchanged and keeps coordinates O(1).
    dk = d[ok]
    flipped = p[ok] * ((2.0 - dk / radius) / dk)[:, None]
    hull_pts = np.vstack([flipped, np.zeros((1, 3))])
    vertices = _hull_vertices(hull_pts)
    if vertices is None:
        visible[ok] = True
        return visible
    vertices = vertices[vertices < len(ok)]
    visible[ok[vertices]] = True
    return visible


def _hull_vertices(points: np.ndarray) -> np.ndarray | None:
    """(K,) vertex indices of the convex hull of points that include the origin.

    Flat input is handled in its own dimension: points spanning only a plane through the origin
    get a 2D hull in that plane, points on a line through the origin keep its two extremes.
    Returns None when Qhull fails even with joggling ("QJ").
    """
    _, evecs = np.linalg.eigh(points.T @ points)
    # Measure the extent along each principal axis directly (eigenvalues lose half the digits).
    extent = np.abs(points @ evecs).max(axis=0)
    rank = int((extent > 1e-9 * extent.max()).sum()) if extent.max() > 0 else 0
    if rank == 0:
        return np.zeros(0, dtype=np.int64)
    if rank == 1:
        c = points @ evecs[:, -1]
        return np.unique([np.argmin(c), np.argmax(c)])
    coords = points if rank == 3 else points @ evecs[:, -2:]
    for options in ("", "QJ"):
        try:
            return ConvexHull(coords, qhull_options=options or None).vertices
        except (QhullError, ValueError):
            continue
    return None


def zbuffer_visible(
    points_cam: np.ndarray,
    uv: np.ndarray,
    block_px: int = 2,
    abs_tol: float = 0.03,
    rel_tol: float = 0.02,
) -> np.ndarray:
    """Keep points near the nearest depth of their pixel block.

    Args:
        points_cam: (M, 3) camera-frame points (z > 0).
        uv: (M, 2) their pixel coordinates (centres at integers; may lie slightly outside the image).
        block_px: block edge in pixels.
        abs_tol, rel_tol: a point is kept when z <= zmin + max(abs_tol, rel_tol * zmin).
    Returns:
        (M,) bool visible.
    """
    z = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)[:, 2]
    if len(z) == 0:
        return np.zeros(0, dtype=bool)
    pix = np.floor(np.asarray(uv, dtype=np.float64) + 0.5).astype(np.int64)
    blk = (pix - pix.min(axis=0)) // int(block_px)
    ncol = int(blk[:, 0].max()) + 1
    key = blk[:, 1] * ncol + blk[:, 0]
    nkey = int(key.max()) + 1
    if nkey > 4 * len(key) + (1 << 20):
        # Sparse blocks (points far outside any image): compact the keys first.
        _, key = np.unique(key, return_inverse=True)
        nkey = int(key.max()) + 1
    zmin = np.full(nkey, np.inf)
    np.minimum.at(zmin, key, z)
    zn = zmin[key]
    return z <= zn + np.maximum(abs_tol, rel_tol * zn)


def hpr_radius(points_cam: np.ndarray, config: VisibilityConfig) -> float:
    """The flip radius that ``config`` uses for these camera-frame points (hpr / shell-hpr)."""
    if config.mode == "shell-hpr":
        return config.s_max * 10.0**config.hpr_exponent
    d = np.linalg.norm(np.asarray(points_cam, dtype=np.float64).reshape(-1, 3), axis=1)
    return float(d.max(initial=0.0)) * 10.0**config.hpr_exponent


def visible_in_frustum(
    points_cam: np.ndarray, camera: Camera, config: VisibilityConfig
) -> tuple[np.ndarray, np.ndarray | None, dict[str, float]]:
    """Apply ``config.mode`` to frustum points already in the camera frame.

    Args:
        points_cam: (M, 3) camera-frame points (from :func:`frustum_cull`).
        camera: the camera (zbuffer mode projects with it).
    Returns:
        visible: (M,) bool; shelled: (M, 3) float32 or None; timings in seconds.
    """
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    shelled = None
    if config.mode == "none":
        visible = np.ones(len(points_cam), dtype=bool)
    elif config.mode == "zbuffer":
        uv, _ = camera.project(points_cam)
        visible = zbuffer_visible(
            points_cam, uv, config.zbuffer_block_px, config.zbuffer_abs_tol, config.zbuffer_rel_tol
        )
        timings["zbuffer"] = time.perf_counter() - t0
    else:
        hull_input = points_cam
        if config.mode == "shell-hpr":
            hull_input = shell_compress(points_cam, config.s_min, config.s_max)
            shelled = hull_input.astype(np.float32)
            timings["shell"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        visible = katz_hpr(hull_input, hpr_radius(hull_input, config))
        timings["hpr"] = time.perf_counter() - t1
    return visible, shelled, timings


def compute_visibility(
    xyz: np.ndarray, camera: Camera, pose: Pose, config: VisibilityConfig = VisibilityConfig()
) -> Visibility:
    """Frustum-cull the cloud for one camera, then apply ``config.mode``.

    Args:
        xyz: (N, 3) world points.
        camera, pose: the camera and its cam_from_world pose.
    Returns:
        Visibility over the M frustum points.
    """
    t0 = time.perf_counter()
    idx, pts = frustum_cull(xyz, camera, pose, config.frustum_margin_px, config.near, config.far)
    t1 = time.perf_counter()
    visible, shelled, timings = visible_in_frustum(pts, camera, config)
    timings = {"cull": t1 - t0, **timings, "total": time.perf_counter() - t0}
    return Visibility(idx, visible, shelled, timings)


def visibility_ground_truth(
    points_cam: np.ndarray,
    uv: np.ndarray,
    depth_map: np.ndarray,
    abs_tol: float = 0.03,
    rel_tol: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """Which points a reference depth map says are visible.

    A point is truly visible when its camera z agrees with the depth at its pixel within
    ``max(abs_tol, rel_tol * depth)``. Points outside the image or on pixels without depth (0) are
    not valid and should be left out of precision/recall counts.

    Args:
        points_cam: (M, 3) camera-frame points.
        uv: (M, 2) their pixel coordinates (centres at integers).
        depth_map: (H, W) depth in metres, 0 = unknown.
    Returns:
        truth: (M,) bool (False where not valid).
        valid: (M,) bool.
    """
    depth_map = np.asarray(depth_map)
    if depth_map.ndim != 2:
        raise LimlocError(f"depth map must have shape (H, W), got {depth_map.shape}")
    h, w = depth_map.shape
    z = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)[:, 2]
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    pix = np.floor(np.nan_to_num(uv, nan=-1.0) + 0.5).astype(np.int64)
    inside = (pix[:, 0] >= 0) & (pix[:, 0] < w) & (pix[:, 1] >= 0) & (pix[:, 1] < h)
    ref = np.zeros(len(z))
    ref[inside] = depth_map[pix[inside, 1], pix[inside, 0]]
    valid = inside & (ref > 0) & np.isfinite(ref)
    truth = valid & (np.abs(z - ref) <= np.maximum(abs_tol, rel_tol * ref))
    return truth, valid
