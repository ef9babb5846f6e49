"""The viewer shows the map as built: its config, its numbers, its Point3Ds and its Localizer."""

from __future__ import annotations

import json

import numpy as np
import pytest

import limloc.executors
import limloc.stages
from limloc.build import build_map
from limloc.cli import main as cli_main
from limloc.dataset import load_dataset
from limloc.errors import LimlocError
from limloc.evaluate import load_localization_map
from limloc.features import FeatureConfig
from limloc.lift import LiftConfig
from limloc.localize import read_results
from limloc.stages import BuildConfig, ReferenceStages, image_counters
from limloc.visibility import VisibilityConfig

viewer = pytest.importorskip("limloc_viewer.app")
model_mod = pytest.importorskip("limloc_viewer.model")

# Not build-map's defaults, so that "as built" cannot pass by coincidence with the defaults.
CONFIG = BuildConfig(visibility=VisibilityConfig(hpr_exponent=3.5), lift=LiftConfig(max_px=2.0),
                     features=FeatureConfig(max_keypoints=1500))


@pytest.fixture(scope="module")
def built(demo_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("asbuilt") / "map"
    calls = []
    stats = build_map(load_dataset(demo_dataset), out, CONFIG, progress=False,
                      on_result=lambda i, view, r, st: calls.append((r, st)))
    return out, stats, calls


@pytest.fixture(scope="module")
def app(demo_dataset, built, tmp_path_factory, free_port):
    a = viewer.ViewerApp(demo_dataset, map_dir=built[0], port=free_port(), prepare=False,
                         cache_dir=tmp_path_factory.mktemp("viewer-cache"))
    yield a
    a.stop()


def _entry(stats_entry: dict) -> dict:
    return {k: v for k, v in stats_entry.items() if k not in ("seconds", "timings")}


def test_opens_with_the_maps_config(app, built):
    m, g = app.model, app.gui
    assert m.map_config == BuildConfig.from_dict(built[1]["config"])
    assert m.map_config.visibility.hpr_exponent == 3.5 and m.map_config.features.max_keypoints == 1500
    assert (g.hpr_exponent.value, g.max_px.value) == (3.5, 2.0)
    assert app.view_config() == m.map_config
    assert "as built" in g.built_state.content and g.reset.disabled


def test_every_reference_reproduces_its_stats_entry(app, built):
    """The stage runner under the map's config gives every reference's stats.json numbers exactly."""
    _, stats, _ = built
    for name in app.model.refs:
        rv = app.model.reference_view(name, app.model.map_config)
        assert rv.as_built and not rv.preview
        assert image_counters(rv.stages.result()) == _entry(stats["images"][name]), name
        assert rv.baseline is stats["images"][name] or rv.baseline == stats["images"][name]


def test_one_stage_runner_one_result_type(app, built):
    """The build's hook (the rerun logger's input) and the viewer get ReferenceStages from run_reference."""
    _, _, calls = built
    assert model_mod.run_reference is limloc.stages.run_reference
    assert limloc.executors.run_reference is limloc.stages.run_reference
    r, st = calls[0]
    rv = app.model.reference_view(r.name, app.model.map_config)
    assert type(st) is type(rv.stages) is ReferenceStages
    np.testing.assert_array_equal(st.fates, rv.stages.fates)
    np.testing.assert_array_equal(st.lift.point_idx, rv.stages.lift.point_idx)
    np.testing.assert_array_equal(st.refinement.xyz, rv.stages.refinement.xyz)


@pytest.mark.parametrize("pick", [0, 7, -1])
def test_panel_counters_are_the_maps(app, built, pick):
    _, stats, _ = built
    name = list(app.model.refs)[pick]
    app.gui.reference.value = name
    app.sync()
    e = stats["images"][name]
    text = app.gui.counters.content
    assert app.state.view.as_built and app.state.view.name == name
    assert f"- lifted: **{e['lifted']:,}**\n" in text
    assert f"- visible points: **{e['visible_points']:,}**\n" in text
    assert f"- frustum points: **{e['frustum_points']:,}**\n" in text
    for key, n in e["fates"].items():
        assert f"fate {key}: **{n:,}**" in text
    assert f"- depth-edge risk: **{100 * e['depth_edge_risk']['ratio']:.1f} %**" in text


def test_edit_shows_changes_then_reset(app, built):
    _, stats, _ = built
    name = list(app.model.refs)[0]
    app.gui.reference.value = name
    e = stats["images"][name]
    app.gui.hpr_exponent.value = 1.0
    app.wait_idle(120)
    app.sync()
    rv = app.state.view
    assert not rv.as_built and not rv.preview
    diffs = model_mod.counter_diffs(rv.counters, e)
    assert "visible points" in diffs
    n = rv.counters["visible_points"]
    assert f"- visible points: **{n:,}** ({n - e['visible_points']:+,})" in app.gui.counters.content
    assert "edited" in app.gui.built_state.content and not app.gui.reset.disabled
    app.reset_to_map()
    assert app.state.view.as_built
    assert f"- visible points: **{e['visible_points']:,}**\n" in app.gui.counters.content
    assert "as built" in app.gui.built_state.content


def test_keypoint_point_is_the_maps_point3d(app, built):
    out, _, _ = built
    lmap = load_localization_map(out)
    name = list(app.model.refs)[2]
    rv = app.model.reference_view(name, app.model.map_config)
    rows = lmap.point_rows[name]
    k = int(np.flatnonzero(rows >= 0)[len(rows) // 3])
    info = app.model.keypoint_info(rv, k)
    np.testing.assert_array_equal(info.point, lmap.xyz[rows[k]])
    want = tuple(n for n in lmap.names if n != name and (lmap.point_rows[n] == rows[k]).any())
    assert info.observers == want
    # The splat disc it was drawn with, plus the lift radius, bounds how far its projection can be.
    reach = CONFIG.lift.max_px + CONFIG.virtual_image.max_splat_px + 1.0
    assert info.fate in (0, 1) and info.pixel_px is not None and 0 <= info.pixel_px <= reach
    app.gui.reference.value = name
    app.gui.keypoint.value = k
    app.sync()
    assert f"keypoint **{k}**" in app.gui.keypoint_info.content
    assert info.fate_label in app.gui.keypoint_info.content


def test_localization_is_limloc_localize(app, built, demo_dataset, tmp_path):
    """Every demo query: the viewer's pose equals `limloc localize`'s to 1e-9, with the same inliers."""
    out = tmp_path / "loc"
    assert cli_main(["localize", str(built[0]), str(demo_dataset), str(out)]) == 0
    want = read_results(out / "results.txt")
    log = {q["name"]: q for q in json.loads((out / "log.json").read_text())["per_query"]}
    assert want, "the CLI localized no query"
    for name in app.model.queries:
        loc = app.model.localize(name)
        assert (loc.pose is not None) == (name in want), name
        assert loc.result.inliers == log[name]["inliers"] == int(loc.result.inlier_mask.sum())
        if loc.pose is not None:
            np.testing.assert_allclose(loc.pose.R, want[name].R, atol=1e-9)
            np.testing.assert_allclose(loc.pose.t, want[name].t, atol=1e-9)


def test_map_of_another_dataset_is_refused(built, demo_dataset, tmp_path):
    from tests.test_build import small_dataset

    names = [v.name for v in load_dataset(demo_dataset).references[:3]]
    ds = small_dataset(demo_dataset, tmp_path / "small", names, with_depth=False)
    # The same check as `limloc qa` (limloc.qa.check_map_matches_dataset), one line naming the map.
    with pytest.raises(LimlocError, match=r"is not a reference image of .*do not belong together") as e:
        model_mod.ViewerModel(ds, map_dir=built[0])
    assert str(built[0]) in str(e.value) and "\n" not in str(e.value)


def test_reference_table_is_worst_first(app, built):
    _, stats, _ = built
    images = stats["images"]
    app.gui.sort_by.value = "lift ratio"
    order = list(app.gui.reference.options)
    assert sorted(order) == sorted(app.model.refs)
    ratios = [images[n]["lift_ratio"] for n in order]
    assert ratios == sorted(ratios)
    worst = order[0]
    assert f"| {worst} | {100 * images[worst]['lift_ratio']:.1f} |" in app.gui.table.content
    app.gui.sort_by.value = "lift error median"
    errs = [images[n]["lift_error_m"]["median"] for n in app.gui.reference.options]
    assert errs == sorted(errs, reverse=True)
    app.gui.sort_by.value = "depth-edge risk"
    risks = [images[n]["depth_edge_risk"]["ratio"] for n in app.gui.reference.options]
    assert risks == sorted(risks, reverse=True) and risks[0] > risks[-1]
    top = app.gui.reference.options[0]
    assert f"| {100 * images[top]['depth_edge_risk']['ratio']:.1f} |" in app.gui.table.content
    app.gui.reference.value = app.gui.reference.options[0]  # selecting from the ranked list
    app.sync()
    assert app.state.view.name == app.gui.reference.options[0]
    app.gui.sort_by.value = "name"
    assert list(app.gui.reference.options) == sorted(app.model.refs)
