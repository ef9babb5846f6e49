"""Tiled builds (limloc.tiled): a dataset whose cloud is a tile store is built by reading, per
reference image, only the tiles its frustum meets; the map is the one reading the store whole
gives, in this process, in worker processes and on a dask cluster."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from limloc.build import build_map
from limloc.cli import main
from limloc.dataset import load_dataset
from limloc.errors import LimlocError
from limloc.geometry import local_origin
from limloc.synthetic import write_shifted_dataset
from limloc.tiled import TiledCloud
from limloc.tiles import open_store, write_chunks
from limloc.virtual_image import estimate_spacing, local_spacing
from limloc.visibility import VisibilityConfig, frustum_cull

from test_build_parallel import CONFIG, NAMES, assert_same_map


def _tiled_copy(src: Path, dst: Path, tile_size: float) -> Path:
    """A copy of the dataset src whose cloud is a tile store (images linked as they are)."""
    from limloc.cloud import load_cloud

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("pointcloud.*"), symlinks=True)
    cloud = load_cloud(next(Path(src).glob("pointcloud.*")))
    write_chunks([("cloud", [(cloud.xyz, cloud.rgb)])], dst / "pointcloud.tiles", tile_size)
    return dst


@pytest.fixture(scope="module")
def tiled_demo(demo_dataset, tmp_path_factory) -> Path:
    return _tiled_copy(demo_dataset, tmp_path_factory.mktemp("tiled") / "ds", tile_size=1.0)


@pytest.fixture(scope="module")
def whole_map(tiled_demo, tmp_path_factory):
    out = tmp_path_factory.mktemp("whole") / "map"
    stats = build_map(load_dataset(tiled_demo), out, CONFIG, progress=False, names=NAMES, tiled=False)
    return out, stats


def test_a_tiled_build_is_the_map_of_the_whole_store(tiled_demo, whole_map, tmp_path):
    ref, ref_stats = whole_map
    out = tmp_path / "map"
    stats = build_map(load_dataset(tiled_demo), out, CONFIG, progress=False, names=NAMES, tiled=True)
    assert stats["cloud_access"] == "tiles" and ref_stats["cloud_access"] == "memory"
    assert_same_map(ref, out)
    # The same spacing, estimated and per point, from the tiles as from the whole cloud.
    assert stats["virtual_image"] == ref_stats["virtual_image"]
    assert stats["config"] == ref_stats["config"]
    # Nothing of the build's scratch (the per-point spacing file) stays in the map.
    assert sorted(p.name for p in out.iterdir()) == ["features.h5", "sfm", "stats.json"]


def test_the_ply_and_its_tile_store_build_one_map(demo_dataset, tiled_demo, whole_map, tmp_path):
    """The store holds the ply's points tile by tile, in another order: the spacing sample, ties
    between equidistant neighbours and the points' numbering follow the points, not their order,
    so the ply's map is the store's, byte for byte (by frustum and read whole)."""
    ref, ref_stats = whole_map
    store = TiledCloud(tiled_demo / "pointcloud.tiles")
    ply = load_dataset(demo_dataset)
    assert not np.array_equal(store.points(np.arange(len(store))), ply.cloud.xyz)  # another order
    stats = build_map(ply, tmp_path / "map", CONFIG, progress=False, names=NAMES)
    assert stats["virtual_image"] == ref_stats["virtual_image"]
    assert_same_map(ref, tmp_path / "map")
    for name in ("points3D.bin", "images.bin"):
        assert (ref / "sfm" / name).read_bytes() == (tmp_path / "map" / "sfm" / name).read_bytes()


def test_a_shuffled_cloud_with_duplicates_builds_the_same_map(demo_dataset, tmp_path):
    """Points repeated exactly (overlapping scans) and the whole cloud in another order: the same
    map byte for byte, the same spacing."""
    from limloc.cloud import load_cloud, save_cloud

    c = load_cloud(demo_dataset / "pointcloud.ply")
    rng = np.random.default_rng(0)
    d = rng.choice(len(c.xyz), len(c.xyz) // 10, replace=False)
    xyz, rgb = np.vstack([c.xyz, c.xyz[d]]), np.vstack([c.rgb, c.rgb[d]])
    stats = []
    for key, order in (("a", np.arange(len(xyz))), ("b", rng.permutation(len(xyz)))):
        ds = tmp_path / f"ds_{key}"
        shutil.copytree(demo_dataset, ds, ignore=shutil.ignore_patterns("pointcloud.*"), symlinks=True)
        save_cloud(ds / "pointcloud.ply", xyz[order], rgb[order])
        stats.append(build_map(load_dataset(ds), tmp_path / f"map_{key}", CONFIG, progress=False, names=NAMES))
    assert stats[0]["virtual_image"] == stats[1]["virtual_image"]
    assert_same_map(tmp_path / "map_a", tmp_path / "map_b")


def test_a_frustum_reads_only_the_tiles_it_meets(tiled_demo):
    """Each reference reads a part of the store, and its frustum points are those of the whole
    cloud's cull; the cache holds no more than its bound (beyond the one tile being read)."""
    ds = load_dataset(tiled_demo)
    store = open_store(tiled_demo / "pointcloud.tiles")
    whole = store.read_all().xyz
    cloud = TiledCloud(tiled_demo / "pointcloud.tiles", cache_points=max(t.count for t in store.tiles) * 3)
    config = VisibilityConfig()
    fractions = []
    for view in ds.references:
        part = cloud.frustum(view.camera, view.pose, config)
        idx, pts = frustum_cull(whole, view.camera, view.pose, config.frustum_margin_px, config.near, config.far)
        np.testing.assert_array_equal(part.idx, idx)
        np.testing.assert_array_equal(part.xyz, whole[idx])
        np.testing.assert_array_equal(part.frustum.z, pts[:, 2])
        read = sum(store.tiles[i].count for i in part.tiles)
        fractions.append(read / len(store))
        assert sum(len(e.xyz) for e in cloud._cache.values()) <= cloud.cache_points + max(
            t.count for t in store.tiles)
    assert max(fractions) < 1.0 and np.median(fractions) < 0.8, fractions
    assert cloud.reads > len(cloud._cache)  # tiles were evicted and read again


def _uneven_cloud(n_dense=20000, n_sparse=600, seed=3) -> np.ndarray:
    """A dense patch, a sparse shell around it and a few isolated points far out: neighbours
    from within a point's tile, from the halo, and from widened searches."""
    rng = np.random.default_rng(seed)
    dense = rng.uniform([-1, -1, 0], [1, 1, 0.05], (n_dense, 3))
    d = rng.normal(size=(n_sparse, 3))
    sparse = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(3, 6, (n_sparse, 1))
    far = rng.uniform(-40, 40, (5, 3))
    return np.concatenate([dense, sparse, far])


@pytest.mark.parametrize("shift", [0.0, 2.0e6])
def test_store_spacings_are_the_whole_clouds(tmp_path, shift):
    xyz = _uneven_cloud() + shift
    write_chunks([("uneven", [(xyz, None)])], tmp_path / "c.tiles", tile_size=1.5)
    store = open_store(tmp_path / "c.tiles")
    assert len(store.tiles) > 20
    whole = store.read_all().xyz
    cloud = TiledCloud(tmp_path / "c.tiles")
    assert cloud.estimate_spacing() == estimate_spacing(whole)
    assert cloud.estimate_spacing(sample=500, seed=7) == estimate_spacing(whole, sample=500, seed=7)
    # From the per-point pass's own search, as in memory.
    assert cloud.write_local_spacing(None, tmp_path / "est.npy") == estimate_spacing(whole)
    (tmp_path / "est.npy").unlink()
    np.testing.assert_array_equal(cloud.local_origin(), local_origin(whole))
    s = estimate_spacing(whole)
    path = tmp_path / "sp.npy"
    assert cloud.write_local_spacing(s, path) == s
    got = np.load(path)
    want = local_spacing(whole, s)
    np.testing.assert_array_equal(got, want)
    assert (want > s).mean() > 0.01  # the sparse parts are raised
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.tiles", "sp.npy"]  # the d_k scratch is gone


@pytest.mark.parametrize("grid_cells", [None, 0])  # looked up in a grid of cells, or axis by axis
def test_near_keeps_the_points_in_cells_beside_a_querys(monkeypatch, grid_cells):
    """tiled._near against its definition: the grid of side h from the queries' low corner less
    2 h; a point is kept when its cell is inside the grid and within one cell of a query's on
    every axis (NaN points never)."""
    from limloc import tiled
    from limloc.tiled import _near

    if grid_cells is not None:
        monkeypatch.setattr(tiled, "NEAR_GRID_CELLS", grid_cells)
    monkeypatch.setattr(tiled, "NEAR_BLOCK", 300)  # several blocks per call

    rng = np.random.default_rng(5)
    for trial in range(60):
        m, n = int(rng.integers(0, 2000)), int(rng.integers(1, 25))
        pts = rng.uniform(-5, 5, (m, 3)) * rng.uniform(0.2, 3)
        if m:
            pts[rng.integers(0, m, 3)] = np.nan
        q = rng.uniform(-3, 3, (n, 3))
        h = float(rng.uniform(0.05, 2.0))
        lo = q.min(axis=0) - 2 * h
        cq = np.floor((q - lo) / h)
        dims = cq.max(axis=0) + 3
        with np.errstate(invalid="ignore"):
            cp = np.floor((pts - lo) / h)
            inside = ((cp >= 0) & (cp <= dims - 1)).all(axis=1)
            beside = (np.abs(cp[:, None, :] - cq[None]) <= 1).all(axis=2).any(axis=1)
        np.testing.assert_array_equal(_near(pts, q, h), inside & beside, err_msg=f"trial {trial}")
    # Far from the origin with a tiny h, a query's cell can round to 0: NaN and points below the
    # grid are still never kept.
    got = _near(np.array([[np.nan, 0.0, 0.0], [1e16 - 4, 0.0, 0.0], [1e16, 0.0, 0.0]]), np.array([[1e16, 0.0, 0.0]]), 0.5)
    assert not got[0] and got[2]


def test_a_sampled_block_is_the_whole_blocks_near_points(tmp_path):
    """TiledCloud._block with queries: the rows, in their order, that _near keeps of the whole
    block, with the neighbouring tiles no query reaches left unread."""
    from scipy.spatial import cKDTree

    from limloc.tiled import _near

    xyz = _uneven_cloud()
    write_chunks([("uneven", [(xyz, None)])], tmp_path / "c.tiles", tile_size=1.5)
    cloud = TiledCloud(tmp_path / "c.tiles")
    st = cloud.store
    ti = max(range(len(st.tiles)), key=lambda i: st.tiles[i].count)
    t = st.tiles[ti]
    own = cloud.tile_points(ti)
    centre = own[np.argmin(np.abs(own - (t.lo + t.hi) / 2).sum(axis=1))]
    halo = 0.05
    whole_rows, whole_pts = cloud._block(ti, halo)
    theirs = whole_pts[(whole_rows < t.start) | (whole_rows >= t.start + t.count)]
    assert len(theirs)
    border = own[np.argmin(cKDTree(theirs).query(own)[0])]  # the own point nearest a neighbour's
    for shift in (0.0, np.array([0.3, -0.2, 0.1])):
        for queries in (centre[None], np.stack([centre, border])):
            q = queries - shift
            keep = np.flatnonzero(_near(whole_pts - shift, q, halo))
            rows, pts = cloud._block(ti, halo, q, shift)
            np.testing.assert_array_equal(rows, whole_rows[keep])
            np.testing.assert_array_equal(pts, whole_pts[keep])
    # The border query reads a neighbour's points; the centre one needs none of them, nor reads them.
    fresh = TiledCloud(tmp_path / "c.tiles")
    rows_centre, _ = fresh._block(ti, halo, centre[None])
    assert fresh._checked_tiles == {ti}
    rows_border, _ = cloud._block(ti, halo, np.stack([centre, border]))
    inside = (rows_border >= t.start) & (rows_border < t.start + t.count)
    assert ((rows_centre >= t.start) & (rows_centre < t.start + t.count)).all()
    assert (~inside).any()


def test_tiled_workers_and_dask_give_the_tiled_map(tiled_demo, whole_map, tmp_path, monkeypatch):
    distributed = pytest.importorskip("distributed")
    import dask

    monkeypatch.setattr("limloc.executors.AFFINITY_RUN", 2)  # three images: a run of two, then one
    ref, _ = whole_map
    ds = load_dataset(tiled_demo)
    stats = build_map(ds, tmp_path / "w2", CONFIG, progress=False, names=NAMES, workers=2, tiled=True)
    assert stats["run"]["workers"] == 2 and stats["cloud_access"] == "tiles"
    assert_same_map(ref, tmp_path / "w2")
    # A run of consecutive images went to one worker as one task; the tiles the workers decoded.
    ran = stats["run"]["local_workers"]
    assert sorted(n for names in ran.values() for n in names) == sorted(NAMES)
    assert any(names[:2] == NAMES[:2] for names in ran.values()), ran
    assert stats["run"]["tile_reads"] >= 1
    # Without work stealing an idle worker does not take a queued image of the other's run: the
    # placement is then the submission's alone.
    with dask.config.set({"distributed.scheduler.work-stealing": False}), distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
            silence_logs=logging.ERROR) as cluster:
        stats = build_map(ds, tmp_path / "dask", CONFIG, progress=False, names=NAMES, executor="dask",
                          scheduler=cluster.scheduler_address, tiled=True)
        workers = sorted(cluster.scheduler_info["workers"])
    assert stats["run"]["executor"] == "dask" and stats["cloud_access"] == "tiles"
    assert_same_map(ref, tmp_path / "dask")
    # Neighbouring images went to one worker, in runs, and each worker read its own tiles.
    assert stats["run"]["dask_workers"] == {workers[0]: NAMES[:2], workers[1]: NAMES[2:]}
    assert stats["run"]["tile_reads"] >= 2


def test_a_far_tiled_store_builds_the_map_of_its_whole_cloud(demo_dataset, tmp_path):
    """2,000 km from the frame's origin: the tiled build runs on the same local origin."""
    far = write_shifted_dataset(demo_dataset, tmp_path / "far", (2.0e6, -1.5e6, 300.0))
    ds_dir = _tiled_copy(far, tmp_path / "far-tiled", tile_size=1.0)
    ds = load_dataset(ds_dir)
    names = NAMES[:2]
    a = build_map(ds, tmp_path / "tiled", CONFIG, progress=False, names=names, tiled=True)
    b = build_map(ds, tmp_path / "whole", CONFIG, progress=False, names=names, tiled=False)
    assert a["local_origin"] == b["local_origin"] != [0.0, 0.0, 0.0]
    assert_same_map(tmp_path / "whole", tmp_path / "tiled")


def test_build_map_chooses_the_access_by_store_size(tiled_demo, tmp_path, monkeypatch):
    out = tmp_path / "map"
    args = ["build-map", str(tiled_demo), str(out), "--quiet", "--max-keypoints", "100"]
    assert main(args + ["--cloud-access", "tiles"]) == 0
    tiled = json.loads((out / "stats.json").read_text())
    assert tiled["cloud_access"] == "tiles" and tiled["run"]["computed"] == len(tiled["images"])
    # auto: a store this small is read whole; one past the threshold by frustum. The same map.
    assert main(args + ["--overwrite"]) == 0
    whole = json.loads((out / "stats.json").read_text())
    assert whole["cloud_access"] == "memory" and whole["totals"] == {**tiled["totals"], "seconds": whole["totals"]["seconds"]}
    monkeypatch.setattr("limloc.tiled.TILED_MIN_POINTS", 1000)
    assert main(args + ["--overwrite"]) == 0
    assert json.loads((out / "stats.json").read_text())["cloud_access"] == "tiles"


def test_an_interrupted_tiled_build_resumes(tiled_demo, whole_map, tmp_path):
    """The checkpoint of a tiled build is keyed by its store: a resumed build reuses it."""
    ref, _ = whole_map
    ds = load_dataset(tiled_demo)
    out = tmp_path / "map"

    def stop(i, *_):
        if i == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        build_map(ds, out, CONFIG, progress=False, names=NAMES, tiled=True, checkpoint=True, on_result=stop)
    assert not out.exists() and len(list(out.with_name("map.partial").glob("*.npz"))) >= 2
    stats = build_map(ds, out, CONFIG, progress=False, names=NAMES, tiled=True, resume=True)
    assert stats["run"]["reused"] >= 2 and stats["run"]["computed"] <= 1
    assert_same_map(ref, out)


def test_a_tiled_build_needs_a_store(demo_dataset, tmp_path):
    with pytest.raises(LimlocError, match="not a tile store"):
        build_map(load_dataset(demo_dataset), tmp_path / "m", CONFIG, progress=False, names=NAMES[:1], tiled=True)


def test_a_far_plane_bounds_what_a_frustum_reads(tiled_demo, tmp_path):
    """build-map --far: the frustum (and so the tiles read) ends at that depth."""
    ds = load_dataset(tiled_demo)
    view = ds.reference(NAMES[0])
    cloud = TiledCloud(tiled_demo / "pointcloud.tiles")
    whole = cloud.frustum(view.camera, view.pose, VisibilityConfig())
    near = cloud.frustum(view.camera, view.pose, VisibilityConfig(far=2.0))
    assert len(near.tiles) < len(whole.tiles) and 0 < len(near.idx) < len(whole.idx)
    assert (near.frustum.z < 2.0).all() and np.isin(near.idx, whole.idx).all()
    out = tmp_path / "map"
    assert main(["build-map", str(tiled_demo), str(out), "--quiet", "--max-keypoints", "100", "--far", "2.0",
                 "--cloud-access", "tiles"]) == 0
    stats = json.loads((out / "stats.json").read_text())
    assert stats["config"]["visibility"]["far"] == 2.0
    assert stats["images"][NAMES[0]]["frustum_points"] == len(near.idx)


def _damage_tile(store_dir: Path, tile, rows, value) -> None:
    """Overwrite rows of a tile's .xyz file in place (a tile damaged after the index was written)."""
    f = store_dir / f"{tile.name}.xyz"
    a = np.fromfile(f, "<f8").reshape(-1, 3)
    a[rows] = value
    a.tofile(f)


def _damaged_copy(tiled_demo: Path, tmp_path: Path, damage: str, every: bool):
    """A copy of the tiled demo whose largest tile has one point (or every point) not finite
    ("nan") or past the bounds its index records ("moved"). Returns (dataset dir, the tile)."""
    ds_dir = tmp_path / "ds"
    shutil.copytree(tiled_demo, ds_dir, symlinks=True)
    t = max(open_store(ds_dir / "pointcloud.tiles").tiles, key=lambda t: t.count)
    _damage_tile(ds_dir / "pointcloud.tiles", t, slice(None) if every else t.count // 2,
                 np.nan if damage == "nan" else t.hi + 0.001)
    return ds_dir, t


@pytest.mark.parametrize("damage", ["nan", "moved"])
def test_a_damaged_tile_stops_a_tiled_build_naming_it(tiled_demo, tmp_path, damage):
    """A tile whose points are not finite or left their tile is refused by the frustum reads as
    by the whole-store read: one line naming the file, no map."""
    ds_dir, t = _damaged_copy(tiled_demo, tmp_path, damage, every=False)
    out = tmp_path / "map"
    with pytest.raises(LimlocError, match=f"{t.name}.xyz: points"):
        build_map(load_dataset(ds_dir), out, CONFIG, progress=False, tiled=True)
    assert not out.exists()
    assert main(["build-map", str(ds_dir), str(out), "--quiet", "--cloud-access", "tiles"]) == 2
    assert not out.exists()


@pytest.mark.parametrize("damage", ["nan", "moved"])
def test_the_overview_refuses_a_damaged_tile_naming_it(tiled_demo, tmp_path, damage):
    ds_dir, t = _damaged_copy(tiled_demo, tmp_path, damage, every=True)  # any sample meets one
    with pytest.raises(LimlocError, match=f"{t.name}.xyz: points are not finite or lie outside"):
        TiledCloud(ds_dir / "pointcloud.tiles").overview(1000)


def test_info_reads_a_stores_index_only(tiled_demo, tmp_path, capsys):
    """info's numbers of a store equal those of its whole read, without reading a tile: a tile
    whose points moved out still gives them (validate and the commands reading points refuse it)."""
    from limloc.dataset import summary

    whole = load_dataset(tiled_demo)
    expect = summary(whole)
    assert whole._cloud == []  # summary did not read the cloud
    cloud = whole.cloud
    assert expect["cloud_points"] == len(cloud) and expect["cloud_colors"] == (cloud.rgb is not None)
    assert expect["cloud_min"] == [round(float(x), 4) for x in cloud.xyz.min(axis=0)]
    assert expect["cloud_max"] == [round(float(x), 4) for x in cloud.xyz.max(axis=0)]
    ds_dir = tmp_path / "ds"
    shutil.copytree(tiled_demo, ds_dir, symlinks=True)
    t = open_store(ds_dir / "pointcloud.tiles").tiles[0]
    _damage_tile(ds_dir / "pointcloud.tiles", t, 0, np.asarray(t.hi) + 5.0)  # moved out of its tile
    capsys.readouterr()
    assert main(["info", str(ds_dir)]) == 0
    assert f"cloud points     {len(cloud):,}" in capsys.readouterr().out
    assert main(["validate", str(ds_dir), "--no-visibility"]) == 2


def test_a_tiled_build_logs_to_rerun_from_its_tiles(tiled_demo, tmp_path):
    """build-map --rerun on a store read by tiles: the cloud entity is the store's per-tile sample
    (all of it at the demo's size), each reference's visible points are store rows read by tile."""
    pytest.importorskip("rerun")
    from test_rerun_log import n_instances, read_rrd

    from limloc.rerun_log import RerunConfig

    rrd = tmp_path / "build.rrd"
    out = tmp_path / "map"
    assert main(["build-map", str(tiled_demo), str(out), "--quiet", "--cloud-access", "tiles",
                 "--max-keypoints", "300", "--rerun", str(rrd)]) == 0
    data = read_rrd(rrd)
    store = open_store(tiled_demo / "pointcloud.tiles")
    assert n_instances(data["/world/cloud"]["Points3D:positions"]) == len(store)
    cloud = load_dataset(tiled_demo).cloud
    stats = json.loads((out / "stats.json").read_text())
    ds = load_dataset(tiled_demo)
    from scipy.spatial import cKDTree

    for view in ds.references[:2]:
        pts = np.array(data[f"/world/refs/{view.name}/visible"]["Points3D:positions"][0])
        assert len(pts) == min(stats["images"][view.name]["visible_points"], RerunConfig().max_visible_points)
        dist, _ = cKDTree(view.pose.transform(cloud.xyz).astype(np.float32)).query(pts)
        assert dist.max() < 1e-4  # every logged point is a store point, in the camera's frame


def test_validate_reads_a_large_store_tile_by_tile(tiled_demo, tmp_path, monkeypatch):
    """Past the threshold validate checks a store as a tiled build reads it (each tile checked,
    duplicates per tile, frustums and visible sets by frustum reads): the report is the one of
    the whole read, and a damaged tile is an error naming its file."""
    from limloc.validate import validate_dataset

    ds_dir = tmp_path / "ds"
    shutil.copytree(tiled_demo, ds_dir, ignore=shutil.ignore_patterns("pointcloud.*"), symlinks=True)
    cloud = load_dataset(tiled_demo).cloud
    dup = np.r_[np.arange(len(cloud.xyz)), np.arange(0, len(cloud.xyz), 97)]  # some points twice
    write_chunks([("cloud", [(cloud.xyz[dup], cloud.rgb[dup])])], ds_dir / "pointcloud.tiles", 1.0)
    whole = validate_dataset(ds_dir, check_images=False)
    monkeypatch.setattr("limloc.tiled.TILED_MIN_POINTS", 1000)
    tiled = validate_dataset(ds_dir, check_images=False)
    assert whole.stats["cloud_access"] == "memory" and tiled.stats["cloud_access"] == "tiles"
    keys = ("cloud_points", "cloud_min", "cloud_max", "duplicate_points", "frustum_points", "visible_points")
    assert {k: tiled.stats[k] for k in keys} == {k: whole.stats[k] for k in keys}
    assert tiled.stats["duplicate_points"] == len(dup) - len(cloud.xyz)
    assert tiled.errors == whole.errors == [] and tiled.warnings == whole.warnings
    t = open_store(ds_dir / "pointcloud.tiles").tiles[-1]
    _damage_tile(ds_dir / "pointcloud.tiles", t, 0, np.nan)
    bad = validate_dataset(ds_dir, check_images=False, visibility=False)
    assert len(bad.errors) == 1 and f"{t.name}.xyz: points are NaN" in bad.errors[0]
