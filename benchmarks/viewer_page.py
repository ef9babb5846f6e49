"""The viewer page in headless Chromium (software WebGL): frame time and slider-to-counter time.

    .venv/bin/python benchmarks/viewer_page.py [--dataset DIR] [--map MAPDIR] [--budgets CLOUD:FRUSTUM ...]

For each display budget (``--budgets``: the viewer's --max-points for the cloud and
--max-frustum-points for the selected reference's frustum points), starts the viewer, opens the page in Debian's chromium
(SwiftShader WebGL, only loopback reachable) and measures, in the page:

* frame time: intervals between ``requestAnimationFrame`` callbacks over ``--seconds`` while the
  3D view is orbited by a dragged mouse; the mean interval and the 90th percentile are reported
  (the median is not: frames without a redraw are short);
* slider change: from typing a new HPR exponent into the page to the page's "visible points"
  counter showing the server's exact result for it (the preview's number counts too, then the
  exact one is waited for).

Writes a JSON report and a markdown table (benchmarks/results/viewer_page.{json,md} by default).
Without --dataset it uses the real import at out/cache/7scenes-redkitchen (and --map out/real-map
when that exists), else the demo scene.
"""

from __future__ import annotations

import argparse
import os
import re
import socket
import statistics
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
REAL = REPO / "out" / "cache" / "7scenes-redkitchen"
REAL_MAP = REPO / "out" / "real-map"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]

RAF_JS = """async (ms) => {
  const t = [];
  const end = performance.now() + ms;
  await new Promise(resolve => {
    const step = (now) => { t.push(now); if (now < end) requestAnimationFrame(step); else resolve(); };
    requestAnimationFrame(step);
  });
  return t;
}"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def li_number(page, prefix: str):
    for t in page.locator("li", has_text=prefix).all_inner_texts():
        m = re.match(rf"\W*{re.escape(prefix)}:\s*([\d,]+)", t)
        if m:
            return int(m.group(1).replace(",", ""))
    return None


def wait_for(pred, timeout: float):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    return None


def measure(ds: Path, map_dir: Path | None, max_points: int, max_frustum: int, seconds: float, chromium: str) -> dict:
    from playwright.sync_api import sync_playwright

    from limloc_viewer.app import ViewerApp

    app = ViewerApp(ds, map_dir=map_dir, port=free_port(), max_points=max_points, max_frustum_points=max_frustum,
                    prepare=False,
                    cache_dir=REPO / "out" / "cache" / "viewer")
    try:
        app.wait_idle(600)
        app.sync()
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, headless=True, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.route("**/*", lambda r: r.continue_() if urlparse(r.request.url).hostname in ("127.0.0.1", "localhost")
                       else r.abort())
            t0 = time.perf_counter()
            page.goto(app.url)
            want = app.state.view.counters["visible_points"]
            wait_for(lambda: li_number(page, "visible points") == want, 300)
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
            # Slider: type a value, wait for the exact count in the page.
            box = page.locator(
                "xpath=//label[normalize-space()='HPR exponent']/ancestor::div[contains(@class,'mantine-Flex-root')][1]"
                "//input[contains(@class,'mantine-NumberInput-input')]")
            t1 = time.perf_counter()
            box.fill("2.5")
            box.press("Enter")

            def exact():
                rv = app.state.view
                return (rv.config.visibility.hpr_exponent == 2.5 and not rv.preview
                        and li_number(page, "visible points") == rv.counters["visible_points"])
            ok = wait_for(exact, 300)
            slider = time.perf_counter() - t1 if ok else None
            browser.close()
        rv = app.state.view
        return {
            "max_points": max_points, "max_frustum_points": max_frustum,
            "cloud_points_drawn": int(len(app.model.display_idx)),
            "frustum_points": rv.counters["frustum_points"],
            "page_first_counters_s": round(first_counters, 2),
            "frames": len(frames), "frame_ms_mean": round(statistics.mean(frames), 1) if frames else None,
            "frame_ms_p90": round(sorted(frames)[int(0.9 * (len(frames) - 1))], 1) if frames else None,
            "slider_to_page_s": None if slider is None else round(slider, 2),
        }
    finally:
        app.stop()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", type=Path, default=None)
    p.add_argument("--map", type=Path, default=None)
    p.add_argument("--budgets", nargs="+", default=["30000:30000", "60000:20000", "100000:100000", "300000:300000"])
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
                 "slider_to_page_s": None, "error": f"{e.__class__.__name__}: {str(e).splitlines()[0]}"}
        print(r, flush=True)
        rows.append(r)
    md = ["| cloud budget | frustum budget | frustum points | first counters (s) | frame mean (ms) | frame p90 (ms) "
          "| slider -> page (s) |", "|---|---|---|---|---|---|---|"]
    fmt = lambda x: "–" if x is None else f"{x:,}" if isinstance(x, int) else str(x)  # noqa: E731
    for r in rows:
        md.append(f"| {r['max_points']:,} | {r['max_frustum_points']:,} | {fmt(r['frustum_points'])} | "
                  f"{fmt(r['page_first_counters_s'])} | {fmt(r['frame_ms_mean'])} | {fmt(r['frame_ms_p90'])} | "
                  f"{fmt(r['slider_to_page_s'])} |" + (f" {r['error']}" if r.get("error") else ""))
    report = {"dataset": str(ds), "map": None if map_dir is None else str(map_dir), "cpus": os.cpu_count(),
              "load_average": os.getloadavg(), "rows": rows}
    write_report(str(args.out) + ".json", str(args.out) + ".md", report, "\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
