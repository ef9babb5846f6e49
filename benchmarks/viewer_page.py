"""The viewer page in headless Chromium (software WebGL): frame time and slider-to-counter time.

    .venv/bin/python benchmarks/viewer_page.py [--dataset DIR] [--map MAPDIR] [--budgets CLOUD:FRUSTUM ...]

For each display budget (``--budgets``: the viewer's --max-points for the cloud and
--max-frustum-points for the selected reference's frustum points), starts the viewer, opens the page in Debian's chromium
(SwiftShader WebGL, only loopback reachable) and measures, in the page:

* orbit frames: intervals between ``requestAnimationFrame`` callbacks over ``--seconds`` while the
  3D view is orbited by a dragged mouse (viser lowers the resolution while the camera moves); the
  mean interval and the 90th percentile are reported (the median is not: frames without a redraw
  are short);
* redraws at rest: the same while a 1 mm sphere is moved every 50 ms, so that the page redraws the
  whole scene at full resolution, as it does after an edit;
* slider change: from typing a new HPR exponent into the page to the page's "visible points"
  counter showing the server's exact result for it (the page's clock, from a MutationObserver),
  and when the server had that result; medians over three values.

Writes a JSON report and a markdown table (benchmarks/results/viewer_page.{json,md} by default).
Without --dataset it uses the real import at out/cache/7scenes-redkitchen (and --map out/real-map
when that exists), else the demo scene.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
REAL = REPO / "out" / "cache" / "7scenes-redkitchen"
REAL_MAP = REPO / "out" / "real-map"
RAF_JS = """async (ms) => {
  const t = [];
  const end = performance.now() + ms;
  await new Promise(resolve => {
    const step = (now) => { t.push(now); if (now < end) requestAnimationFrame(step); else resolve(); };
    requestAnimationFrame(step);
  });
  return t;
}"""


SLIDER_VALUES = (2.5, 3.5, 3.0)
# Records (Date.now(), text) each time the "visible points" counter's text changes.
WATCH_JS = """() => {
  window.__vp = [];
  let last = null;
  new MutationObserver(() => {
    const li = [...document.querySelectorAll("li")].find(e => e.textContent.startsWith("visible points"));
    const text = li ? li.textContent : null;
    if (text !== last) { last = text; window.__vp.push([Date.now(), text]); }
  }).observe(document.body, {subtree: true, childList: true, characterData: true});
}"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measure(ds: Path, map_dir: Path | None, max_points: int, max_frustum: int, seconds: float, chromium: str) -> dict:
    from playwright.sync_api import sync_playwright

    from limloc_viewer.app import ViewerApp
    from limloc_viewer.page import CHROMIUM_ARGS, li_number, open_page, type_value, wait_until

    # As `limloc view` starts: thumbnails on the frustums (prepare), the map opened as built.
    app = ViewerApp(ds, map_dir=map_dir, port=free_port(), max_points=max_points, max_frustum_points=max_frustum,
                    cache_dir=REPO / "out" / "cache" / "viewer")
    try:
        app.wait_idle(600)
        app.sync()
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, headless=True, args=list(CHROMIUM_ARGS))
            t0 = time.perf_counter()
            page = open_page(browser, app.url, 1400, 900, timeout_s=300)
            want = app.state.view.counters["visible_points"]
            wait_until(lambda: li_number(page, "visible points") == want, 300, poll=0.05)
            first_counters = time.perf_counter() - t0
            canvas = page.locator("canvas").first.bounding_box(timeout=120_000)
            cx, cy = canvas["x"] + canvas["width"] / 2, canvas["y"] + canvas["height"] / 2
            page.mouse.move(cx, cy)
            page.mouse.down()
            # Orbit while sampling frames: the drag keeps three.js rendering.
            handle = page.evaluate_handle(f"() => ({RAF_JS})({int(seconds * 1000)})")
            steps = max(int(seconds * 10), 1)
            for i in range(steps):
                page.mouse.move(cx + 80 * ((i % 20) - 10) / 10, cy + 10 * ((i % 7) - 3) / 3)
                time.sleep(seconds / steps)
            page.mouse.up()
            stamps = handle.json_value()
            frames = [b - a for a, b in zip(stamps, stamps[1:])]
            # Redraws at rest, at full resolution (viser lowers it while the camera moves): a 1 mm
            # sphere moved every 50 ms makes the page redraw the whole scene as an edit does.
            lo = np.asarray(app.model.extent[0], np.float64)
            dot = app.server.scene.add_icosphere("/benchmark/redraw", radius=1e-3, color=(0, 0, 0),
                                                 position=tuple(lo))
            stop = threading.Event()

            def poke():
                i = 0
                while not stop.is_set():
                    i += 1
                    dot.position = tuple(lo + 1e-4 * (i % 2))
                    stop.wait(0.05)
            threading.Thread(target=poke, daemon=True).start()
            stamps = page.evaluate(f"({RAF_JS})({int(seconds * 1000)})")
            stop.set()
            dot.remove()
            redraws = [b - a for a, b in zip(stamps, stamps[1:])]
            time.sleep(2)
            # Slider: type a value; the page's own clock says when its counter showed the exact result
            # (a MutationObserver, so polling from here does not add its own delay).
            page.evaluate(WATCH_JS)
            sliders, servers = [], []
            for value in SLIDER_VALUES:
                page.evaluate("() => { window.__vp = []; }")
                server = []

                def exact_on_server():
                    rv = app.state.view
                    return rv.config.visibility.hpr_exponent == value and not rv.preview

                def watch():  # the server's time, even while typing into a busy page blocks here
                    if wait_until(exact_on_server, 300, poll=0.01):
                        server.append(time.time() - t1)
                t1 = time.time()
                threading.Thread(target=watch, daemon=True).start()
                type_value(page, "HPR exponent", value)
                if not wait_until(lambda: exact_on_server() and server and li_number(page, "visible points")
                                  == app.state.view.counters["visible_points"], 300, poll=0.05):
                    break
                want = f"visible points: {app.state.view.counters['visible_points']:,}"
                shown = [t for t, text in page.evaluate("() => window.__vp") if text and text.startswith(want)]
                sliders.append(shown[0] / 1000.0 - t1)
                servers.append(server[0])
                time.sleep(2)
            browser.close()
        rv = app.state.view
        return {
            "max_points": max_points, "max_frustum_points": max_frustum,
            "cloud_points_drawn": int(len(app.model.display_idx)),
            "frustum_points": rv.counters["frustum_points"],
            "page_first_counters_s": round(first_counters, 2),
            "frames": len(frames), "frame_ms_mean": round(statistics.mean(frames), 1) if frames else None,
            "frame_ms_p90": round(sorted(frames)[int(0.9 * (len(frames) - 1))], 1) if frames else None,
            "redraw_ms_mean": round(statistics.mean(redraws), 1) if redraws else None,
            "redraw_ms_p90": round(sorted(redraws)[int(0.9 * (len(redraws) - 1))], 1) if redraws else None,
            "slider_changes": len(sliders),
            "slider_to_page_s": round(statistics.median(sliders), 2) if sliders else None,
            "slider_server_exact_s": round(statistics.median(servers), 2) if servers else None,
        }
    finally:
        app.stop()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", type=Path, default=None)
    p.add_argument("--map", type=Path, default=None)
    p.add_argument("--budgets", nargs="+", default=["20000:10000", "30000:30000", "100000:100000"])
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--chromium", default="/usr/bin/chromium")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "viewer_page")
    args = p.parse_args(argv)
    from report import write_report

    real = args.dataset is None and (REAL / "reference").is_dir()
    ds = args.dataset or (REAL if real else REPO / "assets" / "demo_scene")
    map_dir = args.map or (REAL_MAP if real and (REAL_MAP / "sfm").is_dir() else None)
    rows = []
    for budget in args.budgets:
        n, nf = (int(x) for x in budget.split(":"))
        try:
            r = measure(ds, map_dir, n, nf, args.seconds, args.chromium)
        except Exception as e:  # the page froze: that is the measurement
            r = {"max_points": n, "max_frustum_points": nf, "cloud_points_drawn": None, "frustum_points": None,
                 "page_first_counters_s": None, "frames": 0, "frame_ms_mean": None, "frame_ms_p90": None,
                 "redraw_ms_mean": None, "redraw_ms_p90": None,
                 "slider_to_page_s": None, "slider_server_exact_s": None, "error": f"{e.__class__.__name__}: {str(e).splitlines()[0]}"}
        print(r, flush=True)
        rows.append(r)
    md = [f"# Viewer page in headless Chromium (SwiftShader WebGL, 1400x900): {ds.name}", "",
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}, {time.strftime('%Y-%m-%d')}; "
          "`.venv/bin/python benchmarks/viewer_page.py`", "",
          "| cloud budget | frustum budget | frustum points | first counters (s) | orbit frame mean (ms) | p90 (ms) "
          "| redraw at rest mean (ms) | p90 (ms) | slider -> server exact (s) | slider -> page (s) |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    fmt = lambda x: "–" if x is None else f"{x:,}" if isinstance(x, int) else str(x)  # noqa: E731
    for r in rows:
        md.append(f"| {r['max_points']:,} | {r['max_frustum_points']:,} | {fmt(r['frustum_points'])} | "
                  f"{fmt(r['page_first_counters_s'])} | {fmt(r['frame_ms_mean'])} | {fmt(r['frame_ms_p90'])} | "
                  f"{fmt(r['redraw_ms_mean'])} | {fmt(r['redraw_ms_p90'])} | "
                  f"{fmt(r['slider_server_exact_s'])} | {fmt(r['slider_to_page_s'])} |"
                  + (f" {r['error']}" if r.get("error") else ""))
    report = {"dataset": str(ds), "map": None if map_dir is None else str(map_dir), "cpus": os.cpu_count(),
              "load_average": os.getloadavg(), "rows": rows}
    write_report(str(args.out) + ".json", str(args.out) + ".md", report, "\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
