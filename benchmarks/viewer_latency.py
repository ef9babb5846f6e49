"""Viewer latency on a ~1M-point cloud: time from a control change to its redraw being sent.

Drives the viewer's controls server-side (as a browser's websocket message would) and times
(1) the first redraw (the callback's reconcile, a preview for big frustums) and (2) the exact
full-resolution result, which runs the build's own stages (splatted virtual image, refinement);
and opening a reference (selecting it: the stage runner under the map's config). Prints a table
and writes JSON.

    .venv/bin/python benchmarks/viewer_latency.py [--dataset DIR] [--map MAPDIR] [--points 1000000]

Without --dataset it uses the real import at out/cache/7scenes-redkitchen when present,
else the demo scene's geometry resampled to --points points (images and poses from
assets/demo_scene).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
REAL = REPO / "out" / "cache" / "7scenes-redkitchen"
DEMO = REPO / "assets" / "demo_scene"


def dense_demo(out: Path, points: int) -> Path:
    """The demo scene with its cloud resampled to about ``points`` points."""
    from limloc.cloud import save_cloud
    from limloc.dataset import load_dataset
    from limloc.synthetic import DEMO_CLOUD_SPACING, DEMO_SEED, load_scene, sample_cloud

    n0 = len(load_dataset(DEMO).cloud)
    spacing = DEMO_CLOUD_SPACING * (n0 / points) ** 0.5
    out.mkdir(parents=True, exist_ok=True)
    for split in ("reference", "query"):
        os.symlink(DEMO / split, out / split)
    xyz, rgb = sample_cloud(load_scene(DEMO / "scene.json"), spacing, DEMO_SEED)
    save_cloud(out / "pointcloud.ply", xyz, rgb)
    return out


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def time_change(app, handle, value) -> tuple[float, float, bool]:
    """(first redraw s, exact result s, was a preview)."""
    t0 = time.perf_counter()
    handle.value = value
    first = time.perf_counter() - t0
    preview = bool(app.state.view is not None and app.state.view.preview)
    app.wait_idle(600)
    app.sync()
    return first, time.perf_counter() - t0, preview


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", type=Path, default=None)
    p.add_argument("--map", type=Path, default=None, help="open this map as built (limloc view --map)")
    p.add_argument("--points", type=int, default=1_000_000, help="cloud size when generating")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--reference", default=None, help="reference image to view (default: the first)")
    p.add_argument("--no-rir", action="store_true", help="skip RIR (its metrics need every image's features)")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "viewer_latency",
                   help="writes OUT.json and OUT.md")
    args = p.parse_args(argv)

    from limloc_viewer.app import ViewerApp

    with tempfile.TemporaryDirectory() as tmp:
        ds = args.dataset or (REAL if (REAL / "reference").is_dir() else dense_demo(Path(tmp) / "dense", args.points))
        t0 = time.perf_counter()
        app = ViewerApp(ds, map_dir=args.map, port=free_port(), prepare=False, cache_dir=Path(tmp) / "cache")
        if args.reference:
            app.gui.reference.value = args.reference
        app.wait_idle(600)
        app.sync()
        startup = time.perf_counter() - t0
        g, m = app.gui, app.model
        rv = app.state.view
        opens = []
        for name in list(m.refs)[1:1 + max(args.repeats, 1) + 2]:
            t1 = time.perf_counter()
            g.reference.value = name
            app.wait_idle(600)
            app.sync()
            opens.append(time.perf_counter() - t1)
        g.reference.value = rv.name
        app.sync()
        print(f"dataset {ds}: {len(m.xyz):,} points, reference {rv.name} with {rv.counters['frustum_points']:,} "
              f"frustum points; start-up {startup:.1f} s", flush=True)
        sweeps = [
            ("HPR exponent", g.hpr_exponent, [2.0, 2.5, 3.5, 1.5, 2.75][: max(args.repeats, 1) + 2]),
            ("s_max", g.s_max, [3.0, 4.0, 2.5, 5.0, 6.0][: max(args.repeats, 1) + 2]),
            ("s_min", g.s_min, [0.5, 1.5, 0.8, 1.2, 0.6][: max(args.repeats, 1) + 2]),
            ("visibility mode", g.mode, ["hpr", "zbuffer", "none", "shell-hpr", "hpr"][: max(args.repeats, 1) + 2]),
            ("max_px", g.max_px, [2.0, 1.0, 2.5, 0.5, 3.0][: max(args.repeats, 1) + 2]),
            ("depth blend", g.blend, [0.2, 0.8, 0.4, 0.6, 0.1][: max(args.repeats, 1) + 2]),
        ]
        if not args.no_rir:
            t1 = time.perf_counter()
            m.pair_metrics(float(g.cell_size.value))
            print(f"RIR pair metrics (features of {len(m.refs)} images + matching): {time.perf_counter() - t1:.1f} s")
            app.state.rir = None
            app.sync()
            sweeps.append(("RIR cos threshold", g.cos_threshold, [0.8, 0.95, 0.7, 0.85, 0.9][: max(args.repeats, 1) + 2]))
            sweeps.append(("RIR min inliers", g.min_inliers, [50, 200, 20, 150, 100][: max(args.repeats, 1) + 2]))
        rows = [{"control": "open a reference", "changes": len(opens),
                 "first_redraw_s_median": round(statistics.median(opens), 4), "first_redraw_s_max": round(max(opens), 4),
                 "exact_result_s_median": round(statistics.median(opens), 4), "previews": 0}]
        for label, handle, values in sweeps:
            # Each control's sweep starts from the map as built, as a user's first edit does.
            app.reset_to_map()
            app.wait_idle(600)
            app.sync()
            firsts, fulls, previews = [], [], 0
            for v in values:
                a, b, pv = time_change(app, handle, v)
                firsts.append(a)
                fulls.append(b)
                previews += pv
            rows.append({
                "control": label, "changes": len(values),
                "first_redraw_s_median": round(statistics.median(firsts), 4), "first_redraw_s_max": round(max(firsts), 4),
                "exact_result_s_median": round(statistics.median(fulls), 4), "previews": previews,
            })
        app.stop()
    from report import write_report

    result = {
        "map": str(args.map) if args.map else None,
        "dataset": str(args.dataset or ("7scenes import" if (REAL / "reference").is_dir() else f"demo geometry, {args.points} points")),
        "cloud_points": len(m.xyz), "reference": rv.name, "frustum_points": rv.counters["frustum_points"],
        "preview_points": m.preview_points, "display_points": len(m.display_idx), "startup_s": round(startup, 2),
        "cpus": os.cpu_count(), "load_average": os.getloadavg(), "rows": rows,
    }
    md = [f"# Viewer server latency: {result['dataset']}, {len(m.xyz):,} points", "",
          f"Reference {rv.name} ({rv.counters['frustum_points']:,} frustum points, previews on "
          f"{m.preview_points:,}); {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}, {time.strftime('%Y-%m-%d')}; "
          f"`.venv/bin/python benchmarks/viewer_latency.py{' --map ' + str(args.map) if args.map else ''}"
          f"{' --no-rir' if args.no_rir else ''}`. Each control's sweep starts from the map as built.", "",
          "| control | changes | first redraw median (s) | max (s) | exact result median (s) | previews |",
          "|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['control']} | {r['changes']} | {r['first_redraw_s_median']:.3f} | {r['first_redraw_s_max']:.3f} "
                  f"| {r['exact_result_s_median']:.3f} | {r['previews']} |")
    write_report(str(args.out) + ".json", str(args.out) + ".md", result, "\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
