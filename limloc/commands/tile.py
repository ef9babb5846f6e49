"""limloc tile CLOUD... OUT.tiles"""

from __future__ import annotations

import sys
from pathlib import Path


def register(sub) -> None:
    from ..tiles import TILE_SIZE

    p = sub.add_parser(
        "tile",
        help="cut clouds (ply/pcd/las/laz/e57, many at once) into a tile store",
        description="Cut the clouds into spatial tiles on disk with a small index (limloc.tiles). Written as "
        "DATASET/pointcloud.tiles (in place of DATASET's pointcloud.ply: a dataset holds one cloud), the store is "
        "the dataset's cloud for every command.")
    p.add_argument("clouds", nargs="+", help="cloud files in one world frame (LAS/LAZ tiles as surveys ship them, "
                                             "ply, pcd, e57 with its scans' poses)")
    p.add_argument("out", help="the store directory (e.g. DATASET/pointcloud.tiles)")
    p.add_argument("--tile-size", type=float, default=TILE_SIZE, help=f"tile edge in metres (default {TILE_SIZE:g})")
    p.add_argument("--overwrite", action="store_true", help="replace an existing store")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run, writes=("out",))


def run(args) -> int:
    from ..dataset import dataset_clouds
    from ..tiles import TILE_SIZE, write_store

    log = None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    index = write_store(args.clouds, args.out, args.tile_size, overwrite=args.overwrite, progress=log)
    sp = f", spacing {100 * index['spacing']:.1f} cm" if index["spacing"] is not None else ""
    n, tiles = index["points"], len(index["tiles"])
    print(f"{args.out}: {_count(n, 'point')} in {_count(tiles, 'tile')} of {index['tile_size']:g} m"
          f"{' with colours' if index['colors'] else ''}{sp}; {index['seconds']:.1f} s "
          f"({index['points_per_s'] / 1e6:.1f}M points/s)")
    out = Path(args.out)
    others = [p.name for p in dataset_clouds(out.parent) if p != out] if out.name == "pointcloud.tiles" else []
    if others:  # the store is to be the dataset's cloud: every command refuses a dataset with two
        print(f"note: {out.parent} also holds {', '.join(others)}: remove it to make the store the dataset's cloud "
              f"(a dataset with two clouds is refused)", file=sys.stderr)
    if log and tiles > 1 and n / tiles < FEW_POINTS_PER_TILE:
        # Readers pay per tile (a file to open, a cell index to build): tiny tiles slow every build.
        log(f"note: {n / tiles:,.0f} points per tile on average; a larger --tile-size reads faster "
            f"(the default {TILE_SIZE:g} m)")
    return 0


# Fewer points per tile than this on average gets a note: the demo scene cut into 0.1 m tiles
# (28 points each) built 16x slower by tiles than at 0.7 m (2,700 each).
FEW_POINTS_PER_TILE = 1000


def _count(n: int, what: str) -> str:
    return f"{n:,} {what}{'' if n == 1 else 's'}"
