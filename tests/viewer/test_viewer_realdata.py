"""The viewer on the real 7-Scenes import in headless chromium: the page shows the map as built.

Skipped when the 7-Scenes data is absent (tests/integration/conftest.py: LIMLOC_REALDATA). The map
is built here from every 8th reference (about 15 images) to keep the test within minutes.
"""

from __future__ import annotations

import pytest

from tests.integration.conftest import realdata_dataset, realdata_raw  # noqa: F401  (fixtures)

from limloc_viewer.page import choose, page_counters, stats_counters, type_value, wait_until

pytestmark = [pytest.mark.browser, pytest.mark.realdata]

viewer = pytest.importorskip("limloc_viewer.app")
EVERY = 8


@pytest.fixture(scope="module")
def real_map(realdata_dataset, tmp_path_factory):  # noqa: F811
    from limloc.build import build_map
    from limloc.dataset import load_dataset

    ds = load_dataset(realdata_dataset)
    names = [v.name for v in ds.references[::EVERY]]
    out = tmp_path_factory.mktemp("real-viewer") / "map"
    stats = build_map(ds, out, progress=False, names=names)
    return out, stats, names


@pytest.fixture(scope="module")
def app(realdata_dataset, real_map, free_port, tmp_path_factory):  # noqa: F811
    a = viewer.ViewerApp(realdata_dataset, map_dir=real_map[0], port=free_port(), prepare=False,
                         cache_dir=tmp_path_factory.mktemp("viewer-cache"))
    yield a
    a.stop()


def test_three_references_show_their_stats(page, app, real_map):
    _, stats, names = real_map
    first = app.state.view.name
    assert first in names  # the map's first image is the first reference of the dataset
    wait_until(lambda: page_counters(page) == stats_counters(stats["images"][first]), 120,
               f"the page to show {first}'s stats.json numbers")
    for name in (names[len(names) // 2], names[-1]):
        choose(page, "Reference", name)
        want = stats_counters(stats["images"][name])
        wait_until(lambda: page_counters(page) == want, 120, f"the page to show {name}'s numbers {want}")


def test_edit_then_reset_on_real_data(page, app, real_map):
    _, stats, _ = real_map
    name = app.state.view.name
    want = stats_counters(stats["images"][name])
    type_value(page, "HPR exponent", 3.0)

    def exact():
        rv = app.state.view
        return rv.config.visibility.hpr_exponent == 3.0 and not rv.preview and rv
    rv = wait_until(exact, 180, "the exact result for exponent 3.0")
    n = rv.counters["visible_points"]
    delta = f"({n - want['visible points']:+,})"
    wait_until(lambda: page.locator("li", has_text="visible points").filter(has_text=delta).count() == 1, 60,
               f"the change {delta} on the page")
    page.get_by_role("button", name="Reset to map").click()
    wait_until(lambda: page_counters(page) == want, 60, "the map's numbers after Reset")
