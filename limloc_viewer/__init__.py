"""Web viewer for limloc maps (viser). Imports limloc; limloc never imports it.

``serve(dataset_path, map_dir=None, host, port, block=True) -> Viewer`` starts it, a session per
browser; ``limloc view`` and ``limloc demo`` call it. ``ViewerApp`` is a viewer with one session
that every browser shares, driven directly by scripts and tests.
"""

from __future__ import annotations


def serve(dataset_path=None, map_dir=None, host: str = "127.0.0.1", port: int = 8080, block: bool = True, **kwargs):
    """Start the viewer (see :func:`limloc_viewer.app.serve`); viser is imported only here."""
    from .app import serve as _serve

    return _serve(dataset_path, map_dir=map_dir, host=host, port=port, block=block, **kwargs)


def __getattr__(name):
    if name in ("Viewer", "ViewerApp", "Session"):
        from . import app

        return getattr(app, name)
    raise AttributeError(name)
