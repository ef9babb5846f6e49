"""This machine's cache of a cloud's spacing (limloc.cache): computed once per cloud, read back by
the next build the same to the bit, checked when read, bounded in size, and never a reason for a
build to fail or to differ."""

from __future__ import annotations

import json
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from limloc import cache
from limloc.build import build_map
from limloc.dataset import load_dataset
from limloc.errors import LimlocError
from limloc.stages import resolve_spacings
from limloc.tiled import TiledCloud, resolve_tiled
from limloc.virtual_image import VirtualImageConfig, estimate_local_spacing, estimate_spacing, local_spacing

from test_build_parallel import CONFIG, NAMES, assert_same_map
from test_tiled_build import _tiled_copy

LOCAL = VirtualImageConfig()
ONE = VirtualImageConfig(spacing_mode="cloud")


@pytest.fixture
def own_cache(tmp_path, monkeypatch):
    root = tmp_path / "cache"
    monkeypatch.setenv(cache.CACHE_ENV, str(root))
    monkeypatch.delenv(cache.CACHE_MAX_ENV, raising=False)
    return root


def cloud(n=4000, seed=0) -> np.ndarray:
    """A dense plane beside a sparse one: per-point spacings that differ."""
    rng = np.random.default_rng(seed)
    dense = np.c_[rng.uniform(0, 1, (n, 2)), rng.normal(0, 1e-3, n)]
    sparse = np.c_[rng.uniform(0, 4, (n // 8, 2)), 2 + rng.normal(0, 1e-3, n // 8)]
    return np.concatenate([dense, sparse])


def entries(root):
    d = root / cache.SPACING
    return sorted(p.name for p in d.iterdir() if not p.name.startswith(".")) if d.is_dir() else []


def spacings(xyz, vi=LOCAL):
    record = {}
    value, spacing = resolve_spacings(xyz, vi, record)
    return value, spacing, record["spacing_cached"]


def test_a_clouds_spacing_is_computed_once_and_read_back_to_the_bit(own_cache):
    xyz = cloud()
    value, spacing, cached = spacings(xyz)
    assert not cached and len(entries(own_cache)) == 1
    want_value, want = estimate_local_spacing(xyz)
    assert value == want_value
    np.testing.assert_array_equal(spacing, want)
    assert np.ptp(want) > 0  # the planes' spacings differ: the test compares something
    again_value, again, cached = spacings(xyz.copy())
    assert cached and again_value == value and again.dtype == np.float64
    np.testing.assert_array_equal(again, spacing)
    # One spacing for the cloud, and a given spacing per point: entries of their own.
    one, one_again, cached = spacings(xyz, ONE)
    assert not cached and one == one_again == estimate_spacing(xyz)
    assert spacings(xyz, ONE)[2]
    given = VirtualImageConfig(spacing=0.05)
    _, per_point, cached = spacings(xyz, given)
    assert not cached
    np.testing.assert_array_equal(per_point, local_spacing(xyz, 0.05))
    assert spacings(xyz, given)[2] and len(entries(own_cache)) == 3
    # A configured spacing used as it is has nothing to compute: no entry.
    assert spacings(xyz, VirtualImageConfig(spacing=0.05, spacing_mode="cloud")) == (0.05, 0.05, False)
    assert len(entries(own_cache)) == 3


def test_other_points_are_another_entry(own_cache):
    xyz = cloud()
    spacings(xyz)
    moved = xyz.copy()
    moved[7, 0] = np.nextafter(moved[7, 0], 1.0)
    assert not spacings(moved)[2]
    shuffled = xyz[::-1].copy()  # the same points in another order: other per-point rows
    _, spacing, cached = spacings(shuffled)
    assert not cached
    np.testing.assert_array_equal(spacing, estimate_local_spacing(shuffled)[1])
    assert len(entries(own_cache)) == 3


def test_a_change_of_the_code_is_another_key(tmp_path):
    src = tmp_path / "module.py"
    src.write_text("K = 8\n")
    module = types.SimpleNamespace(__file__=str(src))
    before = cache.code_stamp(module)
    src.write_text("K = 9\n")
    assert cache.code_stamp(module) != before


def test_the_spacing_key_follows_the_code_and_the_settings(own_cache, monkeypatch):
    key = cache.spacing_key("points x", None, "local")
    assert key == cache.spacing_key("points x", None, "local")
    assert len({key, cache.spacing_key("points y", None, "local"), cache.spacing_key("points x", 0.05, "local"),
                cache.spacing_key("points x", None, "cloud")}) == 4
    # Every module that computes or decodes a spacing is in the key's code stamp.
    from limloc import blockstats, rows, tiled, tiles, virtual_image

    seen = []
    monkeypatch.setattr(cache, "code_stamp", lambda *modules: seen.extend(modules) or "other code")
    assert cache.spacing_key("points x", None, "local") != key
    assert set(seen) == {blockstats, rows, tiled, tiles, virtual_image}


def test_an_entry_stored_twice_keeps_the_first(own_cache):
    def writer(text):
        return lambda d: (d / "a.txt").write_text(text)

    first = cache.store(cache.SPACING, "0" * 32, {"spacing": 0.01}, writer("first"))
    second = cache.store(cache.SPACING, "0" * 32, {"spacing": 0.02}, writer("second"))  # lost the rename
    assert first == second and (first / "a.txt").read_text() == "first"
    entry, meta = cache.lookup(cache.SPACING, "0" * 32)
    assert meta["spacing"] == 0.01 and entry == first
    assert [p.name for p in (own_cache / cache.SPACING).iterdir()] == ["0" * 32]  # no temporary left


def test_the_cache_touches_only_what_it_owns(own_cache, monkeypatch):
    import os

    # A cache root that is also a folder of the user's: their files look like nothing of the cache's.
    for rel in ("proj/.git/config", "photos/album/meta.json", "spacing/notes/meta.json", "spacing/.hidden/x",
                "viewer-not/a.txt"):
        (own_cache / rel).parent.mkdir(parents=True, exist_ok=True)
        (own_cache / rel).write_text("mine")
    old = 1e9  # long before any entry: first in line if they counted
    for d in ("proj/.git", "photos/album", "spacing/notes", "spacing/.hidden"):
        os.utime(own_cache / d, (old, old))
    os.utime(own_cache / "spacing/notes/meta.json", (old, old))
    mine = sorted(p.relative_to(own_cache).as_posix() for p in own_cache.rglob("*") if p.is_file())
    def left():
        return sorted(p.relative_to(own_cache).as_posix() for p in own_cache.rglob("*") if p.is_file())

    spacings(cloud(seed=1))
    assert len(cache.entries()) == 1
    with monkeypatch.context() as mp:
        mp.setenv(cache.CACHE_MAX_ENV, "1e-12")  # everything over the limit
        cache.evict()
    assert cache.entries() == [] and left() == mine
    spacings(cloud(seed=2))
    assert cache.clear()[0] == 1 and cache.entries() == [] and left() == mine


@pytest.mark.parametrize("damage", ["flipped byte", "truncated", "file gone", "meta gone", "meta garbage", "shape"])
def test_a_damaged_entry_is_computed_again(own_cache, damage):
    xyz = cloud()
    _, want, _ = spacings(xyz)
    (key,) = entries(own_cache)
    entry = own_cache / cache.SPACING / key
    f = entry / cache.SPACING_FILE
    if damage == "flipped byte":
        b = bytearray(f.read_bytes())
        b[-3] ^= 0x10
        f.write_bytes(bytes(b))
    elif damage == "truncated":
        f.write_bytes(f.read_bytes()[:-8])
    elif damage == "file gone":
        f.unlink()
    elif damage == "meta gone":
        (entry / cache.META).unlink()
    elif damage == "meta garbage":
        (entry / cache.META).write_text("{not json")
    else:  # a file of another length, with a digest that fits it
        np.save(f, want[:-1])
        meta = json.loads((entry / cache.META).read_text())
        meta["files"][cache.SPACING_FILE] = cache.file_sha256(f)
        (entry / cache.META).write_text(json.dumps(meta))
    _, spacing, cached = spacings(xyz.copy())
    assert not cached
    np.testing.assert_array_equal(spacing, want)
    assert spacings(xyz.copy())[2]  # stored again


def test_the_cache_keeps_within_its_limit(own_cache, monkeypatch):
    a, b = cloud(seed=1), cloud(seed=2)
    spacings(a)
    size = sum(p.stat().st_size for p in (own_cache / cache.SPACING).rglob("*") if p.is_file())
    monkeypatch.setenv(cache.CACHE_MAX_ENV, str(1.5 * size / 1e9))
    spacings(b)  # a is the least recently used: it goes
    assert len(entries(own_cache)) == 1
    assert spacings(b.copy())[2] and not spacings(a.copy())[2]
    monkeypatch.setenv(cache.CACHE_MAX_ENV, "0")  # off: nothing read, nothing written
    assert not spacings(a.copy())[2]
    c = cloud(seed=3)
    assert not spacings(c)[2] and not spacings(c)[2]


def test_an_entry_larger_than_the_limit_is_not_kept_and_pushes_nothing_out(own_cache, monkeypatch, capsys):
    a, big = cloud(n=400, seed=1), cloud(n=8000, seed=2)
    spacings(a)
    (kept,) = entries(own_cache)
    size = sum(p.stat().st_size for p in (own_cache / cache.SPACING).rglob("*") if p.is_file())
    monkeypatch.setenv(cache.CACHE_MAX_ENV, str(3 * size / 1e9))  # a's fits; big's per-point file does not
    monkeypatch.setattr(cache, "_WARNED", [])
    value, spacing, cached = spacings(big)
    assert not cached and value == estimate_local_spacing(big)[0]
    np.testing.assert_array_equal(spacing, local_spacing(big, value))
    assert entries(own_cache) == [kept] and spacings(a.copy())[2]
    err = capsys.readouterr().err
    assert "more than LIMLOC_CACHE_MAX_GB" in err and err.count("\n") == 1
    assert not spacings(big)[2] and capsys.readouterr().err == ""  # said once
    assert not [p for p in (own_cache / cache.SPACING).iterdir() if p.name.startswith(".")]  # nothing left over


def test_an_unwritable_cache_leaves_the_result_and_says_so(tmp_path, monkeypatch, capsys):
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    monkeypatch.setenv(cache.CACHE_ENV, str(blocked))
    monkeypatch.setattr(cache, "_WARNED", [])
    xyz = cloud()
    value, spacing, cached = spacings(xyz)
    assert not cached and value == estimate_local_spacing(xyz)[0]
    err = capsys.readouterr().err
    assert str(blocked) in err and "not used" in err and err.count("\n") == 1
    spacings(xyz)
    assert capsys.readouterr().err == ""  # said once


def test_a_cache_shared_read_only_is_read(own_cache, monkeypatch):
    xyz = cloud()
    value, spacing, _ = spacings(xyz)
    (key,) = entries(own_cache)

    def read_only(*args, **kwargs):  # what a read-only mount says (root ignores chmod)
        raise PermissionError(30, "Read-only file system")

    monkeypatch.setattr(cache.os, "utime", read_only)
    again_value, again, cached = spacings(xyz)
    assert cached and again_value == value and entries(own_cache) == [key]
    np.testing.assert_array_equal(again, spacing)


def test_a_bad_cache_limit_is_a_one_line_error(demo_dataset, tmp_path, monkeypatch):
    monkeypatch.setenv(cache.CACHE_MAX_ENV, "lots")
    with pytest.raises(LimlocError, match="LIMLOC_CACHE_MAX_GB"):
        cache.cache_limit()
    out = tmp_path / "map"
    run = subprocess.run([sys.executable, "-m", "limloc.cli", "build-map", str(demo_dataset), str(out), "--quiet"],
                         capture_output=True, text=True)
    assert run.returncode == 2
    assert run.stderr.strip().splitlines() == ["error: LIMLOC_CACHE_MAX_GB must be a number of gigabytes >= 0, "
                                               "got 'lots'"]
    assert not out.exists()


def test_a_build_from_the_cache_is_the_same_map(demo_dataset, own_cache, tmp_path):
    ds = load_dataset(demo_dataset)
    stats = [build_map(ds if i == 0 else load_dataset(demo_dataset), tmp_path / f"map{i}", CONFIG,
                       progress=False, names=NAMES) for i in range(2)]
    assert [s["run"]["spacing_cached"] for s in stats] == [False, True]
    assert stats[0]["virtual_image"] == stats[1]["virtual_image"]
    assert stats[0]["config"] == stats[1]["config"]
    assert_same_map(tmp_path / "map0", tmp_path / "map1")


def test_a_tiled_build_from_the_cache_is_the_same_map(demo_dataset, own_cache, tmp_path):
    ds_dir = _tiled_copy(demo_dataset, tmp_path / "ds", tile_size=1.0)
    stats = [build_map(load_dataset(ds_dir), tmp_path / f"map{i}", CONFIG, progress=False, names=NAMES,
                       workers=1 + i, tiled=True) for i in range(2)]
    assert [s["run"]["spacing_cached"] for s in stats] == [False, True]
    assert stats[0]["virtual_image"] == stats[1]["virtual_image"]
    assert_same_map(tmp_path / "map0", tmp_path / "map1")
    # The build's copy of the per-point file goes with its scratch; the entry stays.
    (key,) = entries(own_cache)
    entry = own_cache / cache.SPACING / key / cache.SPACING_FILE
    store = TiledCloud(ds_dir / "pointcloud.tiles")
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    record = {}
    _, path, _ = resolve_tiled(store, CONFIG, scratch, record)
    assert record["spacing_cached"]
    np.testing.assert_array_equal(np.load(path), np.load(entry))
    # Writing the build's file again (other values) makes a new file: the entry is not written through.
    want = np.load(entry)
    store.write_local_spacing(2 * stats[0]["config"]["virtual_image"]["spacing"], path)
    np.testing.assert_array_equal(np.load(entry), want)
    assert not np.array_equal(np.load(path), want)
    record = {}
    resolve_tiled(store, CONFIG, scratch, record)
    assert record["spacing_cached"]
    # Caching off: the same file, computed in the scratch, and no entry.
    off = tmp_path / "off"
    off.mkdir()
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(cache.CACHE_MAX_ENV, "0")
        record = {}
        _, off_path, _ = resolve_tiled(store, CONFIG, off, record)
    assert not record["spacing_cached"] and not Path(off_path).samefile(entry)
    np.testing.assert_array_equal(np.load(off_path), np.load(entry))
    # A tile file rewritten (even with the same points) is another store to the cache.
    tile = next((ds_dir / "pointcloud.tiles").glob("*.xyz"))
    tile.write_bytes(tile.read_bytes())
    record = {}
    resolve_tiled(TiledCloud(ds_dir / "pointcloud.tiles"), CONFIG, scratch, record)
    assert not record["spacing_cached"]


def test_the_cache_command_lists_and_clears(own_cache, capsys):
    from limloc.cli import main

    xyz = cloud()
    spacings(xyz)
    spacings(xyz, ONE)
    assert main(["cache", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    assert listing["root"] == str(own_cache) and len(listing["entries"]) == 2
    assert {e["meta"]["mode"] for e in listing["entries"]} == {"local", "cloud"}
    assert all(e["meta"]["points"] == len(xyz) and e["bytes"] > 0 for e in listing["entries"])
    assert main(["cache"]) == 0
    text = capsys.readouterr().out
    assert str(own_cache) in text and f"{len(xyz):,} points" in text
    assert main(["cache", "--clear"]) == 0
    assert "removed 2 entries" in capsys.readouterr().out
    assert entries(own_cache) == [] and not spacings(xyz)[2]
