"""Tile store write and read rates, and the tile formats it was chosen over.

    python benchmarks/tile_store.py [--points 20000000] [--json benchmarks/results/tile_store.json] \
        [--md benchmarks/results/tile_store.md]

A generated cloud (points on a street grid's facades and ground, 500 m x 500 m, in chunks of 2M)
is cut into 20 m tiles with limloc.tiles.write_chunks: points per second of the whole write
(sorting, appending, the index and its spacing estimate). Then the rate of reading tiles back,
the store's raw float64 rows (np.memmap, copied to memory) against the same tiles as LAS and
LAZ files through laspy (lazrs), the formats surveys ship.
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from limloc.tiles import open_store, write_chunks  # noqa: E402
from report import write_report  # noqa: E402

CHUNK = 2_000_000


def street_chunks(n: int, seed: int = 0):
    """(xyz, rgb) chunks of n points on the facades and ground of a 500 m street grid."""
    rng = np.random.default_rng(seed)
    left = n
    while left > 0:
        m = min(CHUNK, left)
        xyz = np.empty((m, 3))
        wall = rng.random(m) < 0.6
        # Facades along x = 50 k +- 8 m, 0-15 m high; ground elsewhere.
        k = rng.integers(0, 10, m)
        side = rng.choice([-8.0, 8.0], m)
        xyz[:, 0] = np.where(wall, 50.0 * k + side, rng.uniform(0, 500, m))
        xyz[:, 1] = rng.uniform(0, 500, m)
        xyz[:, 2] = np.where(wall, rng.uniform(0, 15, m), rng.normal(0, 0.01, m))
        rgb = rng.integers(0, 255, (m, 3)).astype(np.uint8)
        left -= m
        yield xyz, rgb


def read_rates(store, root: Path, tiles: int = 40) -> dict:
    import laspy

    picked = sorted(store.tiles, key=lambda t: -t.count)[:tiles]
    n = sum(t.count for t in picked)
    t0 = time.perf_counter()
    for t in picked:
        np.array(store.xyz(t))
    raw = n / (time.perf_counter() - t0)
    out = {"read_tiles": len(picked), "read_points": n, "raw_points_per_s": raw}
    for ext in ("las", "laz"):
        paths = []
        for t in picked:
            p = np.asarray(store.xyz(t))
            header = laspy.LasHeader(point_format=6, version="1.4")
            header.scales, header.offsets = [1e-4] * 3, t.lo
            las = laspy.LasData(header)
            las.x, las.y, las.z = p[:, 0], p[:, 1], p[:, 2]
            path = root / f"{t.name}.{ext}"
            las.write(str(path))
            paths.append(path)
        t0 = time.perf_counter()
        for path in paths:
            las = laspy.read(str(path))
            np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
        out[f"{ext}_points_per_s"] = n / (time.perf_counter() - t0)
        out[f"{ext}_bytes_per_point"] = sum(p.stat().st_size for p in paths) / n
    out["raw_bytes_per_point"] = 24.0
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--points", type=int, default=20_000_000)
    p.add_argument("--json", default="benchmarks/results/tile_store.json")
    p.add_argument("--md", default="benchmarks/results/tile_store.md")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        chunks = list(street_chunks(args.points))  # generated first: the figure is the store's
        index = write_chunks([("generated", iter(chunks))], root / "city.tiles", 20.0)
        del chunks
        store = open_store(root / "city.tiles")
        reads = read_rates(store, root)
    row = {"points": index["points"], "tiles": len(index["tiles"]), "write_s": round(index["seconds"], 2),
           "write_points_per_s": round(index["points_per_s"]), **{k: round(v, 2) if isinstance(v, float) else v
                                                                 for k, v in reads.items()}}
    table = ("| points | tiles | write | write rate | read: raw rows (memmap) | LAS | LAZ | bytes per point "
             "raw / LAS / LAZ |\n|---|---|---|---|---|---|---|---|\n"
             f"| {row['points']:,} | {row['tiles']} | {row['write_s']} s | {row['write_points_per_s'] / 1e6:.1f}M/s | "
             f"{row['raw_points_per_s'] / 1e6:.0f}M/s | {row['las_points_per_s'] / 1e6:.1f}M/s | "
             f"{row['laz_points_per_s'] / 1e6:.1f}M/s | {row['raw_bytes_per_point']:.0f} / "
             f"{row['las_bytes_per_point']:.1f} / {row['laz_bytes_per_point']:.1f} |\n")
    write_report(args.json, args.md, {"machine": platform.node(), "rows": [row]}, table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
