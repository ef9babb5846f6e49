"""Image-only map time: COLMAP's point triangulator against limloc's multi-view DLT.

    python benchmarks/triangulate.py --dataset out/cache/7scenes-redkitchen \
        [--json benchmarks/results/triangulate.json] [--md benchmarks/results/triangulate.md]

Both triangulators start from the same features and the same verified pairs (extracted and matched
once, timed once); then each triangulates (COLMAP with and without its point-only bundle
adjustment). The whole-map figure is extraction + matching + triangulation, what `limloc triangulate`
and `limloc evaluate`'s image-only maps spend. Wall-clock on this machine, with the load average.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from limloc.baseline import BaselineConfig, match_pairs, triangulate_map  # noqa: E402
from limloc.dataset import load_dataset  # noqa: E402
from report import write_report  # noqa: E402
from limloc.features import extract_features  # noqa: E402

VARIANTS = (("dlt", True), ("colmap", True), ("colmap", False))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", required=True, help="native dataset (reference poses and images)")
    p.add_argument("--repeat", type=int, default=3, help="triangulation runs per variant (median reported)")
    p.add_argument("--json", default="benchmarks/results/triangulate.json")
    p.add_argument("--md", default="benchmarks/results/triangulate.md")
    args = p.parse_args(argv)

    ds = load_dataset(args.dataset)
    views = list(ds.references)
    cfg = BaselineConfig()
    t0 = time.perf_counter()
    feats = {v.name: extract_features(v.load_image(grayscale=True), cfg.features) for v in views}
    extract_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    pairs = match_pairs(views, feats, cfg)
    match_s = time.perf_counter() - t0
    rows = []
    for tri, ba in VARIANTS:
        c = BaselineConfig(triangulator=tri, bundle_adjust=ba)
        secs, st = [], None
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            _, _, st, _ = triangulate_map(views, feats, c, pairs=pairs)
            secs.append(time.perf_counter() - t0)
        tri_s = float(np.median(secs))
        rows.append({"triangulator": tri, "bundle_adjust": ba, "triangulation_s": round(tri_s, 3),
                     "map_s": round(extract_s + match_s + tri_s, 3), "points": st.points,
                     "observations": st.observations, "mean_track_length": round(st.mean_track_length, 3),
                     "mean_reprojection_px": round(st.mean_reprojection_px, 3), "lift_ratio": round(st.lift_ratio, 4)})
    dlt = rows[0]["map_s"]
    for r in rows:
        r["map_vs_dlt"] = round(r["map_s"] / dlt, 3)
    report = {"dataset": str(ds.root), "reference_images": len(views), "pairs": len(pairs),
              "extract_s": round(extract_s, 3), "match_s": round(match_s, 3), "rows": rows,
              "machine": {"cpus": os.cpu_count(), "load_avg": os.getloadavg(), "python": platform.python_version()},
              "date": time.strftime("%Y-%m-%d")}
    lines = [f"# Image-only map time: {ds.root.name}, {len(views)} references, {len(pairs)} pairs", "",
             f"Shared: SIFT extraction {extract_s:.1f} s, matching + known-pose verification {match_s:.1f} s "
             f"({report['machine']['cpus']} CPUs, load {report['machine']['load_avg'][0]:.2f}, {report['date']}).", "",
             "| triangulator | bundle adjust | triangulation (s) | whole map (s) | vs DLT | points | track length | reproj (px) | keypoints with a point |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ba = "-" if r["triangulator"] == "dlt" else ("yes" if r["bundle_adjust"] else "no")
        lines.append(f"| {r['triangulator']} | {ba} | {r['triangulation_s']:.2f} | "
                     f"{r['map_s']:.1f} | {r['map_vs_dlt']:.2f}x | {r['points']} | {r['mean_track_length']:.2f} | "
                     f"{r['mean_reprojection_px']:.2f} | {100 * r['lift_ratio']:.1f} % |")
    write_report(args.json, args.md, report, "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
