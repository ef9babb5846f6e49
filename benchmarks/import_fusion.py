"""RGB-D import fusion: ``points`` vs ``tsdf`` on the real 7-Scenes data.

For each setting, imports the raw folder into its own dataset under --out (one import at a
time, each in a child process so its peak RSS is its own), then measures:

* import wall time and the child's peak RSS;
* cloud size and median nearest-neighbour spacing (a density check);
* agreement with held-out query depth, as in tests/integration/test_realdata_import.py: the
  cloud z-buffered into every query (nearest point per pixel), minus the query's own depth
  where both exist; pooled median |dz|, per-query range of median |dz|, pooled signed median,
  and the fraction of the query's depth pixels the cloud covers (median and worst query);
* the other way round, the median distance from the query's back-projected depth pixels to
  the nearest cloud point (``q_to_cloud``; a thick cloud is not penalised by it, a sparse one is
  not rewarded for letting far surfaces show through its gaps).

    .venv/bin/python benchmarks/import_fusion.py [--raw DIR] [--out DIR] [--json FILE]
        [--only NAME ...] [--reuse]

Prints a table and writes JSON (default OUT/results.json).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from limloc.importers import RgbdImportConfig  # noqa: E402

RAW = REPO.parent / "shared" / "data" / "7scenes-redkitchen"
OUT = REPO / "out" / "fusion-exp"

# name -> RgbdImportConfig overrides.
SETTINGS: dict[str, dict] = {
    "points-1cm": dict(fusion="points"),
    "tsdf-1cm-t3-w3": dict(fusion="tsdf", trunc_voxels=3.0, min_weight=3.0),
    "tsdf-1cm-t4-w3": dict(fusion="tsdf", trunc_voxels=4.0, min_weight=3.0),
    "tsdf-1cm-t5-w3": dict(fusion="tsdf", trunc_voxels=5.0, min_weight=3.0),
    "tsdf-1cm-t8-w3": dict(fusion="tsdf", trunc_voxels=8.0, min_weight=3.0),
    "tsdf-1cm-t4-w1": dict(fusion="tsdf", trunc_voxels=4.0, min_weight=1.0),
    "tsdf-1cm-t4-w10": dict(fusion="tsdf", trunc_voxels=4.0, min_weight=10.0),
    "tsdf-0.75cm-t5-w3": dict(fusion="tsdf", voxel=0.0075, trunc_voxels=5.0, min_weight=3.0),
    "tsdf-0.5cm-t5-w3": dict(fusion="tsdf", voxel=0.005, trunc_voxels=5.0, min_weight=3.0),
    "tsdf-0.5cm-t8-w3": dict(fusion="tsdf", voxel=0.005, trunc_voxels=8.0, min_weight=3.0),
}


def zbuffer(xyz: np.ndarray, camera, pose) -> np.ndarray:
    """(H, W) camera-z of the nearest cloud point per pixel, 0 where none projects."""
    from limloc.virtual_image import render_virtual_image

    return render_virtual_image(xyz, np.arange(len(xyz)), camera, pose).depth.astype(np.float64)


def run_one(raw: Path, out: Path, overrides: dict) -> dict:
    """Child process: import, report seconds and own peak RSS."""
    import warnings

    from limloc.importers import import_rgbd

    config = RgbdImportConfig(**overrides)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        stats = import_rgbd(raw, out, config, overwrite=True)
    return {
        "import_s": round(time.perf_counter() - t0, 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        "cloud_points": stats["cloud_points"],
        "options": asdict(config),
    }


def measure(dataset: Path) -> dict:
    from scipy.spatial import cKDTree

    from limloc.dataset import load_dataset

    ds = load_dataset(dataset, load_points=True)
    xyz = ds.cloud.xyz
    sample = xyz[np.random.default_rng(0).choice(len(xyz), min(len(xyz), 200_000), replace=False)]
    tree = cKDTree(xyz)
    nn, _ = tree.query(sample, k=2)
    rng = np.random.default_rng(1)
    per_query, pooled, cover, q_to_cloud = [], [], [], []
    for q in ds.queries:
        depth = q.load_depth()
        zb = zbuffer(xyz, q.camera, q.pose)
        both = (zb > 0) & (depth > 0)
        r = zb[both] - depth[both]
        pooled.append(r)
        per_query.append(float(np.median(np.abs(r))))
        cover.append(both.sum() / max((depth > 0).sum(), 1))
        pix = np.flatnonzero(depth.ravel() > 0)
        pix = rng.choice(pix, min(len(pix), 5000), replace=False)
        uv = np.stack([pix % q.camera.width, pix // q.camera.width], axis=1).astype(np.float64)
        cam = q.camera.unproject(uv) * depth.ravel()[pix, None]
        d, _ = tree.query(q.pose.inverse().transform(cam))
        q_to_cloud.append(d)
    res = np.concatenate(pooled)
    five = np.concatenate(pooled[::10])
    return {
        "queries": len(ds.queries),
        "nn_spacing_mm": round(1000 * float(np.median(nn[:, 1])), 2),
        "median_abs_dz_cm": round(100 * float(np.median(np.abs(res))), 2),
        "median_abs_dz_5q_cm": round(100 * float(np.median(np.abs(five))), 2),
        "per_query_min_cm": round(100 * min(per_query), 2),
        "per_query_max_cm": round(100 * max(per_query), 2),
        "signed_median_cm": round(100 * float(np.median(res)), 2),
        "frac_under_3cm": round(float((np.abs(res) < 0.03).mean()), 3),
        "coverage": round(float(np.median(cover)), 3),
        "coverage_min": round(float(min(cover)), 3),
        "q_to_cloud_cm": round(100 * float(np.median(np.concatenate(q_to_cloud))), 2),
    }


COLUMNS = [
    ("setting", "{:<18}"), ("import_s", "{:>8}"), ("peak_rss_mb", "{:>11}"), ("cloud_points", "{:>12,}"),
    ("nn_spacing_mm", "{:>13}"), ("median_abs_dz_cm", "{:>16}"), ("median_abs_dz_5q_cm", "{:>19}"),
    ("per_query_min_cm", "{:>16}"), ("per_query_max_cm", "{:>16}"), ("signed_median_cm", "{:>16}"),
    ("frac_under_3cm", "{:>14}"), ("coverage", "{:>8}"), ("coverage_min", "{:>12}"), ("q_to_cloud_cm", "{:>13}"),
]


def print_table(rows: list[dict]) -> None:
    print(" ".join(f"{c:>{len(f.format(0)) if c != 'setting' else 18}}" for c, f in COLUMNS))
    for r in rows:
        print(" ".join(f.format(r.get(c, "")) for c, f in COLUMNS))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--raw", type=Path, default=RAW)
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--only", nargs="+", choices=sorted(SETTINGS), help="settings to run (default all)")
    ap.add_argument("--reuse", action="store_true", help="measure existing imports, re-import none")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(run_one(args.raw, args.out / args.child, SETTINGS[args.child])))
        return 0

    args.out.mkdir(parents=True, exist_ok=True)
    json_path = args.json or args.out / "results.json"
    previous = {r["setting"]: r for r in json.loads(json_path.read_text())} if json_path.is_file() else {}
    rows = []
    for name in args.only or SETTINGS:
        if args.reuse and name in previous:
            row = previous[name]
        else:
            proc = subprocess.run(
                [sys.executable, __file__, "--raw", str(args.raw), "--out", str(args.out), "--child", name],
                capture_output=True, text=True,
            )
            if proc.returncode:
                print(proc.stderr, file=sys.stderr)
                return 1
            row = {"setting": name, **json.loads(proc.stdout.strip().splitlines()[-1])}
        row.update(measure(args.out / name))
        rows.append(row)
        previous[name] = row
        print(f"{name}: done", file=sys.stderr, flush=True)
        json_path.write_text(json.dumps(list(previous.values()), indent=1))
    print_table(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
