"""limloc localize MAPDIR DATASET OUT"""

from __future__ import annotations

from ..localize import MATCH_FIRST_LEARNED, QUERY_MAX_KEYPOINTS, LocalizeConfig
from ..matching import MATCHERS
from .build_map import add_learned_arguments, learned_from_args

DEFAULTS = LocalizeConfig()


def add_query_arguments(p) -> None:
    """The query loop's options, shared by localize and evaluate."""
    from ..learned import GLUE_DEFAULTS, PRECISIONS

    p.add_argument("--top-k", type=int, default=DEFAULTS.top_k, help="references retrieved per query")
    p.add_argument("--nearest-refs", type=int, default=DEFAULTS.nearest_refs,
                   help="re-estimate the pose from this many retrieved references nearest to the first estimate "
                        f"(0: off; default {DEFAULTS.nearest_refs})")
    p.add_argument("--match-first", type=int, default=None,
                   help="match this many best-retrieved references for the first pose and the others only when "
                        f"it has fewer than {DEFAULTS.confident_inliers} inliers (0: all at once; default "
                        f"{MATCH_FIRST_LEARNED} for the learned matchers, 0 for nn)")
    p.add_argument("--query-max-keypoints", type=int, default=None,
                   help="keypoints extracted per query image, the strongest (0: the map's max_keypoints; default "
                        "the map's, at most " + ", ".join(f"{n} for {f}" for f, n in QUERY_MAX_KEYPOINTS.items())
                        + ")")
    p.add_argument("--ransac-px", type=float, default=DEFAULTS.ransac_max_error_px,
                   help=f"PnP RANSAC threshold in pixels (default {DEFAULTS.ransac_max_error_px:g})")
    p.add_argument("--matcher", choices=MATCHERS, default="auto",
                   help="auto: the feature type's own (nn for sift, lightglue for aliked/disk/superpoint, "
                        "lighterglue for xfeat)")
    p.add_argument("--match-precision", choices=PRECISIONS, default="auto",
                   help="arithmetic of the learned matchers (auto: LightGlue in bfloat16 where the CPU has it "
                        "natively; float32 elsewhere and for XFeat's LighterGlue)")

    def per_checkpoint(key):
        return ", ".join(f"{f} {'off' if d[key] == -1 else f'{d[key]:g}'}" for f, d in GLUE_DEFAULTS.items())

    p.add_argument("--depth-confidence", type=float, default=None,
                   help="LightGlue's early stopping: a pair ends at the layer where this share of its points is "
                        f"confident (-1: every layer; default per checkpoint: {per_checkpoint('depth_confidence')})")
    p.add_argument("--width-confidence", type=float, default=None,
                   help="LightGlue's point pruning: points less matchable than 1 minus this leave the later "
                        f"layers (-1: none; default per checkpoint: {per_checkpoint('width_confidence')})")


def query_config_from_args(args, **kw) -> LocalizeConfig:
    from ..matching import MatcherConfig

    return LocalizeConfig(top_k=args.top_k, nearest_refs=args.nearest_refs, match_first=args.match_first,
                          query_max_keypoints=args.query_max_keypoints, ransac_max_error_px=args.ransac_px,
                          matcher=MatcherConfig(name=args.matcher, precision=args.match_precision,
                                                depth_confidence=args.depth_confidence,
                                                width_confidence=args.width_confidence), **kw)


def register(sub) -> None:
    p = sub.add_parser("localize", help="localize a dataset's query images on a map (hloc's online steps)")
    p.add_argument("map", metavar="MAPDIR", help="map directory (sfm/ + features.h5)")
    p.add_argument("dataset", help="dataset directory whose query/ images are localized")
    p.add_argument("out", help="output directory: results.txt (hloc format) and log.json")
    p.add_argument("--retrieval", choices=("vocab", "poses"), default=DEFAULTS.retrieval,
                   help="vocab: VLAD on local features; poses: nearest references to the query's pose in "
                        "query/extrinsics.json (debugging)")
    add_query_arguments(p)
    p.add_argument("--features", default=None,
                   help="feature extractor (default: the one recorded in MAPDIR/stats.json, else sift); "
                        "it must be the map's")
    add_learned_arguments(p)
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
    from ..matching import matcher_adaptive, matcher_precision, resolve_matcher

    features = map_feature_config(args.map)
    if args.features is not None:
        features = replace(features or FeatureConfig(), name=args.features)
    features = replace(features or FeatureConfig(), **learned_from_args(args, features))  # the flags override the map's
    require_extractor(features)  # a missing learned extra or weight file fails before any work
    config = query_config_from_args(args, retrieval=args.retrieval, features=features)
    resolve_matcher(config.matcher, features)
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
                               "match_first": config.match_first, "features": config.features.name,
                               "query_max_keypoints": config.query_max_keypoints,
                               "matcher": config.matcher.name, "match_precision": matcher_precision(config.matcher),
                               "match_adaptive": matcher_adaptive(config.matcher)})
    if args.export_hloc:
        export_hloc(args.export_hloc, args.map, lmap, qfeats, {q.name: q.camera for q in queries},
                    run_.results, config.matcher)
    n = len(run_.results)
    print(f"localized {run_.localized} of {n} queries -> {args.out}/results.txt")
    return 0
