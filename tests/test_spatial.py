"""The cloud index: indexed frustum culling returns exactly the brute-force result."""

from __future__ import annotations

import numpy as np
import pytest

from limloc.camera import Camera, Pose
from limloc.errors import LimlocError
from limloc.spatial import auto_cell_size, build_index, cell_points, frustum_cells, load_index, save_index
from limloc.synthetic import look_at
from limloc.visibility import VisibilityConfig, compute_visibility, frustum_cull

PINHOLE = Camera("PINHOLE", 160, 120, (120.0, 110.0, 80.0, 60.0))
FISHEYE = Camera("OPENCV_FISHEYE", 160, 120, (50.0, 50.0, 80.0, 60.0, 0.05, -0.01, 0.0, 0.0))
RADIAL = Camera("SIMPLE_RADIAL", 160, 120, (120.0, 80.0, 60.0, -0.1))


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(11)
    # Clumps and a uniform background: cells of very different fill.
    clumps = rng.normal(size=(20, 3)) * 3
    pts = [c + rng.normal(scale=0.3, size=(400, 3)) for c in clumps]
    pts.append(rng.uniform(-6, 6, size=(6000, 3)))
    return np.vstack(pts)


def _poses():
    return [
        Pose.identity(),
        look_at([0.5, -4.0, 1.0], [0.0, 0.0, 0.0]),
        look_at([5.0, 5.0, 5.0], [0.0, 0.0, 0.0]),
        look_at([0.0, 0.0, 0.0], [-1.0, 0.3, 0.2]),  # camera inside the cloud
    ]


@pytest.mark.parametrize("camera", [PINHOLE, FISHEYE, RADIAL], ids=["pinhole", "fisheye", "radial"])
@pytest.mark.parametrize("cell", [None, 0.37, 5.0])
def test_indexed_cull_equals_brute_force(cloud, camera, cell):
    index = build_index(cloud, cell)
    for pose in _poses():
        for margin, near, far in ((0.0, 1e-3, None), (4.0, 0.5, None), (2.0, 1e-3, 4.0)):
            a_idx, a_pts = frustum_cull(cloud, camera, pose, margin, near, far)
            b_idx, b_pts, b_uv = frustum_cull(cloud, camera, pose, margin, near, far, index=index, return_uv=True)
            np.testing.assert_array_equal(a_idx, b_idx)
            np.testing.assert_array_equal(a_pts, b_pts)
            np.testing.assert_array_equal(b_uv, camera.project(b_pts)[0])
            assert len(a_idx) > 0


def test_pinhole_cells_prune(cloud):
    index = build_index(cloud, 0.5)
    cells = frustum_cells(index, PINHOLE, look_at([0.5, -4.0, 1.0], [0.0, 0.0, 0.0]), 0.0)
    assert 0 < len(cells) < index.n_cells / 2
    np.testing.assert_array_equal(cells, np.sort(cells))


def test_index_layout(cloud):
    index = build_index(cloud, 0.8)
    assert index.starts[0] == 0 and index.starts[-1] == len(cloud) and index.n_cells == len(index.lo)
    np.testing.assert_array_equal(np.sort(index.order), np.arange(len(cloud)))
    for c in (0, index.n_cells // 2, index.n_cells - 1):
        p = cloud[index.order[index.starts[c]:index.starts[c + 1]]]
        np.testing.assert_array_equal(p.min(axis=0), index.lo[c])
        np.testing.assert_array_equal(p.max(axis=0), index.hi[c])
        assert np.all(np.diff(index.order[index.starts[c]:index.starts[c + 1]]) > 0)
    # Both gathering strategies (sort for few points, mask for many) give ascending indices.
    for cells in (np.array([3, 1]), np.arange(index.n_cells)):
        got = cell_points(index, np.sort(cells))
        want = np.sort(np.concatenate([index.order[index.starts[c]:index.starts[c + 1]] for c in cells]))
        np.testing.assert_array_equal(got, want)


def test_index_edge_cases():
    empty = build_index(np.zeros((0, 3)))
    assert empty.n_cells == 0
    assert frustum_cull(np.zeros((0, 3)), PINHOLE, Pose.identity(), index=empty)[0].shape == (0,)
    one = np.array([[0.0, 0.0, 2.0]])
    assert frustum_cull(one, PINHOLE, Pose.identity(), index=build_index(one))[0].tolist() == [0]
    flat = np.column_stack([np.linspace(-1, 1, 50), np.zeros(50), np.full(50, 3.0)])
    assert auto_cell_size(flat.min(0), flat.max(0), len(flat)) > 0
    np.testing.assert_array_equal(
        frustum_cull(flat, PINHOLE, Pose.identity(), index=build_index(flat))[0],
        frustum_cull(flat, PINHOLE, Pose.identity())[0],
    )


def test_index_of_another_cloud_raises(cloud):
    index = build_index(cloud)
    moved = cloud.copy()
    moved[5] += 0.1
    with pytest.raises(LimlocError, match="another cloud"):
        frustum_cull(moved, PINHOLE, Pose.identity(), index=index)
    with pytest.raises(LimlocError, match="another cloud"):
        compute_visibility(cloud[:-1], PINHOLE, Pose.identity(), VisibilityConfig(mode="none"), index=index)
    bad = cloud.copy()
    bad[3, 1] = np.nan
    with pytest.raises(LimlocError, match="NaN"):
        frustum_cull(bad, PINHOLE, Pose.identity(), index=index)
    with pytest.raises(LimlocError, match="cell_size"):
        build_index(cloud, 0.0)


def test_compute_visibility_with_index_matches_without(cloud):
    index = build_index(cloud)
    pose = look_at([0.5, -4.0, 1.0], [0.0, 0.0, 0.0])
    for mode in ("shell-hpr", "zbuffer"):
        cfg = VisibilityConfig(mode=mode)
        a = compute_visibility(cloud, PINHOLE, pose, cfg)
        b = compute_visibility(cloud, PINHOLE, pose, cfg, index=index)
        np.testing.assert_array_equal(a.frustum_idx, b.frustum_idx)
        np.testing.assert_array_equal(a.visible, b.visible)


def test_lazy_index_is_reused_and_rebuilt(monkeypatch, cloud):
    import limloc.visibility as visibility

    monkeypatch.setattr(visibility, "LAZY_INDEX_MIN_POINTS", 100)
    monkeypatch.setattr(visibility, "_INDEX_CACHE", {})
    xyz = cloud.copy()
    pose = look_at([0.5, -4.0, 1.0], [0.0, 0.0, 0.0])
    cfg = VisibilityConfig(mode="none")
    first = compute_visibility(xyz, PINHOLE, pose, cfg)
    (ref, index), = visibility._INDEX_CACHE.values()
    compute_visibility(xyz, PINHOLE, pose, cfg)
    assert next(iter(visibility._INDEX_CACHE.values()))[1] is index
    # Modified in place: the checksum differs, a new index is built, the cull stays exact.
    xyz[first.frustum_idx[0]] += 100.0
    again = compute_visibility(xyz, PINHOLE, pose, cfg)
    assert next(iter(visibility._INDEX_CACHE.values()))[1] is not index
    np.testing.assert_array_equal(again.frustum_idx, frustum_cull(xyz, PINHOLE, pose, cfg.frustum_margin_px)[0])
    del xyz, ref
    import gc

    gc.collect()
    assert visibility._INDEX_CACHE == {}


def test_saved_index_is_memory_mapped_and_culls_the_same(cloud, tmp_path):
    index = build_index(cloud, 0.37)
    loaded = load_index(save_index(index, tmp_path / "index"))
    assert isinstance(loaded.order, np.memmap) and loaded.cell_size == index.cell_size
    for name in ("order", "starts", "lo", "hi", "checksum"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(index, name))
    pose = look_at([0.5, -4.0, 1.0], [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(frustum_cull(cloud, PINHOLE, pose, index=loaded)[0], frustum_cull(cloud, PINHOLE, pose)[0])
    with pytest.raises(LimlocError, match="unreadable cloud index"):
        load_index(tmp_path / "missing")


def test_remembered_index_is_used_without_a_build(monkeypatch, cloud):
    import limloc.visibility as visibility

    monkeypatch.setattr(visibility, "LAZY_INDEX_MIN_POINTS", 100)
    monkeypatch.setattr(visibility, "_INDEX_CACHE", {})
    xyz = cloud.copy()
    index = build_index(xyz, 0.5)

    def no_build(*a, **k):
        raise AssertionError("index rebuilt")

    monkeypatch.setattr(visibility, "build_index", no_build)
    visibility.remember_index(xyz, index)
    pose = look_at([0.5, -4.0, 1.0], [0.0, 0.0, 0.0])
    got = compute_visibility(xyz, PINHOLE, pose)
    np.testing.assert_array_equal(got.visible_idx, compute_visibility(xyz, PINHOLE, pose, index=index).visible_idx)
    with pytest.raises(LimlocError, match="another cloud"):
        visibility.remember_index(xyz[:-1], index)


def test_stable_key_order_is_the_stable_argsort():
    """The packed value sort of the index's cell keys orders as a stable argsort (rows ascending
    within a key), and keys too large to pack go through the argsort itself."""
    from limloc.spatial import _stable_key_order

    rng = np.random.default_rng(4)
    for high in (1, 7, 10**6, 2**40, 2**61):
        key = rng.integers(0, high, 5000).astype(np.int64)
        order, ks = _stable_key_order(key)
        want = np.argsort(key, kind="stable")
        assert order.dtype == np.int64 and np.array_equal(order, want) and np.array_equal(ks, key[want])
    order, ks = _stable_key_order(np.zeros(0, np.int64))
    assert order.shape == ks.shape == (0,)
