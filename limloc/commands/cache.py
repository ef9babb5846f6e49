"""limloc cache [--clear] [--json]"""

from __future__ import annotations

import json
import time

from ..cache import CACHE_ENV, CACHE_MAX_ENV, cache_limit, cache_root, clear, entries


def register(sub) -> None:
    p = sub.add_parser("cache", help="list (or clear) this machine's cache of clouds' spacings and viewer maps")
    p.add_argument("--clear", action="store_true", help="remove every entry")
    p.add_argument("--json", action="store_true", help="print the listing as JSON")
    p.set_defaults(func=run)


def _mb(n: int) -> str:
    return f"{n / 1e6:,.1f} MB"


def format_entries(found: list[dict], limit: int) -> str:
    total = sum(e["bytes"] for e in found)
    lines = [f"cache     {cache_root()} ({CACHE_ENV})",
             f"limit     {limit / 1e9:g} GB ({CACHE_MAX_ENV}{', caching off' if limit == 0 else ''}); "
             f"{len(found)} entries, {_mb(total)}"]
    for e in sorted(found, key=lambda e: -e["last_used"]):
        m = e["meta"]
        what = ""
        if e["kind"] == "spacing":
            what = f"{m.get('points', 0):,} points, spacing {100 * m.get('spacing', 0):.2f} cm, mode {m.get('mode')}"
            what += f", store {m['store']}" if m.get("store") else ""
        used = time.strftime("%Y-%m-%d %H:%M", time.localtime(e["last_used"]))
        lines.append(f"  {e['kind']:<8} {e['key'][:12]:<12} {_mb(e['bytes']):>12}  used {used}  {what}".rstrip())
    return "\n".join(lines)


def run(args) -> int:
    limit = cache_limit()  # a bad LIMLOC_CACHE_MAX_GB is an error here too
    if args.clear:
        n, size = clear()
        print(f"removed {n} entries ({_mb(size)}) from {cache_root()}")
        return 0
    found = entries()
    if args.json:
        print(json.dumps({"root": str(cache_root()), "limit_bytes": limit, "entries": found}, indent=1))
    else:
        print(format_entries(found, limit))
    return 0
