"""Tiled cloud stores: a cloud cut into spatial tiles on disk, each memory-mappable.

A store is a directory (``NAME.tiles``; in a dataset ``pointcloud.tiles`` in place of
``pointcloud.ply``)::

    index.json            {"format": "limloc-tiles", "version": 1, "tile_size": metres,
                           "points": N, "colors": bool, "spacing": metres, "sources": [...],
                           "tiles": [{"key": [i, j, k], "count": n, "start": offset,
                                      "lo": [x, y, z], "hi": [x, y, z]}, ...]}
    <i>_<j>_<k>.xyz       n x 3 float64, little-endian, row-major (the points of the tile)
    <i>_<j>_<k>.rgb       n x 3 uint8 (only when "colors")

Tile ``(i, j, k)`` holds the points with ``floor(x / tile_size) == i`` (and so on for y, z): the
grid is anchored at the frame's origin, so stores of neighbouring surveys share tile boundaries.
Tiles are listed in key order and ``start`` is a tile's first row in the store's order (the
concatenation of its tiles), which is the order the store reads as one cloud.

Raw rows rather than ``.npy``: a tile is appended to while the inputs stream through (no header
to rewrite), it maps with ``np.memmap`` from the count in the index, and a truncated file shows
as a size that disagrees with it. float64 keeps a survey's coordinates exactly as read.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import LimlocError
from .rows import bounds

FORMAT = "limloc-tiles"
VERSION = 1
INDEX = "index.json"
TILE_SIZE = 20.0
STORE_SUFFIX = ".tiles"
# Tiles and points per tile whose nearest-neighbour distances give the store's spacing estimate.
SPACING_TILES = 16
SPACING_POINTS = 2000
# Inputs read in chunks of this many points where the format allows it (LAS/LAZ).
CHUNK_POINTS = 2_000_000


@dataclass(frozen=True)
class Tile:
    """key: (i, j, k) grid cell. count: points. start: first row in the store's order.
    lo, hi: (3,) float64 bounds of its points."""

    key: tuple[int, int, int]
    count: int
    start: int
    lo: np.ndarray
    hi: np.ndarray

    @property
    def name(self) -> str:
        return "_".join(str(k) for k in self.key)


def tile_keys(xyz: np.ndarray, tile_size: float) -> np.ndarray:
    """(N, 3) world points -> (N, 3) int64 tile keys floor(xyz / tile_size)."""
    return np.floor(np.asarray(xyz, np.float64) / float(tile_size)).astype(np.int64)


def _checked_keys(xyz: np.ndarray, tile_size: float, src: str) -> np.ndarray:
    """:func:`tile_keys` of points being written; LimlocError when the tile size is too small for
    them (their keys would leave int64's exact range)."""
    xyz = np.asarray(xyz, np.float64)
    # Over the flat array, without an |xyz| temporary: a cheap pass beside the keys' own.
    q = max(-xyz.min(initial=0.0), xyz.max(initial=0.0)) / float(tile_size)
    if not q < 2.0**53:
        raise LimlocError(f"{src}: --tile-size {tile_size:g} m is too small for coordinates up to "
                          f"{q * tile_size:g} m (tile keys past 2^53)")
    return tile_keys(xyz, tile_size)


def is_store(path: str | os.PathLike) -> bool:
    """Whether path is a tile store directory (it has an index.json)."""
    return Path(path).is_dir() and (Path(path) / INDEX).is_file()


class TileStore:
    """A tile store opened for reading; every check of :func:`open_store` has passed."""

    def __init__(self, root: Path, index: dict, tiles: list[Tile]):
        self.root = root
        self.index = index
        self.tiles = tiles
        self.tile_size = float(index["tile_size"])
        self.points = int(index["points"])
        self.colors = bool(index["colors"])
        self.spacing = index.get("spacing")

    def __len__(self) -> int:
        return self.points

    def xyz(self, tile: Tile) -> np.ndarray:
        """(n, 3) float64 read-only memory map of a tile's points."""
        return np.memmap(self.root / f"{tile.name}.xyz", dtype="<f8", mode="r", shape=(tile.count, 3))

    def rgb(self, tile: Tile) -> np.ndarray | None:
        """(n, 3) uint8 read-only memory map of a tile's colours, None without colours."""
        if not self.colors:
            return None
        return np.memmap(self.root / f"{tile.name}.rgb", dtype=np.uint8, mode="r", shape=(tile.count, 3))

    def copy_xyz(self, tile: Tile) -> np.ndarray:
        """(n, 3) float64 copy of a tile's points, read from its file (about twice as fast as
        copying its memory map, whose every page faults in on first touch)."""
        f = self.root / f"{tile.name}.xyz"
        p = np.empty((tile.count, 3), "<f8")
        if not p.nbytes:
            return p
        with open(f, "rb") as fh:
            got = fh.readinto(memoryview(p).cast("B"))
        if got != p.nbytes:
            raise LimlocError(f"{f}: tile file truncated ({got} of {p.nbytes} bytes)")
        return p

    def read_xyz(self, tile: Tile) -> np.ndarray:
        """(n, 3) float64 copy of a tile's points (:meth:`copy_xyz`); LimlocError naming the
        tile's file when they are not finite or lie outside its cell or its recorded bounds (a
        store edited by hand)."""
        p = self.copy_xyz(tile)
        f = self.root / f"{tile.name}.xyz"
        # The bounds say it all: min and max carry a NaN through, an infinity is one, and the
        # recorded bounds are finite (open_store): one pass per column, no isfinite pass.
        lo, hi = bounds(p)
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise LimlocError(f"{f}: points are NaN or infinite")
        if not (np.array_equal(lo, tile.lo) and np.array_equal(hi, tile.hi)):
            raise LimlocError(f"{f}: points span {lo.tolist()}..{hi.tolist()}, "
                              f"not the bounds {tile.lo.tolist()}..{tile.hi.tolist()} of {INDEX}")
        # floor is monotonic: every point is in the tile's cell when its bounds are.
        if (tile_keys(np.stack([lo, hi]), self.tile_size) != np.asarray(tile.key)).any():
            raise LimlocError(f"{f}: points outside tile {list(tile.key)} of size {self.tile_size:g} m")
        return p

    def read_all(self):
        """The whole store as one limloc.cloud.Cloud, in the store's order (each tile checked by
        :meth:`read_xyz`)."""
        from .cloud import Cloud

        xyz = np.empty((self.points, 3), np.float64)
        rgb = np.empty((self.points, 3), np.uint8) if self.colors else None
        for t in self.tiles:
            xyz[t.start:t.start + t.count] = self.read_xyz(t)
            if rgb is not None:
                rgb[t.start:t.start + t.count] = self.rgb(t)
        return Cloud(xyz, rgb)


def _index_error(path: Path, what: str) -> LimlocError:
    return LimlocError(f"{path}: {what}")


def _is_number(v) -> bool:
    """A JSON number that a float holds (a 400-digit integer is not)."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return False
    try:
        float(v)
    except OverflowError:
        return False
    return True


def _is_numbers(v, n: int) -> bool:
    return isinstance(v, list) and len(v) == n and all(_is_number(x) for x in v)


def _is_ints(v, n: int) -> bool:
    """n JSON integers (1.0 and "1" are not)."""
    return isinstance(v, list) and len(v) == n and all(isinstance(x, int) and not isinstance(x, bool) for x in v)


def open_store(root: str | os.PathLike) -> TileStore:
    """Open a tile store: its index and every tile file's size are checked, nothing else is read.

    Raises LimlocError naming the file: a missing or malformed index.json, a wrong format or
    version, tiles that are not in key order or whose counts and starts disagree, a missing tile
    file, or one whose size is not its count's (a truncated tile).
    """
    from .dataset import read_json

    root = Path(root)
    path = root / INDEX
    if not root.is_dir():
        raise LimlocError(f"{root}: tile store not found")
    if not path.is_file():
        raise _index_error(path, "not found (a tile store records its tiles in index.json)")
    index = read_json(path, "a tile store's index object")
    if index.get("format") != FORMAT:
        raise _index_error(path, f"format must be {FORMAT!r}, got {index.get('format')!r}")
    if index.get("version") != VERSION:
        raise _index_error(path, f"version {index.get('version')!r} is not supported (this limloc reads {VERSION})")
    for key, kind, what in (("tile_size", (int, float), "a number"), ("points", int, "an integer"),
                            ("colors", bool, "true or false"), ("tiles", list, "a list")):
        v = index.get(key)
        if not isinstance(v, kind) or (isinstance(v, bool) and kind is not bool):
            raise _index_error(path, f"{key!r} must be {what}, got {v!r}")
    if not (_is_number(index["tile_size"]) and np.isfinite(index["tile_size"]) and index["tile_size"] > 0):
        raise _index_error(path, f"tile_size must be finite and > 0, got {index['tile_size']}")
    sp = index.get("spacing")
    if sp is not None and not (_is_number(sp) and np.isfinite(sp) and sp > 0):
        raise _index_error(path, f"spacing must be null or a finite number > 0, got {sp!r}")
    tiles, start, prev = [], 0, None
    for i, e in enumerate(index["tiles"]):
        where = f"tiles[{i}]"
        if not isinstance(e, dict) or not all(k in e for k in ("key", "count", "start", "lo", "hi")):
            raise _index_error(path, f"{where} must have key [i, j, k], count, start, lo, hi")
        if not (_is_ints(e["key"], 3) and _is_ints([e["count"], e["start"]], 2)):
            raise _index_error(path, f"{where}: key must be 3 integers and count, start integers, got "
                                     f"key {e['key']!r}, count {e['count']!r}, start {e['start']!r}")
        if not (_is_numbers(e["lo"], 3) and _is_numbers(e["hi"], 3)):
            raise _index_error(path, f"{where}: lo and hi must be 3 numbers each, got {e['lo']!r}, {e['hi']!r}")
        key, count, first = tuple(e["key"]), e["count"], e["start"]
        lo, hi = np.asarray(e["lo"], np.float64), np.asarray(e["hi"], np.float64)
        if count < 1:
            raise _index_error(path, f"{where}: count must be >= 1, got {count}")
        if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (lo <= hi).all()):
            raise _index_error(path, f"{where}: bounds must be finite with lo <= hi, got {e['lo']}, {e['hi']}")
        if prev is not None and key <= prev:
            raise _index_error(path, f"{where}: tiles must be listed once each in key order ({list(key)} after "
                                     f"{list(prev)})")
        if first != start:
            raise _index_error(path, f"{where}: start {first} but the tiles before it hold {start} points")
        tile = Tile(key, count, first, lo, hi)
        for suffix, row in (("xyz", 24), ("rgb", 3)) if index["colors"] else (("xyz", 24),):
            f = root / f"{tile.name}.{suffix}"
            if not f.is_file():
                raise LimlocError(f"{f}: tile file missing ({INDEX} lists tile {list(key)})")
            size = f.stat().st_size
            if size != count * row:
                raise LimlocError(f"{f}: {size} bytes, but {INDEX} says {count} points ({count * row} bytes): "
                                  f"{'truncated' if size < count * row else 'longer than its count'}")
        tiles.append(tile)
        start, prev = start + count, key
    if start != index["points"]:
        raise _index_error(path, f"points is {index['points']} but the tiles hold {start}")
    if not tiles:
        raise _index_error(path, "the store has no tiles")
    return TileStore(root, index, tiles)


# ---------------------------------------------------------------------------- writing


def iter_points(path: Path, chunk: int = CHUNK_POINTS, las_sixteen_bit: bool | None = None):
    """(xyz (n, 3) float64, rgb (n, 3) uint8 or None) chunks of a cloud file: LAS/LAZ in chunks
    (colour depth ``las_sixteen_bit``, None: decided for the file), E57 scan by scan (placed by
    their poses), PLY/PCD whole; LimlocError naming the file."""
    from .cloud import check_cloud_input, iter_las, load_cloud, validate_xyz

    path = Path(path)
    suffix = path.suffix.lower()
    check_cloud_input(path)
    if path.is_dir():  # a tile store, tile by tile (re-tiled at another size)
        store = open_store(path)
        for tile in store.tiles:
            rgb = store.rgb(tile)
            yield store.read_xyz(tile), None if rgb is None else np.array(rgb)
    elif suffix in (".las", ".laz"):
        yield from iter_las(path, chunk, las_sixteen_bit)
    elif suffix == ".e57":
        from .importers.e57 import read_scans

        for xyz, rgb in read_scans(path):
            yield validate_xyz(xyz, str(path)), rgb
    else:  # an empty file is no points, as an empty LAS tile of a survey is
        cloud = load_cloud(path, min_points=0)
        yield cloud.xyz, cloud.rgb


def _group_by_tile(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(order (N,) int64 sorting the points by tile, stably: a tile's points keep their input order;
    first (G,) int64 position in that order where each tile's run starts; keys (G, 3) int64 of those
    tiles, in key order) for (N, 3) tile keys (:func:`tile_keys`)."""
    cols = [keys[:, c] for c in range(3)]
    lo, hi = bounds(keys)
    span = hi - lo + 1
    if float(np.prod(span.astype(np.float64))) < 2.0**62:
        # One integer per point, as small as the chunk's tile range allows: numpy sorts 8- and
        # 16-bit integers stably by radix, in linear time.
        lin = ((cols[0] - lo[0]) * span[1] + (cols[1] - lo[1])) * span[2] + (cols[2] - lo[2])
        if span.prod() <= 2**16:
            lin = lin.astype(np.uint16)
        order = np.argsort(lin, kind="stable")
        s = lin[order]
        first = np.flatnonzero(np.r_[True, s[1:] != s[:-1]])
    else:
        order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
        s = keys[order]
        first = np.flatnonzero(np.r_[True, (s[1:] != s[:-1]).any(axis=1)])
    return order, first, keys[order[first]]


class _Appenders:
    """Append handles of the tile files being written, the least recently used closed past ``cap``:
    each chunk touches most of the tiles the previous one did, and reopening them costs more than
    writing a chunk's rows."""

    def __init__(self, root: Path, cap: int | None = None):
        if cap is None:
            import resource

            # Half the process's descriptors, leaving the rest to the inputs and the libraries.
            soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
            cap = 4096 if soft == resource.RLIM_INFINITY else max(16, min(4096, soft // 2))
        self.root, self.cap, self.files = root, int(cap), {}

    def write(self, name: str, data) -> None:
        f = self.files.pop(name, None)
        if f is None:
            if len(self.files) >= self.cap:
                self.files.pop(next(iter(self.files))).close()
            f = open(self.root / name, "ab")
        self.files[name] = f
        f.write(data)

    def close(self) -> None:
        for f in self.files.values():
            f.close()
        self.files.clear()


def survey_sixteen_bit(inputs, chunk: int = CHUNK_POINTS) -> bool | None:
    """The colour depth of the LAS/LAZ files among ``inputs``, decided for them together: a survey's
    tiles come from one writer, and a dark tile of a 16-bit survey (no value past 255) is not an
    8-bit file. True once one file has a value past 255 (the files after it are not read); None
    with fewer than two LAS files (each decides for itself)."""
    from .cloud import las_file_sixteen_bit

    las = [Path(p) for p in inputs if Path(p).suffix.lower() in (".las", ".laz") and not Path(p).is_dir()]
    if len(las) < 2:
        return None
    return any(las_file_sixteen_bit(p, chunk) for p in las)


def write_store(inputs, out: str | os.PathLike, tile_size: float = TILE_SIZE, overwrite: bool = False,
                progress=None) -> dict:
    """Cut the clouds of ``inputs`` (files, read with :func:`iter_points`) into a tile store at ``out``
    (:func:`write_chunks`)."""
    inputs = [Path(p) for p in inputs]
    if not inputs:
        raise LimlocError("tile: give at least one cloud file")
    from .cloud import check_cloud_input

    for p in inputs:  # a typo in the last of many inputs fails before the first is read
        check_cloud_input(p)
    sixteen = survey_sixteen_bit(inputs)
    sources = ((os.fspath(p), iter_points(p, las_sixteen_bit=sixteen)) for p in inputs)
    return write_chunks(sources, out, tile_size, overwrite, progress)


def write_chunks(sources, out: str | os.PathLike, tile_size: float = TILE_SIZE, overwrite: bool = False,
                 progress=None) -> dict:
    """Write a tile store from ``sources``: (name, iterable of (xyz (n, 3) float64, rgb (n, 3) uint8
    or None)) pairs, chunk by chunk, so a cloud larger than memory streams through.

    Written into a temporary sibling and renamed when complete: a bad input leaves nothing.
    Colours are kept when every chunk has them. Returns the store's index (also in index.json)
    with "seconds" and "points_per_s" of the write.
    """
    import time

    from .atomic import atomic_directory
    from .cloud import validate_xyz

    if not np.isfinite(tile_size) or tile_size <= 0:
        raise LimlocError(f"--tile-size must be finite and > 0, got {tile_size}")
    out = Path(out)
    if overwrite and out.is_dir() and not is_store(out) and any(out.iterdir()):
        # --overwrite replaces a store, never a dataset or any other directory given by mistake.
        raise LimlocError(f"{out}: not a tile store (no {INDEX}), not replaced")
    t0 = time.perf_counter()
    names = []
    with atomic_directory(out, overwrite) as tmp:
        counts: dict[tuple, int] = {}
        lo: dict[tuple, np.ndarray] = {}
        hi: dict[tuple, np.ndarray] = {}
        colors = True
        rgb_written = False
        files = _Appenders(tmp)
        try:
            for src, chunks in sources:
                names.append(src)
                for xyz, rgb in chunks:
                    xyz = validate_xyz(xyz, src)
                    if not len(xyz):
                        continue
                    if rgb is None:
                        colors = False
                    elif np.shape(rgb) != (len(xyz), 3):
                        raise LimlocError(f"{src}: colours must have shape ({len(xyz)}, 3), got {np.shape(rgb)}")
                    order, first, gkeys = _group_by_tile(_checked_keys(xyz, tile_size, src))
                    # np.take gathers whole rows several times faster than xyz[order].
                    xyz = np.take(np.asarray(xyz, "<f8"), order, axis=0)
                    rgb = np.take(np.asarray(rgb, np.uint8), order, axis=0) if rgb is not None else None
                    ends = np.r_[first[1:], len(xyz)]
                    # Bounds of every group in one pass each.
                    glo, ghi = np.minimum.reduceat(xyz, first, axis=0), np.maximum.reduceat(xyz, first, axis=0)
                    for g, (a, b, key) in enumerate(zip(first.tolist(), ends.tolist(), map(tuple, gkeys.tolist()))):
                        name = "_".join(str(k) for k in key)
                        files.write(f"{name}.xyz", xyz[a:b].data)
                        if colors and rgb is not None:
                            files.write(f"{name}.rgb", rgb[a:b].data)
                            rgb_written = True
                        counts[key] = counts.get(key, 0) + (b - a)
                        lo[key] = np.minimum(lo[key], glo[g]) if key in lo else glo[g]
                        hi[key] = np.maximum(hi[key], ghi[g]) if key in hi else ghi[g]
                if progress:
                    progress(f"{src}: {sum(counts.values()):,} points in {len(counts)} tiles")
        finally:
            files.close()
        if not counts:
            raise LimlocError(f"tile: the inputs hold no points ({', '.join(names)})")
        if not colors and rgb_written:
            for f in tmp.glob("*.rgb"):
                f.unlink()
        tiles, start = [], 0
        for key in sorted(counts):
            tiles.append({"key": list(key), "count": counts[key], "start": start,
                          "lo": lo[key].tolist(), "hi": hi[key].tolist()})
            start += counts[key]
        index = {"format": FORMAT, "version": VERSION, "tile_size": float(tile_size), "points": start,
                 "colors": bool(colors), "spacing": None, "sources": names,
                 "tiles": tiles}
        (tmp / INDEX).write_text(json.dumps(index))  # read back by open_store's checks, then rewritten
        store = open_store(tmp)
        index["spacing"] = store_spacing(store)
        (tmp / INDEX).write_text(json.dumps(index, indent=1))
    seconds = time.perf_counter() - t0
    return {**index, "seconds": seconds, "points_per_s": start / max(seconds, 1e-9)}


def store_spacing(store: TileStore, tiles: int = SPACING_TILES, points: int = SPACING_POINTS) -> float | None:
    """Median nearest-neighbour distance over a sample of the store: up to ``points`` points in
    each of up to ``tiles`` of its fullest tiles, their neighbours searched within their tile
    (a reading of the store's density for ``limloc info``; a build estimates its own)."""
    from scipy.spatial import cKDTree

    picked = sorted(store.tiles, key=lambda t: (-t.count, t.key))[:int(tiles)]
    rng = np.random.default_rng(0)
    dists = []
    for t in picked:
        if t.count < 2:
            continue
        p = np.asarray(store.xyz(t)) - t.lo
        rows = np.arange(t.count) if t.count <= points else rng.choice(t.count, int(points), replace=False)
        d, _ = cKDTree(p).query(p[rows], k=min(4, t.count))
        d = np.where(d[:, 1:] > 0, d[:, 1:], np.inf).min(axis=1)
        dists.append(d[np.isfinite(d)])
    d = np.concatenate(dists) if dists else np.zeros(0)
    return float(np.median(d)) if len(d) else None


def store_summary(store: TileStore) -> dict:
    """What ``limloc info`` says of a tile store."""
    counts = np.array([t.count for t in store.tiles])
    return {"tiles": len(store.tiles), "tile_size_m": store.tile_size, "spacing_m": store.spacing,
            "points_per_tile_median": int(np.median(counts)), "points_per_tile_max": int(counts.max())}
