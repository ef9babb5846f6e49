"""The viewer in a real browser (headless chromium, loopback only) on the embedded demo scene."""

from __future__ import annotations

import io
import re
import time

import numpy as np
import pytest

pytestmark = pytest.mark.browser

viewer = pytest.importorskip("limloc_viewer.app")
LOAD_S = 60  # first contact: the client bundle and the scene over websocket, software WebGL


@pytest.fixture(scope="module")
def app(demo_dataset, viewer_cache, free_port):
    a = viewer.ViewerApp(demo_dataset, port=free_port(), cache_dir=viewer_cache)
    yield a
    a.stop()


@pytest.fixture(scope="module")
def page(browser, app):
    ctx = browser.new_context(viewport={"width": 1400, "height": 1000})
    pg = ctx.new_page()
    pg.route("**/*", _block_non_loopback)
    pg.goto(app.url)
    pg.get_by_text("HPR exponent", exact=True).wait_for(timeout=LOAD_S * 1000)
    yield pg
    ctx.close()


def _block_non_loopback(route):
    from urllib.parse import urlparse

    if (urlparse(route.request.url).hostname or "") in ("127.0.0.1", "localhost"):
        route.continue_()
    else:
        route.abort()


def number_input(page, label: str):
    """The number box beside a slider/number control with this label."""
    return page.locator(
        f"xpath=//label[normalize-space()='{label}']/ancestor::div[contains(@class,'mantine-Flex-root')][1]"
        "//input[contains(@class,'mantine-NumberInput-input')]")


def type_value(page, label: str, value) -> None:
    box = number_input(page, label)
    box.fill(str(value))
    box.press("Enter")


def wait_until(pred, timeout: float, what: str):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def li_number(page, prefix: str) -> int | None:
    loc = page.locator("li", has_text=prefix)
    for t in loc.all_inner_texts():
        m = re.match(rf"\s*{re.escape(prefix)}:\s*([\d,]+)", t)
        if m:
            return int(m.group(1).replace(",", ""))
    return None


def test_page_connects(page):
    assert page.get_by_text("HPR exponent", exact=True).is_visible()
    assert page.get_by_role("button", name="Localize").count() == 1


def test_canvas_is_not_blank(page):
    from PIL import Image

    canvas = page.locator("canvas").first

    def variance():
        # The page clipped to the canvas: an element screenshot first waits for the element to be
        # "stable", which a canvas that keeps redrawing on two loaded cores may not be in time.
        box = canvas.bounding_box()
        if not box or box["width"] < 1 or box["height"] < 1:
            return False
        img = np.asarray(Image.open(io.BytesIO(page.screenshot(clip=box))).convert("L"), np.float64)
        return img.var() > 50.0

    wait_until(variance, 30, "the scene canvas to show the cloud")


def test_hpr_slider_changes_visible_points(page, app):
    wait_until(lambda: not app.state.view.preview, 120, "the full-resolution result")
    before = app.state.view.counters["visible points"]
    wait_until(lambda: li_number(page, "visible points") == before, 20, "the counter to show the server's count")
    type_value(page, "HPR exponent", 0.5)

    def full_result():
        rv = app.state.view
        return rv.params.hpr_exponent == 0.5 and not rv.preview and rv
    rv = wait_until(full_result, 60, "the server to recompute for exponent 0.5")
    after = rv.counters["visible points"]
    assert after != before
    wait_until(lambda: li_number(page, "visible points") == after, 20, f"the page to show {after} visible points")


def test_rir_threshold_changes_kept_count(page, app):
    from limloc.reduction import select

    cell = float(app.gui.cell_size.value)
    metrics = wait_until(lambda: app.model.cached_metrics(cell), 150, "RIR pair metrics")
    kept_now = wait_until(lambda: li_number(page, "kept"), 20, "the kept count in the page")
    # A threshold on the slider's grid that keeps a different number of images.
    target = next(c for c in np.round(np.arange(0.5, 1.0001, 0.01), 2)
                  if int(select(metrics, c, app.gui.min_inliers.value, app.gui.min_overlap.value).kept.sum()) != kept_now)
    want = int(select(metrics, target, app.gui.min_inliers.value, app.gui.min_overlap.value).kept.sum())
    type_value(page, "Cos threshold", target)
    wait_until(lambda: li_number(page, "kept") == want, 20, f"the page to show {want} kept images")
    assert int(app.state.selection.kept.sum()) == want


def test_localize_fills_error_readout(page, app):
    page.get_by_role("button", name="Localize").click()
    # Builds the demo map on the first run ever (cached in out/cache/viewer afterwards).
    readout = page.locator("p", has_text=re.compile(r"query .*: (error|not localized)"))
    readout.first.wait_for(timeout=240_000)
    text = readout.first.inner_text()
    assert re.search(r"error \d+(\.\d+)? cm / \d+(\.\d+)? deg", text), text
    assert app.state.localization is not None and app.state.localization.pose is not None
