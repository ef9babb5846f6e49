"""Direct 2D-3D correspondence (paper section 3.3): keypoints take points from the virtual image.

A keypoint takes the point in its own pixel (``LIFT_DIRECT``); on an empty pixel, the point of the
nearest occupied pixel whose centre is within ``max_px`` (``LIFT_NEAREST``); else none
(``LIFT_NONE``). Near depth discontinuities the pixel's point may belong to the other surface
(the fused cloud is blurred by a few centimetres, and keypoints like corners sit on edges), so
``edge_mode`` decides what happens when the depths around a keypoint disagree (``LIFT_AMBIGUOUS``
marks keypoints left unlifted for that reason).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from .errors import LimlocError
from .virtual_image import VirtualImage, pixel_of

LIFT_DIRECT = 0
LIFT_NEAREST = 1
LIFT_NONE = 2
LIFT_AMBIGUOUS = 3
REASONS = {LIFT_DIRECT: "direct", LIFT_NEAREST: "nearest", LIFT_NONE: "none", LIFT_AMBIGUOUS: "ambiguous"}

EDGE_MODES = ("off", "reject", "nearer", "majority", "median")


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
    """

    max_px: float = 2.5
    edge_mode: str = "median"
    edge_radius_px: float = 4.0
    edge_abs_tol: float = 0.02
    edge_rel_tol: float = 0.01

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
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                zmed = np.nanmedian(np.where(is_edge[:, None], nd, np.nan), axis=1)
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
