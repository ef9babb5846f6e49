"""Per-image cost of a map build, stage by stage, in wall and CPU seconds.

    python benchmarks/build_stages.py [--dataset out/cache/7scenes-redkitchen] [--every 4]
        [--json out/bench/build_stages.json]

Runs the build's per-image function (limloc.stages.run_reference, default BuildConfig,
ground truth on) on every N-th reference image in this process, after one warm-up image (the
cloud's spatial index). Each stage function the build calls is timed where the build calls it
(wall and process CPU seconds): features, visibility (split into cull / shell / hpr from its own
timings), render (the splatted virtual image), lift (+ refine where configured), ground truth;
"other" is what the image's total leaves (image and depth reads, bookkeeping). The zbuffer mode's
visibility is timed on the same images. Medians per image; the machine may be shared, so CPU
seconds are the steadier number and the load average is recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from limloc import stages as build  # noqa: E402  (the stage functions are timed where run_reference calls them)
from limloc.stages import BuildConfig, resolve_spacing, run_reference  # noqa: E402
from limloc.dataset import load_dataset  # noqa: E402
from limloc.heap import keep_heap  # noqa: E402
from limloc.visibility import compute_visibility  # noqa: E402
from visibility_speed import Clock  # noqa: E402  (the sibling benchmark script)

# Stage name -> the limloc.stages attributes whose calls it sums.
STAGES = {
    "features": ("extract_features",),
    "visibility": ("visibility_and_frustum",),
    "render": ("stage_render",),
    "lift": ("lift_keypoints", "refine_on_surface"),
    "ground_truth": ("frustum_counts", "lift_errors"),
}
VIS_STEPS = ("cull", "shell", "hpr")


def timed(fn, stage: str, sink: dict):
    """fn, adding each call's (wall, cpu) seconds to sink[stage]."""
    def wrapper(*a, **k):
        with Clock() as c:
            out = fn(*a, **k)
        w, cpu = sink.get(stage, (0.0, 0.0))
        sink[stage] = (w + c.wall, cpu + c.cpu)
        return out
    return wrapper


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", type=Path, default=Path("out/cache/7scenes-redkitchen"))
    ap.add_argument("--every", type=int, default=4, help="use every N-th reference image")
    ap.add_argument("--json", type=Path, default=Path("out/bench/build_stages.json"))
    args = ap.parse_args(argv)
    if args.every < 1:
        print("error: --every must be >= 1", file=sys.stderr)
        return 2

    keep_heap()  # as build_map sets it for the process that runs the images
    ds = load_dataset(args.dataset)
    xyz = ds.cloud.xyz
    config = BuildConfig()
    with Clock() as c:
        spacing = resolve_spacing(xyz, config.virtual_image)
    spacing_s = c.wall
    views = list(ds.references[:: args.every])
    zb = replace(config.visibility, mode="zbuffer")
    with Clock() as c:
        compute_visibility(xyz, views[0].camera, views[0].pose, config.visibility)
    index_s = c.wall

    sink: dict = {}
    for stage, names in STAGES.items():
        for name in names:
            if hasattr(build, name):
                setattr(build, name, timed(getattr(build, name), stage, sink))
    rows = []
    load_before = os.getloadavg()[0]
    for i, view in enumerate(views):
        sink.clear()
        with Clock() as c:
            vis = run_reference(view, xyz, config, True, spacing, keep_shelled=False).visibility
        row = {k: {"wall": v[0], "cpu": v[1]} for k, v in sink.items()}
        row["other"] = {"wall": c.wall - sum(v[0] for v in sink.values()),
                        "cpu": c.cpu - sum(v[1] for v in sink.values())}
        row["image"] = {"wall": c.wall, "cpu": c.cpu}
        for step in VIS_STEPS:
            row["visibility." + step] = {"wall": vis.timings.get(step, 0.0), "cpu": None}
        with Clock() as z:
            compute_visibility(xyz, view.camera, view.pose, zb)
        row["zbuffer visibility"] = {"wall": z.wall, "cpu": z.cpu}
        row["frustum_points"] = len(vis.frustum_idx)
        rows.append(row)
        print(f"  image {i + 1}/{len(views)}: {c.wall:.2f} s wall, {c.cpu:.2f} s CPU", file=sys.stderr, flush=True)

    order = [*STAGES, *(f"visibility.{s}" for s in VIS_STEPS), "other", "image", "zbuffer visibility"]
    med = {}
    for k in order:
        ws = [r[k]["wall"] for r in rows if k in r]
        cs = [r[k]["cpu"] for r in rows if k in r and r[k]["cpu"] is not None]
        med[k] = {"wall": float(np.median(ws)) if ws else None, "cpu": float(np.median(cs)) if cs else None}
    report = {
        "dataset": str(args.dataset), "cloud_points": int(len(xyz)), "images": len(views),
        "frustum_points_median": float(np.median([r["frustum_points"] for r in rows])),
        "spacing_s": spacing_s, "first_visibility_s": index_s, "cpus": os.cpu_count(),
        "loadavg_before": load_before, "loadavg_after": os.getloadavg()[0],
        "median_s": med, "per_image": rows,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=1))

    print(f"{len(views)} images, {len(xyz):,} cloud points, ~{report['frustum_points_median']:,.0f} frustum points, "
          f"load {load_before:.1f}")
    print(f"{'stage (median per image)':26s} {'wall s':>8s} {'CPU s':>8s}")
    fmt = lambda x: f"{x:8.3f}" if x is not None else f"{'-':>8s}"  # noqa: E731
    for k in order:
        print(f"{k:26s} {fmt(med[k]['wall'])} {fmt(med[k]['cpu'])}")
    print(f"(JSON: {args.json})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
