"""limloc build-map DATASET OUT"""

from __future__ import annotations

from dataclasses import replace

from ..build import BuildConfig, build_map, format_stats
from ..dataset import load_dataset
from ..features import EXTRACTORS, FeatureConfig
from ..lift import LiftConfig
from ..virtual_image import VirtualImageConfig
from ..visibility import MODES, VisibilityConfig

# Defaults come from the config dataclasses (one source of truth).
_VIS, _VIMG, _LIFT, _FEAT = VisibilityConfig(), VirtualImageConfig(), LiftConfig(), FeatureConfig()


def register(sub) -> None:
    p = sub.add_parser(
        "build-map",
        help="build a LiM-Loc map (COLMAP model + features.h5, hloc format) from a dataset",
        description="Lift every reference keypoint to the LiDAR cloud (hidden point removal, virtual "
        "image, direct 2D-3D correspondence) and write OUT/sfm, OUT/features.h5 and OUT/stats.json.",
    )
    p.add_argument("dataset", help="dataset directory in the native format")
    p.add_argument("out", help="map directory to write")
    p.add_argument("--visibility", choices=MODES, default=_VIS.mode,
                   help=f"hidden point removal mode (default {_VIS.mode})")
    p.add_argument("--s-min", type=float, default=_VIS.s_min, help=f"inner shell radius (default {_VIS.s_min})")
    p.add_argument("--s-max", type=float, default=_VIS.s_max, help=f"outer shell radius (default {_VIS.s_max})")
    p.add_argument("--hpr-exponent", type=float, default=_VIS.hpr_exponent,
                   help=f"k in the HPR radius R = s_max * 10**k (default {_VIS.hpr_exponent})")
    p.add_argument("--no-splat", action="store_true",
                   help="draw each visible point in its own pixel only (default: discs sized by the cloud spacing)")
    p.add_argument("--splat-scale", type=float, default=_VIMG.splat_scale,
                   help=f"splat disc radius in units of the cloud spacing (default {_VIMG.splat_scale})")
    p.add_argument("--max-splat-px", type=float, default=_VIMG.max_splat_px,
                   help=f"largest splat disc radius in pixels (default {_VIMG.max_splat_px})")
    p.add_argument("--spacing", type=float, default=_VIMG.spacing,
                   help="cloud spacing in metres (default: median nearest-neighbour distance, estimated)")
    p.add_argument("--max-px", type=float, default=_LIFT.max_px,
                   help=f"largest keypoint-to-point distance in pixels when lifting (default {_LIFT.max_px})")
    p.add_argument("--features", choices=sorted(EXTRACTORS), default=_FEAT.name,
                   help=f"local features (default {_FEAT.name})")
    p.add_argument("--max-keypoints", type=int, default=_FEAT.max_keypoints,
                   help=f"keypoints per image, strongest first (default {_FEAT.max_keypoints})")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def config_from_args(args) -> BuildConfig:
    return BuildConfig(
        visibility=replace(_VIS, mode=args.visibility, s_min=args.s_min, s_max=args.s_max,
                           hpr_exponent=args.hpr_exponent),
        virtual_image=replace(_VIMG, splat=not args.no_splat, splat_scale=args.splat_scale,
                              max_splat_px=args.max_splat_px, spacing=args.spacing),
        lift=replace(_LIFT, max_px=args.max_px),
        features=replace(_FEAT, name=args.features, max_keypoints=args.max_keypoints),
    )


def run(args) -> int:
    config = config_from_args(args)
    dataset = load_dataset(args.dataset)
    stats = build_map(dataset, args.out, config, progress=not args.quiet, overwrite=args.overwrite)
    print(f"map written to {args.out}")
    print(format_stats(stats))
    return 0
