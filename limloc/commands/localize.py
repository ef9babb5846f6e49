"""limloc localize MAPDIR DATASET OUT"""

from __future__ import annotations

from ..localize import LocalizeConfig
from ..matching import MATCHERS
from .build_map import add_weight_arguments, weights_from_args

DEFAULTS = LocalizeConfig()


def register(sub) -> None:
    p = sub.add_parser("localize", help="localize a dataset's query images on a map (hloc's online steps)")
    p.add_argument("map", metavar="MAPDIR", help="map directory (sfm/ + features.h5)")
    p.add_argument("dataset", help="dataset directory whose query/ images are localized")
    p.add_argument("out", help="output directory: results.txt (hloc format) and log.json")
    p.add_argument("--retrieval", choices=("vocab", "poses"), default=DEFAULTS.retrieval,
                   help="vocab: VLAD on local features; poses: nearest references to the query's pose in "
                        "query/extrinsics.json (debugging)")
    p.add_argument("--top-k", type=int, default=DEFAULTS.top_k, help="references retrieved per query")
    p.add_argument("--nearest-refs", type=int, default=DEFAULTS.nearest_refs,
                   help="re-estimate the pose from this many matched references nearest to the first estimate "
                        f"(0: off; default {DEFAULTS.nearest_refs})")
    p.add_argument("--ransac-px", type=float, default=DEFAULTS.ransac_max_error_px, help="PnP RANSAC threshold in pixels")
    p.add_argument("--features", default=None,
                   help="feature extractor (default: the one recorded in MAPDIR/stats.json, else sift); "
                        "it must be the map's")
    p.add_argument("--matcher", choices=MATCHERS, default="auto",
                   help="auto: the map's feature type's own (nn for sift, lightglue for aliked/disk/superpoint, "
                        "lighterglue for xfeat)")
    add_weight_arguments(p)
    p.add_argument("--max-queries", type=int, default=None, help="localize only the first N queries (by name)")
    p.add_argument("--rerun", metavar="PATH.rrd", help="record every query (poses, inliers, errors) for the rerun viewer")
    p.add_argument("--rerun-serve", action="store_true", help="stream to a rerun viewer on 127.0.0.1")
    p.add_argument("--export-hloc", metavar="DIR", default=None,
                   help="also write hloc's inputs: features.h5, matches.h5, pairs, queries with intrinsics, sfm/")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run, writes=("out", "rerun", "export_hloc"))


def run(args) -> int:
    from ..rerun_log import recording

    with recording(args.rerun, args.rerun_serve) as log:
        return _run(args, log)


def _run(args, log) -> int:
    from dataclasses import replace

    from ..dataset import load_dataset
    from ..errors import LimlocError
    from ..evaluate import load_localization_map
    from ..localize import Localizer, export_hloc, localize_queries, map_feature_config, write_run

    from ..features import FeatureConfig, require_extractor
    from ..matching import MatcherConfig, resolve_matcher

    features = map_feature_config(args.map)
    if args.features is not None:
        features = replace(features or FeatureConfig(), name=args.features)
    features = replace(features or FeatureConfig(), **weights_from_args(args, features))  # the flags override the map's
    require_extractor(features)  # a missing learned extra or weight file fails before any work
    matcher = MatcherConfig(name=args.matcher)
    resolve_matcher(matcher, features)
    config = LocalizeConfig(retrieval=args.retrieval, top_k=args.top_k, nearest_refs=args.nearest_refs,
                            ransac_max_error_px=args.ransac_px, features=features, matcher=matcher)
    ds = load_dataset(args.dataset)
    if not ds.queries:
        raise LimlocError(f"{ds.root}: no query images")
    if args.max_queries is not None and args.max_queries < 1:
        raise LimlocError(f"--max-queries must be >= 1, got {args.max_queries}")
    queries = sorted(ds.queries, key=lambda q: q.name)[: args.max_queries]
    lmap = load_localization_map(args.map, ds)
    loc = Localizer(lmap, config)
    config = loc.config  # resolved: the map's features and their matcher
    if log is not None:
        log.log_cloud(lmap.xyz, None)
    run_, qfeats = localize_queries(lmap, queries, config, localizer=loc, progress=not args.quiet,
                                    on_query=log.log_query_result if log is not None else None)
    write_run(args.out, run_, {"map": str(args.map), "dataset": str(ds.root), "retrieval": args.retrieval,
                               "top_k": args.top_k, "nearest_refs": args.nearest_refs, "ransac_px": args.ransac_px,
                               "features": config.features.name, "matcher": config.matcher.name})
    if args.export_hloc:
        export_hloc(args.export_hloc, args.map, lmap, qfeats, {q.name: q.camera for q in queries},
                    run_.results, config.matcher)
    n = len(run_.results)
    print(f"localized {run_.localized} of {n} queries -> {args.out}/results.txt")
    return 0
