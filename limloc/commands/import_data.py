"""limloc import {rgbd,colmap} ..."""

from __future__ import annotations

from ..importers import RgbdImportConfig, import_colmap, import_rgbd
from ..importers.rgbd import DEFAULT_VOXEL, FUSIONS

_DEFAULTS = RgbdImportConfig()


def register(sub) -> None:
    p = sub.add_parser("import", help="convert external data into the native dataset format")
    kinds = p.add_subparsers(dest="import_kind", metavar="KIND", required=True)

    r = kinds.add_parser(
        "rgbd",
        help="posed RGB-D frames in the 7-Scenes layout",
        description="Every Nth frame becomes a query, every Mth of the others a reference; the cloud "
        "is fused from all non-query depth maps.",
    )
    r.add_argument("dir", help="folder with frame-XXXXXX.{color.jpg,depth.png,pose.txt} (or sequence sub-folders)")
    r.add_argument("out", help="output dataset directory")
    r.add_argument("--query-every", type=int, default=_DEFAULTS.query_every,
                   help="every Nth frame is a query, 0 for none (default %(default)s)")
    r.add_argument("--reference-every", type=int, default=_DEFAULTS.reference_every,
                   help="every Mth non-query frame is a reference image (default %(default)s)")
    r.add_argument("--voxel", type=float, default=None,
                   help="voxel size of the fused cloud in metres (default "
                   + ", ".join(f"{v:g} for {k}" for k, v in DEFAULT_VOXEL.items()) + ")")
    r.add_argument("--max-depth", type=float, default=_DEFAULTS.max_depth,
                   help="ignore depth beyond this many metres when fusing (default %(default)s)")
    r.add_argument("--min-samples", type=int, default=_DEFAULTS.min_samples,
                   help="points fusion: drop voxels with fewer depth samples than this "
                   "(default %(default)s: keep all)")
    r.add_argument("--fusion", choices=FUSIONS, default=_DEFAULTS.fusion,
                   help="points: average back-projected depth per voxel; tsdf: zero crossing of a "
                   "truncated signed distance field, one thin surface layer (default %(default)s)")
    r.add_argument("--trunc-voxels", type=float, default=_DEFAULTS.trunc_voxels,
                   help="tsdf fusion: truncation distance in voxels (default %(default)s)")
    r.add_argument("--min-weight", type=float, default=_DEFAULTS.min_weight,
                   help="tsdf fusion: drop surface points seen by fewer frames (default %(default)s)")
    r.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    r.set_defaults(func=run_rgbd, writes=("out",))

    c = kinds.add_parser("colmap", help="a COLMAP model, its images and a registered cloud")
    c.add_argument("model_dir", help="COLMAP model folder (text or binary)")
    c.add_argument("images_dir", help="folder the model's image names are relative to")
    c.add_argument("cloud", help="registered point cloud (.ply, .pcd, .las)")
    c.add_argument("out", help="output dataset directory")
    c.add_argument("--query-list", metavar="FILE",
                   help="image names (one per line) that become queries with ground-truth poses")
    c.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    c.set_defaults(func=run_colmap, writes=("out",))


def run_rgbd(args) -> int:
    config = RgbdImportConfig(
        query_every=args.query_every,
        reference_every=args.reference_every,
        voxel=args.voxel,
        max_depth=args.max_depth,
        min_samples=args.min_samples,
        fusion=args.fusion,
        trunc_voxels=args.trunc_voxels,
        min_weight=args.min_weight,
    )
    s = import_rgbd(args.dir, args.out, config, overwrite=args.overwrite, progress=True)
    skipped = f", skipped {s['skipped_invalid_pose']} with invalid poses" if s["skipped_invalid_pose"] else ""
    print(
        f"{args.out}: {s['references']} references, {s['queries']} queries, "
        f"{s['cloud_points']:,} cloud points from {s['fused_frames']} frames{skipped} ({s['seconds']:.1f} s)"
    )
    return 0


def run_colmap(args) -> int:
    s = import_colmap(args.model_dir, args.images_dir, args.cloud, args.out, args.query_list,
                      overwrite=args.overwrite, progress=True)
    skipped = f", skipped {s['unregistered']} unregistered" if s["unregistered"] else ""
    print(f"{args.out}: {s['references']} references, {s['queries']} queries, "
          f"{s['cloud_points']:,} cloud points{skipped} ({s['seconds']:.1f} s)")
    return 0
