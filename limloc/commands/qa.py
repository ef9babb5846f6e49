"""limloc qa MAP DATASET OUT"""

from __future__ import annotations


def register(sub) -> None:
    from ..qa import QAConfig

    c = QAConfig()
    p = sub.add_parser(
        "qa",
        help="per-reference consistency scores without ground truth: which images disagree with the cloud",
        description="Match each reference image with its pose neighbours (the map's matcher, verified without "
        "the poses) and measure how far the lifted points of matched keypoints disagree: reprojection "
        "residuals in pixels and 3D distances. Writes OUT/qa.json, OUT/qa.md, OUT/consistency.png and "
        "OUT/worst/<name>.png (the worst images with their residuals drawn on the photo).",
    )
    p.add_argument("map", help="map directory (limloc build-map)")
    p.add_argument("dataset", help="the dataset the map was built from")
    p.add_argument("out", help="output directory")
    p.add_argument("--neighbors", type=int, default=c.neighbors,
                   help=f"pose neighbours matched with each image (default {c.neighbors})")
    p.add_argument("--max-angle", type=float, default=c.max_angle_deg,
                   help=f"largest viewing-direction difference of a pair, degrees (default {c.max_angle_deg:g})")
    p.add_argument("--min-matches", type=int, default=c.min_matches,
                   help=f"lifted verified matches a pair needs to count (default {c.min_matches})")
    p.add_argument("--worst", type=int, default=c.worst, help=f"worst images drawn (default {c.worst})")
    p.add_argument("--rerun", metavar="PATH.rrd", help="record every reference with its residuals and scores for rerun")
    p.add_argument("--overwrite", action="store_true", help="replace OUT (and the --rerun file) if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run, writes=("out", "rerun"))


def run(args) -> int:
    from ..qa import QAConfig, run_qa
    from ..rerun_log import recording

    config = QAConfig(neighbors=args.neighbors, max_angle_deg=args.max_angle, min_matches=args.min_matches,
                      worst=args.worst)
    with recording(args.rerun, overwrite=args.overwrite) as log:
        report = run_qa(args.map, args.dataset, args.out, config, overwrite=args.overwrite, progress=not args.quiet,
                        rerun=log)
    s = report["summary"]
    worst = ", ".join(f"{n} ({report['images'][n]['consistency_px']:.2f} px)" for n in report["worst"][:5]
                      if report["images"][n]["consistency_px"] is not None)
    print(f"{args.out}: {s.get('scored', 0)} of {len(report['images'])} images scored, median consistency "
          f"{s.get('consistency_px_p50', float('nan')):.2f} px; worst: {worst}")
    return 0
