"""Tile stores (limloc.tiles, ``limloc tile``): the clouds' points cut into tiles on disk, read back
as the dataset's cloud by every command, and refused with one line naming the file when damaged."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from limloc.camera import Pose
from limloc.cli import main
from limloc.cloud import load_cloud, save_cloud
from limloc.errors import LimlocError
from limloc.tiles import open_store, tile_keys, write_store


def _sorted(xyz: np.ndarray, rgb: np.ndarray | None = None):
    order = np.lexsort(xyz.T)
    return xyz[order], (rgb[order] if rgb is not None else None)


def _write_las(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """A LAS 1.4 file of the points with 16-bit colours; returns the coordinates as it stores them."""
    import laspy

    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales = [1e-4] * 3
    header.offsets = xyz.min(axis=0)
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.red, las.green, las.blue = (rgb.astype(np.uint16) * 256).T
    las.write(str(path))
    return load_cloud(path).xyz


def test_a_store_holds_every_point_of_its_clouds_in_its_tiles(demo_dataset, tmp_path, monkeypatch, capsys):
    demo = load_cloud(demo_dataset / "pointcloud.ply")
    half = len(demo) // 2
    save_cloud(tmp_path / "a.ply", demo.xyz[:half], demo.rgb[:half])
    las_xyz = _write_las(tmp_path / "b.las", demo.xyz[half:], demo.rgb[half:])
    # LAS is read in chunks: small ones here, so that tiles are appended to several times.
    monkeypatch.setattr("limloc.tiles.CHUNK_POINTS", 50_000)
    out = tmp_path / "cloud.tiles"
    assert main(["tile", str(tmp_path / "a.ply"), str(tmp_path / "b.las"), str(out), "--tile-size", "2",
                 "--quiet"]) == 0
    assert "points in" in capsys.readouterr().out
    store = open_store(out)
    assert store.points == len(demo) and store.colors and len(store.tiles) > 4
    assert store.spacing == pytest.approx(0.012, rel=0.1)
    starts = [t.start for t in store.tiles]
    assert starts == sorted(starts) and starts[0] == 0
    for t in store.tiles:
        p = np.asarray(store.xyz(t))
        assert (tile_keys(p, 2.0) == t.key).all()
        assert np.array_equal(p.min(axis=0), t.lo) and np.array_equal(p.max(axis=0), t.hi)
    got = store.read_all()
    want_xyz = np.vstack([demo.xyz[:half], las_xyz])
    want_rgb = np.vstack([demo.rgb[:half], demo.rgb[half:]])
    gx, gc = _sorted(got.xyz, got.rgb)
    wx, wc = _sorted(want_xyz, want_rgb)
    assert np.array_equal(gx, wx) and np.array_equal(gc, wc)
    # One chunk or many: the same store.
    monkeypatch.setattr("limloc.tiles.CHUNK_POINTS", 10_000_000)
    write_store([tmp_path / "a.ply", tmp_path / "b.las"], tmp_path / "one.tiles", 2.0)
    assert np.array_equal(load_cloud(tmp_path / "one.tiles").xyz, got.xyz)


def test_a_cloud_without_colours_makes_a_store_without(demo_dataset, tmp_path):
    demo = load_cloud(demo_dataset / "pointcloud.ply")
    save_cloud(tmp_path / "a.ply", demo.xyz[:1000], demo.rgb[:1000])
    save_cloud(tmp_path / "b.ply", demo.xyz[1000:2000])
    index = write_store([tmp_path / "a.ply", tmp_path / "b.ply"], tmp_path / "s.tiles", 1.0)
    assert index["colors"] is False and index["points"] == 2000
    assert not list((tmp_path / "s.tiles").glob("*.rgb")) and load_cloud(tmp_path / "s.tiles").rgb is None


def test_an_e57_file_tiles_its_placed_scans(tmp_path):
    from limloc.importers.e57 import read_scans
    from limloc.synthetic_capture import write_e57

    rng = np.random.default_rng(0)
    scans = [(rng.uniform(-3, 3, (5000, 3)), rng.integers(0, 255, (5000, 3)).astype(np.uint8),
              Pose(np.eye(3), [1.0 * i, 0.0, 0.0])) for i in range(2)]
    path = write_e57(tmp_path / "scans.e57", scans, [])
    store = write_store([path], tmp_path / "s.tiles", 1.5)
    placed = [p for p, _ in read_scans(path)]
    assert store["points"] == 10_000
    # Scan 1 is placed by its pose: it is not scan 0's points again.
    assert not np.allclose(placed[0], placed[1])
    got, _ = _sorted(load_cloud(tmp_path / "s.tiles").xyz)
    want, _ = _sorted(np.vstack(placed))
    assert np.array_equal(got, want)


def _points(sfm: Path) -> dict:
    rec = pycolmap.Reconstruction(str(sfm))
    return {tuple(sorted((e.image_id, e.point2D_idx) for e in p.track.elements)): p.xyz
            for p in rec.points3D.values()}


def test_a_tiled_dataset_is_the_dataset_of_its_cloud(pristine, tmp_path, capsys):
    """Every command reads DATASET/pointcloud.tiles as the dataset's cloud: the map built from it
    is the map of that cloud written as a PLY (in the store's order), point for point."""
    tiled = Path(shutil.copytree(pristine, tmp_path / "tiled"))
    assert main(["tile", str(tiled / "pointcloud.ply"), str(tiled / "pointcloud.tiles"), "--tile-size", "1",
                 "--quiet"]) == 0
    (tiled / "pointcloud.ply").unlink()
    plain = Path(shutil.copytree(pristine, tmp_path / "plain"))
    cloud = load_cloud(tiled / "pointcloud.tiles")
    save_cloud(plain / "pointcloud.ply", cloud.xyz, cloud.rgb)
    capsys.readouterr()
    assert main(["info", str(tiled)]) == 0
    info = capsys.readouterr().out
    assert "cloud tiles" in info and f"cloud points     {len(cloud):,}" in info
    assert main(["validate", str(tiled), "--no-visibility"]) == 0
    maps = {}
    for key, ds in (("tiled", tiled), ("plain", plain)):
        maps[key] = tmp_path / f"map_{key}"
        assert main(["build-map", str(ds), str(maps[key]), "--quiet", "--max-keypoints", "300"]) == 0
    a, b = _points(maps["tiled"] / "sfm"), _points(maps["plain"] / "sfm")
    assert set(a) == set(b) and len(a) > 100
    assert all(np.array_equal(a[k], b[k]) for k in a)
    sa, sb = (json.loads((maps[k] / "stats.json").read_text()) for k in ("tiled", "plain"))
    drop = ("seconds", "timings")
    assert ({n: {k: v for k, v in e.items() if k not in drop} for n, e in sa["images"].items()}
            == {n: {k: v for k, v in e.items() if k not in drop} for n, e in sb["images"].items()})


@pytest.mark.parametrize("case, expect", [
    ("missing", "point cloud file not found"),
    ("suffix", "unsupported cloud format"),
    ("garbage", "not a PLY file"),
    ("tile-size", "--tile-size must be finite and > 0"),
    ("exists", "output exists"),
])
def test_tile_refuses_bad_input_with_one_line(demo_dataset, tmp_path, capfd, case, expect):
    good = demo_dataset / "pointcloud.ply"
    out = tmp_path / "s.tiles"
    args = {"missing": [str(tmp_path / "nope.ply")], "suffix": [str(tmp_path / "c.xyz")],
            "garbage": [str(tmp_path / "g.ply")], "tile-size": [str(good)], "exists": [str(good)]}[case]
    (tmp_path / "c.xyz").write_text("1 2 3\n")
    (tmp_path / "g.ply").write_bytes(b"\x00\x01 not a ply")
    extra = ["--tile-size", "0"] if case == "tile-size" else []
    if case == "exists":
        out.mkdir()
    before = {p.name for p in tmp_path.iterdir()}
    rc = main(["tile", str(good), *args, str(out), "--quiet", *extra] if case != "tile-size"
              else ["tile", *args, str(out), "--quiet", *extra])
    err = [ln for ln in capfd.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ") and expect in err[0], err
    assert {p.name for p in tmp_path.iterdir()} == before  # nothing written, no partial store left
    if case != "exists":
        assert not out.exists()


def test_chunks_stream_into_tiles_far_apart_or_not(tmp_path):
    from limloc.tiles import write_chunks

    rng = np.random.default_rng(1)
    near = rng.uniform(0, 50, (3000, 3))
    far = np.array([[1.0e9, -2.0e9, 3.0e8]])  # a tile range no single int64 key spans at 0.5 m
    chunks = [(near[:1000], None), (near[1000:], None), (far, None)]
    index = write_chunks([("generated", iter(chunks))], tmp_path / "s.tiles", 0.5)
    assert index["sources"] == ["generated"] and index["points"] == 3001 and index["points_per_s"] > 0
    got, _ = _sorted(load_cloud(tmp_path / "s.tiles").xyz)
    want, _ = _sorted(np.vstack([near, far]))
    assert np.array_equal(got, want)
    with pytest.raises(LimlocError, match="NaN or infinite"):
        write_chunks([("bad", iter([(np.array([[0.0, np.nan, 1.0]]), None)]))], tmp_path / "bad.tiles", 1.0)
    assert not (tmp_path / "bad.tiles").exists()


@pytest.mark.parametrize("spread", [3.0, 60.0, 1.0e9])  # 16-bit keys, 64-bit keys, keys no integer spans
def test_points_group_by_tile_stably_in_key_order(spread):
    from limloc.tiles import _group_by_tile

    rng = np.random.default_rng(2)
    xyz = rng.uniform(-spread, spread, (5000, 3))
    order, first, keys = _group_by_tile(tile_keys(xyz, 0.5))
    want = tile_keys(xyz, 0.5)
    assert sorted(order.tolist()) == list(range(len(xyz)))
    assert [tuple(k) for k in keys] == sorted({tuple(k) for k in want.tolist()})
    ends = np.r_[first[1:], len(xyz)]
    for a, b, key in zip(first, ends, keys):
        rows = order[a:b]
        assert (want[rows] == key).all() and (np.diff(rows) > 0).all()  # a tile keeps the input's order


def test_tile_files_append_in_order_past_the_open_file_cap(tmp_path):
    from limloc.tiles import _Appenders

    files = _Appenders(tmp_path, cap=2)
    for i in range(12):
        files.write(f"{i % 5}.bin", bytes([i]))
        assert len(files.files) <= 2
    files.close()
    assert not files.files
    for j in range(5):
        assert (tmp_path / f"{j}.bin").read_bytes() == bytes(range(j, 12, 5))
