"""The one way benchmarks write their results: a JSON file and a Markdown table, both printed-to."""

from __future__ import annotations

import json
from pathlib import Path


def write_report(json_path: str, md_path: str, report: dict, table: str) -> None:
    """Write ``report`` as JSON and ``table`` (Markdown) beside it, creating folders; print the table."""
    for path, body in ((json_path, json.dumps(report, indent=1)), (md_path, table)):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(body)
    print(table)
