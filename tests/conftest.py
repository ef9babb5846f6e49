"""Shared fixtures: the repository root, the embedded demo scene, and the tiny rendered dataset of
the bad-input tests with its map."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DEMO_SCENE = REPO / "assets" / "demo_scene"


@pytest.fixture(scope="session", autouse=True)
def limloc_cache(tmp_path_factory):
    """The suite's limloc.cache: a fresh directory of this session's, never the user's own."""
    from limloc.cache import CACHE_ENV, CACHE_MAX_ENV

    saved = {k: os.environ.get(k) for k in (CACHE_ENV, CACHE_MAX_ENV)}
    os.environ[CACHE_ENV] = str(tmp_path_factory.mktemp("limloc-cache"))
    os.environ.pop(CACHE_MAX_ENV, None)
    yield Path(os.environ[CACHE_ENV])
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def demo_dataset() -> Path:
    """Path of the embedded demo dataset (native format, exact ground truth)."""
    if not (DEMO_SCENE / "reference" / "intrinsics.json").is_file():
        pytest.fail(f"embedded demo scene missing at {DEMO_SCENE}")
    return DEMO_SCENE


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    """The tiny rendered dataset (tests/test_bad_input.make_tiny_dataset), once per module."""
    from tests.test_bad_input import make_tiny_dataset

    return make_tiny_dataset(tmp_path_factory.mktemp("tiny") / "ds")


@pytest.fixture(scope="module")
def pristine_map(pristine, tmp_path_factory) -> Path:
    from limloc.cli import main

    out = tmp_path_factory.mktemp("tinymap") / "map"
    assert main(["build-map", str(pristine), str(out), "--quiet", "--max-keypoints", "300"]) == 0
    return out
