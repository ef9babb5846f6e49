"""The ``limloc`` command line. Parsing and messages only; the stages do the work.

Each module in :mod:`limloc.commands` defines ``register(subparsers)`` which adds one
sub-command and sets ``func`` to a callable taking the parsed arguments and returning an
exit code, and ``writes``, the names of the arguments that are its outputs: the command runs
holding their locks (:func:`limloc.atomic.writing`), so two runs never write one output at once.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from . import __version__, commands
from .atomic import write_error_message, writing
from .errors import LimlocError
from .workers import start_workers

EXIT_BAD_INPUT = 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="limloc", description="LiDAR-image maps for visual localization (LiM-Loc)."
    )
    parser.add_argument("--version", action="version", version=f"limloc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        module.register(sub)
    return parser


def requested_workers(argv: list[str]) -> int:
    """The local worker processes a command line asks for: N of ``--workers N`` (or ``--workers=N``),
    1 without it, with ``--executor dask`` (its workers are the cluster's), with help, or with a value
    that is no integer (the parser's to report)."""
    workers = 1
    for i, arg in enumerate(argv):
        if arg == "--":
            break
        if arg in ("-h", "--help"):
            return 1
        key, eq, value = arg.partition("=")
        if key not in ("--workers", "--executor"):
            continue
        if not eq:
            value = argv[i + 1] if i + 1 < len(argv) else ""
        if key == "--executor" and value != "local":
            return 1
        if key == "--workers":
            try:
                workers = int(value)
            except ValueError:
                return 1
    return workers


def main(argv: list[str] | None = None) -> int:
    # A command that runs local workers starts their fork server first: its imports (0.7-1.1 s)
    # run beside this process's import of the commands (~1 s) instead of after them.
    start_workers(requested_workers(sys.argv[1:] if argv is None else list(argv)))
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    outputs = [getattr(args, a, None) for a in getattr(args, "writes", ())]
    try:
        with writing(outputs):
            return int(args.func(args) or 0)
    except LimlocError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:  # a full disk or a read-only output: one line; the writers left nothing half-written
        msg = write_error_message(e, outputs)
        if msg is None:
            raise
        print(f"error: {' '.join(msg.split())}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
