"""Regenerate docs/screenshot.png (the viewer on the embedded demo scene) or docs/keypoint-ray.png, in headless chromium.

    .venv/bin/python scripts/screenshot.py [--out docs/screenshot.png] [--query NAME]
    .venv/bin/python scripts/screenshot.py --dataset out/cache/7scenes-redkitchen --map out/real-map \
        --no-query --reference frame-000000.color.jpg --side-view --max-points 150000 --out docs/keypoint-ray.png

Starts the viewer on a free loopback port (on the demo scene by default), selects a reference and a
keypoint, localizes one query (the demo map is built into out/cache/viewer on the first run), and
saves the browser window. Only loopback requests leave the browser.
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def side_view(app, kp: int) -> None:
    """Every client's camera beside a keypoint's ray, looking at it; other frustums hidden."""
    rv = app.state.view
    v = app.model.refs[rv.name]
    info = app.model.keypoint_info(rv, kp)
    if info.point is None:
        return
    app.gui.show_frustums.value = False
    for cloud in (app._cloud, app._visible, app._hidden):  # finer points: the ray's end stays in sight
        cloud.point_size *= 0.5
    c = v.pose.center
    ray = info.point - c
    n = float(np.linalg.norm(ray))
    right, up = v.pose.R[0], -v.pose.R[1]
    for client in app.server.get_clients().values():
        with client.atomic():
            client.camera.up_direction = up
            client.camera.position = c + 0.5 * ray + right * 1.5 * n + up * 0.6 * n
            client.camera.look_at = c + 0.6 * ray


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=REPO / "docs" / "screenshot.png")
    p.add_argument("--dataset", default=None, help="dataset (default: the embedded demo scene)")
    p.add_argument("--map", default=None, help="map to open as built")
    p.add_argument("--no-query", action="store_true", help="do not localize a query")
    p.add_argument("--keypoint", type=int, default=None, help="keypoint to pick (default: a lifted one)")
    p.add_argument("--max-points", type=int, default=None, help="the viewer's point budget")
    p.add_argument("--reference", default=None, help="reference image to select (default: the fourth)")
    p.add_argument("--query", default=None, help="query to localize (default: the first)")
    p.add_argument("--side-view", action="store_true",
                   help="look at the picked keypoint's ray from beside it, other frustums hidden")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    args = p.parse_args(argv)

    from playwright.sync_api import sync_playwright

    from limloc_viewer.app import ViewerApp
    from limloc_viewer.page import CHROMIUM_ARGS, open_page

    extra = {} if args.max_points is None else {"max_points": args.max_points}
    app = ViewerApp(args.dataset, map_dir=args.map, port=free_port(), cache_dir=REPO / "out" / "cache" / "viewer",
                    prepare=not args.no_query, **extra)
    try:
        refs, queries = list(app.model.refs), list(app.model.queries)
        app.gui.reference.value = args.reference or refs[min(3, len(refs) - 1)]
        if queries and not args.no_query:
            app.gui.query.value = args.query or queries[0]
            app.localize_selected()
        app.wait_idle(900)
        app.sync()
        rv = app.state.view
        lifted = [int(i) for i in rv.stages.lift.lifted.nonzero()[0]]
        if args.keypoint is not None:
            app.gui.keypoint.value = args.keypoint
        elif lifted:
            app.gui.keypoint.value = lifted[len(lifted) // 2]
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=args.chromium, headless=True, args=list(CHROMIUM_ARGS))
            page = open_page(browser, app.url, 1600, 1000)
            time.sleep(8)  # software WebGL: let the clouds and thumbnails arrive and render
            if args.side_view and int(app.gui.keypoint.value) >= 0:
                side_view(app, int(app.gui.keypoint.value))
                time.sleep(8)
            for close in page.locator("button.mantine-Notification-closeButton").all():
                close.click()
            time.sleep(2)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out))
            browser.close()
    finally:
        app.stop()
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
