"""limloc validate DATASET"""

from __future__ import annotations

import json
import sys

EXIT_ERRORS = 2


def register(sub) -> None:
    p = sub.add_parser(
        "validate",
        help="check a dataset: every error, plus warnings about suspect data",
        description="Run every dataset check and print all errors and warnings (exit 2 with errors, "
        "0 with warnings only).",
    )
    p.add_argument("dataset", help="dataset directory in the native format")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--no-visibility", action="store_true",
                   help="skip hidden point removal per reference image (the slowest check)")
    p.add_argument("--max-per-check", type=int, default=None, help="messages listed per kind of check")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..validate import MAX_PER_CHECK, format_report, validate_dataset

    report = validate_dataset(args.dataset, visibility=not args.no_visibility,
                              max_per_check=args.max_per_check or MAX_PER_CHECK)
    print(json.dumps(report.to_json(), indent=1) if args.json else format_report(report))
    if report.errors:
        # The CLI's contract: one line on stderr, exit 2 (the full list is on stdout).
        print(f"error: {args.dataset}: {len(report.errors)} errors (first: {report.errors[0]})", file=sys.stderr)
        return EXIT_ERRORS
    return 0
