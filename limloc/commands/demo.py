"""limloc demo: the main job on the embedded scene (what `make demo` runs).

Loads the embedded scene and prints its summary, builds and evaluates the maps (LiM-Loc,
image-only, ablations), prints the recall table, then serves the viewer on the map it just
built. With NO_VIEW=1 in the environment (or --no-view) it never starts a server.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..dataset import load_dataset, summary
from ..errors import LimlocError
from .info import format_summary

DEMO_SCENE = Path(__file__).resolve().parents[2] / "assets" / "demo_scene"
DEMO_METHODS = ("limloc", "image-only", "no-hpr")


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the whole pipeline on the embedded demo scene, then serve the viewer")
    p.add_argument("--dataset", default=str(DEMO_SCENE), help="dataset (default: the embedded demo scene)")
    p.add_argument("--out", default="out/demo", help="output directory")
    p.add_argument("--no-view", action="store_true", help="do not start the viewer (also NO_VIEW=1)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)
    p.set_defaults(func=run, writes=("out",))


def no_view_requested(args) -> bool:
    return args.no_view or os.environ.get("NO_VIEW", "").strip() not in ("", "0", "false", "no")


def run(args) -> int:
    from ..evaluate import run_evaluation

    ds = load_dataset(args.dataset, load_points=True)
    print(format_summary(summary(ds)))
    print()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = run_evaluation(ds.root, out / "evaluation", methods=list(DEMO_METHODS), progress=True,
                             overwrite=True)
    table = (out / "evaluation" / "results.md").read_text()
    print(table)
    if no_view_requested(args):
        return 0
    map_dir = Path(results["methods"]["limloc"]["map_dir"])
    if not (map_dir / "sfm").is_dir():
        raise LimlocError(f"{map_dir}: the evaluation left no LiM-Loc map to view")
    from .view import serve_viewer

    print(f"viewer: open http://{args.host}:{args.port} (Ctrl-C to stop)")
    serve_viewer(ds.root, map_dir=map_dir, host=args.host, port=args.port, block=True)
    return 0
