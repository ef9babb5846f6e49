"""Shared fixtures for tests on the real 7-Scenes data.

Fixtures (session-scoped, stable for other integration tests):

``realdata_raw`` -> Path
    The raw 7-Scenes redkitchen folder (frame-XXXXXX.{color.jpg,depth.png,pose.txt},
    camera-intrinsics.txt). Taken from ``$LIMLOC_REALDATA``, default
    ``<repo>/../shared/data/7scenes-redkitchen``. Tests using it are skipped with
    "7-Scenes data not found at <path> (set LIMLOC_REALDATA)" when it is absent.

``realdata_dataset`` -> Path
    That folder imported once with ``limloc import rgbd`` and default options
    (``RgbdImportConfig()``: 50 queries, 113 references, 5 mm TSDF cloud (~1.9M points) fused from the 450
    non-query frames, depth ground truth for all). Cached in ``$LIMLOC_CACHE``, default
    ``<repo>/out/cache/7scenes-redkitchen``, and reused while its ``import.json``
    records the same source and options and it loads with ``load_dataset``; otherwise it is
    re-imported (about a minute). A file lock keeps parallel test runs from importing at once.
    Treat the dataset as read-only.

Mark tests that use them with ``@pytest.mark.realdata``.
"""

from __future__ import annotations

import fcntl
import json
import os
import warnings
from dataclasses import asdict
from pathlib import Path

import pytest

from limloc.dataset import load_dataset
from limloc.errors import LimlocError
from limloc.importers import RgbdImportConfig, import_rgbd

REPO = Path(__file__).resolve().parents[2]
DEFAULT_REALDATA = REPO.parent / "shared" / "data" / "7scenes-redkitchen"
DEFAULT_CACHE = REPO / "out" / "cache" / "7scenes-redkitchen"


def realdata_path() -> Path:
    return Path(os.environ.get("LIMLOC_REALDATA", DEFAULT_REALDATA))


def cache_path() -> Path:
    return Path(os.environ.get("LIMLOC_CACHE", DEFAULT_CACHE))


def _cache_is_current(cache: Path, raw: Path, config: RgbdImportConfig) -> bool:
    try:
        meta = json.loads((cache / "import.json").read_text())
        load_dataset(cache)
    except (OSError, ValueError, LimlocError):
        return False
    return (
        meta.get("importer") == "rgbd"
        and meta.get("source") == str(raw.resolve())
        and meta.get("options") == asdict(config)
    )


@pytest.fixture(scope="session")
def realdata_raw() -> Path:
    raw = realdata_path()
    if not (raw / "camera-intrinsics.txt").is_file():
        pytest.skip(f"7-Scenes data not found at {raw} (set LIMLOC_REALDATA)")
    return raw


@pytest.fixture(scope="session")
def realdata_dataset(realdata_raw: Path) -> Path:
    config = RgbdImportConfig()
    cache = cache_path()
    cache.parent.mkdir(parents=True, exist_ok=True)
    with open(cache.with_name(cache.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not _cache_is_current(cache, realdata_raw, config):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    import_rgbd(realdata_raw, cache, config, overwrite=True)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return cache
