"""The viewer on a tile store reads it as a tiled build does: by frustum, one reference at a time,
never the whole cloud; the scene draws a per-tile sample of the store (TiledCloud.overview)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from limloc.build import build_map
from limloc.cli import main as cli_main
from limloc.cloud import load_cloud
from limloc.dataset import load_dataset
from limloc.features import FeatureConfig
from limloc.stages import BuildConfig, cloud_points, image_counters
from limloc.tiled import TiledCloud
from limloc.tiles import open_store, write_chunks
from limloc.visibility import VisibilityConfig

model_mod = pytest.importorskip("limloc_viewer.model")

CONFIG = BuildConfig(features=FeatureConfig(max_keypoints=600))
BUDGET = 3000


@pytest.fixture(scope="module")
def tiled(demo_dataset, tmp_path_factory):
    """(the demo scene with its cloud as a store of 1 m tiles, a map built from it by frustum)."""
    ds = tmp_path_factory.mktemp("tiled") / "ds"
    shutil.copytree(demo_dataset, ds, ignore=shutil.ignore_patterns("pointcloud.*"), symlinks=True)
    cloud = load_cloud(next(demo_dataset.glob("pointcloud.*")))
    write_chunks([("cloud", [(cloud.xyz, cloud.rgb)])], ds / "pointcloud.tiles", 1.0)
    names = [v.name for v in load_dataset(ds).references][:3]
    out = ds.parent / "map"
    stats = build_map(load_dataset(ds), out, CONFIG, progress=False, names=names, tiled=True)
    assert stats["cloud_access"] == "tiles"
    return ds, out, stats, names


@pytest.fixture(scope="module")
def models(tiled, tmp_path_factory):
    ds, out, _, _ = tiled
    cache = tmp_path_factory.mktemp("cache")
    by_tiles = model_mod.ViewerModel(ds, out, max_points=BUDGET, cache_dir=cache, cloud_access="tiles")
    whole = model_mod.ViewerModel(ds, out, max_points=BUDGET, cache_dir=cache, cloud_access="memory")
    return by_tiles, whole


def test_the_store_is_never_read_whole(models):
    m, whole = models
    assert m.tiled and not whole.tiled
    assert isinstance(m.xyz, TiledCloud) and len(m.xyz) == len(whole.xyz)
    m.reference_view(next(iter(m.in_map)), m.map_config)
    assert m.dataset._cloud == []  # Dataset.cloud (the whole read) was never asked for
    lo, hi = m.extent
    wlo, whi = whole.extent
    assert np.array_equal(lo, wlo) and np.array_equal(hi, whi)


def test_the_overview_is_a_share_of_every_tile(models, tiled):
    m, _ = models
    store = open_store(tiled[0] / "pointcloud.tiles")
    idx = m.display_idx
    assert len(idx) <= BUDGET and np.all(np.diff(idx) > 0)
    share = BUDGET / len(store)
    starts = np.array([t.start for t in store.tiles])
    per_tile = np.bincount(np.searchsorted(starts, idx, side="right") - 1, minlength=len(store.tiles))
    assert per_tile.tolist() == [int(t.count * share) for t in store.tiles]
    # The drawn points and colours are the store's rows, in the viewer's frame.
    assert np.array_equal(m.display_xyz, cloud_points(m.xyz, idx) - m.origin)
    assert np.array_equal(m.display_rgb, m.xyz.colors(idx))
    again, _, _ = TiledCloud(tiled[0] / "pointcloud.tiles").overview(BUDGET)
    assert np.array_equal(again, idx)  # the same sample every time


def test_as_built_by_frustum_and_the_same_as_the_whole_read(models, tiled):
    m, whole = models
    stats, names = tiled[2], tiled[3]
    for name in names:
        rv = m.reference_view(name, m.map_config)
        assert rv.as_built
        assert image_counters(rv.stages.result()) == {
            k: v for k, v in stats["images"][name].items() if k not in ("seconds", "timings")}, name
        wv = whole.reference_view(name, whole.map_config)
        assert np.array_equal(rv.stages.visibility.frustum_idx, wv.stages.visibility.frustum_idx)
        assert np.array_equal(rv.stages.lift.point_idx, wv.stages.lift.point_idx)
        assert np.array_equal(rv.fates, wv.fates)
        i = int(np.flatnonzero(rv.stages.lift.point_idx >= 0)[0])
        a, b = m.keypoint_info(rv, i), whole.keypoint_info(wv, i)
        assert a.cloud_point is not None and np.array_equal(a.cloud_point, b.cloud_point)


def test_an_edit_reruns_the_frustum_read(models, tiled):
    m, whole = models
    name = tiled[3][0]
    for edit in (dict(visibility=VisibilityConfig(hpr_exponent=3.0)),
                 dict(virtual_image=m.map_config.virtual_image.__class__(
                     **{**m.map_config.virtual_image.__dict__, "spacing_mode": "cloud"}))):
        cfg = m.map_config.__class__(**{**m.map_config.__dict__, **edit})
        assert not m.needs_preview(name, cfg)  # no sampled preview: the stages run on the frustum read
        rv, wv = m.reference_view(name, cfg), whole.reference_view(name, cfg)
        assert not rv.as_built
        assert rv.counters == wv.counters
        assert np.array_equal(rv.stages.lift.point_idx, wv.stages.lift.point_idx)
        assert rv.counters != m.reference_view(name, m.map_config).counters or edit.get("virtual_image")


def test_view_refuses_tiles_without_a_store(demo_dataset, tmp_path, capfd):
    rc = cli_main(["view", str(demo_dataset), "--cloud-access", "tiles", "--cache-dir", str(tmp_path)])
    err = [ln for ln in capfd.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2 and len(err) == 1 and "not a tile store" in err[0]


def test_the_app_draws_the_overview_and_the_frustum_read(tiled, tmp_path, free_port):
    """The scene of a store read by tiles: the cloud node holds the overview, the selected
    reference's visible/removed nodes its frustum points (store rows read by tile), and a picked
    keypoint's neighbourhood comes from the same rows."""
    viewer = pytest.importorskip("limloc_viewer.app")
    ds, out, _, names = tiled
    a = viewer.ViewerApp(ds, map_dir=out, port=free_port(), prepare=False, cache_dir=tmp_path,
                         max_points=BUDGET, cloud_access="tiles")
    try:
        m = a.model
        a.select_reference(names[1])
        a.wait_idle(120)
        a.sync()
        assert len(a._cloud.points) == len(m.display_idx)
        np.testing.assert_allclose(a._cloud.points, m.display_xyz.astype(np.float32))
        assert "read by frustum" in a.gui.scene_info.content
        left_out = [n for n in m.refs if n not in names]
        assert f"| {left_out[0]} | not in the map |" in a.gui.table.content  # the map holds three
        rv = a.state.view
        vis = rv.stages.visibility
        rows, shown = a._frustum_sample(vis)
        centre = m.refs[rv.name].pose.center
        expect = (m.points(vis.frustum_idx[rows]) - centre).astype(np.float16)
        np.testing.assert_array_equal(a._visible.points, expect[shown])
        np.testing.assert_array_equal(a._hidden.points, expect[~shown])
        kp = int(np.flatnonzero(rv.stages.lift.point_idx >= 0)[0])
        a.gui.keypoint.value = kp
        a.wait_idle(120)
        a.sync()
        info = m.keypoint_info(rv, kp)
        np.testing.assert_array_equal(info.cloud_point, m.points([rv.stages.lift.point_idx[kp]])[0])
        assert m.dataset._cloud == []
    finally:
        a.stop()


@pytest.mark.parametrize("access", ["tiles", "memory"])
def test_the_viewer_takes_the_builds_spacing_from_the_cache(tiled, access, tmp_path, monkeypatch):
    """The map's estimated spacing is resolved as its build resolved it: the build's limloc.cache
    entry answers, no second entry (a second per-point pass) appears."""
    from limloc import cache

    ds, _, _, names = tiled
    monkeypatch.setenv(cache.CACHE_ENV, str(tmp_path / "cache"))
    out = tmp_path / "map"
    stats = build_map(load_dataset(ds), out, CONFIG, progress=False, names=names[:1], tiled=access == "tiles")
    (built,) = cache.entries()
    assert not stats["run"]["spacing_cached"] and stats["virtual_image"]["spacing_estimated"]
    m = model_mod.ViewerModel(ds, out, max_points=BUDGET, cache_dir=tmp_path / "viewer", cloud_access=access)
    spacing = m.spacing(m.map_config)
    assert [e["key"] for e in cache.entries() if e["kind"] == cache.SPACING] == [built["key"]]
    per_point = np.load(tmp_path / "cache" / cache.SPACING / built["key"] / cache.SPACING_FILE)
    if access == "tiles":
        assert isinstance(spacing, TiledCloud)
        np.testing.assert_array_equal(spacing.spacing_at(np.arange(len(per_point))), per_point)
    else:
        np.testing.assert_array_equal(spacing, per_point)
