"""limloc refine-poses DATASET OUT_DATASET"""

from __future__ import annotations

import json
import sys


def add_refine_arguments(p, prefix: str = "") -> None:
    """The refinement's settings; shared with build-map --refine-poses."""
    from ..pose_refine import RefineConfig

    c = RefineConfig()
    p.add_argument(f"--{prefix}neighbors", type=int, default=c.neighbors,
                   help=f"pose neighbours whose lifted points localize each image (default {c.neighbors})")
    p.add_argument(f"--{prefix}ransac-px", type=float, default=c.ransac_px,
                   help=f"PnP RANSAC threshold in pixels (default {c.ransac_px:g})")
    p.add_argument(f"--{prefix}max-rounds", type=int, default=c.max_rounds,
                   help=f"rounds of re-localization and re-lifting (default {c.max_rounds})")
    p.add_argument(f"--{prefix}shared-offset", action="store_true",
                   help="estimate one camera-from-sensor offset per camera, shared by all its images, instead of "
                        "independent poses (the poses are a sensor's and the camera's calibration to it is off)")
    p.add_argument(f"--{prefix}min-offset-share", type=float, default=c.min_offset_share,
                   help="with --shared-offset: least share of the pooled correspondences the offset must fit within "
                        f"the RANSAC threshold, else the camera keeps its poses (default {c.min_offset_share:g})")


def refine_config_from_args(args, prefix: str = ""):
    from ..pose_refine import RefineConfig

    p = prefix.replace("-", "_")
    return RefineConfig(neighbors=getattr(args, f"{p}neighbors"), ransac_px=getattr(args, f"{p}ransac_px"),
                        max_rounds=getattr(args, f"{p}max_rounds"),
                        min_offset_share=getattr(args, f"{p}min_offset_share"),
                        mode="offset" if getattr(args, f"{p}shared_offset") else "poses")


def register(sub) -> None:
    p = sub.add_parser(
        "refine-poses",
        help="re-estimate every reference pose against the cloud and write a dataset with the repaired poses",
        description="Lift every reference image, re-localize each on its pose neighbours' lifted points "
        "(PnP and pycolmap's pose refinement), re-lift the images that moved, and repeat until no pose moves "
        "more than the tolerance. OUT_DATASET links the images, depth maps and cloud of DATASET and holds the "
        "repaired reference/extrinsics.json and pose_refinement.json (how far each pose moved).",
    )
    p.add_argument("dataset", help="dataset directory in the native format")
    p.add_argument("out", help="dataset directory to write")
    add_refine_arguments(p)
    p.add_argument("--features", default=None, help="local features for matching (default: build-map's)")
    p.add_argument("--workers", type=int, default=1,
                   help="local processes that lift the images (default 1; the same result with any number)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress")
    p.set_defaults(func=run, writes=("out",))


def run(args) -> int:
    from dataclasses import replace

    from ..atomic import check_output
    from ..build import BuildConfig
    from ..dataset import load_dataset, write_with_reference_poses
    from ..features import require_extractor
    from ..pose_refine import refine_poses, refinement_report

    config = refine_config_from_args(args)
    build = BuildConfig()
    if args.features:
        build = replace(build, features=replace(build.features, name=args.features))
    require_extractor(build.features)
    out = check_output(args.out, args.overwrite)
    ds = load_dataset(args.dataset)
    log = None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    if args.workers < 1:
        from ..errors import LimlocError

        raise LimlocError(f"--workers must be >= 1, got {args.workers}")
    ref = refine_poses(ds.references, ds.cloud.xyz, build, config, progress=not args.quiet, log=log,
                       workers=args.workers)
    report = refinement_report(ref)
    write_with_reference_poses(ds.root, out, ref.poses, {"pose_refinement.json": json.dumps(report, indent=1)},
                               overwrite=args.overwrite)
    s = report["summary"]
    print(f"{out}: {len(ref.poses)} reference poses refined in {ref.rounds} rounds "
          f"({'converged' if ref.converged else 'not converged'}, {report['failed']} kept unrefined); moved median "
          f"{1000 * s['median_dt_m']:.1f} mm / {s['median_dr_deg']:.3f} deg, max {1000 * s['max_dt_m']:.1f} mm / "
          f"{s['max_dr_deg']:.3f} deg; {ref.seconds:.1f} s")
    for o in report.get("offsets", []):
        c = o["camera"]
        head = f"camera {c['model']} {c['width']}x{c['height']} ({o['images']} images)"
        if "failed" in o:
            print(f"{head}: kept its recorded poses ({o['failed']})")
            continue
        print(f"{head}: camera-from-sensor offset {1000 * o['dt_m']:.1f} mm / {o['dr_deg']:.3f} deg"
              f"{' (reverted: fits worse)' if o.get('reverted') else ''}")
    return 0
