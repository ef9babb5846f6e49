"""Whole-map build time for several worker counts, with per-image stage medians.

    python benchmarks/map_build.py --dataset out/cache/7scenes-redkitchen [--workers 1,2]
        [--features sift,aliked] [--max-keypoints 2048] [--every 1] [--executors local,dask]
        [--far 60] [--spacing-mode cloud] [--spacing-cache cold,warm] [--json out/bench/map_build.json]

Builds the map of the dataset's reference images with the default BuildConfig, for each feature
type of --features once per worker count (into a temporary directory next to the JSON file,
removed afterwards), checks that every build of a feature type gives the same map as its first,
prints a table and writes JSON and Markdown (with each build's time against SIFT's at the same
worker count). Wall times are on this
machine and shared CPUs change them: the load average is recorded with them, and the CPU seconds
of the whole machine during the build (/proc/stat; the build's own processes on an idle machine)
next to the wall time. Every build with local workers starts its own fork server.
Stage medians come from each build's stats.json (per-image timings); with several workers they
include the slow-down of sharing the cores. --executors dask runs each worker count > 1 also on a
dask.distributed LocalCluster of that many single-threaded worker processes (a tile store goes to
them as its path: each worker opens it). A tiled dataset's cloud is counted from its index, never
read whole. --spacing-cache: cold builds start from an empty limloc.cache (the cloud's spacing
computed), warm ones from a cache that holds the spacing (filled once, untimed, by a one-image build
of the same configuration); every run records which it was.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from limloc.build import BuildConfig, build_map  # noqa: E402
from limloc.cache import CACHE_ENV  # noqa: E402
from limloc.features import FeatureConfig  # noqa: E402
from limloc.dataset import load_dataset  # noqa: E402
from limloc.mapio import load_map, read_features_h5  # noqa: E402

STAGES = ("features", "visibility", "render", "lift", "ground_truth")


def cloud_points(ds) -> int:
    """Points of the dataset's cloud, from a tile store's index (not read) or the cloud read whole."""
    from limloc.tiles import is_store, open_store

    return open_store(ds.cloud_path).points if is_store(ds.cloud_path) else len(ds.cloud)


def run_build(ds, out: Path, config: BuildConfig, names, workers: int, executor: str) -> dict:
    """build_map with ``workers`` local processes, or on a LocalCluster of ``workers`` processes."""
    if executor == "local":
        return build_map(ds, out, config, progress=False, names=names, workers=workers)
    from distributed import LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        return build_map(ds, out, config, progress=False, names=names, executor="dask",
                         scheduler=cluster.scheduler_address)


def stage_medians(stats: dict) -> dict[str, float]:
    """{stage: median seconds per image, "image": median per-image total} from a build's stats."""
    images = list(stats["images"].values())
    out = {s: float(np.median([im["timings"].get(s, 0.0) for im in images])) for s in STAGES}
    out["image"] = float(np.median([im["seconds"] for im in images]))
    return out


def cpu_seconds() -> float:
    """CPU seconds of every process on the machine (/proc/stat: user, nice, system, irq, softirq),
    where it has one: the local workers are forked by limloc.executors' fork server, not by this
    process, so its children's rusage does not hold them; else this process and its finished
    children (user + system)."""
    try:
        with open("/proc/stat") as f:
            ticks = [int(x) for x in f.readline().split()[1:8]]
        return (sum(ticks[:3]) + sum(ticks[5:7])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def fresh_fork_server() -> None:
    """Stop the local workers' fork server if one runs, so that the next build with workers starts
    its own (and pays for its imports) as a command-line build does."""
    import multiprocessing.forkserver as fs

    fs._forkserver._stop()  # the stdlib's own stop (used by its tests); the server restarts on demand


def map_signature(map_dir: Path) -> tuple:
    """What must not depend on the worker count: point3D ids per keypoint and the keypoints."""
    m = load_map(map_dir)
    feats = read_features_h5(map_dir / "features.h5")
    return tuple((n, m.point3d_ids(n).tobytes(), feats[n].keypoints.tobytes(), feats[n].descriptors.tobytes())
                 for n in m.names)


def markdown(report: dict) -> str:
    lines = ["# Map build", "", f"{report['images']} reference images, {report['cloud_points']:,} cloud points, "
             f"{report['cpus']} CPUs.", "",
             "| features | keypoints | executor | workers | spacing | wall (s) | vs 1 worker | cloud preparation (s) | "
             "per image (s) | features per image (s) | vs sift | same map | load |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    sift = {(r["executor"], r["workers"], r["spacing_cache"]): r["wall_s"] for r in report["runs"]
            if r["features"] == "sift"}
    one = {(r["features"], r["spacing_cache"]): r["wall_s"] for r in report["runs"] if r["workers"] == 1}
    for r in report["runs"]:
        key = (r["executor"], r["workers"], r["spacing_cache"])
        ratio = f"{r['wall_s'] / sift[key]:.2f}x" if key in sift else "-"
        k1 = (r["features"], r["spacing_cache"])
        vs1 = f"{r['wall_s'] / one[k1]:.2f}x" if k1 in one else "-"
        spacing = "cached" if r["spacing_cached"] else "computed"
        lines.append(f"| {r['features']} | {r['max_keypoints']} | {r['executor']} | {r['workers']} | {spacing} | "
                     f"{r['wall_s']:.1f} | {vs1} | {r['stage_sum_s'].get('cloud', 0.0):.1f} | {r['per_image_s']:.2f} | "
                     f"{r['stage_median_s']['features']:.3f} | {ratio} | {'yes' if r['same_map_as_first'] else 'NO'} | "
                     f"{r['loadavg_before']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", required=True, help="dataset directory (native format)")
    p.add_argument("--workers", default="1,2", help="comma-separated worker counts (default 1,2)")
    p.add_argument("--every", type=int, default=1, help="use every N-th reference image (default all)")
    p.add_argument("--features", default="sift", help="comma-separated feature types, one build each (default sift)")
    p.add_argument("--max-keypoints", type=int, default=None, help="keypoints per image (default: FeatureConfig's)")
    p.add_argument("--executors", default="local", help="comma-separated: local, dask (default local)")
    p.add_argument("--far", type=float, default=None, help="frustum depth in metres (default: unbounded)")
    p.add_argument("--spacing-mode", default=None, choices=("cloud", "local"), help="default: BuildConfig's")
    p.add_argument("--spacing-cache", default="cold",
                   help="comma-separated: cold (an empty limloc.cache per build), warm (one holding the "
                        "cloud's spacing); default cold")
    p.add_argument("--json", default="out/bench/map_build.json", help="output JSON")
    args = p.parse_args(argv)
    modes = [m.strip() for m in args.spacing_cache.split(",") if m.strip()]
    if not modes or set(modes) - {"cold", "warm"}:
        print(f"error: --spacing-cache takes cold and/or warm, got {args.spacing_cache!r}", file=sys.stderr)
        return 2
    executors = [e.strip() for e in args.executors.split(",") if e.strip()]
    if not executors or set(executors) - {"local", "dask"}:
        print(f"error: --executors takes local and/or dask, got {args.executors!r}", file=sys.stderr)
        return 2
    try:
        counts = [int(w) for w in args.workers.split(",") if w.strip()]
    except ValueError:
        print(f"error: --workers must be comma-separated integers, got {args.workers!r}", file=sys.stderr)
        return 2
    if not counts or min(counts) < 1 or args.every < 1:
        print("error: worker counts and --every must be >= 1", file=sys.stderr)
        return 2

    ds = load_dataset(args.dataset)
    names = [v.name for v in ds.references[:: args.every]]
    t0 = time.perf_counter()
    n_points = cloud_points(ds)
    load_s = time.perf_counter() - t0
    out_json = Path(args.json)
    out_json.parent.mkdir(parents=True, exist_ok=True)
    firsts: dict[str, tuple] = {}
    report = {
        "dataset": str(args.dataset),
        "images": len(names),
        "cloud_points": n_points,
        "cloud_load_s": load_s,
        "cpus": os.cpu_count(),
        "far_m": args.far,
        "spacing_mode": args.spacing_mode,
        "platform": platform.platform(),
        "runs": [],
    }
    scratch = Path(tempfile.mkdtemp(prefix=".map_build.", dir=out_json.parent))
    try:
        runs = [(f.strip(), w, e, m) for f in args.features.split(",") if f.strip() for w in counts
                for e in executors for m in modes if e == "local" or w > 1]
        warm = scratch / "warm-cache"
        for n_run, (feats, w, executor, mode) in enumerate(runs):
            fcfg = FeatureConfig(name=feats)
            if args.max_keypoints is not None:
                fcfg = replace(fcfg, max_keypoints=args.max_keypoints)
            config = BuildConfig(features=fcfg)
            if args.far is not None:
                config = replace(config, visibility=replace(config.visibility, far=args.far))
            if args.spacing_mode is not None:
                config = replace(config, virtual_image=replace(config.virtual_image, spacing_mode=args.spacing_mode))
            out = scratch / f"map-{feats}-{executor}-w{w}-{mode}"
            if mode == "cold":
                os.environ[CACHE_ENV] = str(scratch / f"cold-cache-{n_run}")
            else:
                os.environ[CACHE_ENV] = str(warm)
                build_map(load_dataset(args.dataset), out, config, progress=False, names=names[:1])
                shutil.rmtree(out)
            fresh_fork_server()
            load_before = os.getloadavg()[0]
            t, c = time.perf_counter(), cpu_seconds()
            # A fresh read per build: the cloud's spacing and index are kept per cloud array, and
            # a build after the first would otherwise skip their preparation.
            stats = run_build(load_dataset(args.dataset), out, config, names, w, executor)
            wall, cpu = time.perf_counter() - t, cpu_seconds() - c
            sig = map_signature(out)
            first = firsts.setdefault(feats, sig)
            run = {
                "features": feats,
                "max_keypoints": fcfg.max_keypoints,
                "executor": executor,
                "workers": w,
                "spacing_cache": mode,
                "spacing_cached": stats["run"]["spacing_cached"],
                "wall_s": wall,
                "cpu_s": cpu,
                "per_image_s": wall / len(names),
                "stage_median_s": stage_medians(stats),
                "stage_sum_s": stats["timings"],
                "points3D": stats["totals"]["points3D"],
                "lift_ratio": stats["totals"]["lift_ratio"],
                "same_map_as_first": sig == first,
                "loadavg_before": load_before,
                "loadavg_after": os.getloadavg()[0],
            }
            report["runs"].append(run)
            shutil.rmtree(out)
            print(f"{feats} {executor} workers={w} {mode}: {wall:.1f} s wall, {cpu:.1f} s CPU", file=sys.stderr)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    out_json.write_text(json.dumps(report, indent=1))
    Path(out_json.with_suffix(".md")).write_text(markdown(report))

    print(f"{report['images']} images, {n_points:,} cloud points, {os.cpu_count()} CPUs")
    head = (f"{'features':>8} {'executor':>8} {'workers':>7} {'spacing':>8} {'wall s':>8} {'CPU s':>7} {'load':>5} {'s/img':>6} "
            + " ".join(f"{s[:10]:>10}" for s in (*STAGES, "image")))
    print(head + "   same map")
    for r in report["runs"]:
        med = r["stage_median_s"]
        print(f"{r['features']:>8} {r['executor']:>8} {r['workers']:>7} {r['spacing_cache']:>8} {r['wall_s']:>8.1f} {r['cpu_s']:>7.1f} {r['loadavg_before']:>5.1f} "
              f"{r['per_image_s']:>6.2f} "
              + " ".join(f"{med[s]:>10.3f}" for s in (*STAGES, "image"))
              + f"   {'yes' if r['same_map_as_first'] else 'NO'}")
    print(f"(stage columns: median seconds per image; JSON: {out_json})")
    return 0 if all(r["same_map_as_first"] for r in report["runs"]) else 1


if __name__ == "__main__":
    sys.exit(main())
