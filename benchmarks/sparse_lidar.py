"""Lift quality on generated mobile-mapping LiDAR clouds of varying density.

    python benchmarks/sparse_lidar.py [--json benchmarks/results/sparse_lidar.json] \
        [--md benchmarks/results/sparse_lidar.md]

Each capture (limloc.synthetic_capture: the street scene, a rig of three cameras, a spinning
LiDAR with per-point times and range noise) is written as kapture, imported (deskewed, voxel
fusion) and built four times: ``fixed``, one spacing for the cloud and the lift's fixed refinement
neighbourhood (``spacing_mode="cloud"``, ``refine_grow=0``, ``refine_min_spread=0``: what it
was); ``grown``, one spacing and neighbourhoods that grow past LiDAR rings; ``local``, the defaults
(grown, and a spacing per point: discs and neighbourhoods follow the local density);
``local+off-ray``, the defaults and ``max_off_ray=2`` (an unrefined point more than two of its
spacings off its ray leaves the keypoint unlifted). The table reports the cloud (points, the
build's spacing estimate, median distance of its points to the true surfaces) and, per build, the
90th percentile of the points' spacings, the lift ratio, the share of lifted points refined onto
a fitted surface, and the error of each lifted keypoint's map point against the exact point where
its ray meets the scene (ray cast): median, p90, share within 1 mm / 1 cm / 10 cm.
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

from dataclasses import replace  # noqa: E402

from limloc.build import BuildConfig, build_map  # noqa: E402
from limloc.camera import Pose  # noqa: E402
from limloc.dataset import load_dataset  # noqa: E402
from limloc.evaluate import load_localization_map  # noqa: E402
from limloc.synthetic import ray_hit_points  # noqa: E402
from limloc.importers.kapture import import_kapture  # noqa: E402
from limloc.synthetic_capture import (SpinningLidar, StreetCapture, default_rig,  # noqa: E402
                                      make_street_scene, street_image_times, surface_distance, write_kapture)
from report import write_report  # noqa: E402

CAPTURES = {
    # name: (LiDAR, platform speed m/s)
    "walk-32": (SpinningLidar(rings=32, min_elevation_deg=-30, max_elevation_deg=10, azimuth_step_deg=0.5), 1.5),
    "walk-32-noise1cm": (SpinningLidar(rings=32, min_elevation_deg=-30, max_elevation_deg=10, azimuth_step_deg=0.5,
                                       range_noise=0.01), 1.5),
    "car-32-noise1cm": (SpinningLidar(rings=32, min_elevation_deg=-25, max_elevation_deg=15, azimuth_step_deg=0.2,
                                      range_noise=0.01), 8.0),
    "car-16-noise1cm": (SpinningLidar(rings=16, min_elevation_deg=-15, max_elevation_deg=15, azimuth_step_deg=0.4,
                                      range_noise=0.01), 8.0),
}


_CLOUD = replace(BuildConfig().virtual_image, spacing_mode="cloud")
BUILDS = {
    "fixed": replace(BuildConfig(), virtual_image=_CLOUD,
                     lift=replace(BuildConfig().lift, refine_grow=0, refine_min_spread=0.0)),
    "grown": replace(BuildConfig(), virtual_image=_CLOUD),
    "local": BuildConfig(),
    "local+off-ray": replace(BuildConfig(), lift=replace(BuildConfig().lift, max_off_ray=2.0)),
}


def exact_errors(map_dir: Path, scene) -> tuple[np.ndarray, float]:
    """Distances (K,) of every lifted keypoint's map point to where its ray meets the scene."""
    lmap = load_localization_map(map_dir)
    errs = []
    for name in lmap.names:
        rows = lmap.point_rows[name]
        hit = rows >= 0
        true = ray_hit_points(scene, lmap.cameras[name], lmap.poses[name], lmap.features[name].keypoints[hit])
        e = np.linalg.norm(lmap.xyz[rows[hit]] - true, axis=1)
        errs.append(np.where(np.isfinite(e), e, np.inf))
    return np.concatenate(errs)


def run_capture(name: str, lidar: SpinningLidar, speed: float, root: Path, workers: int) -> dict:
    scene = make_street_scene(length=40.0, width=16.0)
    duration = min(12.0, 30.0 / speed)
    cap = StreetCapture(scene, default_rig(), lidar=lidar, velocity=(speed, 0.0, 0.0), duration_s=duration,
                        start=(3.0, -0.6, 2.0), lidar_from_rig=Pose(np.eye(3), [0.0, 0.0, 0.0]))
    t0 = time.perf_counter()
    k = write_kapture(cap, root / name / "kapture", street_image_times(cap, duration / 8, 0.513), supersample=1)
    gen_s = time.perf_counter() - t0
    ds_dir = root / name / "ds"
    imp = import_kapture(k, ds_dir)  # the importer under test: deskew, voxel fusion
    ds = load_dataset(ds_dir, load_points=True)
    pick = np.random.default_rng(0).choice(len(ds.cloud), min(200_000, len(ds.cloud)), replace=False)
    cloud_d = surface_distance(scene, ds.cloud.xyz[pick])
    row = {"capture": name, "rings": lidar.rings, "speed_m_s": speed, "range_noise_m": lidar.range_noise,
           "references": len(ds.references), "sweeps": imp["sweeps"], "cloud_points": len(ds.cloud),
           "cloud_to_surface_median_mm": round(float(np.median(cloud_d)) * 1e3, 2), "generate_s": round(gen_s, 1)}
    for key, config in BUILDS.items():
        out = root / name / f"map_{key}"
        stats = build_map(ds, out, config, progress=False, workers=workers)
        e = exact_errors(out, scene)
        fates = stats["fates"]
        row["spacing_m"] = round(stats["virtual_image"]["spacing"], 4)
        row[key] = {
            "lift_ratio": round(stats["totals"]["lift_ratio"], 4),
            "refined": round(fates["lifted-refined"] / max(1, fates["lifted"] + fates["lifted-refined"]), 4),
            "error_median_cm": round(float(np.median(e)) * 100, 2),
            "error_p90_cm": round(float(np.percentile(e, 90)) * 100, 2),
            "within_1mm_1cm_10cm": [round(float((e < t).mean()) * 100, 1) for t in (0.001, 0.01, 0.1)],
            "build_s": round(stats["totals"]["seconds"], 1),
            "point_spacing_p90_cm": round(stats["virtual_image"].get("local_spacing", {}).get(
                "p90_m", stats["virtual_image"]["spacing"]) * 100, 2),
        }
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--captures", default=",".join(CAPTURES))
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--json", default="benchmarks/results/sparse_lidar.json")
    p.add_argument("--md", default="benchmarks/results/sparse_lidar.md")
    args = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.captures.split(","):
            lidar, speed = CAPTURES[name]
            rows.append(run_capture(name, lidar, speed, Path(tmp), args.workers))
            print(rows[-1], file=sys.stderr)
    head = ("| capture | rings | speed m/s | noise | cloud points | spacing | cloud-surface median | build | "
            "point spacing p90 | lift ratio | refined | error median / p90 | within 1 mm / 1 cm / 10 cm |")
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        for key in BUILDS:
            b = r[key]
            lines.append(f"| {r['capture']} | {r['rings']} | {r['speed_m_s']} | {r['range_noise_m'] * 100:g} cm | "
                         f"{r['cloud_points']:,} | {r['spacing_m'] * 100:.1f} cm | {r['cloud_to_surface_median_mm']} mm | "
                         f"{key} | {b['point_spacing_p90_cm']:.1f} cm | {b['lift_ratio'] * 100:.1f} % | "
                         f"{b['refined'] * 100:.1f} % | "
                         f"{b['error_median_cm']} / {b['error_p90_cm']} cm | "
                         f"{' / '.join(f'{x:g}' for x in b['within_1mm_1cm_10cm'])} % |")
    table = "\n".join(lines) + "\n"
    write_report(args.json, args.md, {"machine": platform.node(), "rows": rows}, table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
