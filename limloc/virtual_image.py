"""LiDAR virtual images: the visible points projected into a reference camera (paper section 3.3).

Each pixel keeps the nearest (smallest camera z) of the points that cover it, so the virtual
image overlays the reference image exactly and keypoints can take 3D points by pixel position.
Pixel ``(u, v)`` covers ``[u-0.5, u+0.5) x [v-0.5, v+0.5)`` (centres at integers): a point
projecting to ``(u, v)`` lands in ``index[floor(v + 0.5), floor(u + 0.5)]``.

Exact mode (``spacing=None``): a point covers its own pixel only. Where the cloud is sparse
relative to the pixels (a 2 cm cloud at 2 m is a point every 5 px at f = 500), that leaves holes
between foreground points through which hidden background points show, and keypoints get
lifted onto the wrong surface.

Splat mode (``spacing`` given, :func:`estimate_spacing` once per cloud): a point at camera depth
``z`` has a disc of radius ``r = clip(f * spacing * splat_scale / z, 0.5, max_splat_px)`` pixels
around its projection (``f`` the mean focal length), and occlusion is decided with the discs:

* ``occlusion="nearest"``: plain surface splatting. Each disc covers the pixels whose centre is
  within ``r`` (and always its own pixel); each pixel keeps the nearest covering point and its
  camera z, except that covering points within ``depth_band * spacing`` of that nearest depth
  count as one surface and the one projecting closest to the pixel wins (without that band a
  pixel takes the front-most of its overlapping neighbours, up to ``r`` away on a slanted
  surface). A surface hides whatever lies behind it, but its silhouette grows by about
  ``r`` minus half a point gap, so keypoints just outside it are lifted onto it.
* ``occlusion="surround"`` (default): a pixel's nearest point is hidden when, in each of the four
  quadrants around the pixel, the disc of a point nearer by more than ``depth_band * spacing``
  reaches the pixel (:func:`surrounded`): a point seen through a gap of a nearer surface has that
  surface all around, while a point just outside a silhouette keeps a free side and a plane
  never hides itself. Then every pixel takes the kept point projecting closest to it, if that
  point's disc reaches (a distance transform), so silhouettes stay where the points put them and
  discs can be large enough to close every gap.

Measured (benchmarks/splat_sweep.py; demo = assets/demo_scene, every 3rd reference; real =
7-Scenes redkitchen import, every 7th): "surround" with splat_scale 3 keeps lifted points on the
keypoint's true surface far more often than "nearest" at any scale (99 % vs 97-98 % within 1 mm
on the demo) and does not move the real-data lift error; depth_band trades the demo's hidden
points (smaller is better: back faces of thin boxes are within a few centimetres) against the
real fused cloud, whose surfaces are centimetres thick (larger is better). With depth_band 4 (the
default) 99.4 % of the demo's points hidden behind another object and 98.1 % of all its hidden points
(back and side faces just around a box's own edge included) stay out of the virtual image (band 8:
99.3 % / 97.2 %); on the real import bands 2 to 12 give the same lift ratio and error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .camera import Camera, Pose, projected_valid
from .errors import LimlocError
from .rows import medians

# Defaults chosen on the demo scene and 7-Scenes (module docstring).
SPLAT_SCALE = 3.0
MAX_SPLAT_PX = 16.0
DEPTH_BAND = 4.0
OCCLUSION = "surround"
OCCLUSIONS = ("surround", "nearest")
# "local": a spacing per point (:func:`local_spacing`); "cloud": one for the whole cloud.
SPACING_MODES = ("local", "cloud")
# Neighbours whose distance measures how sparse the cloud is around a point (:func:`local_spacing`).
LOCAL_K = 8
# Most a point's spacing may exceed the cloud's: bounds the discs' and neighbourhoods' cost.
MAX_LOCAL_FACTOR = 8.0
# Least sparsity factor that raises a point's spacing. A surface's border and corner points see
# neighbours on one side or in one quadrant only (up to 2x farther); raising them would grow
# silhouettes.
MIN_LOCAL_FACTOR = 2.0
# surrounded(): offsets within this percentile of the disc radii shift whole images; the larger
# discs beyond it are visited pixel by pixel.
COMMON_REACH_PERCENTILE = 99.0


@dataclass(frozen=True)
class VirtualImageConfig:
    """How points are drawn into virtual images.

    splat: draw each point as a disc sized by the cloud spacing (module docstring); False draws
        exact pixels.
    splat_scale: disc radius in units of the cloud spacing (projected at the point's depth).
    max_splat_px: upper bound of the disc radius in pixels (very near points); the surround
        test's cost grows with its square.
    spacing: cloud spacing in metres; None estimates it once per cloud (:func:`estimate_spacing`).
    spacing_mode: "local" (default): each point's spacing is the cloud's, raised where the cloud
        around it is sparser than typical (:func:`local_spacing`: far walls of a LiDAR capture);
        "cloud": the cloud's spacing for every point.
    occlusion: "surround" or "nearest" (module docstring).
    depth_band: in units of the spacing: how much nearer a disc must be to hide a point
        ("surround"), or the depth range counted as one surface ("nearest").
    """

    splat: bool = True
    splat_scale: float = SPLAT_SCALE
    max_splat_px: float = MAX_SPLAT_PX
    spacing: float | None = None
    occlusion: str = OCCLUSION
    depth_band: float = DEPTH_BAND
    spacing_mode: str = "local"

    def __post_init__(self):
        if not isinstance(self.splat, (bool, np.bool_)):
            raise LimlocError(f"virtual image splat must be a boolean, got {self.splat!r}")
        if not np.isfinite(self.splat_scale) or self.splat_scale <= 0:
            raise LimlocError(f"virtual image splat_scale must be finite and > 0, got {self.splat_scale}")
        if not np.isfinite(self.max_splat_px) or not 0.5 <= self.max_splat_px <= 64:
            raise LimlocError(f"virtual image max_splat_px must be in [0.5, 64], got {self.max_splat_px}")
        if self.spacing is not None and (not np.isfinite(self.spacing) or self.spacing <= 0):
            raise LimlocError(f"virtual image spacing must be finite and > 0 (or None), got {self.spacing}")
        if self.occlusion not in OCCLUSIONS:
            raise LimlocError(f"virtual image occlusion must be one of {', '.join(OCCLUSIONS)}, got {self.occlusion!r}")
        if not np.isfinite(self.depth_band) or self.depth_band < 0:
            raise LimlocError(f"virtual image depth_band must be finite and >= 0, got {self.depth_band}")
        if self.spacing_mode not in SPACING_MODES:
            raise LimlocError(f"virtual image spacing_mode must be one of {', '.join(SPACING_MODES)}, "
                              f"got {self.spacing_mode!r}")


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


def pixel_index(u: np.ndarray, v: np.ndarray, width: int, shift: float = 0.0) -> np.ndarray:
    """(K,) int64 linear index row * width + column of the pixels :func:`pixel_of` gives for
    ``uv + shift``, from the (K,) float64 coordinate columns u, v: the same rounding, column by
    column in float (integer values, exact below 2**53), without (K, 2) temporaries."""
    col = np.add(u, shift, dtype=np.float64)
    row = np.add(v, shift, dtype=np.float64)
    for c in (col, row):
        c += 0.5
        np.floor(c, out=c)
    row *= width
    row += col
    return row.astype(np.int64)


# splitmix64's finaliser constants: a cheap, well-mixed 64-bit hash of a point's coordinates.
_MIX = (np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB), np.uint64(0x9E3779B97F4A7C15))


def _mix(h: np.ndarray, columns) -> np.ndarray:
    """h (K,) uint64 mixed with each (K,) uint64 column in turn (splitmix64's finaliser), in place."""
    for col in columns:
        h ^= col
        for shift, mul in ((30, _MIX[0]), (27, _MIX[1])):
            h ^= h >> np.uint64(shift)
            h *= mul
        h ^= h >> np.uint64(31)
    return h


def _seeded(n: int, seed: int) -> np.ndarray:
    return np.full(n, ((int(seed) + 1) * int(_MIX[2])) % 2**64, np.uint64)  # Python ints: no scalar overflow


def point_hash(xyz: np.ndarray, seed: int = 0) -> np.ndarray:
    """(K,) uint64 hash of each of the (K, 3) points' float64 coordinates (-0.0 as 0.0): a value
    of the point itself, the same wherever it sits in a cloud or a tile."""
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    return _mix(_seeded(len(xyz), seed), ((xyz[:, c] + 0.0).view(np.uint64) for c in range(3)))  # + 0.0: -0.0 as 0.0


# The spacing sample takes whole cells of this size (metres), counted from the cloud's lowest
# corner: a point moves to another cell only when the cloud is moved so far that rounding shifts
# it across a cell's face (at 2,000 km from the origin, coordinates round to 0.2 nm). The faces
# sit SAMPLE_CELL_PHASE of a cell off the corner's grid, away from surfaces at round distances
# from it (a floor at the corner, walls whole centimetres apart).
SAMPLE_CELL_M = 0.01
SAMPLE_CELL_PHASE = 0.3819660112501051  # 2 - golden ratio: far from every simple fraction


def spacing_sample(xyz: np.ndarray, corner: np.ndarray, total: int, sample: int = 20000, seed: int = 0,
                   chunk: int = 1 << 20) -> np.ndarray:
    """(S,) int64 ascending rows of the (K, 3) points xyz whose neighbour distances
    :func:`estimate_spacing` measures: those in the cells (SAMPLE_CELL_M, from ``corner``, the
    whole cloud's lowest one) whose hash falls in the lowest sample / total of its range, about
    ``sample`` of a cloud of ``total`` points (all when total <= sample). Chosen by where the
    points are, not by their rows: the same points whatever the cloud's order, and a tile store's
    tiles (xyz a tile, total the store's size) sample together what the whole cloud samples.
    """
    n = len(xyz)
    if total <= sample:
        return np.arange(n, dtype=np.int64)
    limit = np.uint64(min(int(sample / total * 2.0**64), 2**64 - 1))
    corner = np.asarray(corner, np.float64).reshape(3)
    rows = []
    for s in range(0, n, chunk):
        cell = np.floor((np.asarray(xyz[s:s + chunk], np.float64) - corner) / SAMPLE_CELL_M + SAMPLE_CELL_PHASE)
        cell = cell.astype(np.int64)
        h = _mix(_seeded(len(cell), seed), (cell[:, c].view(np.uint64) for c in range(3)))
        rows.append(np.flatnonzero(h < limit) + s)
    return np.concatenate(rows or [np.zeros(0, np.int64)]).astype(np.int64, copy=False)


def estimate_spacing(xyz: np.ndarray, sample: int = 20000, seed: int = 0) -> float:
    """Median nearest-neighbour distance of the cloud, in metres, over a deterministic sample.

    The sample (:func:`spacing_sample`) is chosen by where the points are, and the distances are
    measured from the cloud's lowest corner: the estimate does not depend on the cloud's order
    (a tile store holds the points tile by tile), nor on its frame beyond rounding (a capture
    moved into a projected frame).

    Args:
        xyz: (N, 3) points, N >= 2. sample: about how many points are measured (all when
            N <= sample). seed: picks the sample.
    Returns:
        The median over the sample of each point's distance to its nearest distinct point among
        its 3 nearest (exact duplicates say nothing about the spacing).
    """
    if int(sample) < 1:
        raise LimlocError(f"spacing sample must be >= 1, got {sample}")
    xyz = _spacing_cloud(xyz)
    return _estimate_checked(xyz, sample_rows(xyz, sample, seed))


def sample_rows(xyz: np.ndarray, sample: int = 20000, seed: int = 0) -> np.ndarray:
    """:func:`spacing_sample` of a whole (N, 3) cloud; every point when the cells draw none."""
    rows = spacing_sample(xyz, _corner(xyz), len(xyz), sample, seed)
    return rows if len(rows) else np.arange(len(xyz), dtype=np.int64)


def _estimate_checked(xyz: np.ndarray, rows: np.ndarray) -> float:
    """:func:`estimate_spacing` of a cloud :func:`_spacing_cloud` has checked, over its rows ``rows``."""
    from scipy.spatial import cKDTree

    k = min(4, len(xyz))
    rel = xyz - _corner(xyz)
    # Unbalanced: builds in two thirds of the time; only the distances are used, which any tree finds.
    dist, _ = cKDTree(rel, balanced_tree=False).query(rel[rows], k=k, workers=-1)
    return spacing_from_nearest(nearest_distinct(dist.reshape(len(rows), k)))


def _spacing_cloud(xyz) -> np.ndarray:
    """The (N, 3) float64 cloud :func:`estimate_spacing` measures, checked (N >= 2, finite)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise LimlocError(f"cloud: points must have shape (N, 3), got {xyz.shape}")
    if len(xyz) < 2:
        raise LimlocError(f"cloud: spacing needs at least 2 points, got {len(xyz)}")
    if not np.isfinite(xyz).all():
        raise LimlocError("cloud: points contain NaN or infinite values")
    return xyz


def estimate_local_spacing(xyz: np.ndarray) -> tuple[float, np.ndarray]:
    """(:func:`estimate_spacing` (P, 3) xyz, :func:`local_spacing` of xyz at that spacing): the same
    two values from one neighbour search (the per-point pass's lists hold the estimate's)."""
    xyz = _spacing_cloud(xyz)
    d, nn, near = _kth_neighbours(xyz, LOCAL_K, nearest_rows=sample_rows(xyz))
    spacing = spacing_from_nearest(near)
    return spacing, _local_from_neighbours(d, nn, spacing, MAX_LOCAL_FACTOR, MIN_LOCAL_FACTOR)


def nearest_distinct(dist: np.ndarray) -> np.ndarray:
    """(r,) float64 distance of each point to its nearest distinct point among its 3 nearest
    (inf where they coincide with it), from (r, k) ascending neighbour distances (column 0: the
    point itself)."""
    d = np.asarray(dist, np.float64)[:, 1:4]
    return np.where(d > 0, d, np.inf).min(axis=1, initial=np.inf)


def spacing_from_nearest(near: np.ndarray) -> float:
    """:func:`estimate_spacing`'s result from its sampled points' :func:`nearest_distinct` distances."""
    near = near[np.isfinite(near)]
    if not len(near):
        raise LimlocError("cloud: all sampled points coincide with their neighbours; no spacing")
    return float(np.median(near))


def local_spacing(xyz: np.ndarray, spacing: float, k: int = LOCAL_K, max_factor: float = MAX_LOCAL_FACTOR,
                  min_factor: float = MIN_LOCAL_FACTOR, block: int = 1 << 20) -> np.ndarray:
    """Spacing per point: the cloud's, raised where the cloud around the point is sparser.

    A mobile-mapping cloud is dense beside the trajectory and sparse on far walls (LiDAR rings
    tens of centimetres apart at 20 m); one spacing for all makes the far discs too small to
    close their gaps and the far neighbourhoods too small to fit a plane.

    Args:
        xyz: (P, 3) points, P >= 2. spacing: the cloud's spacing in metres (:func:`estimate_spacing`).
        k: the neighbour whose distance d_k measures the local sparsity (a k-th neighbour rather
            than the nearest, so that points along a dense scan line do not count as dense).
        max_factor: the most a point's spacing may exceed the cloud's.
        min_factor: sparsity below this keeps the cloud's spacing (the borders of surfaces).
        block: points per k-d tree query (bounds the memory of the neighbour lists).
    Returns:
        (P,) float64 metres: spacing * f where f = m / median(d_k), m the median of d_k over the
        point and its k nearest neighbours (so a surface's border takes its interior's value),
        and f is clipped to max_factor and set to 1 below min_factor: on a cloud of even density
        every point keeps the cloud's spacing.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) < 2:
        raise LimlocError(f"cloud: local spacing needs (P, 3) points, P >= 2, got {xyz.shape}")
    if not np.isfinite(spacing) or spacing <= 0:
        raise LimlocError(f"local spacing: spacing must be finite and > 0, got {spacing}")
    d, nn = _kth_neighbours(xyz, k, block)
    return _local_from_neighbours(d, nn, spacing, max_factor, min_factor)


def _corner(xyz: np.ndarray) -> np.ndarray:
    """(3,) float64 lowest corner of the (P, 3) points' bounding box."""
    from .rows import bounds

    return bounds(xyz)[0]


def _kth_neighbours(xyz: np.ndarray, k: int, block: int = 1 << 20, nearest_rows: np.ndarray | None = None):
    """:func:`local_spacing`'s search: (P,) float32 distance of each point to its k-th neighbour and
    (P, k+1) the indices of itself and its k nearest (k at most P - 1; ties settled by
    :func:`nearest_settled`), and with nearest_rows ((S,) ascending rows) their (S,) float64
    :func:`nearest_distinct`; block: points per query."""
    from scipy.spatial import cKDTree

    k = min(int(k), len(xyz) - 1)
    # Relative to the cloud's lowest corner (whatever its order, and a tile store's from its
    # index): far from the origin the tree's boxes keep their precision.
    rel = xyz - _corner(xyz)
    # Unbalanced, as the tile store's searches (limloc.tiled): faster to build and to search
    # (7-Scenes, 1.9M points: 3.1 -> 2.5 s with the query), the same distances.
    tree = cKDTree(rel, balanced_tree=False)

    def search(rows, m):
        dist, idx = tree.query(rel[rows], k=m, workers=-1)
        return dist.reshape(len(rows), m), idx.reshape(len(rows), m)

    d = np.empty(len(xyz), np.float32)
    near = []
    nn = np.empty((len(xyz), k + 1), np.int32 if len(xyz) < 2**31 else np.int64)
    for s in range(0, len(xyz), int(block)):
        rows = np.arange(s, min(len(xyz), s + int(block)))
        dist, idx = nearest_settled(search, rows, k + 1, len(xyz), lambda j: xyz[j])
        d[rows], nn[rows] = dist[:, -1], idx
        if nearest_rows is not None:
            lo, hi = np.searchsorted(nearest_rows, [rows[0], rows[-1] + 1])
            near.append(nearest_distinct(dist[nearest_rows[lo:hi] - s]))
    if nearest_rows is None:
        return d, nn
    return d, nn, np.concatenate(near or [np.zeros(0)])


def nearest_settled(search, rows: np.ndarray, k: int, n: int, coords) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest points of each query, the same set whatever the cloud's order.

    Where points beyond the k-th lie at its very distance (a grid's neighbours), which of them a
    k-d tree keeps depends on the order of the points; here the tied ones of smallest
    :func:`point_hash` are kept, found by searching further for those queries only.

    Args:
        search: (rows (r,), m) -> (dist (r, m) float64 ascending, idx (r, m) int: point ids, n
            or -1 past the cloud's end at distance inf), a k-d tree's query of the rows' points.
        rows: (r,) the query rows. k: neighbours wanted (k < n). n: the cloud's points.
        coords: (ids (q,) int) -> (q, 3) float64 the points' coordinates (hashed).
    Returns:
        dist (r, k) float64 ascending, idx (r, k) int64.
    """
    m = min(k + 1, n)
    dist, idx = search(rows, m)
    # Views of the search's own arrays: the few settled rows are written into them.
    out_d, out_i = dist[:, :k], np.asarray(idx, np.int64)[:, :k]
    if m == k:
        return out_d, out_i
    todo = np.flatnonzero((dist[:, k] == dist[:, k - 1]) & np.isfinite(dist[:, k]))  # inf: no more points
    while len(todo):
        m = min(2 * m + 8, n)
        d, j = search(rows[todo], m)
        more = (d[:, -1] == d[:, k - 1]) & (m < n)  # the tie may go on past m: search further
        done = ~more
        d, j = d[done], j[done].astype(np.int64)
        real = (j >= 0) & (j < n)
        h = np.zeros(j.shape, np.uint64)
        h[real] = point_hash(coords(j[real]))
        pick = np.lexsort((h, d), axis=-1)[:, :k]  # by distance, the tied by hash
        out_d[todo[done]] = np.take_along_axis(d, pick, axis=1)
        out_i[todo[done]] = np.take_along_axis(j, pick, axis=1)
        todo = todo[more]
    return out_d, out_i


def _local_from_neighbours(d: np.ndarray, nn: np.ndarray, spacing: float, max_factor: float,
                           min_factor: float) -> np.ndarray:
    typical = float(np.median(d))
    if not typical > 0:
        return np.full(len(d), float(spacing))
    return spacing_from_neighbours(d[nn], typical, spacing, max_factor, min_factor)


def spacing_from_neighbours(dn: np.ndarray, typical: float, spacing: float, max_factor: float = MAX_LOCAL_FACTOR,
                            min_factor: float = MIN_LOCAL_FACTOR) -> np.ndarray:
    """:func:`local_spacing`'s last step, for any part of a cloud (a tile store reads it tile by tile).

    Args:
        dn: (n, k+1) float32 d_k of each point and of its k nearest neighbours.
        typical: the median of d_k over the whole cloud (> 0). spacing: the cloud's spacing.
    Returns:
        (n,) float64 spacing per point.
    """
    f = medians(dn) / typical
    f = np.where(f < min_factor, 1.0, np.minimum(f, max(1.0, float(max_factor))))
    # float64, and exactly the cloud's spacing where not raised: an even cloud builds as with one.
    return np.where(f == 1.0, float(spacing), spacing * f.astype(np.float64))


def spacing_at(spacing, idx: np.ndarray):
    """The spacing of the cloud points ``idx``: ``spacing`` itself when it is one float for the
    cloud, else (K,) float64 ``spacing[idx]`` of the (P,) per-point spacing."""
    if np.ndim(spacing) == 0:
        return float(spacing)
    return np.asarray(spacing, dtype=np.float64)[np.asarray(idx, np.int64)]


def splat_radii(z: np.ndarray, focal: float, spacing: float, splat_scale: float = SPLAT_SCALE,
                max_splat_px: float = MAX_SPLAT_PX) -> np.ndarray:
    """(K,) float64 disc radii in pixels, clip(focal * spacing * splat_scale / z, 0.5, max_splat_px),
    for (K,) camera depths z > 0 (spacing: metres, one or (K,))."""
    z = np.asarray(z, dtype=np.float64)
    return np.clip(focal * spacing * splat_scale / z, 0.5, max(0.5, max_splat_px))


def zbuffer_pixels(pix: np.ndarray, depth: np.ndarray, ids: np.ndarray, width: int, height: int):
    """Nearest point per pixel.

    Args:
        pix: (K, 2) int64 pixel (column, row), all inside the image.
        depth: (K,) float64 depth; ids: (K,) int64 point ids.
    Returns:
        index (H, W) int64 (-1 empty), depth (H, W) float32 (0 empty). Ties in depth go to the
        smallest id, so the result does not depend on input order.
    """
    return _zbuffer_linear(pix[:, 1] * width + pix[:, 0], depth, ids, width, height)


def _zbuffer_linear(lin: np.ndarray, depth: np.ndarray, ids: np.ndarray, width: int, height: int,
                    d2: np.ndarray | None = None, band=0.0):
    """zbuffer_pixels on (K,) linear pixel indices row * width + column.

    With d2 ((K,) squared pixel distance from each candidate's projection to the pixel centre) and
    band > 0 metres (one, or (K,) per candidate), the candidates within band of a pixel's nearest
    depth count as one surface and the one projecting closest to the pixel wins (so a pixel takes
    the point under it, not the nearest of its overlapping neighbours on a slanted surface).
    """
    zbest = np.full(width * height, np.inf)
    np.minimum.at(zbest, lin, depth)
    band_free = d2 is None or not np.any(np.asarray(band) > 0)
    if not band_free:
        win = depth <= zbest[lin] + band
        lin, depth, ids, d2 = lin[win], depth[win], ids[win], d2[win]
        dbest = np.full(width * height, np.inf)
        np.minimum.at(dbest, lin, d2)
        win = d2 == dbest[lin]
    else:
        win = depth == zbest[lin]
    lw, iw = lin[win], ids[win]
    best = np.full(width * height, -1, np.int64)
    # One winner per pixel by assignment; pixels with several (equal depths) then take the
    # smallest id (cheaper than a minimum over every winner: ties are rare).
    best[lw] = iw
    tie = iw < best[lw]
    if tie.any():
        np.minimum.at(best, lw[tie], iw[tie])
    empty = best < 0
    if band_free:
        # The winner is at the pixel's nearest depth.
        zout = np.where(empty, 0.0, zbest)
    else:
        # The winner's own depth (with a band it need not be the pixel's nearest).
        chosen = win & (ids == best[lin])
        zout = np.zeros(width * height)
        zout[lin[chosen]] = depth[chosen]
    return best.reshape(height, width), zout.astype(np.float32).reshape(height, width)


def splat_candidates(uv: np.ndarray, radius: np.ndarray, width: int, height: int):
    """The pixels each disc covers.

    Args:
        uv: (K, 2) float64 pixel coordinates (centres at integers), inside the image.
        radius: (K,) float64 disc radii in pixels.
    Returns:
        lin: (C,) int64 linear pixel indices (row * width + column) inside the image,
        src: (C,) int64 row of uv each comes from, and off: (C, 2) float64 uv minus the pixel
        centre (where the disc's point lies seen from the pixel). A disc covers the pixels whose
        centre is within its radius of uv, and always uv's own pixel.
    """
    pix = pixel_of(uv)
    lins = [pix[:, 1] * width + pix[:, 0]]
    srcs = [np.arange(len(uv), dtype=np.int64)]
    offs = [uv - pix]
    # Largest integer offset along an axis whose pixel centre can be within r of uv.
    reach = np.floor(radius + 0.5).astype(np.int64)
    for R in np.unique(reach[reach > 0]):
        rows = np.flatnonzero(reach == R)
        p, q, r2 = pix[rows], uv[rows], radius[rows] ** 2
        # Offsets within the disc's reach from any sub-pixel position (a loop over offsets, not points).
        g = np.arange(-R, R + 1)
        du, dv = (a.ravel() for a in np.meshgrid(g, g))
        keep = ((np.abs(du) - 0.5).clip(0) ** 2 + (np.abs(dv) - 0.5).clip(0) ** 2 <= r2.max()) & ((du != 0) | (dv != 0))
        for a, b in zip(du[keep], dv[keep]):
            cu, cv = p[:, 0] + a, p[:, 1] + b
            o = np.stack([q[:, 0] - cu, q[:, 1] - cv], axis=1)
            ok = ((o**2).sum(axis=1) <= r2) & (cu >= 0) & (cu < width) & (cv >= 0) & (cv < height)
            lins.append(cv[ok] * width + cu[ok])
            srcs.append(rows[ok])
            offs.append(o[ok])
    return np.concatenate(lins), np.concatenate(srcs), np.concatenate(offs)


def surrounded(depth: np.ndarray, radius: np.ndarray, band) -> np.ndarray:
    """Pixels whose point nearer discs cover from all sides.

    Args:
        depth: (H, W) float64 or float32 camera z of each pixel's nearest point, inf where empty.
        radius: (H, W) float64 disc radius in pixels of that point (0 where empty).
        band: metres a disc must be nearer by to count: one, or (H, W) per pixel.
    Returns:
        (H, W) bool: in each of the four quadrants around the pixel, a pixel whose point is nearer
        by more than band has a disc that reaches this pixel's centre (depth - band in float64).
        Nearer points of one plane lie in a half-plane of directions, which leaves a quadrant
        free, so a surface never hides itself and a point just outside a silhouette keeps its
        free side; a point seen through a gap between the points of a nearer surface has that
        surface all around.
    """
    h, w = depth.shape
    reach = int(np.floor(radius.max())) if radius.size else 0
    limit = _limit_in(depth.dtype, depth.astype(np.float64) - band)
    r2 = radius**2
    # Offsets up to the reach of nearly all discs: whole-image shifts. Beyond it only the few
    # large discs (near points, sparse points) can cover: only their pixels are visited
    # (:func:`_cover_far`), so one near point does not make every pixel pay for its reach.
    drawn = radius[radius > 0]
    common = int(np.floor(np.percentile(drawn, COMMON_REACH_PERCENTILE))) if drawn.size else 0
    # A loop over pixel offsets (a, b) to the covering pixel, not over points; the offsets of one
    # distance share the image of the depths whose discs reach that far. A pixel is covered in a
    # quadrant when the nearest depth reaching it from there is below its limit: one running
    # minimum per quadrant, compared once.
    offsets = sorted(((a * a + b * b, b, a) for b in range(-reach, reach + 1) for a in range(-reach, reach + 1)
                      if 0 < a * a + b * b <= reach * reach))
    nearest = np.full((4, h, w), np.inf, depth.dtype)
    reaching, reaching_d2 = None, None
    far = []
    for d2, b, a in offsets:
        q = int(a >= 0) + 2 * int(b >= 0)
        if d2 > common * common:
            far.append((d2, b, a, q))
            continue
        if d2 != reaching_d2:
            reaching, reaching_d2 = np.where(r2 >= d2, depth, np.inf), d2
        xs = (slice(max(0, -b), h - max(0, b)), slice(max(0, -a), w - max(0, a)))
        ys = (slice(max(0, b), h + min(0, b)), slice(max(0, a), w + min(0, a)))
        target = nearest[q][xs]
        np.minimum(target, reaching[ys], out=target)
    covered = nearest < limit
    if far:
        _cover_far(covered, depth, limit, r2, np.flatnonzero(radius.ravel() > common), np.array(far, np.int64))
    return covered.all(axis=0)


def _limit_in(dtype, limit: np.ndarray) -> np.ndarray:
    """The float64 limits as ``dtype`` values that compare with ``dtype`` depths as the float64 did:
    for float32 depths each limit rounded up to float32 (a float32 d is below a limit exactly when
    it is below the smallest float32 not under it), halving the surround test's memory traffic."""
    if dtype == np.float64:
        return limit
    with np.errstate(over="ignore"):
        out = limit.astype(dtype)
    low = out < limit
    out[low] = np.nextafter(out[low], dtype.type(np.inf))
    return out


# Most (pixel, offset) pairs of the large discs tested in one step (bounds the temporaries).
FAR_PAIRS_STEP = 1 << 20


def _cover_far(covered, depth, limit, r2, big, far) -> None:
    """The far offsets of :func:`surrounded`, all at once: every (pixel, offset) pair of the big
    discs whose offset is within the disc.

    covered: (4, H, W) bool, set in place; big: (B,) linear indices of the big discs' pixels;
    far: (F, 4) int64 offsets (d2, b, a, quadrant), d2 ascending.
    """
    h, w = depth.shape
    # Big pixels by decreasing reach: the pixels reaching an offset are a prefix.
    big_r2 = r2.ravel()[big]
    order = np.argsort(-big_r2, kind="stable")
    big, big_r2 = big[order], big_r2[order]
    count = np.searchsorted(-big_r2, -far[:, 0], side="right")
    ends = np.cumsum(count)
    s = 0
    while s < len(far):
        # Offsets [s, e) hold at most FAR_PAIRS_STEP pairs (or one offset's).
        e = max(s + 1, int(np.searchsorted(ends, ends[s] - count[s] + FAR_PAIRS_STEP, side="right")))
        c = count[s:e]
        pair_offset = np.repeat(np.arange(s, e), c)
        src = big[np.arange(len(pair_offset)) - np.repeat(np.cumsum(c) - c, c)]
        # The covering pixel is (sy, sx); the covered one (sy - b, sx - a).
        sy, sx = np.divmod(src, w)
        ty, tx = sy - far[pair_offset, 1], sx - far[pair_offset, 2]
        ok = (ty >= 0) & (ty < h) & (tx >= 0) & (tx < w)
        sy, sx, ty, tx, q = sy[ok], sx[ok], ty[ok], tx[ok], far[pair_offset[ok], 3]
        hit = depth[sy, sx] < limit[ty, tx]
        covered[q[hit], ty[hit], tx[hit]] = True
        s = e


def render_virtual_image(
    xyz: np.ndarray,
    point_idx: np.ndarray,
    camera: Camera,
    pose: Pose,
    *,
    spacing: float | None = None,
    splat_scale: float = SPLAT_SCALE,
    max_splat_px: float = MAX_SPLAT_PX,
    occlusion: str = OCCLUSION,
    depth_band: float = DEPTH_BAND,
    projected: tuple[np.ndarray, np.ndarray] | None = None,
) -> VirtualImage:
    """Project the points ``xyz[point_idx]`` into the camera and z-buffer (or splat) them.

    Args:
        xyz: (N, 3) world points (the whole cloud).
        point_idx: (K,) int indices into xyz of the points to draw (e.g. Visibility.visible_idx).
        camera, pose: the camera (any COLMAP model, via Camera.project) and cam_from_world pose.
        spacing: cloud spacing in metres (:func:`estimate_spacing`), or (N,) per point of xyz
            (:func:`local_spacing`): draw discs of radius :func:`splat_radii` (module docstring);
            None draws each point in its own pixel only.
        splat_scale, max_splat_px, occlusion, depth_band: splat parameters (VirtualImageConfig),
            used with spacing.
        projected: the points' camera depths (K,) and pixel coordinates (K, 2) when already known
            (the frustum cull's, the same values as Pose.transform and Camera.project give).
    Returns:
        VirtualImage of the camera's size; points behind the camera or outside the image are dropped
        (with "surround", points up to max_splat_px outside still take part in the occlusion test).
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
    if spacing is not None:
        per_point = np.ndim(spacing) > 0
        if per_point and np.shape(spacing) != (len(xyz),):
            raise LimlocError(f"spacing per point must have shape ({len(xyz)},), got {np.shape(spacing)}")
        # Validates the splat parameters with the config's messages.
        VirtualImageConfig(True, splat_scale, max_splat_px, None if per_point else spacing, occlusion, depth_band)
    w, h = camera.size
    if projected is None:
        pts = pose.transform(np.take(xyz, point_idx, axis=0))
        if not np.isfinite(pts).all():
            raise LimlocError("cloud: points to render contain NaN or infinite values")
        uv, ok = camera.project(pts)
        z = pts[:, 2]
    else:
        z, uv = (np.asarray(a, np.float64) for a in projected)
        if z.shape != point_idx.shape or uv.shape != (len(point_idx), 2):
            raise LimlocError(f"projected: expected ({len(point_idx)},) depths and ({len(point_idx)}, 2) pixels, "
                              f"got {z.shape} and {uv.shape}")
        ok = projected_valid(z, uv)
    if spacing is None:
        ok &= camera.in_image(uv)
        index, depth = zbuffer_pixels(pixel_of(uv[ok]), z[ok], point_idx[ok], w, h)
        return VirtualImage(index, depth)
    focal = float(np.mean(camera.focal_lengths))
    if occlusion == "nearest":
        ok &= camera.in_image(uv)
        uv, z, ids = uv[ok], z[ok], point_idx[ok]
        sp = spacing_at(spacing, ids)
        radius = splat_radii(z, focal, sp, splat_scale, max_splat_px)
        lin, src, off = splat_candidates(uv, radius, w, h)
        band = depth_band * (sp if np.ndim(sp) == 0 else sp[src])
        index, depth = _zbuffer_linear(lin, z[src], ids[src], w, h, (off**2).sum(axis=1), band)
        return VirtualImage(index, depth)
    # Points just outside the image (e.g. the visibility's frustum margin) go on a padded canvas:
    # they are neighbours of the border pixels in the surround test.
    pad = int(np.ceil(max_splat_px))
    ok &= camera.in_image(uv, pad)
    W, H = w + 2 * pad, h + 2 * pad
    # Occlusion and hole filling work on the nearest point per pixel: a farther point in the same
    # pixel has the same neighbours and is hidden whenever the nearest one is.
    if ok.all():  # the frustum's points usually: no masked copies
        u, v, z, ids = uv[:, 0], uv[:, 1], z, point_idx
    else:
        u, v, z, ids = uv[ok, 0], uv[ok, 1], z[ok], point_idx[ok]
    index, zpix = _zbuffer_linear(pixel_index(u, v, W, pad), z, ids, W, H)
    occ = index >= 0
    # float32 depths (the z-buffer's): the surround test reads half the bytes.
    zimg = np.where(occ, zpix, np.float32(np.inf))
    # Each pixel's point's own spacing sizes its disc and how much nearer a hiding disc must be.
    sp = spacing_at(spacing, np.where(occ, index, 0))
    rimg = np.where(occ, splat_radii(np.where(occ, zimg, 1.0), focal, sp, splat_scale, max_splat_px), 0.0)
    keep = occ & ~surrounded(zimg, rimg, depth_band * sp)
    if not keep.any():
        return VirtualImage(np.full((h, w), -1, np.int64), np.zeros((h, w), np.float32))
    # Each pixel takes the kept point projecting closest (pixel centres), if its disc reaches.
    rr, cc = ndimage.distance_transform_edt(~keep, return_distances=False, return_indices=True)
    # Only the image's own pixels are looked up (the padding was context), by linear index.
    crop = (slice(pad, pad + h), slice(pad, pad + w))
    rr, cc = rr[crop], cc[crop]
    near = rr * W + cc
    # The distance as the transform computes it (an exact integer square, then its root).
    gy, gx = np.ogrid[pad:pad + h, pad:pad + w]
    dist = np.sqrt(((rr - gy) ** 2 + (cc - gx) ** 2).astype(np.float64))
    fill = dist <= np.take(rimg, near)
    index = np.where(fill, np.take(index, near), -1)
    depth = np.where(fill, np.take(zpix, near), 0).astype(np.float32)
    return VirtualImage(index, depth)
