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

Fast path (``VisibilityConfig.fast``, default on, hpr and shell-hpr): Qhull's cost grows with the
hull's vertex count, about half of the frustum's points. The frustum points are split into pixel
blocks (``fast_block_px``) and, per block, into depth layers (a gap over
``max(fast_layer_abs_tol, fast_layer_rel_tol * distance)`` between consecutive distances starts a
new layer). Within a block the nearest layer hides the others (a z-buffer); across blocks Katz HPR
decides, run on the nearest point of each block only, and the nearest layer's points take their
representative's answer. On 7-Scenes this keeps the exact path's precision and raises its recall
(benchmarks/visibility_speed.py); ``fast=False`` runs the exact path.

Katz HPR on many points (:func:`katz_hpr`) skips most of Qhull's work with the same answer: the
flip radius is thousands of times the distances, so a flipped point can only be pushed off the
hull by points within a small angle of it (about 3 px on 7-Scenes); the points that no such
neighbour rises above are vertices, and Qhull runs on the neighbourhoods of the few others
(:func:`_certified_vertices`; on 7-Scenes a few hundred of the ~35k representatives, none of 67M
frustum points' answers changed over the 113 reference images).

Culling: a :class:`limloc.spatial.CloudIndex` (built once per cloud) limits the per-point test to
the cells whose boxes meet the frustum, with the same result as the brute-force test.
:func:`compute_visibility` builds one lazily for large clouds and reuses it while the same array
is passed again (:func:`remember_index` hands it one built elsewhere, e.g. a worker process's
memory-mapped copy). The cull computes each frustum point's camera coordinates and pixel once
(:class:`FrustumPoints`, returned by :func:`visibility_and_frustum` for later stages), in
cache-sized chunks.
"""

from __future__ import annotations

import time
import weakref
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from .camera import Camera, Pose, rigid_row
from .cloud import validate_xyz
from .errors import LimlocError
from .spatial import CloudIndex, build_index, cell_points, cloud_checksum, frustum_cells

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
    fast: hpr / shell-hpr run Katz on the nearest point of each pixel block, and a block's
        nearest depth layer takes its answer (module docstring); False runs it on every point.
    fast_block_px: block edge in pixels of the fast path.
    fast_layer_abs_tol, fast_layer_rel_tol: a distance gap over max(abs, rel * distance) metres
        between consecutive points of a block starts a new depth layer.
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
    # Tuned on 7-Scenes (benchmarks/visibility_speed.py): the exact path's precision at higher
    # recall, with ~35k hull points per 640x480 image instead of ~600k.
    fast: bool = True
    fast_block_px: float = 3.0
    fast_layer_abs_tol: float = 0.015
    fast_layer_rel_tol: float = 0.01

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
        for name in ("zbuffer_abs_tol", "zbuffer_rel_tol", "fast_layer_abs_tol", "fast_layer_rel_tol"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise LimlocError(f"{name} must be finite and >= 0, got {v}")
        if not isinstance(self.fast, (bool, np.bool_)):
            raise LimlocError(f"fast must be a boolean, got {self.fast!r}")
        if not np.isfinite(self.fast_block_px) or self.fast_block_px <= 0:
            raise LimlocError(f"fast_block_px must be finite and > 0, got {self.fast_block_px}")


@dataclass(frozen=True)
class Visibility:
    """Result of :func:`compute_visibility` for one camera.

    frustum_idx: (M,) int64 cloud indices of the points in the frustum.
    visible: (M,) bool, per frustum point.
    shelled: (M, 3) float32 shell-compressed camera-frame points (shell-hpr only, else None).
    timings: seconds per step ("cull", "shell", "hpr", "zbuffer", "total"; "cull" includes
        building a lazy index on a cloud's first use).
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
    index: CloudIndex | None = None,
    return_uv: bool = False,
):
    """Points that project into the image (any camera model, via Camera.project).

    Args:
        xyz: (N, 3) world points.
        camera, pose: the camera and its cam_from_world pose.
        margin_px: keep points up to this many pixels outside the image.
        near, far: camera-z clipping in metres (far None = unbounded).
        index: a :class:`limloc.spatial.CloudIndex` of xyz: only the points of cells that meet the
            frustum are tested (same result as without it).
        return_uv: also return the points' pixel coordinates.
    Returns:
        idx: (M,) int64 indices into xyz, ascending.
        points_cam: (M, 3) float64 camera-frame points.
        uv: (M, 2) float64 pixel coordinates (centres at integers), only with return_uv.
    """
    if index is None:
        xyz = validate_xyz(xyz, "cloud")
    else:
        xyz = _checked_cloud(xyz, index)
    out = _cull(xyz, index, camera, pose, margin_px, near, far)
    return out if return_uv else out[:2]


@dataclass(frozen=True)
class FrustumPoints:
    """The frustum points of one camera as columns (what the cull computed once, for later stages).

    idx: (M,) int64 ascending cloud indices.
    x, y, z: (M,) float64 camera-frame coordinates (x, y None when not asked for).
    u, v: (M,) float64 pixel coordinates (centres at integers).
    """

    idx: np.ndarray
    x: np.ndarray | None
    y: np.ndarray | None
    z: np.ndarray
    u: np.ndarray
    v: np.ndarray

    @property
    def points_cam(self) -> np.ndarray:
        """(M, 3) float64 camera-frame points."""
        return np.stack([self.x, self.y, self.z], axis=1)

    @property
    def uv(self) -> np.ndarray:
        """(M, 2) float64 pixel coordinates."""
        return np.stack([self.u, self.v], axis=1)


def _cull(xyz, index, camera, pose, margin_px, near, far):
    """frustum_cull on a validated (N, 3) float64 cloud: (idx, points_cam (M, 3), uv (M, 2))."""
    fr = _cull_columns(xyz, index, camera, pose, margin_px, near, far)
    return fr.idx, fr.points_cam, fr.uv


# Points per step of the elementwise per-point passes: their temporaries then stay in the CPU
# cache (measured: half the time of whole-array passes at 700k points).
CHUNK = 1 << 15


def _cull_columns(xyz, index, camera, pose, margin_px, near, far, need_xy: bool = True) -> FrustumPoints:
    """The frustum points of a validated (N, 3) float64 cloud (and an index checked against it)."""
    _check_clip(near, far)
    if not np.isfinite(margin_px) or margin_px < 0:
        raise LimlocError(f"frustum margin must be >= 0 px, got {margin_px}")
    if index is None:
        idx = np.arange(len(xyz), dtype=np.int64)
    else:
        idx = cell_points(index, frustum_cells(index, camera, pose, margin_px, near, far))
    n = len(idx)
    outs = [np.empty(n, np.int64)] + [np.empty(n) for _ in range(5 if need_xy else 3)]
    m = 0
    for s in range(0, n, CHUNK):
        rows = idx[s:s + CHUNK]
        # A row gather (faster than xyz[rows]); the brute-force cull's rows are a slice.
        c = xyz[s:s + CHUNK] if index is None else np.take(xyz, rows, axis=0)
        cols = _project_chunk(c, rows, camera, pose, margin_px, near, far)
        if not need_xy:
            cols = (cols[0], *cols[3:])
        k = len(cols[0])
        for out, col in zip(outs, cols):
            out[m:m + k] = col
        m += k
    outs = [o[:m] for o in outs]
    if not need_xy:
        outs = [outs[0], None, None, *outs[1:]]
    return FrustumPoints(*outs)


def _project_chunk(c, rows, camera, pose, margin_px, near, far):
    """(rows, x, y, z, u, v) of the (K, 3) world points c (cloud rows ``rows``) in the frustum."""
    # Row by row with elementwise ufuncs (camera.rigid_row: no BLAS, no einsum reduction order):
    # the indexed and brute-force culls and Pose.transform compute the same bits for a point.
    R, t = pose.R, pose.t
    cols = (c[:, 0], c[:, 1], c[:, 2])

    def row(k):
        return rigid_row(cols, R, t, k)

    z = row(2)
    keep = z > near
    if far is not None:
        keep &= z < far
    if not camera.is_pinhole:
        sel = np.flatnonzero(keep)
        rows, z = rows[sel], z[sel]
        c = c[sel]
        cols = (c[:, 0], c[:, 1], c[:, 2])
        x, y = row(0), row(1)
        uv, ok = camera.project(np.stack([x, y, z], axis=1))
        ok &= camera.in_image(uv, margin_px)
        sel = np.flatnonzero(ok)
        return rows[sel], x[sel], y[sel], z[sel], uv[sel, 0], uv[sel, 1]
    # Pinhole: project every candidate (most pass) and select once, with Camera.project's formula
    # (Camera.pinhole_uv) without its masks. Points with z <= near are dropped by keep.
    x, y = row(0), row(1)
    u, v = camera.pinhole_uv(x, y, z)
    w, h, m = camera.width, camera.height, float(margin_px)
    keep &= u >= -0.5 - m
    keep &= u < w - 0.5 + m
    keep &= v >= -0.5 - m
    keep &= v < h - 0.5 + m
    sel = np.flatnonzero(keep)
    return rows[sel], x[sel], y[sel], z[sel], u[sel], v[sel]


def _checked_cloud(xyz: np.ndarray, index: CloudIndex | None) -> np.ndarray:
    """xyz as (N, 3) float64 after one pass that finds non-finite values and checks the index."""
    return _checked_sums(xyz, index)[0]


def _checked_sums(xyz: np.ndarray, index: CloudIndex | None) -> tuple[np.ndarray, np.ndarray]:
    """(_checked_cloud's array, its (1,) checksum)."""
    arr = np.asarray(xyz)
    if arr.ndim != 2 or arr.shape[1] != 3:
        return validate_xyz(arr, "cloud"), np.zeros(1)  # raises with the shape
    arr = arr.astype(np.float64, copy=False)
    sums = cloud_checksum(arr)
    if not np.isfinite(sums).all():
        validate_xyz(arr, "cloud")  # raises naming the bad points (or passes on overflow)
    if index is not None and (len(arr) != index.n_points or not np.array_equal(sums, index.checksum)):
        index.check(arr)
    return arr, sums


def as_points(points, what: str) -> np.ndarray:
    """(M, 3) float64 view of ``points``, or a LimlocError naming the bad shape or type."""
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise LimlocError(f"{what}: points must be numbers ({e})") from e
    if p.size == 0:
        return p.reshape(0, 3)
    if p.ndim != 2 or p.shape[1] != 3:
        raise LimlocError(f"{what}: points must have shape (M, 3), got {p.shape}")
    return p


def _norm_cols(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(M,) float64 sqrt(x^2 + y^2 + z^2) of (M,) coordinate columns (the same values as
    np.linalg.norm of the stacked (M, 3) points)."""
    d = x * x
    d += y * y
    d += z * z
    return np.sqrt(d, out=d)


def _shell_scale(d: np.ndarray, s_min: float, s_max: float) -> np.ndarray:
    """(M,) factors that move points at distances d (M,) onto the shell (0 for d == 0)."""
    ok = d > 0
    if not ok.any():
        return np.zeros_like(d)
    all_ok = bool(ok.all())
    dk = d if all_ok else d[ok]
    dmin, dmax = dk.min(), dk.max()
    span = dmax - dmin
    a = (s_max - s_min) / span if span > 0 else 0.0
    scale = ((dk - dmin) * a + s_min) / dk
    if all_ok:
        return scale
    out = np.zeros_like(d)
    out[ok] = scale
    return out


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
    p = as_points(points_cam, "shell_compress")
    scale = _shell_scale(_norm_cols(p[:, 0], p[:, 1], p[:, 2]), s_min, s_max)
    return p * scale[:, None]


# Katz HPR on at least this many points first certifies most hull vertices locally
# (_certified_vertices) and runs Qhull on the neighbourhoods of the rest only.
LOCAL_HULL_MIN_POINTS = 2048
# Neighbourhood radius of the local hull, in units of the largest angle at which one flipped point
# can rise above another's radial plane. A candidate on the edge of the input (the frustum's border)
# may need its neighbourhood grown far past that; the full hull is cheaper only once the local one
# holds more than LOCAL_HULL_MAX_SHARE of the points, or after LOCAL_HULL_MAX_ROUNDS growths.
LOCAL_HULL_GROW = 3.0
LOCAL_HULL_MAX_SHARE = 0.5
LOCAL_HULL_MAX_ROUNDS = 16
# More uncertified points than this fraction, or more neighbours within the angle than this on
# average (over LOCAL_HULL_SAMPLE points): the local hulls would cover most of the input.
LOCAL_HULL_MAX_FRACTION = 0.2
LOCAL_HULL_MAX_NEIGHBOURS = 24
LOCAL_HULL_SAMPLE = 512


def katz_hpr(points: np.ndarray, radius: float) -> np.ndarray:
    """Katz et al. 2007 hidden point removal from a viewpoint at the origin.

    Spherical flip ``p_hat = p + 2 (R - |p|) p / |p|``; a point is visible when its flipped version
    is a vertex of the convex hull of the flipped points and the origin.

    Defined edge cases: points at the origin (no direction) are not visible. Flat input is solved
    in its own dimension (points on a plane through the origin: 2D hull in that plane; points on
    one line through the origin: the nearest on each side). Where Qhull fails even with joggling
    ("QJ"), every usable point is reported visible.

    Large inputs take a shortcut with the same answer (:func:`_certified_vertices`): with the
    flip radius far beyond the distances, only flipped points within a small angle of each other
    can decide about each other, so most vertices are certified pairwise and Qhull runs on the
    neighbourhoods of the others.

    Args:
        points: (M, 3) viewpoint-centred points.
        radius: flip radius R, at least the largest distance.
    Returns:
        (M,) bool visible.
    """
    p = as_points(points, "hpr")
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
    rho = 2.0 - dk / radius
    flipped = p[ok] * (rho / dk)[:, None]
    vertices = None
    if len(ok) >= LOCAL_HULL_MIN_POINTS:
        vertices = _certified_vertices(flipped, rho, p[ok] / dk[:, None])
    if vertices is None:
        vertices = _hull_vertices(np.vstack([flipped, np.zeros((1, 3))]))
        if vertices is None:
            visible[ok] = True
            return visible
        vertices = vertices[vertices < len(ok)]
    visible[ok[vertices]] = True
    return visible


def _chord(angle) -> np.ndarray:
    """Chord length between unit vectors ``angle`` radians apart."""
    return 2.0 * np.sin(np.asarray(angle, np.float64) / 2.0)


def _certified_vertices(flipped: np.ndarray, rho: np.ndarray, dirs: np.ndarray) -> np.ndarray | None:
    """Hull vertices of flipped points and the origin, local work only; None where it would not pay.

    Flipped point i at ``rho_i * dirs_i``: the plane through it normal to dirs_i has every other
    point below it unless ``rho_j cos(angle_ij) >= rho_i``, which needs the angle to be at most
    ``arccos(min rho / max rho)``, a few pixels for large flip radii. Points without such a
    neighbour are vertices. For the others Qhull runs on the points within an angle r of them;
    a point that is not a vertex there is not one of the full hull (a subset's hull), and a vertex
    there is one when the plane of one of its facets leaves every point outside that neighbourhood
    below it (the plane's cap of directions, seen from its normal, lies within r of the point).

    Args:
        flipped: (n, 3) flipped points; rho: (n,) their norms; dirs: (n, 3) unit directions.
    Returns:
        (K,) int64 vertex indices into flipped, or None (run the full hull instead).
    """
    from scipy.spatial import cKDTree

    n = len(flipped)
    rmax = float(rho.max())
    tol = 1e-9  # relative: flags a few more points than needed, never fewer
    theta = float(np.arccos(np.clip(rho.min() * (1 - tol) / rmax, -1.0, 1.0)))
    if dirs[:, 2].min() > 0.1:
        # Points per angle-theta disc if spread evenly over their image-plane extent: too many
        # means the full hull is cheaper, known before building a tree.
        u, v = dirs[:, 0] / dirs[:, 2], dirs[:, 1] / dirs[:, 2]
        area = max(float(np.ptp(u) * np.ptp(v)), 1e-300)
        if n * np.pi * np.tan(theta) ** 2 / area > LOCAL_HULL_MAX_NEIGHBOURS:
            return None
    # Unbalanced: faster to build, and every search below is used as a set (order-free).
    tree = cKDTree(dirs, balanced_tree=False)
    r = float(_chord(theta)) * (1 + tol) + 1e-12
    # On a sample first: dense input (e.g. every frustum point, not one per pixel block) has many
    # points within the angle and most of them uncertified; the full hull is cheaper then.
    sample = np.unique(np.linspace(0, n - 1, LOCAL_HULL_SAMPLE).astype(np.int64))
    around = tree.query_ball_point(dirs[sample], r, return_sorted=False)
    if np.mean([len(x) for x in around]) > LOCAL_HULL_MAX_NEIGHBOURS:
        return None
    j = np.concatenate([np.asarray(x, np.int64) for x in around])
    i = np.repeat(sample, [len(x) for x in around])
    rises = (rho[j] * np.einsum("ij,ij->i", dirs[i], dirs[j]) >= rho[i] * (1 - tol)) & (i != j)
    if len(np.unique(i[rises])) > LOCAL_HULL_MAX_FRACTION * len(sample):
        return None
    pairs = tree.query_pairs(r, output_type="ndarray")
    a, b = pairs[:, 0], pairs[:, 1]
    cos = np.einsum("ij,ij->i", dirs[a], dirs[b])
    flagged = np.zeros(n, dtype=bool)
    flagged[a[rho[b] * cos >= rho[a] * (1 - tol)]] = True
    flagged[b[rho[a] * cos >= rho[b] * (1 - tol)]] = True
    cand = np.flatnonzero(flagged)
    if len(cand) == 0:
        return np.arange(n, dtype=np.int64)
    if len(cand) > LOCAL_HULL_MAX_FRACTION * n:
        return None
    reach = np.full(len(cand), max(LOCAL_HULL_GROW * theta, 1e-9))
    for _ in range(LOCAL_HULL_MAX_ROUNDS):
        near = tree.query_ball_point(dirs[cand], _chord(reach), return_sorted=False)
        sub = np.unique(np.concatenate([cand, *(np.asarray(x, np.int64) for x in near)]))
        if len(sub) > LOCAL_HULL_MAX_SHARE * n:
            return None
        try:
            hull = ConvexHull(np.vstack([flipped[sub], np.zeros((1, 3))]))
        except (QhullError, ValueError):
            return None
        slot = np.full(len(sub) + 1, -1, np.int64)  # local point -> candidate number
        slot[np.searchsorted(sub, cand)] = np.arange(len(cand))
        is_vertex = np.zeros(len(sub) + 1, dtype=bool)
        is_vertex[hull.vertices] = True
        is_vertex = is_vertex[np.searchsorted(sub, cand)]
        # Per facet corner at a candidate: normal tilt from the point's direction + cap radius.
        corner = hull.simplices.ravel()
        facet = np.repeat(np.arange(len(hull.simplices)), hull.simplices.shape[1])
        at = slot[corner] >= 0
        corner, facet = corner[at], facet[at]
        normal, offset = hull.equations[facet, :3], hull.equations[facet, 3]
        tilt = np.arccos(np.clip(np.einsum("ij,ij->i", normal, dirs[sub[corner]]), -1.0, 1.0))
        cap = np.arccos(np.clip(-offset / rmax, -1.0, 1.0))
        need = np.full(len(cand), np.inf)
        np.minimum.at(need, slot[corner], tilt + cap)
        open_ = is_vertex & (need > reach * (1 - tol))
        if not open_.any():
            break
        grown = need[open_] * (1 + 1e-3)
        if not np.isfinite(grown).all():
            return None
        # Past pi the cap is the whole sphere (the chord's largest value).
        reach[open_] = np.minimum(grown, np.pi)
    else:
        return None
    keep = ~flagged
    keep[cand[is_vertex]] = True
    return np.flatnonzero(keep).astype(np.int64)


def _hull_vertices(points: np.ndarray) -> np.ndarray | None:
    """(K,) vertex indices of the convex hull of points that include the origin.

    Flat input is handled in its own dimension: points spanning only a plane through the origin
    get a 2D hull in that plane, points on a line through the origin keep its two extremes.
    Returns None when Qhull fails even with joggling ("QJ").
    """
    # einsum, not BLAS: (N,3) matmuls gain nothing from threads and stall under load.
    _, evecs = np.linalg.eigh(np.einsum("ki,kj->ij", points, points))
    # Measure the extent along each principal axis directly (eigenvalues lose half the digits).
    extent = np.abs(np.einsum("ki,ij->kj", points, evecs)).max(axis=0)
    rank = int((extent > 1e-9 * extent.max()).sum()) if extent.max() > 0 else 0
    if rank == 0:
        return np.zeros(0, dtype=np.int64)
    if rank == 1:
        c = np.einsum("ki,i->k", points, evecs[:, -1])
        return np.unique([np.argmin(c), np.argmax(c)])
    coords = points if rank == 3 else np.einsum("ki,ij->kj", points, evecs[:, -2:])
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
        uv: (M, 2) their finite pixel coordinates (centres at integers; may lie slightly outside
            the image).
        block_px: block edge in pixels.
        abs_tol, rel_tol: a point is kept when z <= zmin + max(abs_tol, rel_tol * zmin).
    Returns:
        (M,) bool visible.
    """
    z = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)[:, 2]
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    return _zbuffer_columns(z, uv[:, 0], uv[:, 1], block_px, abs_tol, rel_tol)


def _block_keys(u: np.ndarray, v: np.ndarray, block_px: float, pixel_first: bool) -> np.ndarray:
    """(M,) int64 block number (row-major over the points' bounding box) of (M,) pixel coordinates.

    pixel_first: blocks of whole pixels, floor((floor(u + 0.5) - min) / block_px) (the zbuffer's),
    else floor((u + 0.5) / block_px) - min (the fast path's). Float arithmetic on integer values
    (exact below 2**53), in cache-sized chunks; the bounds come from the coordinates' extremes
    (the block functions do not decrease).
    """
    def block(c, lo):
        if pixel_first:
            # floor(a / n) == a // n for integer-valued a and n; float floor_divide is much slower.
            b = np.floor(c + 0.5)
            b -= lo
            b /= block_px
            return np.floor(b, out=b)
        b = c + 0.5
        b /= block_px
        np.floor(b, out=b)
        b -= lo
        return b

    m = len(u)
    ext = np.array([[u.min(), v.min()], [u.max(), v.max()]])
    lo = np.floor(ext[0] + 0.5) if pixel_first else np.floor((ext[0] + 0.5) / block_px)
    ncol = float(block(ext[1, :1], lo[0])[0]) + 1
    key = np.empty(m, np.int64)
    for s in range(0, m, CHUNK):
        e = min(m, s + CHUNK)
        bv = block(v[s:e], lo[1])
        bv *= ncol
        bv += block(u[s:e], lo[0])
        key[s:e] = bv
    return key


def _zbuffer_columns(z, u, v, block_px, abs_tol, rel_tol) -> np.ndarray:
    """zbuffer_visible on (M,) columns."""
    m = len(z)
    if m == 0:
        return np.zeros(0, dtype=bool)
    key = _block_keys(u, v, int(block_px), pixel_first=True)
    nkey = int(key.max()) + 1
    if nkey > 4 * len(key) + (1 << 20):
        # Sparse blocks (points far outside any image): compact the keys first.
        _, key = np.unique(key, return_inverse=True)
        nkey = int(key.max()) + 1
    zmin = np.full(nkey, np.inf)
    np.minimum.at(zmin, key, z)
    visible = np.empty(m, dtype=bool)
    for s in range(0, m, CHUNK):
        zn = zmin[key[s:s + CHUNK]]
        tol = zn * rel_tol
        np.maximum(tol, abs_tol, out=tol)
        tol += zn
        np.less_equal(z[s:s + CHUNK], tol, out=visible[s:s + CHUNK])
    return visible


def layer_representatives(
    uv: np.ndarray, dist: np.ndarray, block_px: float = 3.0, abs_tol: float = 0.015, rel_tol: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel block, the points of the nearest depth layer and their representative.

    Within a block, points sorted by distance start a new layer where the gap to the previous
    one exceeds ``max(abs_tol, rel_tol * previous distance)``; the block's nearest point
    represents its first layer (of points closer together than the sort's distance step, at
    most 2**-16 of the largest distance, the first in input order).

    Args:
        uv: (M, 2) finite pixel coordinates (centres at integers).
        dist: (M,) distances from the viewpoint (metres).
        block_px: block edge in pixels.
    Returns:
        rep: (B,) int64 indices into the M points of each block's nearest point.
        block: (M,) int64 the block (index into rep) of each point in its block's first layer,
            -1 for points of deeper layers.
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    dist = np.asarray(dist, np.float64).reshape(-1)
    return _layers(uv[:, 0], uv[:, 1], dist, block_px, abs_tol, rel_tol)


def _sort_by_block_and_distance(key: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The points ordered by (key, distance, index): ((M,) int64 order, (M,) int64 sorted keys).

    One int64 value sort (cheaper than an argsort) of block | quantised distance | index bits:
    the distance steps (at least 2**-16 of the largest) only order points within a block.
    """
    m = len(dist)
    ibits = max(1, (m - 1).bit_length())
    kbits = max(1, int(key.max()).bit_length())
    # At most 40 bits: dist * (2**qbits - 1) / dmax must not round up past 2**qbits - 1.
    qbits = min(63 - ibits - kbits, 40)
    if qbits < 16:
        order = np.lexsort((np.arange(m), dist, key))
        return order, key[order]
    dmax = float(dist.max())
    qscale = ((1 << qbits) - 1) / dmax if dmax > 0 else 0.0
    packed = np.empty(m, np.int64)
    for s in range(0, m, CHUNK):
        e = min(m, s + CHUNK)
        q = (dist[s:e] * qscale).astype(np.int64)
        q <<= ibits
        q |= np.arange(s, e, dtype=np.int64)
        p = key[s:e] << (qbits + ibits)
        p |= q
        packed[s:e] = p
    packed.sort()
    keys = packed >> (qbits + ibits)
    packed &= (1 << ibits) - 1
    return packed, keys


def _layers(u, v, dist, block_px, abs_tol, rel_tol) -> tuple[np.ndarray, np.ndarray]:
    """layer_representatives on (M,) columns."""
    m = len(dist)
    if m == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order, sorted_block, first = _sorted_layers(u, v, dist, block_px, abs_tol, rel_tol)
    block = np.empty(m, dtype=np.int64)
    block[order] = sorted_block
    return order[first], block


def _sorted_layers(u, v, dist, block_px, abs_tol, rel_tol) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The points in (block, distance) order, M > 0: (M,) int64 order, (M,) int64 block number in
    that order (-1 for points of a deeper layer), (B,) int64 positions where the blocks start."""
    m = len(dist)
    key = _block_keys(u, v, float(block_px), pixel_first=False)
    if int(key.max()) >= 1 << 38:
        _, key = np.unique(key, return_inverse=True)
    order, ks = _sort_by_block_and_distance(key, dist)
    ds = dist[order]
    new_block = np.empty(m, dtype=bool)
    new_block[0] = True
    np.not_equal(ks[1:], ks[:-1], out=new_block[1:])
    # Layer starts after a block's first point; a point is in its block's first layer when their
    # running count has not moved since the block started (the count never decreases).
    gap = np.zeros(m, dtype=bool)
    for s in range(1, m, CHUNK):
        e = min(m, s + CHUNK)
        prev = ds[s - 1:e - 1]
        tol = prev * rel_tol
        np.maximum(tol, abs_tol, out=tol)
        np.greater(ds[s:e] - prev, tol, out=gap[s:e])
    gap &= ~new_block
    idx_t = np.int32 if m < (1 << 31) else np.int64
    starts = np.cumsum(gap, dtype=idx_t)
    first_layer = starts == np.maximum.accumulate(np.where(new_block, starts, 0))
    block_no = np.cumsum(new_block, dtype=np.int64)
    block_no -= 1
    block_no[~first_layer] = -1
    return order, block_no, np.flatnonzero(new_block)


def katz_hpr_layers(
    points: np.ndarray,
    uv: np.ndarray,
    dist: np.ndarray,
    radius: float,
    block_px: float = 3.0,
    abs_tol: float = 0.015,
    rel_tol: float = 0.01,
) -> np.ndarray:
    """Katz HPR on each pixel block's nearest point; the block's nearest layer takes its answer.

    Args:
        points: (M, 3) viewpoint-centred hull input (e.g. shell-compressed camera-frame points).
        uv: (M, 2) finite pixel coordinates; dist: (M,) metric distances (for the layers).
        radius: the flip radius.
    Returns:
        (M,) bool visible; points of deeper layers are never visible.
    """
    p = as_points(points, "hpr")
    if len(p) == 0:
        return np.zeros(0, dtype=bool)
    rep, block = layer_representatives(uv, dist, block_px, abs_tol, rel_tol)
    rep_visible = np.r_[katz_hpr(p[rep], radius), False]  # index -1: deeper layers
    return rep_visible[block]


def hpr_radius(points_cam: np.ndarray, config: VisibilityConfig) -> float:
    """The flip radius that ``config`` uses for these camera-frame points (hpr / shell-hpr)."""
    if config.mode == "shell-hpr":
        return config.s_max * 10.0**config.hpr_exponent
    d = np.linalg.norm(np.asarray(points_cam, dtype=np.float64).reshape(-1, 3), axis=1)
    return float(d.max(initial=0.0)) * 10.0**config.hpr_exponent


def visible_in_frustum(
    points_cam: np.ndarray, camera: Camera, config: VisibilityConfig, uv: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None, dict[str, float]]:
    """Apply ``config.mode`` to frustum points already in the camera frame.

    Args:
        points_cam: (M, 3) camera-frame points (from :func:`frustum_cull`).
        camera: the camera (zbuffer and the fast path project with it when uv is None).
        uv: (M, 2) their pixel coordinates, if known (frustum_cull(..., return_uv=True)).
    Returns:
        visible: (M,) bool; shelled: (M, 3) float32 or None; timings in seconds.
    """
    points_cam = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    if uv is None and (config.mode == "zbuffer" or (config.fast and config.mode != "none")):
        uv, _ = camera.project(points_cam)
    uv = np.full((len(points_cam), 2), np.nan) if uv is None else np.asarray(uv, np.float64).reshape(-1, 2)
    fr = FrustumPoints(np.arange(len(points_cam)), points_cam[:, 0], points_cam[:, 1], points_cam[:, 2],
                       uv[:, 0], uv[:, 1])
    return _visible_columns(fr, config, keep_shelled=True)


def _visible_columns(fr: FrustumPoints, config: VisibilityConfig, keep_shelled: bool):
    """visible_in_frustum on the cull's columns; shelled only with keep_shelled (shell-hpr)."""
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    m = len(fr.z)
    if config.mode == "none":
        return np.ones(m, dtype=bool), None, timings
    if config.mode == "zbuffer":
        visible = _zbuffer_columns(fr.z, fr.u, fr.v, config.zbuffer_block_px, config.zbuffer_abs_tol,
                                   config.zbuffer_rel_tol)
        timings["zbuffer"] = time.perf_counter() - t0
        return visible, None, timings
    dist = _norm_cols(fr.x, fr.y, fr.z)
    fast = config.fast and m > 0 and bool(np.isfinite(fr.u).all() and np.isfinite(fr.v).all())
    shelled = scale = None
    if config.mode == "shell-hpr":
        _check_shell(config.s_min, config.s_max)
        scale = _shell_scale(dist, config.s_min, config.s_max)
        if keep_shelled or not fast:
            hull_input = fr.points_cam * scale[:, None]
            shelled = hull_input.astype(np.float32) if keep_shelled else None
        radius = config.s_max * 10.0**config.hpr_exponent
        timings["shell"] = time.perf_counter() - t0
    else:
        radius = float(dist.max(initial=0.0)) * 10.0**config.hpr_exponent
    t1 = time.perf_counter()
    if fast:
        order, block, first = _sorted_layers(fr.u, fr.v, dist, config.fast_block_px, config.fast_layer_abs_tol,
                                             config.fast_layer_rel_tol)
        rep = order[first]
        # The hull input of the representatives only (the same values as the full array's rows).
        reps = np.stack([fr.x[rep], fr.y[rep], fr.z[rep]], axis=1)
        if scale is not None:
            reps *= scale[rep, None]
        visible = np.empty(m, dtype=bool)
        visible[order] = np.r_[katz_hpr(reps, radius), False][block]  # block -1: deeper layers
    else:
        visible = katz_hpr(hull_input if scale is not None else fr.points_cam, radius)
    timings["hpr"] = time.perf_counter() - t1
    return visible, shelled, timings


# Lazily built indexes of recently seen clouds: id -> (weak reference, index).
_INDEX_CACHE: dict[int, tuple[weakref.ref, CloudIndex]] = {}
_INDEX_CACHE_SIZE = 4
# Below this many points brute-force culling is as fast as building an index.
LAZY_INDEX_MIN_POINTS = 200_000


def _lazy_index(xyz) -> tuple[np.ndarray, CloudIndex | None]:
    """(xyz as validated (N, 3) float64, its cached index or None).

    Large arrays get an index built on first use and kept while the same array object is
    passed with the same coordinate sums; small clouds and non-arrays are culled brute force.
    """
    arr, sums = _checked_sums(xyz, None)
    if not isinstance(xyz, np.ndarray) or len(arr) < LAZY_INDEX_MIN_POINTS:
        return arr, None
    key = id(xyz)
    hit = _INDEX_CACHE.get(key)
    if hit is not None and hit[0]() is xyz and np.array_equal(sums, hit[1].checksum):
        return arr, hit[1]
    index = build_index(arr)
    for k in [k for k, (ref, _) in _INDEX_CACHE.items() if ref() is None]:
        del _INDEX_CACHE[k]
    while len(_INDEX_CACHE) >= _INDEX_CACHE_SIZE:
        del _INDEX_CACHE[next(iter(_INDEX_CACHE))]
    _INDEX_CACHE[key] = (weakref.ref(xyz, lambda _, k=key: _INDEX_CACHE.pop(k, None)), index)
    return arr, index


def remember_index(xyz: np.ndarray, index: CloudIndex) -> None:
    """Use ``index`` (built elsewhere, e.g. loaded with :func:`limloc.spatial.load_index`) whenever
    this array object is culled without an explicit index, as if it had been built lazily.

    Raises LimlocError when the index is not the array's.
    """
    arr = _checked_cloud(xyz, index)
    if not isinstance(xyz, np.ndarray) or len(arr) < LAZY_INDEX_MIN_POINTS:
        return
    key = id(xyz)
    _INDEX_CACHE.pop(key, None)
    while len(_INDEX_CACHE) >= _INDEX_CACHE_SIZE:
        del _INDEX_CACHE[next(iter(_INDEX_CACHE))]
    _INDEX_CACHE[key] = (weakref.ref(xyz, lambda _, k=key: _INDEX_CACHE.pop(k, None)), index)


def compute_visibility(
    xyz: np.ndarray,
    camera: Camera,
    pose: Pose,
    config: VisibilityConfig = VisibilityConfig(),
    index: CloudIndex | None = None,
) -> Visibility:
    """Frustum-cull the cloud for one camera, then apply ``config.mode``.

    Args:
        xyz: (N, 3) world points.
        camera, pose: the camera and its cam_from_world pose.
        index: a prebuilt :func:`limloc.spatial.build_index` of xyz (None: one is built lazily
            for large clouds and reused while the same array object is passed again).
    Returns:
        Visibility over the M frustum points.
    """
    return visibility_and_frustum(xyz, camera, pose, config, index)[0]


def visibility_and_frustum(
    xyz: np.ndarray,
    camera: Camera,
    pose: Pose,
    config: VisibilityConfig = VisibilityConfig(),
    index: CloudIndex | None = None,
    keep_shelled: bool = True,
) -> tuple[Visibility, FrustumPoints]:
    """:func:`compute_visibility` (same arguments) that also returns the frustum points it culled
    (camera frame and pixels, so that later stages need not transform them again).

    keep_shelled: fill Visibility.shelled (shell-hpr); False skips compressing every point when
        only the visible set is wanted.
    """
    t0 = time.perf_counter()
    fr = frustum_columns(xyz, camera, pose, config, index)
    return visibility_of_frustum(fr, config, keep_shelled, cull_seconds=time.perf_counter() - t0), fr


def frustum_columns(
    xyz: np.ndarray,
    camera: Camera,
    pose: Pose,
    config: VisibilityConfig = VisibilityConfig(),
    index: CloudIndex | None = None,
) -> FrustumPoints:
    """The cull of :func:`visibility_and_frustum` alone (same arguments): the frustum points
    with the columns ``config.mode`` needs. Culls of parts of a cloud (the tiles of a store)
    give, concatenated, the columns of the whole cloud's cull: each point's values are computed
    on their own."""
    if index is None:
        arr, index = _lazy_index(xyz)
    else:
        arr = _checked_cloud(xyz, index)
    return _cull_columns(arr, index, camera, pose, config.frustum_margin_px, config.near, config.far,
                         need_xy=config.mode in ("shell-hpr", "hpr"))


def visibility_of_frustum(fr: FrustumPoints, config: VisibilityConfig = VisibilityConfig(),
                          keep_shelled: bool = True, cull_seconds: float = 0.0) -> Visibility:
    """The Visibility of culled frustum points (:func:`frustum_columns`): ``config.mode`` applied
    to them; ``cull_seconds`` is reported as the "cull" timing."""
    t0 = time.perf_counter()
    visible, shelled, timings = _visible_columns(fr, config, keep_shelled)
    timings = {"cull": cull_seconds, **timings, "total": cull_seconds + time.perf_counter() - t0}
    return Visibility(fr.idx, visible, shelled, timings)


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
