"""limloc evaluate DATASET OUT"""

from __future__ import annotations

from .build_map import add_learned_arguments, learned_from_args
from .localize import add_query_arguments, query_config_from_args
from .reduce import add_rir_arguments, rir_config_from_args


def register(sub) -> None:
    from ..evaluate import DEFAULT_METHODS, METHODS
    from ..features import EXTRACTORS, FeatureConfig
    p = sub.add_parser("evaluate", help="build each method's map, localize the queries, score against ground truth")
    p.add_argument("dataset", help="dataset directory with query ground truth")
    p.add_argument("out", help="output directory: results.json, results.md, recall.png, error_cdf.png, maps/, runs/")
    p.add_argument("--features", default="sift",
                   help=f"comma-separated extractors from {','.join(sorted(EXTRACTORS))}; each method runs once per "
                        "extractor, keyed <method>+<extractor> in results.json when several are given "
                        "(aliked, disk, xfeat, superpoint need the learned extra: make test-learned; superpoint "
                        "also --superpoint-weights and --superpoint-lightglue-weights)")
    p.add_argument("--max-keypoints", type=int, default=FeatureConfig().max_keypoints,
                   help=f"keypoints per image, strongest first (default {FeatureConfig().max_keypoints})")
    add_query_arguments(p)
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                   help=f"comma-separated subset of {','.join(METHODS)} (default {','.join(DEFAULT_METHODS)}); "
                        "image-only uses the default triangulator, image-only-colmap / image-only-dlt name theirs")
    p.add_argument("--degrade", action="store_true",
                   help="also localize on the LiM-Loc map with keypoints removed (20/50/80 %%) and points shifted (1/3/10/20 cm)")
    p.add_argument("--max-queries", type=int, default=None, help="evaluate only the first N queries (by name)")
    p.add_argument("--reference-every", type=int, default=1, help="use every N-th reference image (by name)")
    add_rir_arguments(p, prefix="rir-")
    add_learned_arguments(p)
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress (the results table is still printed)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run of the same settings and data from OUT.partial/ "
                        "(finished maps, per-image map results and query runs are reused)")
    p.add_argument("--rerun", metavar="PATH.rrd", help="record the LiM-Loc map's build and its queries for rerun")
    p.add_argument("--rerun-serve", action="store_true", help="stream to a rerun viewer on 127.0.0.1")
    p.set_defaults(func=run, writes=("out", "rerun"))


def run(args) -> int:
    from ..evaluate import EvalConfig, check_evaluation, format_markdown, run_evaluation
    from ..features import FeatureConfig

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    template = FeatureConfig(max_keypoints=args.max_keypoints, **learned_from_args(args))
    config = EvalConfig(max_queries=args.max_queries, reference_every=args.reference_every,
                        rir=rir_config_from_args(args, prefix="rir-"),
                        features=template,
                        localize=query_config_from_args(args))
    # A missing learned extra, weight file or an impossible matcher fails here, before a recording opens.
    features = check_evaluation(config, args.features)
    from ..rerun_log import recording

    with recording(args.rerun, args.rerun_serve) as log:
        results = run_evaluation(args.dataset, args.out, methods, config, progress=not args.quiet, features=features,
                                 degrade=args.degrade, rerun=log, overwrite=args.overwrite, resume=args.resume)
    print(format_markdown(results))
    return 0
