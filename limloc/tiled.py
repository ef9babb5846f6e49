"""A tile store read by frustum (:mod:`limloc.tiles`): how a map build reads a tiled cloud.

For each reference image only the tiles whose bounds meet the camera's frustum are read
(:func:`limloc.spatial.boxes_in_frustum`); each is culled with its own cell index and the culls are
concatenated in the store's order, so the stages see exactly the frustum points an in-memory
build of the store sees, and the map is the same. Decoded tiles stay in a least-recently-used
cache shared by consecutive images, bounded in points; memory follows what one camera sees, not
the size of the cloud.

What a build needs of the whole cloud before its first image is computed tile by tile as well:

* the local origin, from the tiles' bounds (:func:`limloc.geometry.local_origin` of the cloud);
* the spacing estimate: :func:`limloc.virtual_image.estimate_spacing`'s sample and value;
* the per-point spacing (:func:`limloc.virtual_image.local_spacing`), into a memory-mapped file.

Neighbours are searched in a point's tile and the part of the tiles around it within a halo;
a point whose k-th neighbour is farther than the halo is searched again with the halo doubled,
so every search finds the neighbours a search of the whole cloud finds.
"""

from __future__ import annotations

import hashlib
import os
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import LimlocError
from .blockstats import file_blocks, median
from .rows import bounds, box_rows
from .tiles import TileStore, open_store

# A build reads a store this large by frustum unless told otherwise; a smaller one is read whole
# (the same map; reading it whole is faster when it fits in memory several times over).
TILED_MIN_POINTS = 20_000_000
# How a command reads a dataset's cloud (:func:`read_by_tiles`).
CLOUD_ACCESS = ("auto", "tiles", "memory")
# Decoded tiles kept for the next images, in points (24 bytes each, plus their cell index).
CACHE_POINTS = 16_000_000
# First halo of a neighbour search: this many of the store's spacings, at most this fraction of
# the tile size (doubled for the points whose neighbours may lie beyond it).
HALO_SPACINGS = 32
HALO_SPACINGS_SAMPLE = 4
# Threads of the passes over every tile before the first image (spacing estimate, per-point spacing).
PREP_THREADS = 4
HALO_FRACTION = 0.125
# The most cells _near looks points up in (bytes of a bool grid); points per block of the lookup.
NEAR_GRID_CELLS = 1 << 24
NEAR_BLOCK = 1 << 15


@dataclass(frozen=True)
class FrustumPart:
    """The frustum points of one camera read from a store.

    xyz: (K, 3) float64 points in the cloud's run frame (the store minus ``origin``).
    idx: (K,) int64 ascending rows of the store (its read-as-one-cloud order).
    frustum: limloc.visibility.FrustumPoints of xyz (its idx 0..K-1).
    tiles: (T,) int64 tiles read.
    """

    xyz: np.ndarray
    idx: np.ndarray
    frustum: object
    tiles: np.ndarray


class _Tile:
    __slots__ = ("xyz", "index")

    def __init__(self, xyz, index):
        self.xyz, self.index = xyz, index


class TiledCloud:
    """A tile store as a build's cloud: frustum reads, point lookups by store row, and the
    spacing a build runs with. Picklable (a path, the origin and the spacing's file); each process
    opens the store and keeps its own cache.

    Args:
        root: the store directory.
        origin: (3,) the frame the stages run in is the store minus origin (the build's local origin).
        spacing: one float for every point, or the path of a (P,) float64 .npy of per-point spacings.
        cache_points: the cache's bound in points.
    """

    def __init__(self, root: str | os.PathLike, origin=None, spacing: float | str | None = None,
                 cache_points: int = CACHE_POINTS):
        self.root = os.fspath(root)
        self.origin = np.zeros(3) if origin is None else np.asarray(origin, np.float64).reshape(3)
        self.spacing = spacing
        self.cache_points = int(cache_points)
        self._open()

    def _open(self) -> None:
        self._store: TileStore | None = None
        self._cache: OrderedDict[int, _Tile] = OrderedDict()
        self._cached = 0
        self._box_arrays = None
        self._checked_tiles: set[int] = set()
        self.reads = 0  # tiles decoded (cache misses)

    def __getstate__(self):
        return {"root": self.root, "origin": self.origin, "spacing": self.spacing, "cache_points": self.cache_points}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._open()

    @property
    def store(self) -> TileStore:
        if self._store is None:
            from .cloud import require_points

            store = open_store(self.root)
            require_points(self.root, len(store))  # as the whole read refuses it
            self._store = store
        return self._store

    def __len__(self) -> int:
        return len(self.store)

    def with_run_frame(self, origin, spacing) -> "TiledCloud":
        """This store read in the frame ``store - origin`` with the build's ``spacing``."""
        out = TiledCloud(self.root, origin, spacing, self.cache_points)
        out._store = self._store
        return out

    # ------------------------------------------------------------------ whole-store numbers

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """((3,), (3,)) float64 bounds of all points (from the index)."""
        lo, hi = self.tile_boxes()
        return lo.min(axis=0), hi.max(axis=0)

    def local_origin(self) -> np.ndarray:
        """:func:`limloc.geometry.local_origin` of the store's points."""
        from .geometry import local_origin

        return local_origin(np.stack(self.bounds()))

    def fingerprint(self) -> str:
        """Identity of the store's contents for checkpoint keys: its index and each tile file's
        size and modification time."""
        h = hashlib.sha256((Path(self.root) / "index.json").read_bytes())
        for t in self.store.tiles:
            for suffix in ("xyz", "rgb") if self.store.colors else ("xyz",):
                st = (Path(self.root) / f"{t.name}.{suffix}").stat()
                h.update(f"{t.name}.{suffix}:{st.st_size}:{st.st_mtime_ns};".encode())
        return h.hexdigest()

    def _starts(self) -> np.ndarray:
        return np.array([t.start for t in self.store.tiles] + [len(self.store)], np.int64)

    def _rows(self, idx: np.ndarray):
        """Yield (tile position, positions in idx, rows in the tile) for store rows idx."""
        idx = np.asarray(idx, np.int64)
        starts = self._starts()
        if len(idx) and (idx.min() < 0 or idx.max() >= starts[-1]):
            raise LimlocError(f"{self.root}: store rows out of range")
        tile = np.searchsorted(starts, idx, side="right") - 1
        order = np.argsort(tile, kind="stable")
        ts = tile[order]
        first = np.flatnonzero(np.r_[True, ts[1:] != ts[:-1]]) if len(ts) else np.zeros(0, np.int64)
        for a, b in zip(first, np.r_[first[1:], len(ts)]):
            ti = int(ts[a])
            pos = order[a:b]
            yield ti, pos, idx[pos] - starts[ti]

    def points(self, idx: np.ndarray) -> np.ndarray:
        """(K, 3) float64 points of store rows idx, in the dataset's frame."""
        out = np.empty((len(idx), 3))
        for ti, pos, rows in self._rows(idx):
            out[pos] = self.store.xyz(self.store.tiles[ti])[rows]
        return out

    def colors(self, idx: np.ndarray) -> np.ndarray | None:
        """(K, 3) uint8 colours of store rows idx, None when the store has none."""
        if not self.store.colors:
            return None
        out = np.empty((len(idx), 3), np.uint8)
        for ti, pos, rows in self._rows(idx):
            out[pos] = self.store.rgb(self.store.tiles[ti])[rows]
        return out

    def overview(self, max_points: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """A level-of-detail sample of the whole store for drawing: from every tile the same share
        of its points (``floor(count * max_points / total)``, drawn at random so that a scan order
        does not alias), read from the memory-mapped tiles without decoding them.

        Returns:
            idx (K,) int64 ascending store rows (K <= max_points), xyz (K, 3) float64 in the
            dataset's frame, rgb (K, 3) uint8 or None.
        Raises LimlocError naming a tile's file when its sampled points are not finite or leave
        the tile's recorded bounds (the frustum reads check every point).
        """
        st = self.store
        total = len(st)
        share = 1.0 if total <= max_points else max_points / total
        idx, xyz, rgb = [], [], []
        for ti, t in enumerate(st.tiles):
            n = t.count if share == 1.0 else int(t.count * share)
            if n == 0:
                continue
            rows = np.arange(t.count) if n == t.count else np.sort(
                np.random.default_rng([seed, ti]).choice(t.count, n, replace=False))
            p = np.asarray(st.xyz(t)[rows], np.float64)
            if not np.isfinite(p).all() or (p < t.lo).any() or (p > t.hi).any():
                raise LimlocError(f"{Path(self.root) / (t.name + '.xyz')}: points are not finite or lie outside "
                                  f"the tile's recorded bounds")
            idx.append(t.start + rows)
            xyz.append(p)
            if st.colors:
                rgb.append(np.asarray(st.rgb(t)[rows], np.uint8))
        if not idx:
            return np.zeros(0, np.int64), np.zeros((0, 3)), (np.zeros((0, 3), np.uint8) if st.colors else None)
        return np.concatenate(idx), np.concatenate(xyz), (np.concatenate(rgb) if st.colors else None)

    def spacing_at(self, idx: np.ndarray):
        """The spacing of store rows idx: the one float, or (K,) float64."""
        if not isinstance(self.spacing, str):  # one float (or None: not resolved)
            return self.spacing
        # Mapped for this read only: pages a long-lived map has touched stay in the process's
        # resident set, which would grow to the whole file over a build's frustums.
        with _mapped(self.spacing, "r") as m:
            return np.asarray(m[np.asarray(idx, np.int64)], np.float64)

    # ------------------------------------------------------------------ neighbour searches

    def tile_slices(self) -> list[slice]:
        """Each tile's rows of the store (and of a per-point file in store order)."""
        return [slice(t.start, t.start + t.count) for t in self.store.tiles]

    def tile_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo (T, 3), hi (T, 3)) bounds of the tiles' points, in the dataset's frame."""
        if self._box_arrays is None:
            st = self.store
            self._box_arrays = (np.array([t.lo for t in st.tiles]), np.array([t.hi for t in st.tiles]))
        return self._box_arrays

    def _first_read(self, ti: int) -> np.ndarray | None:
        """Tile ti's checked copy (:meth:`limloc.tiles.TileStore.read_xyz`) on its first read in
        this process, None after."""
        if ti in self._checked_tiles:
            return None
        p = self.store.read_xyz(self.store.tiles[ti])
        self._checked_tiles.add(ti)
        return p

    def tile_points(self, ti: int) -> np.ndarray:
        """Tile ti's points: on their first read the checked copy, after that memory-mapped."""
        p = self._first_read(ti)
        return p if p is not None else np.asarray(self.store.xyz(self.store.tiles[ti]))

    def tile_copy(self, ti: int) -> np.ndarray:
        """(n, 3) float64 copy of tile ti's points, checked on their first read (that check's own
        copy is the one returned, so a first read copies the tile once)."""
        p = self._first_read(ti)
        return p if p is not None else self.store.copy_xyz(self.store.tiles[ti])

    def _block(self, ti: int, halo: float, queries: np.ndarray | None = None,
               shift=0.0) -> tuple[np.ndarray, np.ndarray]:
        """(store rows (m,), points (m, 3)) of tile ti and of the points around it within halo.

        With queries ((n, 3) in ``points - shift``): only the points :func:`_near` them, tile by
        tile (the rows, in the order, of that filter over the whole block), and none of the tiles
        that no query reaches (a few sampled points rarely lie near their tile's border).
        """
        st = self.store
        t = st.tiles[ti]
        lo, hi = t.lo - halo, t.hi + halo
        tlo, thi = self.tile_boxes()
        near = np.flatnonzero(~((thi < lo).any(axis=1) | (tlo > hi).any(axis=1)))
        if queries is not None:
            # _near keeps points within 2 halo of a query on every axis; 3 halo leaves a margin.
            q = queries + shift
            gap = np.maximum(tlo[near][:, None] - q[None], q[None] - thi[near][:, None]).max(axis=2)
            near = near[(gap <= 3 * halo).any(axis=1) | (near == ti)]
        rows, pts = [], []
        for j in near.tolist():
            u = st.tiles[j]
            p = self.tile_points(j)
            if j != ti:
                # Test first the axis the box cuts most of this tile's extent away on.
                inter = np.minimum(hi, u.hi) - np.maximum(lo, u.lo)
                sel = box_rows(p, lo, hi, int(np.argmin(inter / np.maximum(u.hi - u.lo, 1e-12))))
                p = p[sel]
            else:
                sel = np.arange(u.count)
            if queries is not None:
                # (p - 0.0 is p: no copy of the tile for the spacing estimate's searches)
                at = np.flatnonzero(_near(p if np.all(np.asarray(shift) == 0) else p - shift, queries, halo))
                sel, p = sel[at], p[at]
            rows.append(u.start + sel)
            pts.append(p)
        return np.concatenate(rows), np.concatenate(pts)

    def knn(self, ti: int, rows: np.ndarray, k: int, shift):
        """The k nearest store points of rows ``rows`` of tile ti, searched in ``points - shift``.

        Returns:
            (dist (n, k) float64, nn (n, k) int64 store rows), what a k-d tree of the whole
            store's ``points - shift`` answers.
        """
        from scipy.spatial import cKDTree

        st = self.store
        q = self.tile_points(ti)[rows] - shift
        dist = np.full((len(rows), k), np.inf)
        nn = np.full((len(rows), k), -1, np.int64)
        lo, hi = self.bounds()
        whole = float((hi - lo).max()) + st.tile_size
        halo = HALO_FRACTION * st.tile_size
        sample = len(rows) * 16 < st.tiles[ti].count  # a few queries: only the points near them
        if st.spacing:  # most points' neighbours lie within a few spacings: start there
            # A sample's block holds only the cells around its queries: small cells, a small tree.
            halo = min(halo, (HALO_SPACINGS_SAMPLE if sample else HALO_SPACINGS) * float(st.spacing))
        todo = np.arange(len(rows))
        while len(todo):
            brows, bpts = self._block(ti, halo, q[todo] if sample else None, shift)
            bpts = bpts - shift
            if not sample and len(todo) * 16 < len(brows):
                sel = np.flatnonzero(_near(bpts, q[todo], halo))
                brows, bpts = brows[sel], bpts[sel]
            kk = min(k, len(brows))
            if kk == 0:
                halo *= 2
                continue
            d, j = cKDTree(bpts, balanced_tree=False).query(q[todo], k=kk, workers=-1)
            d, j = d.reshape(len(todo), kk), j.reshape(len(todo), kk)
            # Found: every point outside the block is farther than the halo from a point of the tile.
            done = (d[:, -1] <= halo) if kk == k else np.zeros(len(todo), bool)
            if halo >= whole:
                done[:] = True
            dist[todo[done], :kk] = d[done]
            nn[todo[done], :kk] = brows[j[done]]
            todo = todo[~done]
            halo *= 2
        return dist, nn

    def estimate_spacing(self, sample: int = 20000, seed: int = 0) -> float:
        """:func:`limloc.virtual_image.estimate_spacing` of the store's points (the same sample,
        the same neighbours, the same value)."""
        from .virtual_image import nearest_distinct, spacing_from_nearest

        if len(self) < 2:
            raise LimlocError(f"{self.root}: spacing needs at least 2 points, got {len(self)}")
        shift = self.bounds()[0]
        k = min(4, len(self))
        parts = self._sample_parts(sample, seed)
        # Tile by tile, in threads: the searches release the GIL; the median takes them in any order.
        return spacing_from_nearest(np.concatenate(list(_threaded(
            lambda part: nearest_distinct(self.knn(part[0], part[1], k, shift)[0]), parts))))

    def _sample_parts(self, sample: int = 20000, seed: int = 0) -> list[tuple[int, np.ndarray]]:
        """[(tile, its rows in the estimate's sample)] for the tiles that have some
        (:func:`limloc.virtual_image.spacing_sample`, each tile's share of the whole cloud's)."""
        from .virtual_image import spacing_sample

        n, corner = len(self), self.bounds()[0]
        tiles = range(len(self.store.tiles))
        parts = list(zip(tiles, _threaded(lambda ti: spacing_sample(self.tile_points(ti), corner, n, sample, seed),
                                          tiles)))
        if not sum(len(r) for _, r in parts):  # as sample_rows: every point when the cells draw none
            parts = [(ti, np.arange(t.count, dtype=np.int64)) for ti, t in enumerate(self.store.tiles)]
        return [(ti, r) for ti, r in parts if len(r)]

    def write_local_spacing(self, spacing: float | None, path: str | os.PathLike) -> float:
        """:func:`limloc.virtual_image.local_spacing` of the store's points, written as a (P,)
        float64 .npy at ``path`` tile by tile (two passes: each point's d_k and neighbours, then
        the median over its neighbours; the neighbours wait in a scratch file beside ``path``,
        4 bytes a neighbour). spacing None: the store's :meth:`estimate_spacing`, taken from the
        first pass's neighbours (as :func:`limloc.virtual_image.estimate_local_spacing`).
        Returns the spacing."""
        from numpy.lib.format import open_memmap

        from .virtual_image import (LOCAL_K, nearest_distinct, nearest_settled, spacing_from_nearest,
                                    spacing_from_neighbours, spacing_sample)

        st = self.store
        n = len(st)
        if n < 2:
            raise LimlocError(f"{self.root}: local spacing needs at least 2 points, got {n}")
        if spacing is not None and (not np.isfinite(spacing) or spacing <= 0):
            raise LimlocError(f"local spacing: spacing must be finite and > 0, got {spacing}")
        k = min(LOCAL_K, n - 1)
        shift = self.bounds()[0]  # local_spacing's: the cloud's lowest corner
        # Scratch beside the output: each point's d_k, and its neighbours (one search per point).
        dk_path = Path(path).with_name(Path(path).stem + "-dk.npy")
        nn_path = Path(path).with_name(Path(path).stem + "-nn.npy")
        # Every file is mapped per tile and unmapped after it (_mapped): memory stays one tile's
        # (a map held over the whole pass keeps every page it wrote resident: 5 GB at 100M points).
        # (Each file is created and sized here; the map open_memmap returns is dropped at once.)
        open_memmap(dk_path, mode="w+", dtype=np.float32, shape=(n,))
        open_memmap(nn_path, mode="w+", dtype=np.int32 if n < 2**31 else np.int64, shape=(n, k + 1))
        Path(path).unlink(missing_ok=True)  # a new file: never written through a link (limloc.cache's)
        open_memmap(path, mode="w+", dtype=np.float64, shape=(n,))
        def search(ti):
            # Ties at the k-th distance settled as local_spacing's (the same neighbours); the
            # tile's share of the estimate's sample while its points are at hand.
            found = nearest_settled(lambda r, m: self.knn(ti, r, m, shift), np.arange(st.tiles[ti].count), k + 1, n,
                                    self.points)
            return found, spacing_sample(self.tile_points(ti), shift, n) if spacing is None else None

        try:
            near = []
            for t, ((d, j), sampled) in zip(st.tiles, _threaded(search, range(len(st.tiles)))):
                with _mapped(dk_path, "r+") as dk, _mapped(nn_path, "r+") as nn:
                    dk[t.start:t.start + t.count] = d[:, -1]
                    nn[t.start:t.start + t.count] = j
                if sampled is not None and len(sampled):
                    near.append(nearest_distinct(d[sampled]))
            if spacing is None:
                # The cells drew no point (a cloud in a few of them): the estimate over every point.
                spacing = spacing_from_nearest(np.concatenate(near)) if near else self.estimate_spacing()
            # The median over every point, two counting passes over the tiles (limloc.blockstats).
            typical = median(file_blocks(dk_path, self.tile_slices()), n)
            for t in st.tiles:
                rows = slice(t.start, t.start + t.count)
                if typical > 0:
                    with _mapped(dk_path, "r") as dk, _mapped(nn_path, "r") as nn:
                        value = spacing_from_neighbours(np.asarray(dk[np.asarray(nn[rows])]), typical, spacing)
                else:
                    value = float(spacing)
                with _mapped(path, "r+") as out:
                    out[rows] = value
        finally:
            for scratch in (dk_path, nn_path):
                scratch.unlink(missing_ok=True)
        return float(spacing)

    # ------------------------------------------------------------------ frustum reads

    def _tile(self, ti: int) -> _Tile:
        hit = self._cache.get(ti)
        if hit is not None:
            self._cache.move_to_end(ti)
            return hit
        from .spatial import build_index
        from .visibility import LAZY_INDEX_MIN_POINTS

        t = self.store.tiles[ti]
        xyz = self.tile_copy(ti)  # checked once per process, however often re-read
        if self.origin.any():
            xyz -= self.origin
        entry = _Tile(xyz, build_index(xyz) if t.count >= LAZY_INDEX_MIN_POINTS else None)
        self.reads += 1
        self._cache[ti] = entry
        self._cached += t.count
        while self._cached > self.cache_points and len(self._cache) > 1:
            old, e = self._cache.popitem(last=False)
            self._cached -= len(e.xyz)
        return entry

    def frustum(self, camera, pose, config) -> FrustumPart:
        """The frustum points of the camera at ``pose`` (cam_from_run-frame) under the
        limloc.visibility.VisibilityConfig ``config``: the tiles that meet the frustum, each culled
        with :func:`limloc.visibility.frustum_columns`, in store order."""
        from .spatial import boxes_in_frustum
        from .visibility import FrustumPoints, frustum_columns

        st = self.store
        lo, hi = self.tile_boxes()
        ids = boxes_in_frustum(lo - self.origin, hi - self.origin, camera, pose, config.frustum_margin_px, config.near, config.far)
        # Each tile's cull goes straight into buffers sized for every point of the tiles read:
        # only the rows written take memory, and no tile's columns are held twice.
        cap = int(sum(st.tiles[i].count for i in ids.tolist()))
        need_xy = config.mode in ("shell-hpr", "hpr")
        names = ("x", "y", "z", "u", "v") if need_xy else ("z", "u", "v")
        idx, xyz = np.empty(cap, np.int64), np.empty((cap, 3))
        cols = {n: np.empty(cap) for n in names}
        k = 0
        for ti in ids.tolist():
            e = self._tile(ti)
            fr = frustum_columns(e.xyz, camera, pose, config, e.index)
            m = len(fr.idx)
            idx[k:k + m] = st.tiles[ti].start + fr.idx
            np.take(e.xyz, fr.idx, axis=0, out=xyz[k:k + m])
            for n in names:
                cols[n][k:k + m] = getattr(fr, n)
            k += m
            del fr
        col = {n: cols[n][:k] for n in names}
        fr = FrustumPoints(np.arange(k, dtype=np.int64), col.get("x"), col.get("y"), col["z"], col["u"], col["v"])
        return FrustumPart(xyz[:k], idx[:k], fr, ids)


def _threaded(fn, items):
    """fn over items on one thread per CPU (at most PREP_THREADS), results in the items' order
    (:func:`limloc.executors.threaded`)."""
    from .executors import threaded

    return threaded(fn, items, min(os.cpu_count() or 1, PREP_THREADS))


@contextmanager
def _mapped(path, mode: str):
    """A .npy file memory-mapped for one block of work, flushed (when writable) and unmapped after."""
    m = np.load(path, mmap_mode=mode)
    try:
        yield m
        if mode != "r":
            m.flush()
    finally:
        del m


def read_by_tiles(cloud_path: str | os.PathLike, access: str = "auto") -> bool:
    """Whether a command reads the dataset cloud at ``cloud_path`` by frustum from its tile store.

    access: ``tiles`` (the cloud must be a store), ``memory`` (read whole), ``auto``: by frustum
    when it is a store of at least TILED_MIN_POINTS points. The one rule for build-map and view.
    """
    if access not in CLOUD_ACCESS:
        raise LimlocError(f"unknown cloud access {access!r} (use {', '.join(CLOUD_ACCESS)})")
    store = Path(cloud_path).is_dir()
    if access == "tiles" and not store:
        raise LimlocError(f"{cloud_path}: not a tile store (limloc tile makes one); reading by tiles needs one")
    if access == "auto":
        return store and len(open_store(cloud_path)) >= TILED_MIN_POINTS
    return access == "tiles"


def _near(points: np.ndarray, queries: np.ndarray, h: float) -> np.ndarray:
    """(m,) bool: the points of cells of side h next to a query's cell (a superset of the points
    within h of a query in every coordinate)."""
    lo = bounds(queries)[0] - 2 * h
    cq = np.floor((queries - lo) / h).astype(np.int64)
    dims = cq.max(axis=0) + 3
    grid = _near_grid(cq, dims)
    if grid is not None:
        return _in_grid(points, grid, lo, h, dims)
    off = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    around = (cq[:, None, :] + off[None]).reshape(-1, 3)
    around = around[((around >= 0) & (around < dims)).all(axis=1)]  # (a cell of 0 when lo rounds far)
    qcells = np.unique(np.ravel_multi_index(around.T, dims))
    # Axis by axis first: a point in a cell next to a query's is next to one on each axis, which
    # few of a tile's points are for a few sampled queries, so each axis reads fewer points.
    rows, cells = np.arange(len(points)), []
    for a in range(3):
        x = points[rows, a] if a else points[:, a]
        c = np.floor((x - lo[a]) / h)
        ok = (c >= 0) & (c <= dims[a] - 1)  # whole numbers inside the grid
        beside = np.zeros(int(dims[a]), bool)
        beside[(cq[:, a, None] + np.arange(-1, 2)).ravel()] = True
        ok[ok] = beside[c[ok].astype(np.int64)]
        keep = np.flatnonzero(ok)
        rows, cells = rows[keep], [k[keep] for k in cells] + [c[keep].astype(np.int64)]
    out = np.zeros(len(points), bool)
    # A lookup in the few sorted query cells, not a sort of every point's cell (np.isin).
    pc = np.ravel_multi_index(cells, dims)
    at = np.searchsorted(qcells, pc).clip(max=len(qcells) - 1)
    out[rows[qcells[at] == pc]] = True
    return out


def _near_grid(cq: np.ndarray, dims: np.ndarray) -> np.ndarray | None:
    """The cells :func:`_near` keeps as a flat bool grid of (dims + 2) cells (a cell of padding
    on each side), None when that grid would be too big."""
    size = dims + 2
    if float(np.prod(size.astype(np.float64))) > NEAR_GRID_CELLS:
        return None
    # calloc's zeros: only the pages of marked cells and of the points' cells are ever touched.
    grid = np.zeros(tuple(int(n) for n in size), bool)
    for dx in (0, 1, 2):  # a query's cell is at c + 1 once padded; its neighbours at c .. c + 2
        for dy in (0, 1, 2):
            for dz in (0, 1, 2):
                grid[cq[:, 0] + dx, cq[:, 1] + dy, cq[:, 2] + dz] = True
    # The padding stays unmarked (cells outside the grid, NaN), even for a query whose cell is 0
    # (coordinates so large that lo = min - 2 h rounds by more than h).
    grid[0], grid[-1], grid[:, 0], grid[:, -1], grid[:, :, 0], grid[:, :, -1] = (False,) * 6
    return grid.ravel()


def _in_grid(points: np.ndarray, grid: np.ndarray, lo: np.ndarray, h: float, dims: np.ndarray) -> np.ndarray:
    """(m,) bool: each point's cell (floor((p - lo) / h), as :func:`_near` computes it, bit for
    bit) looked up in :func:`_near_grid`'s grid; cells outside clip onto the unmarked padding."""
    size = (dims + 2).astype(np.float64)
    out = np.empty(len(points), bool)
    for s in range(0, len(points), NEAR_BLOCK):  # blocks whose temporaries stay in the cache
        p = points[s:s + NEAR_BLOCK]
        flat = None
        for a in range(3):
            c = p[:, a] - lo[a]
            c /= h
            np.floor(c, out=c)
            np.fmax(c, -1, out=c)  # fmax: a NaN goes to -1 too, onto the padding
            np.fmin(c, dims[a], out=c)
            c += 1
            flat = c if flat is None else flat * size[a] + c  # whole numbers: exact in float64
        out[s:s + len(p)] = grid[flat.astype(np.intp)]
    return out


def resolve_tiled(cloud: TiledCloud, config, scratch: str | os.PathLike, record: dict | None = None):
    """:func:`limloc.stages.resolve_config` for a tile store: (config with the spacing set, the
    spacing the stages use (one float, or the path of the per-point spacing file placed in
    ``scratch``), whether it was estimated). Both come from this machine's cache
    (:mod:`limloc.cache`, keyed by the store's :meth:`TiledCloud.fingerprint`) when a run on the
    same store computed them; ``record["spacing_cached"]`` says whether they did."""
    from dataclasses import replace

    from .cache import SPACING, SPACING_FILE, cached_spacing, place_file, spacing_key, store

    vi = config.virtual_image
    estimated = vi.spacing is None
    local = vi.spacing_mode == "local"
    path = Path(scratch) / "tiled-spacing.npy"
    hit = None
    if estimated or local:
        key = spacing_key(f"tiles {cloud.fingerprint()}", vi.spacing, vi.spacing_mode)
        hit = cached_spacing(key, len(cloud), local)
        if hit is not None:
            value, cached = hit
            try:
                if local:
                    place_file(cached, path)
            except OSError:  # removed by another process since: compute it
                hit = None
        if hit is None:
            if local:  # the estimate from the per-point pass's own search
                value = cloud.write_local_spacing(None if estimated else float(vi.spacing), path)
            else:
                value = cloud.estimate_spacing() if estimated else float(vi.spacing)
            meta = {"spacing": float(value), "points": len(cloud), "mode": vi.spacing_mode, "store": str(cloud.root)}
            # The build's file into the entry: a link where the file systems allow, no second pass.
            store(SPACING, key, meta, (lambda e: place_file(path, e / SPACING_FILE)) if local else None)
        vi = replace(vi, spacing=value)
        config = replace(config, virtual_image=vi)
    if record is not None:
        record["spacing_cached"] = hit is not None
    if not local:
        return config, float(vi.spacing), estimated
    return config, os.fspath(path), estimated
