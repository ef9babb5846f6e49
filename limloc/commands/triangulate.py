"""limloc triangulate DATASET MAP"""

from __future__ import annotations

import argparse
import sys

from .build_map import add_learned_arguments, learned_from_args


def register(sub) -> None:
    from ..baseline import TRIANGULATORS, BaselineConfig
    from ..features import EXTRACTORS, FeatureConfig

    base, feat = BaselineConfig(), FeatureConfig()
    p = sub.add_parser(
        "triangulate",
        help="image-only map from the reference poses alone (COLMAP's point triangulator), hloc format",
        description="Match nearby reference images, verify the matches with the known poses and triangulate "
        "them with COLMAP's point triangulator (pycolmap), the poses held fixed. Writes MAP/sfm, "
        "MAP/features.h5, MAP/pairs.txt, MAP/matches.h5, MAP/database.db and MAP/stats.json.",
    )
    p.add_argument("dataset", help="dataset directory in the native format (reference poses are used)")
    p.add_argument("map", help="map directory to write")
    p.add_argument("--features", choices=sorted(EXTRACTORS), default=feat.name,
                   help=f"local features (default {feat.name}); the learned ones need the learned extra")
    p.add_argument("--max-keypoints", type=int, default=feat.max_keypoints,
                   help=f"keypoints per image, strongest first (default {feat.max_keypoints})")
    p.add_argument("--features-h5", metavar="PATH", default=None,
                   help="take the reference features from this hloc features.h5 (e.g. a LiM-Loc map's) instead "
                        "of extracting them; --features names their extractor, for the matcher")
    p.add_argument("--pairs-per-image", type=int, default=base.pairs_per_image,
                   help=f"nearest references matched with each image (default {base.pairs_per_image})")
    p.add_argument("--max-pair-angle", type=float, default=base.max_pair_angle_deg,
                   help=f"largest viewing-direction difference of a pair in degrees (default {base.max_pair_angle_deg:g})")
    p.add_argument("--bundle-adjust", action=argparse.BooleanOptionalAction, default=base.bundle_adjust,
                   help="COLMAP's retriangulation and point-only bundle adjustment (poses fixed) after "
                        "triangulating (default on)")
    p.add_argument("--triangulator", choices=TRIANGULATORS, default=base.triangulator,
                   help=f"colmap: COLMAP's point triangulator; dlt: limloc's multi-view DLT (default {base.triangulator})")
    add_learned_arguments(p)
    p.add_argument("--overwrite", action="store_true", help="replace MAP if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run, writes=("map",))


def run(args) -> int:
    from ..baseline import BaselineConfig, build_baseline_map
    from ..dataset import load_dataset
    from ..features import FeatureConfig, require_extractor
    from ..mapio import read_reference_features

    fcfg = FeatureConfig(name=args.features, max_keypoints=args.max_keypoints, **learned_from_args(args))
    require_extractor(fcfg)
    config = BaselineConfig(features=fcfg, pairs_per_image=args.pairs_per_image,
                            max_pair_angle_deg=args.max_pair_angle, triangulator=args.triangulator,
                            bundle_adjust=args.bundle_adjust)
    ds = load_dataset(args.dataset)
    feats = read_reference_features(args.features_h5, ds.references) if args.features_h5 else None
    st = build_baseline_map(ds, args.map, config, features=feats, overwrite=args.overwrite, progress=not args.quiet)
    print(f"{args.map}: {st.points} points from {st.reference_images} images ({st.triangulator}); "
          f"{st.pairs} pairs, {st.verified_matches} of {st.raw_matches} matches verified; "
          f"mean track length {st.mean_track_length:.2f}, mean reprojection error {st.mean_reprojection_px:.2f} px; "
          f"{100 * st.lift_ratio:.1f} % of keypoints have a point; {st.seconds:.1f} s", file=sys.stdout)
    return 0
