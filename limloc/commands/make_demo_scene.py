"""limloc make-demo-scene OUT"""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser(
        "make-demo-scene",
        help="regenerate the synthetic demo dataset (deterministic; the copy in assets/demo_scene)",
    )
    p.add_argument("out", help="output dataset directory")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument("--quiet", action="store_true", help="do not report each rendered image")
    p.set_defaults(func=run, writes=("out",))


def run(args) -> int:
    from ..synthetic import write_demo_scene

    out = write_demo_scene(args.out, overwrite=args.overwrite, progress=not args.quiet)
    print(out)
    return 0
