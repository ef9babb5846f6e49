"""Keypoint fates: what happened to each reference keypoint in a build, defined once.

Every keypoint of a reference image ends in exactly one fate. The build counts them per image in
stats.json, the viewer colours keypoints by them and the rerun log uses their ids as class ids;
all three read this table, and the README's legend is generated from it (:func:`legend_markdown`).

Decided in this order (the first that applies):

1. ``outside-image``: the keypoint's pixel is not inside the image (or not finite).
2. ``lifted-refined``: lifted, and its point was moved onto the fitted surface along its ray
   (:func:`limloc.lift.refine_on_surface`).
3. ``lifted``: lifted; its point is the cloud point as it is.
4. ``depth-edge``: left unlifted because the depths around it disagree (``LIFT_AMBIGUOUS``).
5. ``off-ray``: left unlifted because no surface fits its point's neighbourhood and that point
   lies off the keypoint's ray by more than ``max_off_ray`` of its spacings (``LIFT_OFF_RAY``).
6. ``removed-by-visibility``: no visible point within ``max_px``, but a frustum point that the
   visibility step removed projects within ``max_px`` of it: without hidden point removal it
   would have taken that point.
7. ``no-point``: no cloud point within ``max_px`` at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import LimlocError
from .rows import finite_rows


@dataclass(frozen=True)
class Fate:
    """id: stable small integer (arrays, rerun class ids). key: stable name (stats.json).
    label: what it means, for people. color: RGB. lifted: the keypoint has a 3D point."""

    id: int
    key: str
    label: str
    color: tuple[int, int, int]
    lifted: bool


FATE_LIFTED = Fate(0, "lifted", "lifted: took the cloud point at its pixel", (40, 200, 80), True)
FATE_REFINED = Fate(1, "lifted-refined", "lifted, its point refined onto the surface", (0, 170, 200), True)
FATE_NO_POINT = Fate(2, "no-point", "no point within max_px", (255, 215, 0), False)
FATE_REMOVED = Fate(3, "removed-by-visibility", "its point was removed by visibility", (230, 40, 40), False)
FATE_EDGE = Fate(4, "depth-edge", "depth-edge ambiguous: left unlifted", (255, 130, 0), False)
FATE_OUTSIDE = Fate(5, "outside-image", "outside the valid image", (150, 150, 150), False)
FATE_OFF_RAY = Fate(6, "off-ray", "no surface fits and its point is off the ray: left unlifted", (180, 80, 220), False)

FATES: tuple[Fate, ...] = (FATE_LIFTED, FATE_REFINED, FATE_NO_POINT, FATE_REMOVED, FATE_EDGE, FATE_OUTSIDE,
                           FATE_OFF_RAY)
BY_ID = {f.id: f for f in FATES}
BY_KEY = {f.key: f for f in FATES}
LIFTED_IDS = tuple(f.id for f in FATES if f.lifted)
assert [f.id for f in FATES] == list(range(len(FATES))), "fate ids index FATES"


def _square(radius: float) -> np.ndarray:
    """(K, 2) int64 pixel offsets of the square that holds every pixel centre within ``radius`` of
    a point in the pixel at offset (0, 0) (the exact distance is tested by the caller)."""
    r = int(np.ceil(radius)) + 1
    g = np.arange(-r, r + 1)
    du, dv = np.meshgrid(g, g)
    return np.stack([du.ravel(), dv.ravel()], axis=1)


def occupancy(u: np.ndarray, v: np.ndarray, size: tuple[int, int], select: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: the pixels holding a point.

    Args:
        u, v: (M,) pixel coordinates of points (centres at integers); outside or non-finite ones
            are ignored. select: (M,) bool, only these points (all when None).
        size: (width, height).
    """
    from .visibility import CHUNK

    w, h = size
    occ = np.zeros(h * w, bool)
    u, v = np.asarray(u, np.float64).reshape(-1), np.asarray(v, np.float64).reshape(-1)
    # In cache-sized steps over the columns (a frustum's points are millions). A point's pixel is
    # floor(x + 0.5): the image test runs on x + 0.5 in floats (NaN and huge values fall outside
    # before any cast), and inside it the cast's truncation is that floor (x + 0.5 >= 0).
    for s in range(0, len(u), CHUNK):
        cu = u[s:s + CHUNK] + 0.5
        cv = v[s:s + CHUNK] + 0.5
        ok = cu >= 0
        ok &= cu < w
        ok &= cv >= 0
        ok &= cv < h
        if select is not None:
            ok &= select[s:s + CHUNK]
        lin = cv[ok].astype(np.int64)
        lin *= w
        lin += cu[ok].astype(np.int64)
        occ[lin] = True
    return occ.reshape(h, w)


def near_points(keypoints: np.ndarray, uv: np.ndarray, size: tuple[int, int], radius: float) -> np.ndarray:
    """(N,) bool: some point of ``uv`` has its pixel centre within ``radius`` px of the keypoint.

    Args:
        keypoints: (N, 2) pixel coordinates (centres at integers), inside the image.
        uv: (M, 2) pixel coordinates of points (centres at integers); outside ones are ignored.
        size: (width, height).
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    return near_occupied(keypoints, occupancy(uv[:, 0], uv[:, 1], size), radius)


def near_occupied(keypoints: np.ndarray, occupied: np.ndarray, radius: float) -> np.ndarray:
    """(N,) bool: some pixel of the (H, W) bool ``occupied`` (:func:`occupancy`) has its centre
    within ``radius`` px of the keypoint ((N, 2) pixel coordinates, centres at integers)."""
    from .virtual_image import pixel_of

    h, w = occupied.shape
    kp = np.asarray(keypoints, np.float64).reshape(-1, 2)
    if not len(kp) or not occupied.any():
        return np.zeros(len(kp), bool)
    base = pixel_of(kp)
    off = _square(radius)
    cols = base[:, None, 0] + off[None, :, 0]
    rows = base[:, None, 1] + off[None, :, 1]
    inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    close = np.hypot(cols - kp[:, None, 0], rows - kp[:, None, 1]) <= radius + 1e-9
    return (inside & close & occupied[rows.clip(0, h - 1), cols.clip(0, w - 1)]).any(axis=1)


def keypoint_fates(keypoints: np.ndarray, point_idx: np.ndarray, reason: np.ndarray, refined: np.ndarray | None,
                   removed: np.ndarray, size: tuple[int, int], max_px: float) -> np.ndarray:
    """(N,) uint8 fate id per keypoint (the order of the module docstring).

    Args:
        keypoints: (N, 2) pixel coordinates (centres at integers).
        point_idx: (N,) int64 cloud index per keypoint, -1 not lifted (limloc.lift.Lift).
        reason: (N,) uint8 limloc.lift LIFT_* codes.
        refined: (N,) bool, the point was moved onto the surface (limloc.lift.Refinement); None: none was.
        removed: (H, W) bool :func:`occupancy` of the frustum points the visibility step removed.
        size: (width, height). max_px: the lift's radius (LiftConfig.max_px).
    """
    from .lift import LIFT_AMBIGUOUS, LIFT_OFF_RAY
    from .virtual_image import pixel_of

    kp = np.asarray(keypoints, np.float64).reshape(-1, 2)
    idx = np.asarray(point_idx).reshape(-1)
    reason = np.asarray(reason).reshape(-1)
    if not (len(kp) == len(idx) == len(reason)) or (refined is not None and len(refined) != len(kp)):
        raise LimlocError(f"fates: {len(kp)} keypoints, {len(idx)} point indices, {len(reason)} reasons")
    w, h = size
    if np.shape(removed) != (h, w) or np.asarray(removed).dtype != bool:
        raise LimlocError(f"fates: removed points must be an ({h}, {w}) bool occupancy, got "
                          f"{np.shape(removed)} {np.asarray(removed).dtype}")
    fates = np.full(len(kp), FATE_NO_POINT.id, np.uint8)
    finite = finite_rows(kp)
    pix = np.full((len(kp), 2), -1, np.int64)
    pix[finite] = pixel_of(kp[finite])
    inside = finite & (pix[:, 0] >= 0) & (pix[:, 0] < w) & (pix[:, 1] >= 0) & (pix[:, 1] < h)
    lifted = idx >= 0
    unlifted = inside & ~lifted & (reason != LIFT_AMBIGUOUS) & (reason != LIFT_OFF_RAY)
    rows = np.flatnonzero(unlifted)
    fates[rows[near_occupied(kp[rows], removed, max_px)]] = FATE_REMOVED.id
    fates[inside & ~lifted & (reason == LIFT_AMBIGUOUS)] = FATE_EDGE.id
    fates[inside & ~lifted & (reason == LIFT_OFF_RAY)] = FATE_OFF_RAY.id
    fates[inside & lifted] = FATE_LIFTED.id
    if refined is not None:
        fates[inside & lifted & np.asarray(refined, bool)] = FATE_REFINED.id
    fates[~inside] = FATE_OUTSIDE.id
    return fates


def fate_counts(fates: np.ndarray) -> dict[str, int]:
    """{fate key: count} over every fate (zeros included), in table order."""
    n = np.bincount(np.asarray(fates, np.int64).reshape(-1), minlength=len(FATES))
    if len(n) > len(FATES):
        raise LimlocError(f"fates: unknown fate id {len(n) - 1}")
    return {f.key: int(n[f.id]) for f in FATES}


def legend_markdown() -> str:
    """The README's legend table (colour swatch as hex, key, meaning)."""
    lines = ["| id | colour | fate | meaning |", "|---|---|---|---|"]
    for f in FATES:
        hexc = "#{:02x}{:02x}{:02x}".format(*f.color)
        lines.append(f"| {f.id} | `{hexc}` | `{f.key}` | {f.label} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(legend_markdown())
