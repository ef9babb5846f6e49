"""Per-image cost of visibility (cull, shell + HPR), virtual image and lifting, by cloud size.

    python benchmarks/visibility_speed.py [--dataset DIR] [--images N] [--sizes 3e6 1e7]
        [--baseline-max 4e6] [--json out/bench/visibility_speed.json]

Clouds: the imported dataset (default 7-Scenes redkitchen, ~1.7M points) and generated rooms
(limloc.synthetic.make_room_scene sampled to the requested counts with 3 mm range noise) seen
from the demo's reference poses. Per cloud: the index build, then per image the default fast
shell-hpr (median seconds per stage, wall and CPU), the zbuffer mode, the exact path
(fast=False) on --exact-images images, and the naive baseline, Open3D's hidden_point_removal
on the whole cloud without culling, on --baseline-images images (clouds up to --baseline-max
points). On the dataset, precision/recall of exact and fast against the depth maps at
max(3 cm, 2 %) and max(6 cm, 4 %). Peak RSS is the process's high-water mark after each cloud.
CPU seconds approximate unloaded wall time on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from limloc.dataset import load_dataset  # noqa: E402
from limloc.lift import lift_keypoints  # noqa: E402
from limloc.spatial import build_index  # noqa: E402
from limloc.synthetic import DEMO_CAMERA, demo_poses, make_room_scene, sample_surface_points  # noqa: E402
from limloc.virtual_image import render_virtual_image  # noqa: E402
from limloc.visibility import VisibilityConfig, compute_visibility, visibility_ground_truth  # noqa: E402

TOLERANCES = {"strict": (0.03, 0.02), "loose": (0.06, 0.04)}


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class Clock:
    """Wall and CPU seconds of a block."""

    def __enter__(self):
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.w, time.process_time() - self.c


def naive_open3d_hpr(xyz: np.ndarray, center: np.ndarray, exponent: float) -> int:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    radius = float(np.linalg.norm(xyz - center, axis=1).max()) * 10.0**exponent
    _, idx = pcd.hidden_point_removal(center, radius)
    return len(idx)


def bench_cloud(name, xyz, views, args, depth_views=None, exact_images=None) -> dict:
    """views: [(camera, pose)]; depth_views: matching depth maps (or None) for precision/recall."""
    rng = np.random.default_rng(0)
    fast_cfg = VisibilityConfig()
    exact_cfg = replace(fast_cfg, fast=False)
    zb_cfg = replace(fast_cfg, mode="zbuffer")
    with Clock() as c:
        index = build_index(xyz)
    row = {"cloud": name, "points": int(len(xyz)), "images": len(views), "index_build_s": c.wall,
           "index_cells": index.n_cells, "index_mb": index.nbytes / 2**20}
    stages = {k: [] for k in ("cull", "shell+hpr", "virtual_image", "lift", "total", "total_cpu",
                              "zbuffer_total", "zbuffer_cpu", "exact_total", "exact_cpu", "baseline", "baseline_cpu")}
    counts = {p: {t: np.zeros(3, np.int64) for t in TOLERANCES} for p in ("exact", "fast")}
    frustum = []
    for i, (camera, pose) in enumerate(views):
        kp = (rng.uniform(0, 1, (4096, 2)) * [camera.width - 1, camera.height - 1]).astype(np.float32)
        with Clock() as c:
            vis = compute_visibility(xyz, camera, pose, fast_cfg, index=index)
            vimg = render_virtual_image(xyz, vis.visible_idx, camera, pose)
            t_vi = time.perf_counter()
            lift_keypoints(kp, vimg)
            t_lift = time.perf_counter() - t_vi
        t = vis.timings
        stages["cull"].append(t["cull"])
        stages["shell+hpr"].append(t.get("shell", 0.0) + t["hpr"])
        stages["virtual_image"].append(c.wall - t["total"] - t_lift)
        stages["lift"].append(t_lift)
        stages["total"].append(c.wall)
        stages["total_cpu"].append(c.cpu)
        frustum.append(len(vis.frustum_idx))
        with Clock() as c:
            compute_visibility(xyz, camera, pose, zb_cfg, index=index)
        stages["zbuffer_total"].append(c.wall)
        stages["zbuffer_cpu"].append(c.cpu)
        exact = None
        if i < (args.exact_images if exact_images is None else exact_images):
            with Clock() as c:
                exact = compute_visibility(xyz, camera, pose, exact_cfg, index=index)
            stages["exact_total"].append(c.wall)
            stages["exact_cpu"].append(c.cpu)
        if i < args.baseline_images and len(xyz) <= args.baseline_max:
            with Clock() as c:
                naive_open3d_hpr(xyz, pose.center, fast_cfg.hpr_exponent)
            stages["baseline"].append(c.wall)
            stages["baseline_cpu"].append(c.cpu)
        if depth_views is not None and exact is not None:
            pts = pose.transform(xyz[vis.frustum_idx])
            uv, _ = camera.project(pts)
            for t, tol in TOLERANCES.items():
                truth, valid = visibility_ground_truth(pts, uv, depth_views[i], *tol)
                for path, v in (("exact", exact.visible), ("fast", vis.visible)):
                    v = v & valid
                    counts[path][t] += [(v & truth).sum(), v.sum(), truth.sum()]
        print(f"  {name} image {i + 1}/{len(views)}: {len(vis.frustum_idx)} frustum points, "
              f"fast {stages['total'][-1]:.2f}s", file=sys.stderr, flush=True)
    row["frustum_points_mean"] = float(np.mean(frustum))
    row["median_s"] = {k: (float(np.median(v)) if v else None) for k, v in stages.items()}
    row["n"] = {k: len(v) for k, v in stages.items()}
    m = row["median_s"]
    if m["baseline"]:
        row["baseline_ratio_wall"] = m["baseline"] / m["total"]
        row["baseline_ratio_cpu"] = m["baseline_cpu"] / m["total_cpu"]
    if depth_views is not None:
        row["precision_recall"] = {
            path: {t: {"precision": float(tp / max(nv, 1)), "recall": float(tp / max(nt, 1))}
                   for t, (tp, nv, nt) in c.items()}
            for path, c in counts.items()
        }
    row["peak_rss_mb"] = peak_rss_mb()
    return row


def synthetic_cloud(n: int) -> np.ndarray:
    return sample_surface_points(make_room_scene(), count=int(n), seed=1, noise=0.003)


def print_table(rows):
    cols = ["cull", "shell+hpr", "virtual_image", "lift", "total", "total_cpu", "zbuffer_total",
            "exact_total", "baseline"]
    print(f"\n{'cloud':>12s} {'points':>9s} {'frustum':>8s} " + " ".join(f"{c:>13s}" for c in cols)
          + f" {'ratio':>6s} {'rss MB':>7s}")
    for r in rows:
        m = r["median_s"]
        cells = " ".join(f"{m[c]:13.3f}" if m[c] is not None else f"{'-':>13s}" for c in cols)
        ratio = f"{r['baseline_ratio_wall']:6.1f}" if "baseline_ratio_wall" in r else f"{'-':>6s}"
        print(f"{r['cloud']:>12s} {r['points']:9d} {r['frustum_points_mean']:8.0f} {cells} {ratio} {r['peak_rss_mb']:7.0f}")
    for r in rows:
        if "precision_recall" in r:
            print(f"\n{r['cloud']}: precision/recall against depth maps")
            for path, c in r["precision_recall"].items():
                print(f"  {path:6s} " + "  ".join(
                    f"{t} {v['precision']:.3f}/{v['recall']:.3f}" for t, v in c.items()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", type=Path, default=Path("out/cache/7scenes-redkitchen-default"))
    ap.add_argument("--images", type=int, default=6, help="dataset images")
    ap.add_argument("--synthetic-images", type=int, default=4)
    ap.add_argument("--sizes", type=float, nargs="*", default=[3e6, 1e7], help="generated cloud sizes")
    ap.add_argument("--exact-images", type=int, default=6, help="images per cloud also run with fast=False")
    ap.add_argument("--synthetic-exact-images", type=int, default=1)
    ap.add_argument("--baseline-images", type=int, default=1)
    ap.add_argument("--baseline-max", type=float, default=4e6, help="largest cloud for the baseline")
    ap.add_argument("--json", type=Path, default=Path("out/bench/visibility_speed.json"))
    args = ap.parse_args(argv)

    rows = []
    if args.dataset and args.dataset.is_dir():
        ds = load_dataset(args.dataset, check_images=False)
        refs = [v for v in ds.references if v.depth_path is not None]
        pick = np.unique(np.linspace(0, len(refs) - 1, min(args.images, len(refs))).round().astype(int))
        views = [refs[i] for i in pick]
        xyz = ds.cloud.xyz
        print(f"{ds.root}: {len(xyz)} points, {len(views)} images", file=sys.stderr)
        rows.append(bench_cloud("dataset", xyz, [(v.camera, v.pose) for v in views], args,
                                [v.load_depth() for v in views]))
        del xyz, ds
    ref_poses, _ = demo_poses()
    pick = np.unique(np.linspace(0, len(ref_poses) - 1, args.synthetic_images).round().astype(int))
    for n in args.sizes:
        with Clock() as c:
            xyz = synthetic_cloud(n)
        print(f"generated {len(xyz)} points in {c.wall:.1f}s", file=sys.stderr)
        row = bench_cloud(f"room-{n / 1e6:g}M", xyz, [(DEMO_CAMERA, ref_poses[i]) for i in pick], args,
                          exact_images=args.synthetic_exact_images)
        row["generate_s"] = c.wall
        rows.append(row)
        del xyz
    print_table(rows)
    out = {"config": {k: getattr(VisibilityConfig(), k) for k in VisibilityConfig.__dataclass_fields__},
           "args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
