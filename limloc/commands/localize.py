"""limloc localize MAPDIR DATASET OUT"""

from __future__ import annotations

from ..localize import LocalizeConfig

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
    p.add_argument("--ransac-px", type=float, default=DEFAULTS.ransac_max_error_px, help="PnP RANSAC threshold in pixels")
    p.add_argument("--features", default=None,
                   help="feature extractor (default: the one recorded in MAPDIR/stats.json, else sift)")
    p.add_argument("--max-queries", type=int, default=None, help="localize only the first N queries (by name)")
    p.add_argument("--rerun", metavar="PATH.rrd", help="record every query (poses, inliers, errors) for the rerun viewer")
    p.add_argument("--rerun-serve", action="store_true", help="stream to a rerun viewer on 127.0.0.1")
    p.add_argument("--export-hloc", metavar="DIR", default=None,
                   help="also write hloc's inputs: features.h5, matches.h5, pairs, queries with intrinsics, sfm/")
    p.set_defaults(func=run)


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

    features = map_feature_config(args.map) or DEFAULTS.features
    if args.features is not None:
        features = replace(features, name=args.features)
    config = LocalizeConfig(retrieval=args.retrieval, top_k=args.top_k, ransac_max_error_px=args.ransac_px,
                            features=features)
    ds = load_dataset(args.dataset)
    if not ds.queries:
        raise LimlocError(f"{ds.root}: no query images")
    if args.max_queries is not None and args.max_queries < 1:
        raise LimlocError(f"--max-queries must be >= 1, got {args.max_queries}")
    queries = sorted(ds.queries, key=lambda q: q.name)[: args.max_queries]
    lmap = load_localization_map(args.map)
    loc = Localizer(lmap, config)
    if log is not None:
        log.log_cloud(lmap.xyz, None)
    run_, qfeats = localize_queries(lmap, queries, config, localizer=loc, progress=True,
                                    on_query=log.log_query_result if log is not None else None)
    write_run(args.out, run_, {"map": str(args.map), "dataset": str(ds.root), "retrieval": args.retrieval,
                               "top_k": args.top_k, "ransac_px": args.ransac_px})
    if args.export_hloc:
        export_hloc(args.export_hloc, args.map, lmap, qfeats, {q.name: q.camera for q in queries},
                    run_.results, config.matcher)
    n = len(run_.results)
    print(f"localized {run_.localized} of {n} queries -> {args.out}/results.txt")
    return 0
