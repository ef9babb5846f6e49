"""limloc build-map DATASET OUT"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

from ..build import EXECUTORS, BuildConfig, build_map, check_run_options, checkpoint_dir, format_stats
from ..dataset import load_dataset
from ..features import EXTRACTORS, FeatureConfig, require_extractor
from ..lift import LiftConfig
from ..tiled import CLOUD_ACCESS, TILED_MIN_POINTS
from ..virtual_image import SPACING_MODES, VirtualImageConfig
from ..visibility import MODES, VisibilityConfig
from .reduce import add_rir_arguments, rir_config_from_args

# Defaults come from the config dataclasses (one source of truth).
_VIS, _VIMG, _LIFT, _FEAT = VisibilityConfig(), VirtualImageConfig(), LiftConfig(), FeatureConfig()


def add_learned_arguments(p) -> None:
    """The learned extractors' arithmetic and the user-supplied weight files (SuperPoint's are not
    shipped); shared by the commands that extract."""
    from ..learned import PRECISIONS

    p.add_argument("--feature-precision", choices=PRECISIONS, default=None,
                   help="arithmetic of a learned extractor (auto: bfloat16 for disk where the CPU has it "
                        "natively, else float32; default: auto, or the map's recorded one)")
    g = p.add_argument_group("user-supplied weights (superpoint)")
    g.add_argument("--superpoint-weights", metavar="PATH", default=None,
                   help="SuperPoint weight file (superpoint_v1.pth layout); required for --features superpoint")
    g.add_argument("--superpoint-lightglue-weights", metavar="PATH", default=None,
                   help="LightGlue checkpoint for SuperPoint (superpoint_lightglue.pth); required to match "
                        "superpoint features with LightGlue")


def learned_from_args(args, base: FeatureConfig | None = None) -> dict:
    """FeatureConfig fields set by add_learned_arguments' flags (absolute paths; unset flags keep ``base``'s)."""
    out = {}
    if getattr(args, "feature_precision", None) is not None:
        out["precision"] = args.feature_precision
    elif base is not None:
        out["precision"] = base.precision
    for k in ("superpoint_weights", "superpoint_lightglue_weights"):
        v = getattr(args, k, None)
        if v is not None:
            out[k] = str(Path(v).expanduser().resolve())
        elif base is not None:
            out[k] = getattr(base, k)
    return out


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
    p.add_argument("--far", type=float, default=_VIS.far, metavar="M",
                   help="the frustum ends this far from the camera, in metres (default: unbounded; in a "
                   "city a camera need not reach the next district)")
    p.add_argument("--no-splat", action="store_true",
                   help="draw each visible point in its own pixel only (default: discs sized by the cloud spacing)")
    p.add_argument("--splat-scale", type=float, default=_VIMG.splat_scale,
                   help=f"splat disc radius in units of the cloud spacing (default {_VIMG.splat_scale})")
    p.add_argument("--max-splat-px", type=float, default=_VIMG.max_splat_px,
                   help=f"largest splat disc radius in pixels (default {_VIMG.max_splat_px})")
    p.add_argument("--spacing", type=float, default=_VIMG.spacing,
                   help="cloud spacing in metres (default: median nearest-neighbour distance, estimated)")
    p.add_argument("--spacing-mode", choices=SPACING_MODES, default=_VIMG.spacing_mode,
                   help="local (default): each point's spacing raised where the cloud around it is sparser "
                        "than the cloud's (splat discs, refinement neighbourhoods and --max-off-ray follow it); "
                        "cloud: one spacing for every point")
    p.add_argument("--refine", choices=("plane", "none"), default=_LIFT.refine,
                   help="move each lifted point onto its keypoint's ray, on the plane of its visible neighbours "
                        "(plane, default), or keep the cloud point itself (none: the paper's form, one Point3D "
                        "per cloud point)")
    p.add_argument("--max-px", type=float, default=_LIFT.max_px,
                   help=f"largest keypoint-to-point distance in pixels when lifting (default {_LIFT.max_px})")
    p.add_argument("--max-off-ray", type=float, default=_LIFT.max_off_ray, metavar="SPACINGS",
                   help="leave a keypoint unlifted when no surface fits its point's neighbourhood and the point "
                   "lies more than this many of its spacings (and than --max-px) off its ray (LiDAR captures: 2; "
                   f"default {_LIFT.max_off_ray:g}: off)")
    p.add_argument("--features", choices=sorted(EXTRACTORS), default=_FEAT.name,
                   help=f"local features (default {_FEAT.name}); aliked, disk, xfeat and superpoint need the learned "
                        "extra (make test-learned) and are matched with LightGlue / LighterGlue at localization; "
                        "superpoint also needs --superpoint-weights (and --superpoint-lightglue-weights)")
    p.add_argument("--max-keypoints", type=int, default=_FEAT.max_keypoints,
                   help=f"keypoints per image, strongest first (default {_FEAT.max_keypoints})")
    add_learned_arguments(p)
    p.add_argument("--overwrite", action="store_true", help="replace OUT (and the --rerun file) if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    # Finished per-image results are always kept in OUT.partial/ until the map is complete.
    r = p.add_argument_group("Reference Image Reduction (build from the kept images only)")
    r.add_argument("--rir", action="store_true", help="run RIR first; the removals go to OUT/rir.json")
    add_rir_arguments(r, prefix="rir-")
    from .refine_poses import add_refine_arguments

    q = p.add_argument_group("pose repair (re-estimate every reference pose against the cloud first)")
    q.add_argument("--refine-poses", action="store_true",
                   help="refine the reference poses (as limloc refine-poses) and build with them; stats.json "
                        "records how far each moved under pose_refinement")
    add_refine_arguments(q, prefix="refine-")
    g = p.add_argument_group("running the build (the map does not depend on these)")
    g.add_argument("--workers", type=int, default=1,
                   help="reference images built in parallel by this many local processes (default 1)")
    g.add_argument("--executor", choices=EXECUTORS, default="local",
                   help="local processes, or a dask.distributed cluster (needs --scheduler; its workers "
                   "must see DATASET at the same path)")
    g.add_argument("--scheduler", metavar="ADDRESS", help="dask scheduler address, e.g. tcp://host:8786")
    g.add_argument("--cloud-access", choices=CLOUD_ACCESS, default="auto",
                   help="a tile store dataset: read per image only the tiles its frustum meets (tiles), or "
                   f"the whole store (memory); auto: tiles from {TILED_MIN_POINTS:,} points on, the same map "
                   "either way")
    g.add_argument("--resume", action="store_true",
                   help="reuse the per-image results an interrupted build left in OUT.partial/ (results "
                   "of another config, cloud, pose or image are recomputed)")
    g.add_argument("--rerun", metavar="PATH.rrd", help="record every image's stages for the rerun viewer")
    g.add_argument("--rerun-serve", action="store_true",
                   help="stream the recording to rerun viewers on 127.0.0.1 (port 9876)")
    p.set_defaults(func=run, writes=("out", "rerun"))


def config_from_args(args) -> BuildConfig:
    return BuildConfig(
        visibility=replace(_VIS, mode=args.visibility, s_min=args.s_min, s_max=args.s_max,
                           hpr_exponent=args.hpr_exponent, far=args.far),
        virtual_image=replace(_VIMG, splat=not args.no_splat, splat_scale=args.splat_scale,
                              max_splat_px=args.max_splat_px, spacing=args.spacing,
                              spacing_mode=args.spacing_mode),
        lift=replace(_LIFT, max_px=args.max_px, refine=args.refine, max_off_ray=args.max_off_ray),
        features=replace(_FEAT, name=args.features, max_keypoints=args.max_keypoints, **learned_from_args(args)),
    )


def run(args) -> int:
    config = config_from_args(args)
    require_extractor(config.features)  # a missing extra or weight file fails first
    check_run_options(args.workers, args.executor, args.scheduler)
    from ..rerun_log import recording

    with recording(args.rerun, args.rerun_serve, overwrite=args.overwrite) as log:
        dataset = load_dataset(args.dataset)
        on_result = None
        if log is not None:
            log.log_dataset_cloud(dataset, args.cloud_access)
            on_result = log.on_build_result
        names, rir_report = None, None
        if args.rir:
            from ..reduction import reduce_views

            selection, _, rir_report = reduce_views(dataset.references, rir_config_from_args(args, "rir-"),
                                                    feature_config=config.features, progress=not args.quiet)
            names = selection.kept_names
            print(f"RIR kept {rir_report['kept_count']} of {rir_report['images']} reference images", file=sys.stderr)
        extra, lifted = {}, None
        if args.refine_poses:
            from ..build import measures_ground_truth
            from ..pose_refine import refine_poses, refinement_report
            from ..stages import resolve_config
            from .refine_poses import refine_config_from_args

            refs = [v for v in dataset.references if names is None or v.name in set(names)]
            log = None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
            # Lifted as the build lifts (its resolved config, spacing and ground-truth switch), so
            # that the build takes the lifts made at the refined poses instead of repeating them.
            # A rerun recording needs every image's stage outputs, which those lifts do not keep.
            xyz = dataset.cloud.xyz
            resolved, spacing, _ = resolve_config(config, xyz)
            ref = refine_poses(refs, xyz, resolved, refine_config_from_args(args, "refine-"), spacing=spacing,
                               progress=not args.quiet, log=log,
                               workers=args.workers if args.executor == "local" else 1,
                               with_ground_truth=measures_ground_truth(refs),
                               keep_results=on_result is None)
            dataset = replace(dataset, references=tuple(replace(v, pose=ref.poses.get(v.name, v.pose))
                                                        for v in dataset.references))
            extra["pose_refinement"] = refinement_report(ref)
            lifted = ref.results
        stats = build_map(dataset, args.out, config, progress=not args.quiet, overwrite=args.overwrite,
                          workers=args.workers, executor=args.executor, scheduler=args.scheduler,
                          checkpoint=True, resume=args.resume, on_result=on_result, names=names,
                          extra_stats=extra, tiled={"auto": None, "tiles": True, "memory": False}[args.cloud_access],
                          lifted=lifted)
        if rir_report is not None:
            from ..atomic import write_json_atomic

            write_json_atomic(Path(args.out) / "rir.json", rir_report)
    print(f"map written to {args.out}")
    if args.resume:
        r = stats["run"]
        print(f"reused {r['reused']} of {r['reused'] + r['computed'] + r['lifted_before']} images from "
              f"{checkpoint_dir(args.out)}")
    print(format_stats(stats))
    return 0
