"""Wall time of the ``limloc build-map`` command line, for one or more source trees in alternating rounds.

    python benchmarks/cli_build.py --dataset out/cache/7scenes-redkitchen [--workers 2] [--rounds 3]
        [--tree this=. --tree before=/path/to/other/checkout] [--json out/bench/cli_build.json]

Each round runs ``python -m limloc.cli build-map DATASET OUT --workers N --quiet`` once per tree, in
the order given, as a user runs it: a fresh interpreter (its imports, the workers' start, the cloud
read, the images, the map's writing), from a scratch directory outside every tree with
``PYTHONPATH`` set to that tree, so that ``-m`` imports that tree's ``limloc``. Alternating rounds
put the trees under the same drift of a shared machine. Per build: the command's wall seconds,
the build's own seconds (stats.json ``totals.seconds``, from ``build_map``'s start), the machine's
CPU seconds while it ran (/proc/stat) and the load average before it; every build of a round must
give the same points3D count as the first tree's. Writes JSON and a Markdown table next to it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from map_build import cpu_seconds  # noqa: E402  (the sibling benchmark script)


def parse_tree(spec: str) -> tuple[str, Path]:
    """``NAME=PATH`` -> (NAME, absolute PATH of a checkout holding limloc/)."""
    name, eq, path = spec.partition("=")
    if not eq or not name:
        raise argparse.ArgumentTypeError(f"--tree takes NAME=PATH, got {spec!r}")
    root = Path(path).expanduser().resolve()
    if not (root / "limloc" / "cli.py").is_file():
        raise argparse.ArgumentTypeError(f"{root}: no limloc/cli.py (not a limloc checkout)")
    return name, root


def build_once(tree: Path, dataset: Path, out: Path, workers: int, scratch: Path) -> dict:
    """One command-line build with ``tree``'s limloc: wall, build seconds, CPU, load, points3D."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = [sys.executable, "-m", "limloc.cli", "build-map", str(dataset), str(out), "--workers", str(workers),
           "--quiet"]
    load = os.getloadavg()[0]
    t, c = time.perf_counter(), cpu_seconds()
    proc = subprocess.run(cmd, cwd=scratch, env=env, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t, cpu_seconds() - c
    if proc.returncode != 0:
        raise SystemExit(f"{tree}: build-map failed ({proc.returncode}): {proc.stderr.strip()[-500:]}")
    stats = json.loads((out / "stats.json").read_text())
    return {"wall_s": wall, "build_s": stats["totals"]["seconds"], "cpu_s": cpu, "loadavg_before": load,
            "points3D": stats["totals"]["points3D"]}


def markdown(report: dict) -> str:
    names = [t["name"] for t in report["trees"]]
    lines = ["# Command-line map builds", "",
             f"`limloc build-map {report['dataset']} OUT --workers {report['workers']} --quiet`, "
             f"{report['images']} reference images, {report['cpus']} CPUs, {report['rounds']} alternating rounds "
             f"({', '.join(names)}).", "",
             "| tree | command wall (s) | build (s) | CPU (s) | per round: command wall (s) |",
             "|---|---|---|---|---|"]
    for name in names:
        runs = [r for r in report["runs"] if r["tree"] == name]
        med = {k: float(np.median([r[k] for r in runs])) for k in ("wall_s", "build_s", "cpu_s")}
        lines.append(f"| {name} | {med['wall_s']:.2f} | {med['build_s']:.2f} | {med['cpu_s']:.1f} | "
                     + " / ".join(f"{r['wall_s']:.2f}" for r in runs) + " |")
    lines += ["", "Medians over the rounds; load average before each build: "
              + ", ".join(f"{r['loadavg_before']:.1f}" for r in report["runs"]) + "."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", type=Path, required=True, help="dataset directory (native format)")
    p.add_argument("--workers", type=int, default=2, help="--workers of every build (default 2)")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds (default 3)")
    p.add_argument("--tree", type=parse_tree, action="append", default=None,
                   help="NAME=PATH of a checkout to run, repeatable (default: this checkout as 'this')")
    p.add_argument("--json", type=Path, default=Path("out/bench/cli_build.json"), help="output JSON")
    args = p.parse_args(argv)
    if args.workers < 1 or args.rounds < 1:
        print("error: --workers and --rounds must be >= 1", file=sys.stderr)
        return 2
    trees = args.tree or [("this", Path(__file__).resolve().parents[1])]
    dataset = args.dataset.expanduser().resolve()
    meta = json.loads(subprocess.run(
        [sys.executable, "-c", "import json, sys; from limloc.dataset import load_dataset; "
         "print(json.dumps(len(load_dataset(sys.argv[1]).references)))", str(dataset)],
        cwd=trees[0][1], capture_output=True, text=True, check=True).stdout)
    report = {"dataset": str(args.dataset), "images": meta, "workers": args.workers, "rounds": args.rounds,
              "cpus": os.cpu_count(), "trees": [{"name": n, "path": str(t)} for n, t in trees], "runs": []}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix="limloc-cli-build-"))
    try:
        for r in range(args.rounds):
            first = None
            for name, tree in trees:
                out = scratch / "map"
                shutil.rmtree(out, ignore_errors=True)
                run = {"tree": name, "round": r, **build_once(tree, dataset, out, args.workers, scratch)}
                first = run["points3D"] if first is None else first
                run["same_points3D_as_first_tree"] = run["points3D"] == first
                report["runs"].append(run)
                print(f"round {r + 1} {name}: command {run['wall_s']:.2f} s, build {run['build_s']:.2f} s, "
                      f"CPU {run['cpu_s']:.1f} s, load {run['loadavg_before']:.1f}", file=sys.stderr, flush=True)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    args.json.write_text(json.dumps(report, indent=1))
    md = markdown(report)
    args.json.with_suffix(".md").write_text(md)
    print(md)
    return 0 if all(r["same_points3D_as_first_tree"] for r in report["runs"]) else 1


if __name__ == "__main__":
    sys.exit(main())
