"""Per-query localization time: feature extraction, retrieval, matching, PnP.

    python benchmarks/localize_time.py --map out/eval/maps/limloc --data DATASET [--queries 20]
        [--top-k 10 5] [--json out/localize_time.json]

Loads a map (as written by ``limloc build-map`` or ``limloc evaluate``), localizes the first N
queries of the dataset with each top-k, prints a table of per-stage medians and writes JSON.
Times are wall-clock on this machine; the load average is recorded with them because other
processes sharing the CPU change them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from limloc.dataset import load_dataset  # noqa: E402
from limloc.evaluate import load_localization_map  # noqa: E402
from limloc.localize import LocalizeConfig, Localizer  # noqa: E402

STAGES = ("extract", "retrieval", "matching", "pnp", "total")


def stage_table(rows: list[dict]) -> dict[str, dict[str, float]]:
    """{stage: {median, mean, p90}} over queries (seconds)."""
    out = {}
    for s in STAGES:
        v = np.array([r[s] for r in rows])
        out[s] = {"median": float(np.median(v)), "mean": float(v.mean()), "p90": float(np.percentile(v, 90))}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--map", required=True, help="map directory")
    p.add_argument("--data", required=True, help="dataset with query images")
    p.add_argument("--queries", type=int, default=20, help="number of queries (first by name)")
    p.add_argument("--top-k", type=int, nargs="+", default=[10], help="retrieval top-k values to time")
    p.add_argument("--json", default="out/localize_time.json", help="output JSON")
    args = p.parse_args(argv)

    ds = load_dataset(args.data)
    queries = sorted(ds.queries, key=lambda q: q.name)[: args.queries]
    if not queries:
        print(f"error: {args.data}: no query images", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    lmap = load_localization_map(args.map)
    load_s = time.perf_counter() - t0
    images = {q.name: q.load_image(grayscale=True) for q in queries}
    report = {
        "map": str(args.map), "dataset": str(ds.root), "queries": len(queries),
        "reference_images": len(lmap.names), "points3d": int(len(lmap.xyz)), "map_load_seconds": load_s,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "loadavg_start": list(os.getloadavg())},
        "runs": {},
    }
    for k in args.top_k:
        config = LocalizeConfig(top_k=k)
        t1 = time.perf_counter()
        loc = Localizer(lmap, config)
        index_s = time.perf_counter() - t1
        rows, ok = [], 0
        for q in queries:
            res, _ = loc.localize_image(q.name, images[q.name], q.camera, q.pose)
            ok += res.success
            rows.append({**{s: res.timings.get(s, 0.0) for s in STAGES[:-1]}, "total": res.seconds})
        report["runs"][f"top{k}"] = {"top_k": k, "index_seconds": index_s, "localized": ok,
                                    "stages": stage_table(rows), "per_query_total": [r["total"] for r in rows]}
    report["machine"]["loadavg_end"] = list(os.getloadavg())

    print(f"map {args.map}: {len(lmap.names)} references, {len(lmap.xyz):,} points; {len(queries)} queries; "
          f"load average {report['machine']['loadavg_start'][0]:.1f}")
    print(f"{'top-k':>6} {'localized':>9} " + " ".join(f"{s + ' (ms)':>15}" for s in STAGES))
    for name, r in report["runs"].items():
        st = r["stages"]
        print(f"{r['top_k']:>6} {r['localized']:>5}/{len(queries):<3} "
              + " ".join(f"{1000 * st[s]['median']:>15.1f}" for s in STAGES))
    print("(medians over queries)")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
