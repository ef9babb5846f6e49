"""Direct 2D-3D correspondence (paper section 3.3): keypoints take points from the virtual image.

A keypoint takes the point in its own pixel (``LIFT_DIRECT``); on an empty pixel, the point of the
nearest occupied pixel whose centre is within ``max_px`` (``LIFT_NEAREST``); else none
(``LIFT_NONE``). Near depth discontinuities the pixel's point may belong to the other surface
(the fused cloud is blurred by a few centimetres, and keypoints like corners sit on edges), so
``edge_mode`` decides what happens when the depths around a keypoint disagree (``LIFT_AMBIGUOUS``
marks keypoints left unlifted for that reason).

A cloud point lies up to half a point gap beside the keypoint's ray (about 1 cm on a 2 cm cloud).
:func:`refine_on_surface` (``refine="plane"``, the default) moves each lifted keypoint's 3D point
to where its ray meets the plane fitted to the chosen point's visible neighbours, when they are
planar: the lateral error goes, and on exact geometry the point lands on the true surface. Where
the neighbourhood is not planar (creases, edges, clutter) or the ray grazes it, the cloud point is
kept as it is; with ``max_off_ray`` set, unless it lies farther off the keypoint's ray than that
many of its spacings and than the lift's own pixel reach: then the keypoint is left unlifted
(``LIFT_OFF_RAY``, :func:`drop_off_ray`), as on a sparse cloud such a point is as likely on another
surface (measured 4.5-13 cm median error). Spacings are per point where the build resolves them so
(:func:`limloc.virtual_image.local_spacing`): a sparse part of the cloud gets larger neighbourhoods
and tolerances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import LimlocError
from .rows import nanmedians
from .virtual_image import VirtualImage, pixel_of, spacing_at

LIFT_DIRECT = 0
LIFT_NEAREST = 1
LIFT_NONE = 2
LIFT_AMBIGUOUS = 3
LIFT_OFF_RAY = 4
REASONS = {LIFT_DIRECT: "direct", LIFT_NEAREST: "nearest", LIFT_NONE: "none", LIFT_AMBIGUOUS: "ambiguous",
           LIFT_OFF_RAY: "off-ray"}

EDGE_MODES = ("off", "reject", "nearer", "majority", "median")
REFINES = ("plane", "none")


@dataclass(frozen=True)
class LiftConfig:
    """Lifting parameters.

    max_px: largest distance in pixels from a keypoint to the centre of the pixel it takes when
        its own pixel is empty (0 = own pixel only).
    edge_mode: what to do where the neighbourhood's depths disagree (a depth edge):
        "off" keep the nearest-pixel point; "reject" leave the keypoint unlifted;
        "nearer" take the closest pixel on the neighbourhood's nearer surface; "median" (default)
        take the closest pixel whose depth agrees with the neighbourhood's median depth; "majority" keep the nearest-pixel
        point only when most of the neighbourhood lies on its surface, else leave it unlifted.
    edge_radius_px: neighbourhood radius (integer pixel offsets) for the edge test; "median"
        may take a point anywhere in it.
    edge_abs_tol, edge_rel_tol: depths disagree when max - min > max(abs, rel * min).
    refine: "plane" (default) or "none" (the cloud point itself; :func:`refine_on_surface`).
    refine_neighbors: most neighbours in the plane fit (the chosen point included).
    refine_radius: neighbours lie within this many cloud spacings of the chosen point.
    refine_max_curvature: largest surface variation l0 / (l0 + l1 + l2) of the neighbours'
        covariance eigenvalues that counts as a plane (0 for a perfect plane; about 0.1 or more
        across a crease).
    refine_min_incidence: smallest |cos| between the ray and the plane's normal (grazing rays
        turn small plane errors into large shifts along the ray).
    refine_inlier_tol: smallest distance (in cloud spacings) from a candidate plane that counts a
        neighbour on it (:func:`robust_planes`; noisy clouds get more).
    refine_grow: for sparse clouds: a keypoint whose neighbourhood is too small or a line (a
        LiDAR ring) tries again with twice the radius and twice the neighbours, up to this many
        times (0: off). On uniform clouds it rarely triggers (the demo scene: 99.3 % -> 99.6 %
        refined, the same share within 1 mm of the true surface).
    refine_min_spread: smallest ratio of the neighbours' second to first covariance eigenvalue
        that counts as a surface patch rather than a line of points (0: off).
    max_off_ray: with refinement, a lifted point that was not refined and lies farther from its
        keypoint's ray than this many of its spacings, and than max_px pixels at its depth, leaves
        the keypoint unlifted (0: off, the default). 2 makes sparse LiDAR lifts more accurate at a
        higher lift ratio (benchmarks/sparse_lidar.py) but on the 7-Scenes import cost a query at
        (3-10 cm, 1°) for a 0.5 % lower lift ratio.
    """

    max_px: float = 2.5
    edge_mode: str = "median"
    edge_radius_px: float = 4.0
    edge_abs_tol: float = 0.02
    edge_rel_tol: float = 0.01
    refine: str = "plane"
    refine_neighbors: int = 12
    refine_radius: float = 4.0
    refine_max_curvature: float = 0.05
    refine_min_incidence: float = 0.1
    refine_inlier_tol: float = 0.05
    refine_grow: int = 3
    refine_min_spread: float = 0.05
    max_off_ray: float = 0.0

    def __post_init__(self):
        if not np.isfinite(self.max_px) or self.max_px < 0:
            raise LimlocError(f"lift max_px must be finite and >= 0, got {self.max_px}")
        if self.edge_mode not in EDGE_MODES:
            raise LimlocError(f"lift edge_mode must be one of {', '.join(EDGE_MODES)}, got {self.edge_mode!r}")
        if not np.isfinite(self.edge_radius_px) or self.edge_radius_px < 0 or self.edge_radius_px > 16:
            raise LimlocError(f"lift edge_radius_px must be in [0, 16], got {self.edge_radius_px}")
        for name in ("edge_abs_tol", "edge_rel_tol"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise LimlocError(f"lift {name} must be finite and >= 0, got {v}")
        if self.refine not in REFINES:
            raise LimlocError(f"lift refine must be one of {', '.join(REFINES)}, got {self.refine!r}")
        if isinstance(self.refine_neighbors, bool) or not isinstance(self.refine_neighbors, (int, np.integer)) \
                or not 3 <= self.refine_neighbors <= 64:
            raise LimlocError(f"lift refine_neighbors must be an integer in [3, 64], got {self.refine_neighbors!r}")
        if not np.isfinite(self.refine_radius) or self.refine_radius <= 0:
            raise LimlocError(f"lift refine_radius must be finite and > 0, got {self.refine_radius}")
        if not np.isfinite(self.refine_max_curvature) or not 0 <= self.refine_max_curvature <= 1 / 3:
            raise LimlocError(f"lift refine_max_curvature must be in [0, 1/3], got {self.refine_max_curvature}")
        if not np.isfinite(self.refine_inlier_tol) or self.refine_inlier_tol <= 0:
            raise LimlocError(f"lift refine_inlier_tol must be finite and > 0, got {self.refine_inlier_tol}")
        if not np.isfinite(self.refine_min_incidence) or not 0 < self.refine_min_incidence <= 1:
            raise LimlocError(f"lift refine_min_incidence must be in (0, 1], got {self.refine_min_incidence}")
        if isinstance(self.refine_grow, bool) or not isinstance(self.refine_grow, (int, np.integer)) \
                or not 0 <= self.refine_grow <= 6:
            raise LimlocError(f"lift refine_grow must be an integer in [0, 6], got {self.refine_grow!r}")
        if not np.isfinite(self.refine_min_spread) or not 0 <= self.refine_min_spread <= 1:
            raise LimlocError(f"lift refine_min_spread must be in [0, 1], got {self.refine_min_spread}")
        if not np.isfinite(self.max_off_ray) or self.max_off_ray < 0:
            raise LimlocError(f"lift max_off_ray must be finite and >= 0, got {self.max_off_ray}")


@dataclass(frozen=True)
class Lift:
    """point_idx: (N,) int64 cloud index per keypoint, -1 none. reason: (N,) uint8 LIFT_* code."""

    point_idx: np.ndarray
    reason: np.ndarray

    @property
    def lifted(self) -> np.ndarray:
        """(N,) bool."""
        return self.point_idx >= 0

    @property
    def ratio(self) -> float:
        """Fraction of keypoints lifted (0 for none)."""
        return float(self.lifted.mean()) if len(self.point_idx) else 0.0


def _offsets(radius: float) -> np.ndarray:
    """(K, 2) int64 integer offsets (du, dv) with |offset| <= radius, nearest first."""
    r = int(np.ceil(radius))
    g = np.arange(-r, r + 1)
    du, dv = np.meshgrid(g, g)
    off = np.stack([du.ravel(), dv.ravel()], axis=1)
    n2 = (off**2).sum(axis=1)
    off = off[n2 <= radius**2 + 1e-9]
    return off[np.argsort((off**2).sum(axis=1), kind="stable")]


def lift_keypoints(keypoints: np.ndarray, vimg: VirtualImage, config: LiftConfig = LiftConfig()) -> Lift:
    """Assign a cloud point to each keypoint from the virtual image.

    Args:
        keypoints: (N, 2) float32 pixel coordinates (centres at integers).
        vimg: the reference camera's virtual image.
    Returns:
        Lift with point_idx (N,) int64 (-1 none) and reason (N,) uint8.
    """
    kp = np.asarray(keypoints)
    if kp.ndim != 2 or kp.shape[1] != 2:
        raise LimlocError(f"keypoints must have shape (N, 2), got {kp.shape}")
    kp = kp.astype(np.float64)
    if not np.isfinite(kp).all():
        raise LimlocError("keypoints contain NaN or infinite values")
    n = len(kp)
    h, w = vimg.index.shape
    if h == 0 or w == 0:
        return Lift(np.full(n, -1, np.int64), np.full(n, LIFT_NONE, np.uint8))
    # The search covers pixels whose centre can be within max_px of a keypoint anywhere in its pixel.
    search = _offsets(config.max_px + np.sqrt(0.5))
    edge = _offsets(config.edge_radius_px) if config.edge_mode != "off" else np.zeros((0, 2), np.int64)
    allo = np.unique(np.vstack([search, edge]), axis=0)
    pix = pixel_of(kp)
    cols = pix[:, None, 0] + allo[None, :, 0]
    rows = pix[:, None, 1] + allo[None, :, 1]
    inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    cc, rr = np.clip(cols, 0, w - 1), np.clip(rows, 0, h - 1)
    idx = np.where(inside, vimg.index[rr, cc], -1)  # (N, K)
    dep = np.where(idx >= 0, vimg.depth[rr, cc].astype(np.float64), np.nan)
    dist = np.hypot(cols - kp[:, None, 0], rows - kp[:, None, 1])

    # The keypoint's own pixel always counts; its centre is the nearest one anyway.
    own_k = ((allo == 0).all(axis=1))[None, :]
    cand = (idx >= 0) & ((dist <= config.max_px) | own_k)
    dsel = np.where(cand, dist, np.inf)
    best = np.argmin(dsel, axis=1)
    rows_n = np.arange(n)
    found = np.isfinite(dsel[rows_n, best])
    point = np.where(found, idx[rows_n, best], -1).astype(np.int64)
    own = (allo[best] == 0).all(axis=1)
    reason = np.full(n, LIFT_NONE, dtype=np.uint8)
    reason[found & own] = LIFT_DIRECT
    reason[found & ~own] = LIFT_NEAREST

    if config.edge_mode != "off" and n and found.any():
        in_edge = ((allo**2).sum(axis=1) <= config.edge_radius_px**2 + 1e-9)[None, :]
        nd = np.where(in_edge & (idx >= 0), dep, np.nan)
        with np.errstate(all="ignore"):
            zmin = np.nanmin(np.where(np.isnan(nd), np.inf, nd), axis=1)
            zmax = np.nanmax(np.where(np.isnan(nd), -np.inf, nd), axis=1)
        tol_min = np.maximum(config.edge_abs_tol, config.edge_rel_tol * zmin)
        is_edge = found & np.isfinite(zmin) & (zmax - zmin > tol_min)
        if config.edge_mode == "reject":
            point[is_edge] = -1
            reason[is_edge] = LIFT_AMBIGUOUS
        elif config.edge_mode == "nearer":
            # The closest pixel on the nearer surface.
            with np.errstate(invalid="ignore"):
                on_near = nd <= (zmin + tol_min)[:, None]
            near_d = np.where(on_near, dist, np.inf)
            near_k = np.argmin(near_d, axis=1)
            point[is_edge] = np.where(np.isfinite(near_d[rows_n, near_k]), idx[rows_n, near_k], -1)[is_edge]
            near_own = (allo[near_k] == 0).all(axis=1)
            reason[is_edge] = np.where(near_own, LIFT_DIRECT, LIFT_NEAREST)[is_edge]
        elif config.edge_mode == "median":
            # The closest pixel on the neighbourhood's median surface (robust to a minority of
            # foreground bleed or leaked background points).
            # Only the edge rows' medians are used (the others are NaN).
            zmed = np.full(n, np.nan)
            edge_rows = np.flatnonzero(is_edge)
            if edge_rows.size:
                zmed[edge_rows] = nanmedians(nd[edge_rows])
            with np.errstate(all="ignore"):
                tolm = np.maximum(config.edge_abs_tol, config.edge_rel_tol * zmed)
                on_med = np.abs(nd - zmed[:, None]) <= tolm[:, None]
            med_d = np.where(on_med, dist, np.inf)
            med_k = np.argmin(med_d, axis=1)
            # No pixel on the median surface (e.g. an even split): nothing to take.
            point[is_edge] = np.where(np.isfinite(med_d[rows_n, med_k]), idx[rows_n, med_k], -1)[is_edge]
            med_own = (allo[med_k] == 0).all(axis=1)
            reason[is_edge] = np.where(med_own, LIFT_DIRECT, LIFT_NEAREST)[is_edge]
        else:  # majority: the chosen point's surface must hold most of the neighbourhood
            z0 = dep[rows_n, best]
            tol0 = np.maximum(config.edge_abs_tol, config.edge_rel_tol * z0)
            with np.errstate(invalid="ignore"):
                same = (np.abs(nd - z0[:, None]) <= tol0[:, None]).sum(axis=1)
            occ = (~np.isnan(nd)).sum(axis=1)
            bad = is_edge & (2 * same <= occ)
            point[bad] = -1
            reason[bad] = LIFT_AMBIGUOUS
    # An edge rule that found nothing leaves the keypoint unlifted, never "lifted" without a point.
    reason[(point < 0) & (reason != LIFT_NONE)] = LIFT_AMBIGUOUS
    return Lift(point, reason)


def depth_edge_risk(keypoints: np.ndarray, depth: np.ndarray, vimg: VirtualImage,
                    config: LiftConfig = LiftConfig()) -> np.ndarray:
    """Lifted keypoints beside a depth edge: a small pose error would move them onto another surface.

    The depths of the occupied pixels within ``edge_radius_px`` of the keypoint, with its lifted
    depth among them, are sorted; a jump between two consecutive ones larger than
    max(edge_abs_tol, edge_rel_tol * depth) is a depth discontinuity (a slanted surface, whose
    depths change steadily across the neighbourhood, has none).

    Args:
        keypoints: (N, 2) pixel coordinates (centres at integers).
        depth: (N,) camera-frame depth of each keypoint's lifted point (NaN where not lifted).
        vimg: the virtual image the keypoints were lifted from.
    Returns:
        (N,) bool, True for a lifted keypoint with a depth discontinuity around it.
    """
    kp = np.asarray(keypoints, np.float64).reshape(-1, 2)
    z = np.asarray(depth, np.float64).reshape(-1)
    if len(z) != len(kp):
        raise LimlocError(f"depth_edge_risk: {len(kp)} keypoints but {len(z)} depths")
    h, w = vimg.index.shape
    risk = np.zeros(len(kp), bool)
    lifted = np.isfinite(z) & np.isfinite(kp).all(axis=1)
    if not lifted.any() or h == 0 or w == 0:
        return risk
    off = _offsets(config.edge_radius_px)
    pix = pixel_of(kp[lifted])
    cols = pix[:, None, 0] + off[None, :, 0]
    rows = pix[:, None, 1] + off[None, :, 1]
    inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    cc, rr = np.clip(cols, 0, w - 1), np.clip(rows, 0, h - 1)
    nd = np.where(inside & (vimg.index[rr, cc] >= 0), vimg.depth[rr, cc].astype(np.float64), np.nan)
    nd = np.sort(np.concatenate([z[lifted][:, None], nd], axis=1), axis=1)  # NaN last
    with np.errstate(invalid="ignore"):
        jump = np.diff(nd, axis=1) > np.maximum(config.edge_abs_tol, config.edge_rel_tol * nd[:, :-1])
    risk[lifted] = jump.any(axis=1)
    return risk


@dataclass(frozen=True)
class Refinement:
    """xyz: (N, 3) float64 world point per keypoint (NaN where not lifted).
    refined: (N,) bool, True where xyz is the ray-plane intersection rather than the cloud point."""

    xyz: np.ndarray
    refined: np.ndarray


# Fewest neighbours (the chosen point included) that define a plane worth trusting.
MIN_PLANE_POINTS = 5
# Least share of the neighbours that the chosen plane must hold.
MIN_INLIER_FRACTION = 0.5
# Most neighbours of a grown neighbourhood (LiftConfig.refine_grow).
MAX_GROWN_NEIGHBORS = 96
# Neighbours (nearest first) whose pairs with the chosen point propose candidate planes.
PROPOSERS = 8


def _fit_planes(nbr: np.ndarray, w: np.ndarray):
    """Least-squares planes of weighted point sets.

    Args:
        nbr: (K, k, 3) points; w: (K, k) bool or float weights.
    Returns:
        normal (K, 3) unit, centre (K, 3), count (K,) weight sums, curvature (K,) surface
        variation l0 / (l0 + l1 + l2) of the weighted covariance (0 for a perfect plane), spread
        (K,) l1 / l2 (0 for points on a line, about 1 for a round patch).
    """
    w = np.asarray(w, dtype=np.float64)
    count = w.sum(axis=1)
    # Batched matmuls: a small loop per neighbourhood, several times faster than einsum here.
    centre = np.matmul(w[:, None, :], nbr)[:, 0] / np.maximum(count, 1)[:, None]
    rel = nbr - centre[:, None]
    cov = np.matmul((rel * w[..., None]).transpose(0, 2, 1), rel) / np.maximum(count, 1)[:, None, None]
    evals, evecs = np.linalg.eigh(cov)  # ascending: column 0 is the normal
    tiny = np.finfo(np.float64).tiny
    curvature = evals[:, 0] / np.maximum(evals.sum(axis=1), tiny)
    spread = evals[:, 1] / np.maximum(evals[:, 2], tiny)
    return evecs[:, :, 0], centre, count, curvature, spread


def robust_planes(nbr: np.ndarray, valid: np.ndarray, p0: np.ndarray, spacing, inlier_tol: float):
    """The plane through each chosen point that most of its neighbours lie on.

    Near a crease a least-squares fit over all neighbours blends the two faces, so candidate
    planes through the chosen point and pairs of its nearest neighbours are scored by their
    inliers and the best one's inliers are fitted again. The inlier distance adapts to the cloud:
    max(inlier_tol * spacing, 2.5 * the median rms residual of the plain fits), i.e. to the noise
    of a real scan where most neighbourhoods are planes.

    Args:
        nbr: (K, k, 3) neighbours of each chosen point, nearest first (the point itself first).
        valid: (K, k) bool. p0: (K, 3) the chosen points.
        spacing: metres, one or (K,) (each chosen point's).
    Returns:
        normal (K, 3), centre (K, 3), count (K,) inliers, curvature (K,) and spread (K,) of the
        inlier fit (:func:`_fit_planes`).
    """
    normal, centre, count, curvature, spread = _fit_planes(nbr, valid)
    ok = count >= MIN_PLANE_POINTS
    if not ok.any():
        return normal, centre, count, curvature, spread
    d = np.abs(np.matmul(nbr - centre[:, None], normal[:, :, None])[..., 0])
    rms = np.sqrt((np.where(valid, d, 0.0) ** 2).sum(axis=1) / np.maximum(count, 1))
    tol = np.broadcast_to(np.maximum(inlier_tol * np.asarray(spacing, np.float64), 2.5 * float(np.median(rms[ok]))),
                          (len(nbr),))
    m = min(PROPOSERS, nbr.shape[1])
    i, j = np.triu_indices(m, 1)
    i, j = i[i > 0], j[i > 0]  # index 0 is the chosen point itself
    if not len(i):
        return normal, centre, count, curvature, spread
    a, b = nbr[:, i] - p0[:, None], nbr[:, j] - p0[:, None]
    # a x b as np.cross computes it (a1 b2 - a2 b1, ...), without its generic axis handling.
    cand = np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)  # (K, C, 3)
    norm = np.linalg.norm(cand, axis=2)
    usable = valid[:, i] & valid[:, j] & (norm > 1e-12)
    cand = cand / np.where(norm > 0, norm, 1)[..., None]
    dist = np.abs(np.matmul(cand, (nbr - p0[:, None]).transpose(0, 2, 1)))  # (K, C, k)
    inl = (dist <= tol[:, None, None]) & valid[:, None, :] & usable[..., None]
    score = inl.sum(axis=2) - np.where(usable, 0, 1)  # unusable candidates lose ties
    best = np.argmax(score, axis=1)
    keep = inl[np.arange(len(nbr)), best]
    use = ok & usable.any(axis=1)
    normal2, centre2, count2, curv2, spread2 = _fit_planes(nbr[use], keep[use])
    normal[use], centre[use], count[use], curvature[use], spread[use] = normal2, centre2, count2, curv2, spread2
    return normal, centre, count, curvature, spread


# _drawn_near marks the windows' points in a cloud-sized mask when they are more than this
# fraction of the cloud (1 / share), else takes them with np.unique (measured on 1.9M points:
# 10k ids 1.0 ms by np.unique, 0.45 ms by the mask; 3k ids 0.25 / 0.34 ms).
DRAWN_MASK_SHARE = 256
# Largest window half-size of _drawn_near in pixels.
MAX_DRAWN_REACH = 32


def _drawn_near(vimg: VirtualImage, camera, p0: np.ndarray, radius: np.ndarray, n_cloud: int) -> np.ndarray:
    """(D,) sorted int64 cloud indices drawn in the virtual image near the chosen points, a superset
    of the drawn points within ``radius`` (K,) metres of each of p0 (K, 3, camera frame).

    A drawn point holds the pixel it projects to ("surround" occlusion: a kept point wins its own
    pixel), and a point within r of p0 (depth >= z - r) projects within f r sqrt(1 + (x / z)^2) /
    (z - r) pixels of p0 along x (likewise y: the offset a - (x / z) c of a neighbour at (a, b, c)
    from p0 is at most r sqrt(1 + (x / z)^2)): each point's window reaches that far (+1 for the pixel
    rounding, at most MAX_DRAWN_REACH), so the k-d tree is built over the points the
    neighbourhoods can use and each neighbourhood is the one the whole image gives, whatever the
    other keypoints (a pinhole bound: a distorted camera's holds near the image centre)."""
    h, w = vimg.index.shape
    uv, front = camera.project(p0)
    f = float(np.max(camera.focal_lengths))
    z = p0[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        tilt = np.sqrt(1.0 + (np.maximum(np.abs(p0[:, 0]), np.abs(p0[:, 1])) / z) ** 2)
        px = f * radius * tilt / np.maximum(z - radius, 1e-6)
    use = front & np.isfinite(px)
    reach = np.clip(np.ceil(px[use]) + 1, 1, MAX_DRAWN_REACH).astype(np.int64)
    pix = pixel_of(uv[use])
    parts = []
    # One gather per window size: a (k, side, side) block of the index image (clipped at the
    # borders: a window partly outside reads border pixels, a superset).
    for r in np.unique(reach).tolist():
        p = pix[reach == r]
        g = np.arange(-r, r + 1)
        cols = np.clip(p[:, 0, None] + g, 0, w - 1)
        rows = np.clip(p[:, 1, None] + g, 0, h - 1)
        ids = vimg.index[rows[:, :, None], cols[:, None, :]].reshape(-1)
        parts.append(ids[ids >= 0])
    ids = np.concatenate(parts) if parts else np.zeros(0, np.int64)
    if len(ids) * DRAWN_MASK_SHARE < n_cloud:
        return np.unique(ids).astype(np.int64)
    mark = np.zeros(n_cloud, bool)  # cheaper than np.unique on many repeats (splatted pixels)
    mark[ids] = True
    return np.flatnonzero(mark)


def refine_on_surface(keypoints: np.ndarray, point_idx: np.ndarray, vimg: VirtualImage, xyz: np.ndarray,
                      camera, pose, spacing, config: LiftConfig = LiftConfig()) -> Refinement:
    """3D points on the keypoints' rays, on the plane through each chosen point's neighbourhood.

    Args:
        keypoints: (N, 2) pixel coordinates (centres at integers).
        point_idx: (N,) int64 cloud index per keypoint, -1 none (Lift.point_idx).
        vimg: the virtual image the points came from; its points are the candidate neighbours
            (visible from this camera, so a fit never mixes in hidden surfaces).
        xyz: (P, 3) world cloud. camera, pose: the reference camera and its cam_from_world.
        spacing: cloud spacing in metres (limloc.virtual_image.estimate_spacing), or (P,) per
            point of xyz (limloc.virtual_image.local_spacing): a keypoint's neighbourhood is
            sized by its chosen point's.
    Returns:
        Refinement. With config.refine == "none" every lifted keypoint keeps its cloud point.
        Otherwise, per lifted keypoint: up to refine_neighbors drawn points within
        refine_radius * spacing of its point (camera frame) give a plane (least squares); when at
        least MIN_PLANE_POINTS of them are planar (refine_max_curvature), the ray meets the plane
        at |cos| >= refine_min_incidence in front of the camera, and the intersection is within
        refine_radius * spacing of the point, the intersection replaces it.
    """
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    idx = np.asarray(point_idx, dtype=np.int64).reshape(-1)
    if len(kp) != len(idx):
        raise LimlocError(f"refine: {len(kp)} keypoints but {len(idx)} point indices")
    if np.ndim(spacing) == 0 and (not np.isfinite(spacing) or spacing <= 0):
        raise LimlocError(f"refine: spacing must be finite and > 0, got {spacing}")
    if np.ndim(spacing) > 0 and np.shape(spacing) != (len(xyz),):
        raise LimlocError(f"refine: spacing per point must have shape ({len(xyz)},), got {np.shape(spacing)}")
    out = np.full((len(kp), 3), np.nan)
    refined = np.zeros(len(kp), bool)
    hit = idx >= 0
    if not hit.any():
        return Refinement(out, refined)
    out[hit] = xyz[idx[hit]]
    if config.refine == "none":
        return Refinement(out, refined)
    rows = np.flatnonzero(hit)
    p0 = pose.transform(xyz[idx[rows]])
    ray = camera.unproject(kp[rows])
    ray = ray / np.linalg.norm(ray, axis=1, keepdims=True)
    sp = np.broadcast_to(spacing_at(spacing, idx[rows]), (len(rows),))
    radius = config.refine_radius * sp
    k = int(config.refine_neighbors)
    for _ in range(int(config.refine_grow) + 1):
        good, meet, sparse = _refine_at(kp[rows], p0, ray, vimg, xyz, camera, pose, sp, radius, k, config)
        # Rounded to 1 nm: processes may differ in the last bit (BLAS kernels), and the map's point
        # merging must not (points on a plane at x = 0 would fall on either side of a cell boundary).
        out[rows[good]] = np.round(pose.inverse().transform(meet[good]), 9) + 0.0
        refined[rows[good]] = True
        # Only neighbourhoods that were too small or a line try a larger radius (not creases).
        again = ~good & sparse
        if not again.any():
            break
        # Twice the radius and twice the neighbours (dense lines would fill k on their own).
        rows, p0, ray, sp = rows[again], p0[again], ray[again], sp[again]
        radius, k = 2.0 * radius[again], min(2 * k, MAX_GROWN_NEIGHBORS)
    return Refinement(out, refined)


def _refine_at(kp, p0, ray, vimg, xyz, camera, pose, spacing, radius, k, config):
    """One neighbourhood size of :func:`refine_on_surface` (spacing, radius: (K,) metres per
    keypoint): (good (K,) bool, meet (K, 3) camera frame ray-plane points, sparse (K,) bool: too
    few neighbours or a line of them)."""
    from scipy.spatial import cKDTree

    K = len(kp)
    none = np.zeros(K, bool)
    drawn = _drawn_near(vimg, camera, p0, radius, len(xyz))
    if len(drawn) < MIN_PLANE_POINTS:
        return none, np.full((K, 3), np.nan), ~none
    cam_pts = pose.transform(np.take(xyz, drawn, axis=0))
    k = min(int(k), len(drawn))
    # Built once per image and queried once: an unbalanced, uncompacted tree builds in half the
    # time and finds the same neighbours.
    tree = cKDTree(cam_pts, balanced_tree=False, compact_nodes=False)
    dist, nn = tree.query(p0, k=k, distance_upper_bound=float(radius.max()))
    dist, nn = dist.reshape(K, k), nn.reshape(K, k)
    valid = np.isfinite(dist) & (dist <= radius[:, None])
    nbr = cam_pts[np.where(valid, nn, 0)]  # (K, k, 3)
    normal, centre, count, curvature, spread = robust_planes(nbr, valid, p0, spacing, config.refine_inlier_tol)
    cos = np.einsum("ij,ij->i", normal, ray)
    # A ray along its plane (cos 0) meets it nowhere: t is inf or NaN there, and so is meet (not good).
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.einsum("ij,ij->i", normal, centre) / cos
        meet = ray * t[:, None]
    enough = count >= np.maximum(MIN_PLANE_POINTS, MIN_INLIER_FRACTION * valid.sum(axis=1))
    patch = spread >= config.refine_min_spread if config.refine_min_spread > 0 else np.ones(K, bool)
    # Most neighbours must be on the plane: a few points of clutter can line up by chance.
    good = (enough & patch & (curvature <= config.refine_max_curvature)
            & (np.abs(cos) >= config.refine_min_incidence) & np.isfinite(t) & (t > 0)
            & (np.linalg.norm(meet - p0, axis=1) <= radius))
    return good, meet, ~enough | ~patch


def drop_off_ray(keypoints: np.ndarray, lift: Lift, refinement: Refinement, camera, pose, spacing,
                 config: LiftConfig = LiftConfig()) -> tuple[Lift, Refinement]:
    """Leave unlifted the keypoints whose point was not refined and lies off their ray.

    Args:
        keypoints: (N, 2) pixel coordinates (centres at integers). lift, refinement: their lift and
            refinement (:func:`refine_on_surface`). camera, pose: the reference camera, cam_from_world.
        spacing: cloud spacing in metres, or (P,) per cloud point (each point's own).
    A point is off its ray when farther from it than max_off_ray of its spacings and than the
    lift's pixel reach (max_px at the point's depth; a nearest-pixel lift is that far by design).
    Returns:
        (Lift, Refinement) with those keypoints at point -1, reason LIFT_OFF_RAY, xyz NaN; the
        inputs themselves when config.max_off_ray is 0 or the lift does not refine.
    """
    if config.max_off_ray <= 0 or config.refine == "none":
        return lift, refinement
    cand = np.flatnonzero((lift.point_idx >= 0) & ~refinement.refined)
    if not len(cand):
        return lift, refinement
    p = pose.transform(refinement.xyz[cand])
    ray = camera.unproject(np.asarray(keypoints, np.float64).reshape(-1, 2)[cand])
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    off = np.linalg.norm(p - np.einsum("ij,ij->i", p, ray)[:, None] * ray, axis=1)
    # Off the ray by more than the cloud's sampling there and than the lift's own pixel reach
    # (max_px at the point's depth: a dense cloud's nearest-pixel lift is that far by design).
    reach = config.max_px * np.abs(p[:, 2]) / float(np.mean(camera.focal_lengths))
    drop = cand[off > np.maximum(config.max_off_ray * spacing_at(spacing, lift.point_idx[cand]), reach)]
    if not len(drop):
        return lift, refinement
    idx, reason, xyz = lift.point_idx.copy(), lift.reason.copy(), refinement.xyz.copy()
    idx[drop], reason[drop], xyz[drop] = -1, LIFT_OFF_RAY, np.nan
    return Lift(idx, reason), Refinement(xyz, refinement.refined)
