"""Tiled builds: per-image time and peak memory as the cloud grows while the cameras see the same.

    python benchmarks/tiled_build.py [--blocks 2,4,6] [--spacing 0.05] [--camera-blocks 2] \
        [--references 40] [--far 60] [--memory-up-to 120000000] [--spacing-mode cloud] \
        [--city DATASET ...] [--trees PATH,PATH] \
        [--json benchmarks/results/tiled_build.json] [--md benchmarks/results/tiled_build.md]

Generated cities (limloc.synthetic_city) of n x n blocks at one cloud spacing, the cameras driving
around the same first blocks, their frustums ending at --far metres: the cloud grows with the
city, the frustums do not (without a far plane a camera looking down a street sees the city's
far end: 1.3M frustum points in a 12M-point city, 12.6M in a 47M one). Each city is
built in a fresh process from its tile store read by frustum (limloc.tiled), and, up to a size,
from the store read whole, on the same references: per-image median seconds with features
excluded (reported apart), the cloud's preparation before the first image, peak RSS of the
process (its own high-water mark, VmHWM, and the peaks of its anonymous and file-backed parts: mapped
files count in RSS), frustum
points, and whether the two maps agree; whether the cloud's spacing came from limloc.cache
(``$LIMLOC_CACHE_DIR``, inherited: run twice with one cache for a cold and a warm build). --city reuses generated datasets (limloc.synthetic_city)
instead of generating; --trees builds with other checkouts of limloc too (before/after a change).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from report import write_report  # noqa: E402

CHILD = r"""
import json, resource, sys, threading, time
from limloc.build import BuildConfig, build_map
from limloc.dataset import load_dataset
from limloc.features import FeatureConfig
from limloc.virtual_image import VirtualImageConfig
from limloc.visibility import VisibilityConfig
ds_dir, out, names, mode, tiled = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), sys.argv[4], sys.argv[5] == "1"
far = float(sys.argv[6]) if sys.argv[6] != "none" else None
peak = {"RssAnon": 0, "RssFile": 0}
steps = []  # (seconds since start, GB): where the kernel's high-water mark grew by 0.25 GB or more
t_start = time.perf_counter()

def sample():  # /proc/self/status every 0.1 s: which part of the resident set peaks, and when
    while True:
        with open("/proc/self/status") as f:
            for line in f:
                key = line.split(":")[0]
                if key in peak:
                    peak[key] = max(peak[key], int(line.split()[1]))
                elif key == "VmHWM":
                    hwm = int(line.split()[1]) / 1024**2
                    if not steps or hwm >= steps[-1][1] + 0.25:
                        steps.append((round(time.perf_counter() - t_start, 1), round(hwm, 2)))
        time.sleep(0.1)

threading.Thread(target=sample, daemon=True).start()
ds = load_dataset(ds_dir)
cfg = BuildConfig(visibility=VisibilityConfig(far=far), virtual_image=VirtualImageConfig(spacing_mode=mode),
                  features=FeatureConfig(max_keypoints=2048))
t0 = time.perf_counter()
stats = build_map(ds, out, cfg, progress=False, names=names, tiled=tiled)
stats["wall_s"] = time.perf_counter() - t0
# The kernel's high-water mark of this process's own memory: ru_maxrss would also count the
# parent's at the spawn (exec keeps the larger), and the parent may have just generated the city.
with open("/proc/self/status") as f:
    stats["peak_rss_gb"] = next(int(l.split()[1]) for l in f if l.startswith("VmHWM")) / 1024**2
stats["ru_maxrss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
stats["peak_anon_gb"], stats["peak_file_gb"] = peak["RssAnon"] / 1024**2, peak["RssFile"] / 1024**2
stats["hwm_steps"] = steps
print(json.dumps(stats))
"""


def run(ds: Path, out: Path, names, mode: str, tiled: bool, far: float | None, tree: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    p = subprocess.run([sys.executable, "-c", CHILD, str(ds), str(out), json.dumps(names), mode, "1" if tiled else "0",
                        "none" if far is None else str(far)], capture_output=True, text=True, env=env,
                       cwd=tree)  # `python -c` puts the working directory first on sys.path
    if p.returncode:
        raise SystemExit(p.stderr)
    return json.loads(p.stdout.strip().splitlines()[-1])


def summary(stats: dict) -> dict:
    ims = list(stats["images"].values())
    per = [im["seconds"] - im["timings"].get("features", 0.0) for im in ims]
    return {
        "per_image_s": float(np.median(per)),
        "features_s": float(np.median([im["timings"].get("features", 0.0) for im in ims])),
        "frustum_points": int(np.median([im["frustum_points"] for im in ims])),
        "cloud_s": stats["timings"].get("cloud"),
        "spacing_cached": stats["run"].get("spacing_cached"),
        "wall_s": stats["wall_s"],
        "peak_rss_gb": stats["peak_rss_gb"],
        "peak_anon_gb": stats["peak_anon_gb"],
        "peak_file_gb": stats["peak_file_gb"],
        "hwm_steps": stats.get("hwm_steps"),
        "points3D": stats["totals"]["points3D"],
        "lifted": stats["totals"]["lifted"],
    }


def markdown(rows) -> str:
    lines = ["| points | tiles | tree | access | per image (no features) | features | cloud preparation | spacing | "
             "build wall | peak RSS | peak anon / file | frustum points (median) | points3D |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for key in ("tiles", "memory"):
            if key not in r:
                continue
            s = r[key]
            parts = (f"{s['peak_anon_gb']:.2f} / {s['peak_file_gb']:.2f} GB" if "peak_anon_gb" in s else "")
            lines.append(f"| {r['points']:,} | {r.get('tile_count', '')} | {r.get('tree', '')} | {key} | "
                         f"{s['per_image_s']:.3f} s | {s['features_s']:.3f} s | {s['cloud_s']:.1f} s | "
                         f"{cached_word(s.get('spacing_cached'))} | "
                         f"{s['wall_s']:.1f} s | {s['peak_rss_gb']:.2f} GB | {parts} | {s['frustum_points']:,} | "
                         f"{s['points3D']:,} |")
    return "\n".join(lines) + "\n"


def cached_word(cached) -> str:
    """How a run got the cloud's spacing (limloc.cache); rows measured before the cache: blank."""
    return "" if cached is None else "cached" if cached else "computed"


def cpu_model() -> str:
    try:
        return next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor()


def describe(tree: Path) -> str:
    """The checkout's commit, marked when its tracked files differ from it."""
    git = ["git", "-C", str(tree)]
    head = subprocess.run(git + ["rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(git + ["diff", "--quiet", "HEAD"]).returncode != 0
    return (head or str(tree)) + (" + changes" if dirty else "")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--blocks", default="2,4,6")
    p.add_argument("--spacing", type=float, default=0.05)
    p.add_argument("--camera-blocks", type=int, default=2)
    p.add_argument("--references", type=int, default=40)
    p.add_argument("--memory-up-to", type=int, default=120_000_000, help="in-memory builds up to this many points")
    p.add_argument("--spacing-mode", default="cloud", choices=("cloud", "local"))
    p.add_argument("--far", type=float, default=60.0, help="frustum depth in metres (0: unbounded)")
    p.add_argument("--scratch", default=None, help="where the generated datasets go (default: a temporary folder)")
    p.add_argument("--city", nargs="*", default=None, help="generated city datasets to build instead of --blocks")
    p.add_argument("--trees", default=str(Path(__file__).resolve().parents[1]),
                   help="comma-separated limloc checkouts to build with (default: this one)")
    p.add_argument("--json", default="benchmarks/results/tiled_build.json")
    p.add_argument("--md", default="benchmarks/results/tiled_build.md")
    args = p.parse_args(argv)
    args.far = args.far or None
    from limloc.synthetic_city import write_city_dataset

    trees = [Path(t).resolve() for t in args.trees.split(",")]
    rows = []
    with tempfile.TemporaryDirectory(dir=args.scratch) as tmp:
        tmp = Path(tmp)
        cities = [Path(c) for c in args.city] if args.city else [int(x) for x in args.blocks.split(",")]
        for n in cities:
            t0 = time.perf_counter()
            if isinstance(n, Path):
                ds, gen = n, None
            else:
                ds = write_city_dataset(tmp / f"city{n}", None, (n, n), spacing=args.spacing,
                                        camera_blocks=(args.camera_blocks,) * 2, max_references=args.references,
                                        colors=False)
                gen = round(time.perf_counter() - t0, 1)
            index = json.loads((ds / "pointcloud.tiles" / "index.json").read_text())
            names = sorted(p.name for p in (ds / "reference" / "images").iterdir())[:args.references]
            for tree in trees:
                row = {"city": str(n), "points": index["points"], "tile_count": len(index["tiles"]),
                       "references": len(names), "generate_and_write_s": gen, "tree": describe(tree)}
                for key, tiled in (("tiles", True), ("memory", False)):
                    if not tiled and index["points"] > args.memory_up_to:
                        continue
                    row[key] = summary(run(ds, tmp / f"map-{n.name if isinstance(n, Path) else n}-{key}", names,
                                           args.spacing_mode, tiled, args.far, tree))
                if "memory" in row:
                    row["same_map"] = all(row["tiles"][k] == row["memory"][k] for k in ("points3D", "lifted"))
                rows.append(row)
                print(json.dumps(row), flush=True)
                for m in tmp.glob("map-*"):
                    shutil.rmtree(m)
            if not isinstance(n, Path):
                shutil.rmtree(ds)
    table = markdown(rows)
    write_report(args.json, args.md, {"machine": platform.node(), "cpu": cpu_model(), "spacing_m": args.spacing,
                                      "camera_blocks": args.camera_blocks, "spacing_mode": args.spacing_mode, "far_m": args.far,
                                      "rows": rows}, table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
