"""limloc evaluate DATASET OUT"""

from __future__ import annotations


from .reduce import add_rir_arguments, rir_config_from_args


def register(sub) -> None:
    from ..evaluate import METHODS

    p = sub.add_parser("evaluate", help="build each method's map, localize the queries, score against ground truth")
    p.add_argument("dataset", help="dataset directory with query ground truth")
    p.add_argument("out", help="output directory: results.json, results.md, recall.png, error_cdf.png, maps/, runs/")
    p.add_argument("--features", default="sift", help="feature extractor for every method")
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated subset of {','.join(METHODS)}")
    p.add_argument("--degrade", action="store_true",
                   help="also localize on the LiM-Loc map with keypoints removed (20/50/80 %%) and points shifted (1/3/10/20 cm)")
    p.add_argument("--max-queries", type=int, default=None, help="evaluate only the first N queries (by name)")
    p.add_argument("--reference-every", type=int, default=1, help="use every N-th reference image (by name)")
    add_rir_arguments(p, prefix="rir-")
    p.add_argument("--rerun", metavar="PATH.rrd", help="record the LiM-Loc map's build and its queries for rerun")
    p.add_argument("--rerun-serve", action="store_true", help="stream to a rerun viewer on 127.0.0.1")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..evaluate import EvalConfig, format_markdown, run_evaluation

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    config = EvalConfig(max_queries=args.max_queries, reference_every=args.reference_every,
                        rir=rir_config_from_args(args, prefix="rir-"))
    from ..rerun_log import recording

    with recording(args.rerun, args.rerun_serve) as log:
        results = run_evaluation(args.dataset, args.out, methods, config, progress=True, features=args.features,
                                 degrade=args.degrade, rerun=log)
    print(format_markdown(results))
    return 0
