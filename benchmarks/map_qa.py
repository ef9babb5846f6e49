"""Cost of map QA (`limloc qa`) and of pose refinement (`limloc refine-poses`) on one dataset.

    python benchmarks/map_qa.py --map MAP --dataset DATASET [--modes poses,offset] [--workers N] \
        [--build-added] [--json benchmarks/results/map_qa.json] [--md benchmarks/results/map_qa.md]

QA runs on the given map (built from DATASET); refinement on DATASET's references in each of
``--modes`` (independent poses, one shared camera offset; its lifting is the build's per-image
stage, timed inside). ``--build-added``: what refinement adds to a map build, the wall time of
`limloc build-map DATASET OUT --refine-poses` minus that of `limloc build-map DATASET OUT` (same
workers; the build takes the refinement's lifts at the refined poses). Wall-clock on this
machine, with the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from limloc.build import BuildConfig  # noqa: E402
from limloc.dataset import load_dataset  # noqa: E402
from report import write_report  # noqa: E402
from limloc.pose_refine import MODES, RefineConfig, refine_poses, refinement_report  # noqa: E402
from limloc.qa import run_qa  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--map", required=True)
    p.add_argument("--dataset", required=True)
    p.add_argument("--modes", default="poses,offset", help="refinement modes to time (empty: none)")
    p.add_argument("--workers", type=int, default=1, help="local processes that lift the images")
    p.add_argument("--build-added", action="store_true",
                   help="also time build-map with and without --refine-poses (the refinement's added cost)")
    p.add_argument("--json", default="benchmarks/results/map_qa.json")
    p.add_argument("--md", default="benchmarks/results/map_qa.md")
    args = p.parse_args(argv)
    ds = load_dataset(args.dataset)
    n = len(ds.references)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        qa = run_qa(args.map, args.dataset, Path(tmp) / "qa")
        qa_s = time.perf_counter() - t0
    row = {"images": n, "qa_s": round(qa_s, 2), "qa_s_per_image": round(qa_s / n, 3),
           "qa_median_consistency_px": qa["summary"].get("consistency_px_p50")}
    modes = [m for m in args.modes.split(",") if m]
    if set(modes) - set(MODES):
        p.error(f"--modes: one of {', '.join(MODES)}")
    row["refine"] = {}
    for mode in modes:
        t0 = time.perf_counter()
        ref = refine_poses(ds.references, ds.cloud.xyz, BuildConfig(), RefineConfig(mode=mode),
                           workers=args.workers)
        rep = refinement_report(ref)
        row["refine"][mode] = {"workers": args.workers, "s": round(time.perf_counter() - t0, 2),
                               "s_per_image": round(ref.seconds / n, 3),
                               "rounds": ref.rounds, "converged": ref.converged, "summary": rep["summary"],
                               **({"offsets": rep["offsets"]} if "offsets" in rep else {})}
    if args.build_added:
        row["build"] = {}
        with tempfile.TemporaryDirectory() as tmp:
            for label, extra in (("plain", []), ("refine_poses", ["--refine-poses"])):
                out = Path(tmp) / label
                t0 = time.perf_counter()
                r = subprocess.run([sys.executable, "-m", "limloc.cli", "build-map", str(ds.root), str(out), "--quiet",
                                    "--workers", str(args.workers), *extra], capture_output=True, text=True)
                if r.returncode != 0:
                    sys.exit(f"build-map {' '.join(extra)} failed: {r.stderr.strip()}")
                stats = json.loads((out / "stats.json").read_text())
                row["build"][label] = {"s": round(time.perf_counter() - t0, 2), "run": stats["run"]}
        added = row["build"]["refine_poses"]["s"] - row["build"]["plain"]["s"]
        row["build"]["added_s"] = round(added, 2)
        row["build"]["added_s_per_image"] = round(added / n, 3)
    report = {"dataset": str(ds.root), "map": args.map, **row,
              "machine": {"cpus": os.cpu_count(), "load_avg": os.getloadavg(), "python": platform.python_version()},
              "date": time.strftime("%Y-%m-%d")}
    lines = [f"# Map QA and pose refinement cost: {ds.root.name}, {n} references", "",
             f"{report['machine']['cpus']} CPUs, load {report['machine']['load_avg'][0]:.2f}, {report['date']}.", "",
             "| step | seconds | per image |", "|---|---|---|",
             f"| limloc qa | {row['qa_s']:.1f} | {row['qa_s_per_image']:.3f} |"]
    for mode, r in row["refine"].items():
        state = "converged" if r["converged"] else "not converged"
        failed = [o["failed"] for o in r.get("offsets", []) if "failed" in o]
        if failed:
            state += "; " + "; ".join(failed)
        lines.append(f"| refine-poses mode {mode}, {r['workers']} worker(s) ({r['rounds']} rounds, {state}, "
                     f"lifting included) | {r['s']:.1f} | {r['s_per_image']:.3f} |")
    if "build" in row:
        b = row["build"]
        lines += [f"| build-map, {args.workers} worker(s) | {b['plain']['s']:.1f} | {b['plain']['s'] / n:.3f} |",
                  f"| build-map --refine-poses ({b['refine_poses']['run']['lifted_before']} images' lifts taken "
                  f"from the refinement) | {b['refine_poses']['s']:.1f} | {b['refine_poses']['s'] / n:.3f} |",
                  f"| added by the refinement | {b['added_s']:.1f} | {b['added_s_per_image']:.3f} |"]
    write_report(args.json, args.md, report, "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
