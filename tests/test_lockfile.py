"""scripts/lockfile.py: the venv checked against the pins (what `make test` runs first)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lockfile():
    spec = importlib.util.spec_from_file_location("lockfile", REPO / "scripts" / "lockfile.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_freeze_round_trips_and_check_finds_each_difference(lockfile, tmp_path):
    lock = tmp_path / "lock.txt"
    lock.write_text(lockfile.freeze([]))
    pins = lockfile.read_lock(lock)
    assert pins["numpy"] and "limloc" not in pins and "setuptools" not in pins
    assert lockfile.check([lock]) == []
    # One version moved, one pin missing, one pin for a package not installed.
    moved = dict(pins, numpy="0.0.1")
    del moved["pytest"]
    moved["not-a-real-package"] = "1.0"
    lock.write_text("# comment\n" + "".join(f"{n}=={v}\n" for n, v in moved.items()))
    problems = lockfile.check([lock])
    assert f"numpy: locked 0.0.1, installed {pins['numpy']}" in problems
    assert f"pytest: installed {pins['pytest']}, not in the lock" in problems
    assert "not-a-real-package: locked 1.0, not installed" in problems
    assert len(problems) == 3


def test_repository_locks_parse_and_agree(lockfile):
    base = lockfile.read_lock(REPO / "constraints.txt")
    learned = lockfile.read_lock(REPO / "constraints-learned.txt")
    assert {"numpy", "pycolmap", "hypothesis", "open3d", "pip"} <= set(base)
    assert learned["torch"].endswith("+cpu") and not set(base) & (set(learned) - {"setuptools"})


def test_bad_lines_are_named(lockfile, tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("numpy>=2\n")
    with pytest.raises(SystemExit, match=r"bad.txt:1: not a 'name==version' pin"):
        lockfile.read_lock(bad)
    assert lockfile.canonical("Foo_Bar.baz") == "foo-bar-baz"
