"""Shared fixtures: the repository root and the embedded demo scene."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DEMO_SCENE = REPO / "assets" / "demo_scene"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def demo_dataset() -> Path:
    """Path of the embedded demo dataset (native format, exact ground truth)."""
    if not (DEMO_SCENE / "reference" / "intrinsics.json").is_file():
        pytest.fail(f"embedded demo scene missing at {DEMO_SCENE}")
    return DEMO_SCENE
