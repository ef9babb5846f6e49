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

Culling: a :class:`limloc.spatial.CloudIndex` (built once per cloud) limits the per-point test to
the cells whose boxes meet the frustum, with the same result as the brute-force test.
:func:`compute_visibility` builds one lazily for large clouds and reuses it while the same array
is passed again.
"""

from __future__ import annotations

import time
import weakref
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from .camera import Camera, Pose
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


def _cull(xyz, index, camera, pose, margin_px, near, far):
    """frustum_cull on a validated (N, 3) float64 cloud (and an index checked against it)."""
    _check_clip(near, far)
    if not np.isfinite(margin_px) or margin_px < 0:
        raise LimlocError(f"frustum margin must be >= 0 px, got {margin_px}")
    if index is None:
        idx = None
        cols = xyz.T
    else:
        idx = cell_points(index, frustum_cells(index, camera, pose, margin_px, near, far))
        cols = xyz[idx].T
    # Row by row with elementwise ufuncs (no BLAS, no einsum reduction order): the indexed and
    # brute-force culls then compute bit-identical values for the same point.
    R, t = pose.R, pose.t
    z = cols[0] * R[2, 0]
    z += cols[1] * R[2, 1]
    z += cols[2] * R[2, 2]
    z += t[2]
    keep = z > near
    if far is not None:
        keep &= z < far
    sel = np.flatnonzero(keep)
    if idx is not None:
        sel_idx = idx[sel]
    else:
        sel_idx = sel.astype(np.int64)
    c = cols[:, sel]
    rows = []
    for k in (0, 1):
        r = c[0] * R[k, 0]
        r += c[1] * R[k, 1]
        r += c[2] * R[k, 2]
        r += t[k]
        rows.append(r)
    zs = z[sel]
    pts = np.stack([rows[0], rows[1], zs], axis=1)
    if camera.is_pinhole:
        # Camera.project's pinhole formula (same operations), without its masks: every point
        # here has z > near.
        K = camera.K()
        u = K[0, 0] * rows[0]
        u /= zs
        u += K[0, 2]
        v = K[1, 1] * rows[1]
        v /= zs
        v += K[1, 2]
        w, h, m = camera.width, camera.height, float(margin_px)
        ok = (u >= -0.5 - m) & (u < w - 0.5 + m) & (v >= -0.5 - m) & (v < h - 0.5 + m)
        uv = np.stack([u, v], axis=1)
    else:
        uv, ok = camera.project(pts)
        ok &= camera.in_image(np.nan_to_num(uv, nan=-1e9), margin_px)
    if ok.all():
        return sel_idx, pts, uv
    return sel_idx[ok], pts[ok], uv[ok]


def _checked_cloud(xyz: np.ndarray, index: CloudIndex | None) -> np.ndarray:
    """xyz as (N, 3) float64 after one pass that finds non-finite values and checks the index."""
    arr = np.asarray(xyz)
    if arr.ndim != 2 or arr.shape[1] != 3:
        return validate_xyz(arr, "cloud")  # raises with the shape
    arr = arr.astype(np.float64, copy=False)
    sums = cloud_checksum(arr)
    if not np.isfinite(sums).all():
        validate_xyz(arr, "cloud")  # raises naming the bad points (or passes on overflow)
    if index is not None and (len(arr) != index.n_points or not np.array_equal(sums, index.checksum)):
        index.check(arr)
    return arr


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
    d = np.sqrt(np.einsum("ij,ij->i", p, p))
    ok = d > 0
    if not ok.any():
        return np.zeros_like(p)
    all_ok = bool(ok.all())
    dk = d if all_ok else d[ok]
    dmin, dmax = dk.min(), dk.max()
    span = dmax - dmin
    a = (s_max - s_min) / span if span > 0 else 0.0
    scale = ((dk - dmin) * a + s_min) / dk
    if all_ok:
        return p * scale[:, None]
    out = np.zeros_like(p)
    out[ok] = p[ok] * scale[:, None]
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


def layer_representatives(
    uv: np.ndarray, dist: np.ndarray, block_px: float = 3.0, abs_tol: float = 0.015, rel_tol: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel block, the points of the nearest depth layer and their representative.

    Within a block, points sorted by distance start a new layer where the gap to the previous
    one exceeds ``max(abs_tol, rel_tol * previous distance)``; the block's nearest point
    represents its first layer.

    Args:
        uv: (M, 2) finite pixel coordinates (centres at integers).
        dist: (M,) distances from the viewpoint (metres).
        block_px: block edge in pixels.
    Returns:
        rep: (B,) int64 indices into the M points of each block's nearest point.
        block: (M,) int64 the block (index into rep) of each point in its block's first layer,
            -1 for points of deeper layers.
    """
    m = len(dist)
    if m == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    blk = np.floor((np.asarray(uv, np.float64) + 0.5) / float(block_px)).astype(np.int64)
    blk -= blk.min(axis=0)
    key = blk[:, 1] * (int(blk[:, 0].max()) + 1) + blk[:, 0]
    if int(key.max()) >= 1 << 38:
        _, key = np.unique(key, return_inverse=True)
    # One integer sort by (block, distance): 24-bit distance steps (0.25 um over 4 m) only order
    # points within a block; the layer gaps use the true distances.
    dmax = float(dist.max())
    q = (dist * ((1 << 24) - 1) / dmax).astype(np.int64) if dmax > 0 else np.zeros(m, np.int64)
    order = np.argsort((key << 24) | q)
    ks, ds = key[order], dist[order]
    new_block = np.empty(m, dtype=bool)
    new_block[0] = True
    np.not_equal(ks[1:], ks[:-1], out=new_block[1:])
    new_layer = new_block.copy()
    new_layer[1:] |= ds[1:] - ds[:-1] > np.maximum(abs_tol, rel_tol * ds[:-1])
    # A point is in its block's first layer when no layer started since the block did.
    block_no = np.cumsum(new_block) - 1
    layers_since = np.cumsum(new_layer) - (np.cumsum(new_layer)[new_block])[block_no]
    sorted_block = np.where(layers_since == 0, block_no, -1)
    block = np.empty(m, dtype=np.int64)
    block[order] = sorted_block
    return order[new_block].astype(np.int64), block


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
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    shelled = None
    points_cam = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    if config.mode == "none":
        return np.ones(len(points_cam), dtype=bool), None, timings
    needs_uv = config.mode == "zbuffer" or config.fast
    if needs_uv and uv is None:
        uv, _ = camera.project(points_cam)
    if config.mode == "zbuffer":
        visible = zbuffer_visible(
            points_cam, uv, config.zbuffer_block_px, config.zbuffer_abs_tol, config.zbuffer_rel_tol
        )
        timings["zbuffer"] = time.perf_counter() - t0
        return visible, None, timings
    hull_input = points_cam
    if config.mode == "shell-hpr":
        hull_input = shell_compress(points_cam, config.s_min, config.s_max)
        shelled = hull_input.astype(np.float32)
        timings["shell"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    radius = hpr_radius(hull_input, config)
    if config.fast and np.isfinite(uv).all():
        dist = np.sqrt(np.einsum("ij,ij->i", points_cam, points_cam))
        visible = katz_hpr_layers(
            hull_input, uv, dist, radius, config.fast_block_px, config.fast_layer_abs_tol,
            config.fast_layer_rel_tol,
        )
    else:
        visible = katz_hpr(hull_input, radius)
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
    arr = _checked_cloud(xyz, None)
    if not isinstance(xyz, np.ndarray) or len(arr) < LAZY_INDEX_MIN_POINTS:
        return arr, None
    key = id(xyz)
    hit = _INDEX_CACHE.get(key)
    if hit is not None and hit[0]() is xyz and np.array_equal(cloud_checksum(arr), hit[1].checksum):
        return arr, hit[1]
    index = build_index(arr)
    for k in [k for k, (ref, _) in _INDEX_CACHE.items() if ref() is None]:
        del _INDEX_CACHE[k]
    while len(_INDEX_CACHE) >= _INDEX_CACHE_SIZE:
        del _INDEX_CACHE[next(iter(_INDEX_CACHE))]
    _INDEX_CACHE[key] = (weakref.ref(xyz, lambda _, k=key: _INDEX_CACHE.pop(k, None)), index)
    return arr, index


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
    t0 = time.perf_counter()
    if index is None:
        arr, index = _lazy_index(xyz)
    else:
        arr = _checked_cloud(xyz, index)
    idx, pts, uv = _cull(arr, index, camera, pose, config.frustum_margin_px, config.near, config.far)
    t1 = time.perf_counter()
    visible, shelled, timings = visible_in_frustum(pts, camera, config, uv=uv)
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
