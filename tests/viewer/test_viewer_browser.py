"""The viewer in a real browser (headless chromium, loopback only) on the embedded demo scene."""

from __future__ import annotations

import io
import re

import numpy as np
import pytest

pytestmark = pytest.mark.browser

viewer = pytest.importorskip("limloc_viewer.app")
from limloc_viewer.page import (choose, li_number, page_counters, stats_counters, type_value,  # noqa: E402
                                wait_until)


@pytest.fixture(scope="module")
def built(demo_dataset, tmp_path_factory):
    """A map of the demo scene, built as `limloc build-map` builds it (its stats.json is the truth)."""
    from limloc.build import build_map
    from limloc.dataset import load_dataset

    out = tmp_path_factory.mktemp("browser-map") / "map"
    stats = build_map(load_dataset(demo_dataset), out, progress=False)
    return out, stats


@pytest.fixture(scope="module")
def app(demo_dataset, built, viewer_cache, free_port):
    a = viewer.ViewerApp(demo_dataset, map_dir=built[0], port=free_port(), cache_dir=viewer_cache)
    yield a
    a.stop()


def test_page_connects(page):
    assert page.get_by_text("HPR exponent", exact=True).is_visible()
    assert page.get_by_role("button", name="Localize", exact=True).count() == 1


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


def test_counters_are_the_maps_stats(page, app, built):
    """The first reference, and two chosen in the page's dropdown: the page shows stats.json's numbers."""
    _, stats = built
    refs = list(app.model.refs)
    first = refs[0]
    wait_until(lambda: page_counters(page) == stats_counters(stats["images"][first]), 30,
               f"the page to show {first}'s stats.json numbers")
    assert page.get_by_text("as built", exact=False).count() >= 1
    for name in (refs[5], refs[-1]):
        choose(page, "Reference", name)
        want = stats_counters(stats["images"][name])
        wait_until(lambda: page_counters(page) == want, 30, f"the page to show {name}'s stats.json numbers {want}")
        assert app.state.view.name == name and app.state.view.as_built


def test_hpr_slider_edits_and_reset_restores(page, app, built):
    _, stats = built
    name = app.state.view.name
    want = stats_counters(stats["images"][name])
    wait_until(lambda: page_counters(page) == want, 30, "the as-built numbers")
    type_value(page, "HPR exponent", 0.5)

    def full_result():
        rv = app.state.view
        return rv.config.visibility.hpr_exponent == 0.5 and not rv.preview and rv
    rv = wait_until(full_result, 60, "the server to recompute for exponent 0.5")
    after = rv.counters["visible_points"]
    assert after != want["visible points"]
    wait_until(lambda: li_number(page, "visible points") == after, 20, f"the page to show {after} visible points")
    delta = f"({after - want['visible points']:+,})"
    wait_until(lambda: page.locator("li", has_text="visible points").filter(has_text=delta).count() == 1, 20,
               f"the change {delta} against the map")
    assert page.get_by_text("edited", exact=False).count() >= 1
    page.get_by_role("button", name="Reset to map").click()
    wait_until(lambda: page_counters(page) == want, 30, "the map's numbers after Reset")
    assert app.state.view.as_built


def test_keypoint_pick_states_its_fate(page, app):
    from limloc.fates import BY_ID

    rv = app.state.view
    k = len(rv.features) // 2
    type_value(page, "Keypoint index", k)
    label = BY_ID[int(rv.fates[k])].label
    page.locator("p", has_text=f"keypoint {k} at").filter(has_text=label).first.wait_for(timeout=20_000)


def test_rir_threshold_changes_kept_count(page, app):
    from limloc.reduction import select

    cell = float(app.gui.cell_size.value)
    assert app.model.cached_metrics(cell) is None  # not computed before anyone asks
    page.get_by_role("button", name="Compute RIR metrics").click()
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
    page.get_by_role("button", name="Localize", exact=True).click()
    readout = page.locator("p", has_text=re.compile(r"query .*: (error|not localized)"))
    readout.first.wait_for(timeout=240_000)
    text = readout.first.inner_text()
    assert re.search(r"error \d+(\.\d+)? cm / \d+(\.\d+)? deg", text), text
    assert app.state.localization is not None and app.state.localization.pose is not None


def test_upload_a_photo_localizes_it(page, app):
    """A photo given through the page (a demo query's JPEG and its focal length) gets a pose."""
    from limloc.camera import pose_error

    q = next(iter(app.model.queries.values()))
    type_value(page, "Photo focal (px)", round(q.camera.focal_lengths[0], 3))
    page.locator("input[type=file]").first.set_input_files(str(q.image_path))
    readout = page.locator("p", has_text=re.compile(rf"photo {re.escape(q.image_path.name)}: "))
    readout.first.wait_for(timeout=120_000)
    assert "localized" in readout.first.inner_text()
    loc = app.state.localization
    assert loc.uploaded and loc.name == q.image_path.name and loc.pose is not None
    t, r = pose_error(loc.pose, q.pose)
    assert t < 0.05 and r < 2.0, (t, r)


def test_upload_of_a_non_image_is_a_reason(page, app, tmp_path):
    bad = tmp_path / "notes.png"
    bad.write_bytes(b"not an image")
    page.locator("input[type=file]").first.set_input_files(str(bad))
    page.get_by_text(re.compile("photo not localized: notes.png: unreadable image")).first.wait_for(
        timeout=30_000)


def test_two_browsers_have_their_own_sessions(browser, demo_dataset, built, viewer_cache, free_port):
    """`limloc view` gives each browser its own session: a reference chosen in one page changes
    that page only, and each page shows its own reference's stats.json numbers."""
    from limloc_viewer.page import open_page

    _, stats = built
    v = viewer.Viewer(demo_dataset, map_dir=built[0], port=free_port(), prepare=False, cache_dir=viewer_cache)
    pages = []
    try:
        pages = [open_page(browser, v.url) for _ in range(2)]
        wait_until(lambda: len(v.sessions) == 2, 60, "a session per page")
        refs = list(v.model.refs)
        first = stats_counters(stats["images"][refs[0]])
        for pg in pages:
            wait_until(lambda pg=pg: page_counters(pg) == first, 60, f"{refs[0]}'s numbers in each page")
        choose(pages[0], "Reference", refs[5])
        want = stats_counters(stats["images"][refs[5]])
        wait_until(lambda: page_counters(pages[0]) == want, 60, f"the first page to show {refs[5]}")
        assert page_counters(pages[1]) == first
        assert sorted(s.state.view.name for s in v.sessions.values()) == sorted([refs[0], refs[5]])
    finally:
        for pg in pages:
            pg.context.close()
        v.stop()
