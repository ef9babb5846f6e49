"""limloc import {rgbd,colmap,kapture,e57} ..."""

from __future__ import annotations

from ..importers import KaptureImportConfig, RgbdImportConfig, import_colmap, import_kapture, import_rgbd
from ..importers.e57 import CAMERA_AXES, E57ImportConfig, import_e57
from ..importers.kapture import DESKEW_MODES
from ..importers.rgbd import DEFAULT_VOXEL, FUSIONS
from ..trajectory import TIMESTAMP_UNITS

_DEFAULTS = RgbdImportConfig()
_KAPTURE = KaptureImportConfig()
_E57 = E57ImportConfig()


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

    k = kinds.add_parser(
        "kapture",
        help="a kapture capture: cameras, rigs, trajectories, LiDAR sweeps, depth maps",
        description="Every camera record of the mapping kapture with a pose (its own trajectory or "
        "its rig's, interpolated between samples) becomes a reference image; camera records of "
        "--query become queries (ground truth when that kapture has trajectories). The cloud is "
        "--cloud, or the mapping kapture's LiDAR sweeps (each point placed at its own time when "
        "the files carry one) and depth maps fused on a voxel grid.",
    )
    k.add_argument("mapping", help="mapping kapture directory (with sensors/sensors.txt)")
    k.add_argument("out", help="output dataset directory")
    k.add_argument("--query", metavar="KAPTURE", help="query kapture directory")
    k.add_argument("--cloud", metavar="FILE", help="registered cloud (.ply, .pcd, .las, .laz, .e57) instead of the "
                   "mapping kapture's LiDAR and depth records")
    k.add_argument("--voxel", type=float, default=_KAPTURE.voxel,
                   help="voxel of the fused cloud in metres (default %(default)s)")
    k.add_argument("--deskew", choices=DESKEW_MODES, default=_KAPTURE.deskew,
                   help="auto: place each LiDAR point with the trajectory at its own time when the point "
                   "file has a t/time/timestamp field; off: one pose per sweep (default %(default)s)")
    k.add_argument("--timestamp-unit", choices=tuple(TIMESTAMP_UNITS), default=_KAPTURE.timestamp_unit,
                   help="unit of the kapture's integer timestamps (default %(default)s)")
    k.add_argument("--point-time-unit", choices=tuple(TIMESTAMP_UNITS), default=_KAPTURE.point_time_unit,
                   help="unit of per-point times, after the sweep's timestamp (default %(default)s)")
    k.add_argument("--max-gap", type=float, default=_KAPTURE.max_gap_s, metavar="SECONDS",
                   help="longest interval between trajectory samples a pose is interpolated across "
                   "(default %(default)s)")
    k.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    k.add_argument("--quiet", action="store_true", help="no progress bars")
    k.set_defaults(func=run_kapture, writes=("out",))

    e = kinds.add_parser(
        "e57",
        help="an E57 file: laser scans placed by their poses, pinhole photos as references",
        description="The scans (placed by their poses) are fused into the cloud on a voxel grid; the "
        "file's pinhole images become reference images (every Nth a query with --query-every), or "
        "the photos of --images with the cameras and poses of --poses.",
    )
    e.add_argument("e57", help="the .e57 file")
    e.add_argument("out", help="output dataset directory")
    e.add_argument("--query-every", type=int, default=_E57.query_every,
                   help="every Nth image becomes a query with its pose as ground truth (default %(default)s: none)")
    e.add_argument("--voxel", type=float, default=_E57.voxel,
                   help="voxel of the fused cloud in metres (default %(default)s)")
    e.add_argument("--camera-axes", choices=tuple(CAMERA_AXES), default=_E57.camera_axes,
                   help="axes of the file's camera frames: opencv (x right, y down, z toward the scene) or "
                   "opengl (x right, y up, looking along -z) (default %(default)s)")
    e.add_argument("--images", metavar="DIR", help="photos kept outside the E57 file (with --poses)")
    e.add_argument("--poses", metavar="FILE", help="JSON: image name -> model, width, height, params, world_from_cam")
    e.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    e.set_defaults(func=run_e57, writes=("out",))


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


def run_kapture(args) -> int:
    config = KaptureImportConfig(voxel=args.voxel, deskew=args.deskew, timestamp_unit=args.timestamp_unit,
                                 point_time_unit=args.point_time_unit, max_gap_s=args.max_gap)
    s = import_kapture(args.mapping, args.out, args.query, args.cloud, config, overwrite=args.overwrite,
                       progress=not args.quiet)
    src = "from --cloud" if s["cloud"] == "file" else (
        f"fused from {s['sweeps']} sweeps (deskew {'on' if s['sweeps_deskewed'] else 'off'}) "
        f"and {s['depth_maps']} depth maps")
    print(f"{args.out}: {s['references']} references, {s['queries']} queries, "
          f"{s['cloud_points']:,} cloud points {src} ({s['seconds']:.1f} s)")
    return 0


def run_e57(args) -> int:
    config = E57ImportConfig(voxel=args.voxel, query_every=args.query_every, camera_axes=args.camera_axes)
    s = import_e57(args.e57, args.out, config, images_dir=args.images, poses=args.poses, overwrite=args.overwrite)
    skipped = f", skipped {len(s['skipped_images'])} non-pinhole images" if s["skipped_images"] else ""
    print(f"{args.out}: {s['references']} references, {s['queries']} queries, {s['cloud_points']:,} cloud points "
          f"from {s['scans']} scans{skipped} ({s['seconds']:.1f} s)")
    return 0
