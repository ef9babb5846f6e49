"""A voxel-cell index over a cloud, built once and reused to frustum-cull it for many cameras.

Points are grouped by cubic cell; each non-empty cell keeps the bounding box of its own points.
Culling tests the boxes against the camera's frustum (conservatively: a box is dropped only when it
lies entirely outside one bounding plane) and hands the points of the remaining cells to the exact
per-point test, so an indexed cull returns exactly what the brute-force cull returns.

The index does not keep the cloud alive; it stores a checksum (the coordinate sum) that
:meth:`CloudIndex.check` compares against the cloud it is used with. The cloud must not be
modified in place after the index is built (a change that keeps the sum cannot be detected).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import Camera, Pose
from .cloud import validate_xyz
from .errors import LimlocError
from .rows import bounds

# Average points per cell the automatic cell size aims at (for points filling the bounding box;
# surface clouds put more in each occupied cell).
TARGET_POINTS_PER_CELL = 64


@dataclass(frozen=True)
class CloudIndex:
    """Points grouped by voxel cell.

    cell_size: cell edge in metres.
    order: (N,) int64 point indices, grouped by cell (ascending within a cell).
    starts: (C+1,) int64; cell c holds ``order[starts[c]:starts[c+1]]``.
    lo, hi: (C, 3) float64 bounding box of each cell's points.
    checksum: (1,) float64 coordinate sum of the cloud the index was built from.
    """

    cell_size: float
    order: np.ndarray = field(repr=False)
    starts: np.ndarray = field(repr=False)
    lo: np.ndarray = field(repr=False)
    hi: np.ndarray = field(repr=False)
    checksum: np.ndarray = field(repr=False)

    @property
    def n_points(self) -> int:
        return int(len(self.order))

    @property
    def n_cells(self) -> int:
        return int(len(self.lo))

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.order, self.starts, self.lo, self.hi))

    def matches(self, xyz: np.ndarray) -> bool:
        """Whether ``xyz`` (N, 3) float64, already validated, is the cloud this index was built from."""
        return len(xyz) == self.n_points and bool(np.array_equal(cloud_checksum(xyz), self.checksum))

    def check(self, xyz: np.ndarray) -> None:
        """Raise LimlocError unless ``xyz`` is the cloud this index was built from."""
        if not self.matches(xyz):
            raise LimlocError(
                f"cloud index was built for another cloud ({self.n_points} points; got {len(xyz)} "
                "points or different coordinates)"
            )


def cloud_checksum(xyz: np.ndarray) -> np.ndarray:
    """(1,) float64 sum of all coordinates: one contiguous pass, non-finite when a coordinate is
    (or on overflow)."""
    a = np.ascontiguousarray(xyz, dtype=np.float64)
    return np.array([np.add.reduce(a.reshape(-1))])


def auto_cell_size(lo: np.ndarray, hi: np.ndarray, n: int) -> float:
    """Cell edge giving about TARGET_POINTS_PER_CELL points per cell of the bounding box."""
    ext = np.asarray(hi, np.float64) - np.asarray(lo, np.float64)
    scale = float(ext.max()) if len(ext) else 0.0
    if not scale > 0:
        return 1.0
    # Flat or linear clouds: give the thin axes a nominal thickness so the volume is not zero.
    ext = np.maximum(ext, scale * 1e-3)
    cells = max(1.0, n / TARGET_POINTS_PER_CELL)
    return float(np.cbrt(np.prod(ext) / cells))


def _stable_key_order(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((N,) int64 np.argsort(key, kind="stable"), key in that order) for (N,) int64 keys >= 0:
    one sort of key | row bits (a value sort, faster than the stable argsort) where they fit."""
    n = len(key)
    ibits = max(1, (n - 1).bit_length())
    if n == 0 or int(key.max()).bit_length() + ibits > 63:
        order = np.argsort(key, kind="stable").astype(np.int64)
        return order, key[order]
    packed = key << ibits
    packed |= np.arange(n, dtype=np.int64)
    packed.sort()
    ks = packed >> ibits
    packed &= (1 << ibits) - 1
    return packed, ks


def build_index(xyz: np.ndarray, cell_size: float | None = None) -> CloudIndex:
    """Group the cloud's points by cell.

    Args:
        xyz: (N, 3) world points.
        cell_size: cell edge in metres (None: from the bounding box and point count).
    Returns:
        CloudIndex.
    """
    xyz = validate_xyz(xyz, "cloud")
    n = len(xyz)
    if n == 0:
        z = np.zeros((0, 3))
        return CloudIndex(1.0 if cell_size is None else float(cell_size), np.zeros(0, np.int64),
                          np.zeros(1, np.int64), z, z.copy(), np.zeros(1))
    lo, hi = bounds(xyz)
    if cell_size is None:
        cell_size = auto_cell_size(lo, hi, n)
    if not np.isfinite(cell_size) or cell_size <= 0:
        raise LimlocError(f"cloud index cell_size must be finite and > 0, got {cell_size}")
    dims = np.floor((hi - lo) / cell_size).astype(np.int64) + 1
    if float(np.prod(dims.astype(np.float64))) >= 2.0**62:
        raise LimlocError(f"cloud index: cell_size {cell_size} is too small for the cloud's extent")
    # Column by column (no (N, 3) temporaries): min(floor((x - lo) / cell), dims - 1), row-major.
    key = None
    for c in range(3):
        a = xyz[:, c] - lo[c]
        a /= cell_size
        np.floor(a, out=a)
        k = a.astype(np.int64)
        np.minimum(k, dims[c] - 1, out=k)
        if key is None:
            key = k
        else:
            key *= dims[c]
            key += k
    order, ks = _stable_key_order(key)
    first = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    starts = np.r_[first, n].astype(np.int64)
    pts = np.take(xyz, order, axis=0)  # whole rows: several times faster than xyz[order]
    cell_lo = np.minimum.reduceat(pts, first, axis=0)
    cell_hi = np.maximum.reduceat(pts, first, axis=0)
    return CloudIndex(float(cell_size), order, starts, cell_lo, cell_hi, cloud_checksum(xyz))


def _pinhole_planes(camera: Camera, margin_px: float) -> np.ndarray:
    """(4, 3) camera-frame normals n of the image's side planes through the centre (inside: n.x >= 0).

    The planes are those of ``Camera.in_image`` with the margin: ``u >= -0.5 - m`` is
    ``fx x + (cx' + 0.5 + m) z >= 0`` and so on (cx' the principal point with centres at integers).
    """
    K = camera.K()
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    m = float(margin_px)
    w, h = camera.width, camera.height
    return np.array(
        [
            [fx, 0.0, cx + 0.5 + m],
            [-fx, 0.0, w - 0.5 + m - cx],
            [0.0, fy, cy + 0.5 + m],
            [0.0, -fy, h - 0.5 + m - cy],
        ]
    )


def frustum_cells(
    index: CloudIndex,
    camera: Camera,
    pose: Pose,
    margin_px: float = 0.0,
    near: float = 1e-3,
    far: float | None = None,
) -> np.ndarray:
    """Cells whose bounding box may hold a point of the camera's frustum (:func:`boxes_in_frustum`).

    Returns:
        (K,) int64 cell ids, ascending.
    """
    return boxes_in_frustum(index.lo, index.hi, camera, pose, margin_px, near, far)


def boxes_in_frustum(
    lo: np.ndarray,
    hi: np.ndarray,
    camera: Camera,
    pose: Pose,
    margin_px: float = 0.0,
    near: float = 1e-3,
    far: float | None = None,
) -> np.ndarray:
    """Boxes that may hold a point of the camera's frustum (the cull of :func:`limloc.visibility.frustum_cull`
    with the same margin and clipping keeps no point outside them).

    A box is dropped only when it lies entirely outside one bounding plane: pinhole models test
    the four side planes and near/far; other models (whose image border is curved) near/far only.

    Args:
        lo, hi: (C, 3) float64 world-frame box corners (cells of an index, tiles of a store).
    Returns:
        (K,) int64 box ids, ascending.
    """
    lo, hi = np.asarray(lo, np.float64).reshape(-1, 3), np.asarray(hi, np.float64).reshape(-1, 3)
    if len(lo) == 0:
        return np.zeros(0, np.int64)
    # World-frame planes n_w . X + d >= 0 (inside); n_w = R^T n_cam, through the centre for sides.
    normals = [np.array([0.0, 0.0, 1.0])]
    offsets = [-float(near)]
    if far is not None:
        normals.append(np.array([0.0, 0.0, -1.0]))
        offsets.append(float(far))
    if camera.is_pinhole:
        for n in _pinhole_planes(camera, margin_px):
            normals.append(n / np.linalg.norm(n))
            offsets.append(0.0)
    n_cam = np.array(normals)
    d_cam = np.array(offsets)
    # Camera frame: n.(R X + t) + d = (R^T n).X + (n.t + d).
    n_w = n_cam @ pose.R
    d_w = n_cam @ pose.t + d_cam
    # Slack for round-off between this test and the per-point one (boxes are exact point bounds).
    scale = np.abs(lo).max() + np.abs(hi).max() + np.abs(pose.t).max() + 1.0
    slack = 1e-9 * scale
    keep = np.ones(len(lo), dtype=bool)
    for nw, dw in zip(n_w, d_w):
        # The box corner farthest along the normal.
        corner = np.where(nw >= 0, hi, lo)
        keep &= np.einsum("ij,j->i", corner, nw) + dw >= -slack
    return np.flatnonzero(keep).astype(np.int64)


def cell_points(index: CloudIndex, cells: np.ndarray) -> np.ndarray:
    """(K,) int64 ascending point indices of the given cells."""
    cells = np.asarray(cells, dtype=np.int64)
    if len(cells) == 0:
        return np.zeros(0, np.int64)
    s, e = index.starts[cells], index.starts[cells + 1]
    counts = e - s
    total = int(counts.sum())
    # Concatenated ranges s[i]:e[i] without a Python loop.
    pos = np.arange(total, dtype=np.int64) - np.repeat(np.cumsum(counts) - counts - s, counts)
    sel = index.order[pos]
    if total * 8 < index.n_points:
        return np.sort(sel)
    # A mask is cheaper than sorting when many points are selected.
    mask = np.zeros(index.n_points, dtype=bool)
    mask[sel] = True
    return np.flatnonzero(mask).astype(np.int64)


_INDEX_ARRAYS = ("order", "starts", "lo", "hi", "checksum")


def save_index(index: CloudIndex, directory: str | os.PathLike) -> Path:
    """Write the index as .npy files in ``directory`` (created) for :func:`load_index`."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    for name in _INDEX_ARRAYS:
        np.save(d / f"{name}.npy", getattr(index, name))
    np.save(d / "cell_size.npy", np.array([index.cell_size]))
    return d


def load_index(directory: str | os.PathLike, mmap: bool = True) -> CloudIndex:
    """The index :func:`save_index` wrote, its arrays memory-mapped read-only by default (worker
    processes then share one copy in the page cache)."""
    d = Path(directory)
    try:
        arrays = {name: np.load(d / f"{name}.npy", mmap_mode="r" if mmap else None) for name in _INDEX_ARRAYS}
        cell_size = float(np.load(d / "cell_size.npy")[0])
    except (OSError, ValueError, IndexError) as e:
        raise LimlocError(f"{d}: unreadable cloud index ({e})") from e
    return CloudIndex(cell_size, **arrays)
