"""Outputs that appear whole or not at all."""

from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from pathlib import Path

from .errors import LimlocError


@contextmanager
def atomic_directory(out: str | os.PathLike, overwrite: bool = False):
    """Yield a fresh, empty temporary sibling directory of ``out`` (``.<name>.partial``) to write into.

    Leaving the block normally replaces ``out`` with it; an exception removes it and leaves any
    existing ``out`` untouched. An existing ``out`` without ``overwrite`` is refused before
    anything is created.
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise LimlocError(f"{out}: output exists (pass --overwrite to replace it)")
    tmp = out.with_name(f".{out.name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
