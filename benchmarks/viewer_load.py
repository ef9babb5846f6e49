"""Viewer under load: redraw latency with 1 and with 6 browsers at once, and memory.

Each client is a viser websocket client on loopback (limloc_viewer.page.LoopbackClient) with its own
session (``limloc view`` gives every browser one); each session, on its own thread, changes its
controls as a user does (the depth blend, a keypoint, the inspector layer, and every sixth event
the shell radius, which recomputes visibility). Latency is from the control change to the client
receiving its redraw (the first 5 kB after the change: the panel image or the points; the echo of
the value alone is ~100 bytes). Also the process's RSS growth over the whole run.

    .venv/bin/python benchmarks/viewer_load.py [--dataset DIR] [--map MAPDIR] [--events 40]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
DEMO = REPO / "assets" / "demo_scene"
REDRAW_BYTES = 5_000
KINDS = ("blend", "keypoint", "layer", "s_max")
# One user's cycle: the blend only in the photo layer (the depth layers do not blend, so there is
# nothing to redraw), the shell radius once per cycle.
CYCLE = ("blend", "keypoint", "layer", "keypoint", "layer", "s_max")


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def user(session, client, events: int, offset: int, out: list) -> None:
    """One user's events; appends (kind, latency s) to ``out``."""
    g, cfg = session.gui, session.model.map_config
    n = len(session.state.view.features)
    for k in range(events):
        kind = CYCLE[k % len(CYCLE)]
        b0 = client.bytes
        t0 = time.monotonic()
        if kind == "blend":
            g.blend.value = ((k + offset) % 9 + 1) / 10
        elif kind == "keypoint":
            g.keypoint.value = (37 * (k + offset)) % n
        elif kind == "layer":
            g.layer.value = "virtual depth" if g.layer.value == "photo" else "photo"
        else:
            g.s_max.value = float(cfg.visibility.s_max) + (0.5 if (k // len(CYCLE)) % 2 == 0 else 0.0)
        while client.bytes - b0 < REDRAW_BYTES:
            if time.monotonic() - t0 > 120:
                raise RuntimeError(f"no redraw within 120 s after a {kind} change")
            time.sleep(0.002)
        out.append((kind, time.monotonic() - t0))


def percentile(xs, q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def run(viewer, n_clients: int, events: int) -> dict:
    from limloc_viewer.page import LoopbackClient, wait_until

    clients = [LoopbackClient(viewer.url) for _ in range(n_clients)]
    try:
        wait_until(lambda: len(viewer.sessions) == n_clients, 300, f"{n_clients} sessions")
        sessions = [viewer.sessions[k] for k in sorted(viewer.sessions)]
        refs = list(viewer.model.refs)
        for i, s in enumerate(sessions):  # each its own reference
            s.gui.reference.value = refs[i % len(refs)]
            s.sync()
        viewer.wait_idle(600)
        rss_before = rss_mb()
        results: list = []
        threads = [threading.Thread(target=user, args=(s, c, events, 3 * i, results))
                   for i, (s, c) in enumerate(zip(sessions, clients))]
        t0 = time.monotonic()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.monotonic() - t0
        rss_after = rss_mb()
        if len(results) != n_clients * events:
            raise RuntimeError(f"{n_clients * events - len(results)} events got no redraw")
    finally:
        for c in clients:
            c.close()
        wait_until(lambda: len(viewer.sessions) == 0, 60, "the sessions to close")
    lat = [x for _, x in results]
    row = {"clients": n_clients, "events": len(results), "wall_s": round(wall, 2),
           "rss_before_events_mb": round(rss_before, 1), "rss_after_events_mb": round(rss_after, 1),
           "p50_ms": round(1000 * statistics.median(lat), 1), "p95_ms": round(1000 * percentile(lat, 0.95), 1)}
    for kind in KINDS:
        xs = [x for k, x in results if k == kind]
        row[f"{kind}_p50_ms"] = round(1000 * statistics.median(xs), 1)
        row[f"{kind}_p95_ms"] = round(1000 * percentile(xs, 0.95), 1)
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", type=Path, default=DEMO)
    p.add_argument("--map", type=Path, default=None, help="open this map as built (limloc view --map)")
    p.add_argument("--events", type=int, default=40, help="events per client")
    p.add_argument("--clients", default="1,6", help="comma-separated client counts")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "viewer_load",
                   help="writes OUT.json and OUT.md")
    args = p.parse_args(argv)

    import os

    from limloc_viewer.app import Viewer
    from report import write_report

    with tempfile.TemporaryDirectory() as tmp:
        viewer = Viewer(args.dataset, map_dir=args.map, port=free_port(), prepare=False, build_map=False,
                        cache_dir=Path(tmp) / "cache")
        try:
            rss0 = rss_mb()
            rows = [run(viewer, int(n), args.events) for n in args.clients.split(",")]
            rss1 = rss_mb()
        finally:
            viewer.stop()
    load = os.getloadavg()[0]
    report = {"dataset": str(args.dataset), "map": str(args.map) if args.map else None, "rows": rows,
              "rss_start_mb": round(rss0, 1), "rss_end_mb": round(rss1, 1), "rss_growth_mb": round(rss1 - rss0, 1),
              "load_average_1min": round(load, 2), "cpus": os.cpu_count()}
    md = [f"Viewer under load: {args.dataset.name}, {args.events} events per client, {os.cpu_count()} CPUs, "
          f"load {load:.1f}. Latency: control change to the client receiving its redraw.", "",
          "| clients | events | p50 (ms) | p95 (ms) | blend p50/p95 | keypoint p50/p95 | layer p50/p95 | "
          "s_max (recompute) p50/p95 | wall (s) | RSS over the events (MB) |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['clients']} | {r['events']} | {r['p50_ms']:.0f} | {r['p95_ms']:.0f} | "
                  + " | ".join(f"{r[k + '_p50_ms']:.0f} / {r[k + '_p95_ms']:.0f}" for k in KINDS)
                  + f" | {r['wall_s']:.1f} | {r['rss_before_events_mb']:.0f} → {r['rss_after_events_mb']:.0f} |")
    md += ["", f"RSS {rss0:.0f} MB with the viewer started and no session, {rss1:.0f} MB after every run: "
           "the shared caches (the last stage results, features) stay filled when sessions close."]
    write_report(str(args.out) + ".json", str(args.out) + ".md", report, "\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
