"""Viewer fixtures: free loopback ports, a headless chromium that can reach only loopback."""

from __future__ import annotations

import shutil
import socket
from pathlib import Path

import pytest

from limloc_viewer import page as viewer_page

CHROMIUM = Path(viewer_page.CHROMIUM)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def free_port():
    """A function returning a free loopback port."""
    return _free_port


@pytest.fixture(scope="session")
def viewer_cache(repo_root) -> Path:
    """Maps the viewer builds for the demo scene, kept across runs (out/ is not tracked)."""
    d = repo_root / "out" / "cache" / "viewer"
    d.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.is_file() or shutil.which(str(CHROMIUM)) is None:
        pytest.skip(f"{CHROMIUM} not found (`make setup` installs Debian's chromium)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=list(viewer_page.CHROMIUM_ARGS))
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def page(browser, app):
    """The viewer page of the module's ``app`` fixture, once its controls are drawn."""
    pg = viewer_page.open_page(browser, app.url)
    yield pg
    pg.context.close()
