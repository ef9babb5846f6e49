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


def _write_binary_pcd(path: Path, xyz: np.ndarray, rgb: np.ndarray | None = None) -> None:
    """A binary PCD of float64 coordinates (and packed rgb): a survey's export far from the origin."""
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")] + ([("rgb", "<u4")] if rgb is not None else [])
    rows = np.empty(len(xyz), fields)
    rows["x"], rows["y"], rows["z"] = xyz.T
    extra = ""
    if rgb is not None:
        c = rgb.astype(np.uint32)
        rows["rgb"] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
        extra = " rgb"
    n = len(xyz)
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z{extra}\nSIZE 8 8 8{' 4' if extra else ''}\n"
            f"TYPE F F F{' F' if extra else ''}\nCOUNT 1 1 1{' 1' if extra else ''}\nWIDTH {n}\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    with open(path, "wb") as f:
        f.write(head.encode())
        rows.tofile(f)


def test_a_binary_pcd_of_doubles_reads_its_coordinates_exactly(tmp_path, capfd):
    rng = np.random.default_rng(4)
    xyz = rng.uniform(0, 30, (500, 3)) + [512345.678, 4012345.123, 41.5]
    rgb = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    _write_binary_pcd(tmp_path / "a.pcd", xyz, rgb)
    _write_binary_pcd(tmp_path / "b.pcd", xyz)
    a, b = load_cloud(tmp_path / "a.pcd"), load_cloud(tmp_path / "b.pcd")
    assert np.array_equal(a.xyz, xyz) and np.array_equal(a.rgb, rgb)
    assert np.array_equal(b.xyz, xyz) and b.rgb is None
    assert main(["tile", str(tmp_path / "a.pcd"), str(tmp_path / "a.tiles"), "--quiet"]) == 0
    got = load_cloud(tmp_path / "a.tiles")
    gx, gc = _sorted(got.xyz, got.rgb)
    wx, wc = _sorted(xyz, rgb)
    assert np.array_equal(gx, wx) and np.array_equal(gc, wc)
    # A damaged one is one line naming the file (Open3D's own warnings silenced).
    (tmp_path / "bad.pcd").write_bytes((tmp_path / "b.pcd").read_bytes()[:400])
    capfd.readouterr()
    assert main(["tile", str(tmp_path / "bad.pcd"), str(tmp_path / "bad.tiles"), "--quiet"]) == 2
    err = [ln for ln in capfd.readouterr().err.splitlines() if ln.strip()]
    assert err == [f"error: {tmp_path / 'bad.pcd'}: unreadable PCD file"]


def test_tile_overwrite_replaces_a_store_and_nothing_else(demo_dataset, tmp_path, capfd):
    good = str(demo_dataset / "pointcloud.ply")
    store = tmp_path / "s.tiles"
    assert main(["tile", good, str(store), "--quiet", "--tile-size", "2"]) == 0
    assert main(["tile", good, str(store), "--quiet", "--overwrite"]) == 0
    assert json.loads((store / "index.json").read_text())["tile_size"] == 20.0
    # A dataset given as the output by mistake: refused, every file kept.
    ds = Path(shutil.copytree(demo_dataset, tmp_path / "ds"))
    before = sorted(p.relative_to(ds) for p in ds.rglob("*"))
    capfd.readouterr()
    assert main(["tile", good, str(ds), "--quiet", "--overwrite"]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert err == [f"error: {ds}: not a tile store (no index.json), not replaced"]
    assert sorted(p.relative_to(ds) for p in ds.rglob("*")) == before
    # A file in the way: refused before any work.
    (tmp_path / "f.tiles").write_text("x")
    assert main(["tile", good, str(tmp_path / "f.tiles"), "--quiet", "--overwrite"]) == 2
    assert "is not a directory, not replaced" in capfd.readouterr().err
    assert (tmp_path / "f.tiles").read_text() == "x"


def test_tile_checks_every_input_before_reading_any(demo_dataset, tmp_path, capfd):
    good = str(demo_dataset / "pointcloud.ply")
    (tmp_path / "somedir").mkdir()
    cases = {"nope.laz": "point cloud file not found", "somedir": "a directory, neither a cloud file nor a tile store",
             "c.xyz": "unsupported cloud format"}
    (tmp_path / "c.xyz").write_text("1 2 3\n")
    for name, expect in cases.items():
        out = tmp_path / "new" / "deep" / "x.tiles"
        # Progress on: the first input's line would show if it were read before the last was checked.
        rc = main(["tile", good, str(tmp_path / name), str(out)])
        err = [ln for ln in capfd.readouterr().err.splitlines() if ln.strip()]
        assert rc == 2 and len(err) == 1 and err[0].startswith(f"error: {tmp_path / name}: ") and expect in err[0], err
        assert not (tmp_path / "new").exists()
    # A failure while reading leaves no parent it created either.
    (tmp_path / "g.ply").write_bytes(b"\x00 not a ply")
    assert main(["tile", good, str(tmp_path / "g.ply"), str(tmp_path / "new" / "deep" / "x.tiles"), "--quiet"]) == 2
    assert not (tmp_path / "new").exists()
    # A tile size too small for the coordinates' keys.
    assert main(["tile", good, str(tmp_path / "t.tiles"), "--quiet", "--tile-size", "1e-300"]) == 2
    assert "is too small for coordinates" in capfd.readouterr().err
    assert not (tmp_path / "t.tiles").exists()


def test_a_store_retiles_at_another_size(demo_dataset, tmp_path):
    good = str(demo_dataset / "pointcloud.ply")
    assert main(["tile", good, str(tmp_path / "a.tiles"), "--quiet", "--tile-size", "0.5"]) == 0
    assert main(["tile", str(tmp_path / "a.tiles"), str(tmp_path / "b.tiles"), "--quiet", "--tile-size", "2"]) == 0
    assert main(["tile", good, str(tmp_path / "c.tiles"), "--quiet", "--tile-size", "2"]) == 0
    b, c = open_store(tmp_path / "b.tiles"), open_store(tmp_path / "c.tiles")
    assert [(t.key, t.count) for t in b.tiles] == [(t.key, t.count) for t in c.tiles]
    bx, bc = _sorted(b.read_all().xyz, b.read_all().rgb)
    cx, cc = _sorted(c.read_all().xyz, c.read_all().rgb)
    assert np.array_equal(bx, cx) and np.array_equal(bc, cc)


def test_tile_holds_its_output_lock(demo_dataset, tmp_path, capfd):
    from limloc.atomic import output_lock

    out = tmp_path / "s.tiles"
    with output_lock(out):
        assert main(["tile", str(demo_dataset / "pointcloud.ply"), str(out), "--quiet"]) == 2
    assert "is being written by pid" in capfd.readouterr().err
    assert not out.exists()


def test_a_las_files_colour_depth_is_decided_for_the_whole_file(tmp_path):
    """16-bit colours whose last chunk happens to be dark (every value <= 255) stay 16-bit there:
    read in chunks (the store) as read whole (a dataset's pointcloud.las)."""
    import laspy

    from limloc.tiles import iter_points

    rng = np.random.default_rng(5)
    xyz = rng.uniform(0, 10, (3000, 3))
    c16 = rng.integers(256, 65536, (3000, 3)).astype(np.uint16)
    c16[2000:] = rng.integers(1, 256, (1000, 3))  # dark: 16-bit values below 256
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales, header.offsets = [1e-4] * 3, [0.0] * 3
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz.T
    las.red, las.green, las.blue = c16.T
    las.write(str(tmp_path / "a.las"))
    whole = load_cloud(tmp_path / "a.las").rgb
    chunks = np.vstack([rgb for _, rgb in iter_points(tmp_path / "a.las", chunk=1000)])
    assert np.array_equal(chunks, whole)
    assert np.array_equal(whole, (c16 // 256).astype(np.uint8))
    # 8-bit values in the 16-bit fields (some writers) are taken as they are, whole or by chunks.
    las.red, las.green, las.blue = (c16 % 256).T
    las.write(str(tmp_path / "b.las"))
    chunks = np.vstack([rgb for _, rgb in iter_points(tmp_path / "b.las", chunk=1000)])
    assert np.array_equal(chunks, (c16 % 256).astype(np.uint8))
    assert np.array_equal(load_cloud(tmp_path / "b.las").rgb, chunks)


def test_a_surveys_colour_depth_is_decided_over_its_files(tmp_path):
    """A 16-bit survey cut into LAS tiles, one of them dark (every value <= 255, e.g. a night
    street): tiled together, the dark one is 16-bit too (its colours near black), not taken for an
    8-bit file; an 8-bit survey (8-bit values in the 16-bit fields) stays as it is."""
    import laspy

    rng = np.random.default_rng(8)

    def write(path, xyz, c):
        header = laspy.LasHeader(point_format=7, version="1.4")
        header.scales, header.offsets = [1e-4] * 3, [0.0] * 3
        las = laspy.LasData(header)
        las.x, las.y, las.z = xyz.T
        las.red, las.green, las.blue = c.T
        las.write(str(path))

    bright = rng.integers(256, 65536, (500, 3)).astype(np.uint16)
    dark = rng.integers(0, 256, (400, 3)).astype(np.uint16)
    xa, xb = rng.uniform(0, 4, (500, 3)), rng.uniform(0, 4, (400, 3)) + [10.0, 0, 0]
    write(tmp_path / "a.las", xa, bright)
    write(tmp_path / "b.las", xb, dark)
    write_store([tmp_path / "a.las", tmp_path / "b.las"], tmp_path / "s.tiles", 20.0)
    whole = open_store(tmp_path / "s.tiles").read_all()
    far = whole.xyz[:, 0] >= 10.0
    got = whole.rgb[far][np.lexsort(whole.xyz[far].T)]
    want = (dark // 256).astype(np.uint8)[np.lexsort(load_cloud(tmp_path / "b.las").xyz.T)]
    np.testing.assert_array_equal(got, want)
    assert got.max() == 0  # 16-bit values below 256 are near black
    # Alone, the dark file decides for itself: 8-bit values.
    alone = write_store([tmp_path / "b.las"], tmp_path / "b.tiles", 20.0)
    assert alone["points"] == 400 and open_store(tmp_path / "b.tiles").read_all().rgb.max() > 200
    # An 8-bit survey: every file's values as they are.
    write(tmp_path / "c.las", xa, bright % 256)
    write_store([tmp_path / "c.las", tmp_path / "b.las"], tmp_path / "c.tiles", 20.0)
    eight = open_store(tmp_path / "c.tiles").read_all()
    assert eight.rgb[eight.xyz[:, 0] >= 10.0].max() == dark.max()


def test_an_ascii_pcd_must_hold_the_points_its_header_says(tmp_path):
    xyz = np.random.default_rng(6).uniform(0, 5, (10, 3))
    head = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA ascii\n")
    rows = [f"{a:.9f} {b:.9f} {c:.9f}\n" for a, b, c in xyz]
    (tmp_path / "ok.pcd").write_text(head.format(n=10) + "".join(rows))
    np.testing.assert_allclose(load_cloud(tmp_path / "ok.pcd").xyz, xyz, rtol=1e-6)  # SIZE 4: float32 values
    (tmp_path / "empty.pcd").write_text(head.format(n=0))
    assert len(load_cloud(tmp_path / "empty.pcd", min_points=0).xyz) == 0
    # Open3D fills a short body with uninitialised memory and reads a word as 0: refused here.
    cases = {"short": head.format(n=10) + "".join(rows[:6]), "header-only": head.format(n=4),
             "word": head.format(n=10) + "".join(rows[:-1]) + "1.0 abc 2.0\n",
             "ragged": head.format(n=10) + "".join(rows[:-1]) + "1.0 2.0\n"}
    for name, text in cases.items():
        (tmp_path / f"{name}.pcd").write_text(text)
        with pytest.raises(LimlocError, match=f"{name}.pcd: (truncated or )?malformed PCD file"):
            load_cloud(tmp_path / f"{name}.pcd")


def test_tiling_a_datasets_cloud_says_to_remove_the_other(demo_dataset, tmp_path, capfd):
    ds = Path(shutil.copytree(demo_dataset, tmp_path / "ds"))
    capfd.readouterr()
    assert main(["tile", str(ds / "pointcloud.ply"), str(ds / "pointcloud.tiles"), "--quiet"]) == 0
    err = capfd.readouterr().err
    assert f"note: {ds} also holds pointcloud.ply: remove it" in err
    assert main(["info", str(ds)]) == 2
    assert "several clouds (pointcloud.ply, pointcloud.tiles): keep one" in capfd.readouterr().err
    (ds / "pointcloud.ply").unlink()
    assert main(["info", str(ds)]) == 0
    # A linked store (a refined dataset links its source's cloud) is replaced, its target kept.
    (tmp_path / "link.tiles").symlink_to(ds / "pointcloud.tiles")
    assert main(["tile", str(demo_dataset / "pointcloud.ply"), str(tmp_path / "link.tiles"), "--quiet",
                 "--overwrite", "--tile-size", "3"]) == 0
    assert not (tmp_path / "link.tiles").is_symlink() and open_store(tmp_path / "link.tiles").tile_size == 3.0
    assert open_store(ds / "pointcloud.tiles").tile_size == 20.0


def test_a_store_index_with_numbers_a_float_cannot_hold_is_refused(demo_dataset, tmp_path):
    write_store([demo_dataset / "pointcloud.ply"], tmp_path / "s.tiles", tile_size=2.0)
    edits = {"spacing": lambda d: d.update(spacing=10**400), "tile_size": lambda d: d.update(tile_size=10**400),
             "lo": lambda d: d["tiles"][0]["lo"].__setitem__(0, 10**400),
             "hi below lo": lambda d: d["tiles"][0].update(hi=[v - 1 for v in d["tiles"][0]["lo"]]),
             "key": lambda d: d["tiles"][0].update(key=[0.5, 0, 0])}
    for name, edit in edits.items():
        s = Path(shutil.copytree(tmp_path / "s.tiles", tmp_path / f"{name}.tiles"))
        index = json.loads((s / "index.json").read_text())
        edit(index)
        (s / "index.json").write_text(json.dumps(index))
        with pytest.raises(LimlocError, match="index.json: "):
            open_store(s)
