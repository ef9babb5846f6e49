"""The generated city block (limloc.synthetic_city): exact geometry streamed into a tile store,
rendered references with exact depth, and a tiled build that is the map of the store read whole."""

from __future__ import annotations

import numpy as np
import pytest

from limloc.build import BuildConfig, build_map
from limloc.dataset import load_dataset
from limloc.features import FeatureConfig
from limloc.synthetic import load_scene
from limloc.synthetic_capture import surface_distance
from limloc.synthetic_city import city_cloud_chunks, city_poses, make_city_scene, write_city_dataset
from limloc.tiles import open_store

from test_build_parallel import assert_same_map


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    out = tmp_path_factory.mktemp("city") / "ds"
    return write_city_dataset(out, points=None, spacing=0.12, blocks=(2, 1), camera_blocks=(1, 1), step_m=12.0,
                              max_references=6, tile_size=10.0)


def test_the_city_cloud_lies_on_its_surfaces_and_nowhere_inside(city):
    scene = load_scene(city / "scene.json")
    store = open_store(city / "pointcloud.tiles")
    xyz = store.read_all().xyz
    assert len(store.tiles) > 10 and store.colors
    sample = xyz[np.random.default_rng(0).choice(len(xyz), 20000, replace=False)]
    assert surface_distance(scene, sample).max() < 1e-9
    inside = np.zeros(len(sample), int)
    for box in scene.boxes:
        inside += box.contains(sample, eps=-1e-6)  # strictly inside a box: never a LiDAR return
    assert inside.max() == 0
    # One sample per 12 cm cell of the visible surfaces: the density asked for.
    area = sum(s.area for s in scene.surfaces if s.sampled)
    assert 0.6 < len(xyz) * 0.12**2 / area < 1.0


def test_the_city_cloud_streams_in_bounded_chunks_deterministically():
    scene = make_city_scene((1, 1), seed=2)
    a = list(city_cloud_chunks(scene, 0.2, seed=4, chunk=20000, colors=False))
    b = list(city_cloud_chunks(scene, 0.2, seed=4, chunk=20000, colors=False))
    assert len(a) > 5 and all(len(x) < 20000 + (10 / 0.2) ** 2 for x, _ in a)
    assert all(np.array_equal(x, y) for (x, _), (y, _) in zip(a, b)) and all(c is None for _, c in a)
    other = next(city_cloud_chunks(scene, 0.2, seed=5, chunk=20000, colors=False))[0]
    assert not np.array_equal(other[:100], a[0][0][:100])
    # Another scene seed: other building heights, another cloud.
    taller = sum(len(x) for x, _ in city_cloud_chunks(make_city_scene((1, 1), seed=3), 0.2, seed=4, colors=False))
    assert taller != sum(len(x) for x, _ in a)


def test_the_trajectory_drives_the_camera_blocks_streets():
    refs, queries = city_poses(step_m=4.0, blocks=(2, 2))
    centres = np.array([p.center for p in refs])
    assert len(refs) > 100 and len(queries) > 5
    assert np.allclose(centres[:, 2], 2.2)
    # On street centre lines: x or y at S/2 + i (B + S).
    on = lambda c: np.isclose((c - 7.0) % 54.0, 0.0) | np.isclose((c - 7.0) % 54.0, 54.0)  # noqa: E731
    assert (on(centres[:, 0]) | on(centres[:, 1])).all()


def test_a_tiled_city_build_is_the_map_of_the_whole_store(city, tmp_path):
    ds = load_dataset(city)
    config = BuildConfig(features=FeatureConfig(max_keypoints=400))
    names = [v.name for v in ds.references][:4]
    tiled = build_map(ds, tmp_path / "tiled", config, progress=False, names=names, tiled=True)
    whole = build_map(ds, tmp_path / "whole", config, progress=False, names=names, tiled=False)
    assert tiled["cloud_access"] == "tiles" and whole["cloud_access"] == "memory"
    assert_same_map(tmp_path / "whole", tmp_path / "tiled")
    assert tiled["virtual_image"] == whole["virtual_image"]
    # Exact geometry: the lifted keypoints lie on the surfaces the depth maps saw.
    assert tiled["totals"]["lift_ratio"] > 0.9
    assert tiled["lift_error_m"]["median"] < 0.03
    fr = [im["frustum_points"] for im in tiled["images"].values()]
    assert max(fr) < 0.7 * len(open_store(city / "pointcloud.tiles"))
