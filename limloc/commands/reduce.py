"""limloc reduce DATASET OUT.json"""

from __future__ import annotations

from ..dataset import load_dataset
from ..reduction import SELECTIONS, RIRConfig

DEFAULTS = RIRConfig()


def add_rir_arguments(p, prefix: str = "") -> None:
    """RIR options; shared with build-map --rir so defaults live in RIRConfig only."""
    p.add_argument(f"--{prefix}cell", type=float, default=DEFAULTS.cell_size, help="grid cell size in metres")
    p.add_argument(f"--{prefix}grid", choices=("2d", "3d"), default=DEFAULTS.grid, help="3d cells or 2d ground-plane cells")
    p.add_argument(f"--{prefix}up-axis", type=int, choices=(0, 1, 2), default=DEFAULTS.up_axis, help="world up axis for --grid 2d")
    p.add_argument(f"--{prefix}cos", type=float, default=DEFAULTS.cos_threshold, help="shooting-direction cosine threshold")
    p.add_argument(f"--{prefix}min-inliers", type=int, default=DEFAULTS.min_inliers, help="pose-verified match threshold")
    p.add_argument(f"--{prefix}min-overlap", type=float, default=DEFAULTS.min_overlap,
                   help="pose-verified matches as a fraction of the smaller image's keypoints")
    p.add_argument(f"--{prefix}selection", choices=SELECTIONS, default=DEFAULTS.selection,
                   help="cover: keep the fewest images that cover every removed one (default); pairwise: the "
                        "paper's rule, of each redundant pair the image with fewer keypoints goes")


def rir_config_from_args(args, prefix: str = "") -> RIRConfig:
    g = lambda k: getattr(args, prefix.replace("-", "_") + k)  # noqa: E731
    return RIRConfig(cell_size=g("cell"), grid=g("grid"), up_axis=g("up_axis"), cos_threshold=g("cos"),
                     min_inliers=g("min_inliers"), min_overlap=g("min_overlap"), selection=g("selection"))


def register(sub) -> None:
    p = sub.add_parser("reduce", help="Reference Image Reduction: choose the reference images to keep")
    p.add_argument("dataset", help="dataset directory in the native format")
    p.add_argument("out", help="output JSON (kept and removed image names, with the reason for each removal)")
    add_rir_arguments(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run of the same settings and data from OUT.partial/ "
                        "(its features and matched pairs are reused)")
    p.set_defaults(func=run, writes=("out",))


def run(args) -> int:
    from ..reduction import reduce_with_checkpoint

    config = rir_config_from_args(args)
    ds = load_dataset(args.dataset)
    report = reduce_with_checkpoint(ds, args.out, config, resume=args.resume, progress=not args.quiet)
    print(
        f"kept {report['kept_count']} of {report['images']} reference images "
        f"({100 * report['kept_fraction']:.1f} %), {report['cells']} cells, "
        f"{report['pairs_matched']} pairs matched, {report['seconds']:.1f} s "
        f"(features {report['timings']['features']:.1f} s, matching {report['timings']['matching']:.1f} s) -> {args.out}"
    )
    return 0
