"""This machine's cache of what is derived from a cloud alone and slow to derive again.

The cloud's spacing (its estimate and, per point, :func:`limloc.virtual_image.local_spacing`)
depends on nothing but the points, yet a build spends its first seconds (7-Scenes: 3 s, a
289M-point tile store: minutes) computing it. Each result is kept under the cache root, keyed by
the cloud's identity, the settings and the code that computes it, and read back by the next build,
viewer or QA run of that cloud, checked against the digest it was written with.

Layout: ``<root>/<kind>/<key>/`` holds ``meta.json`` (what the entry is, its files' sha256) and
the entry's files; an entry appears by renaming a complete temporary directory, so a reader sees
it whole or not at all. ``<root>`` is ``$LIMLOC_CACHE_DIR``, else ``$XDG_CACHE_HOME/limloc``,
else ``~/.cache/limloc`` (the viewer keeps its maps in ``<root>/viewer``). Entries past
``$LIMLOC_CACHE_MAX_GB`` (default 10) go, least recently used first (an entry larger than that
alone is not kept); ``LIMLOC_CACHE_MAX_GB=0`` turns caching off. An entry that fails its check is computed again and replaced; a cache that
cannot be written leaves the result as computed, with one warning.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import sys
import time
import uuid
from pathlib import Path

import numpy as np

from .errors import LimlocError

CACHE_ENV = "LIMLOC_CACHE_DIR"
CACHE_MAX_ENV = "LIMLOC_CACHE_MAX_GB"
DEFAULT_MAX_GB = 10.0
META = "meta.json"
# A temporary entry this old belongs to a writer that was killed: removed by the next eviction.
STALE_S = 24 * 3600
# File reads while hashing: large enough that hashlib releases the GIL, small enough to stream.
HASH_BLOCK = 1 << 22


def cache_root() -> Path:
    """``$LIMLOC_CACHE_DIR``, else ``$XDG_CACHE_HOME/limloc``, else ``~/.cache/limloc``."""
    own = os.environ.get(CACHE_ENV)
    if own:
        return Path(own)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "limloc"


def cache_limit() -> int:
    """Bytes the cache may hold (``$LIMLOC_CACHE_MAX_GB``, GB of 10^9 bytes); 0: no caching."""
    env = os.environ.get(CACHE_MAX_ENV)
    if env is None or env == "":
        return int(DEFAULT_MAX_GB * 1e9)
    try:
        gb = float(env)
    except ValueError:
        gb = float("nan")
    if not (np.isfinite(gb) and gb >= 0):
        raise LimlocError(f"{CACHE_MAX_ENV} must be a number of gigabytes >= 0, got {env!r}")
    return int(gb * 1e9)


def hash_array(h, a: np.ndarray) -> None:
    """Feed ``a``'s dtype, shape and bytes (C order) to the hashlib object ``h``."""
    a = np.ascontiguousarray(a)
    h.update(f"{a.dtype.str}{a.shape}".encode())
    h.update(memoryview(a).cast("B"))


def hash_file(h, path: str | os.PathLike) -> None:
    """Feed the bytes of the file at ``path`` to the hashlib object ``h``, a block at a time."""
    with open(path, "rb") as f:
        while block := f.read(HASH_BLOCK):
            h.update(block)


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    hash_file(h, path)
    return h.hexdigest()


def code_stamp(*modules) -> str:
    """Identity of the code computing an entry: these modules' source files and the numerical
    libraries' versions (a changed module computes its entries anew)."""
    import scipy

    h = hashlib.sha256(f"numpy {np.__version__} scipy {scipy.__version__}".encode())
    for m in modules:
        h.update(Path(m.__file__).read_bytes())
    return h.hexdigest()


def entry_key(parts: dict) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:32]


def _warn(what: str, e: OSError) -> None:
    _say_once("not writable", f"limloc: cache {cache_root()} not used ({what}: {e.strerror or e})")


def _say_once(topic: str, line: str) -> None:
    """One line on stderr per topic and process."""
    if topic not in _WARNED:
        _WARNED.append(topic)
        print(line, file=sys.stderr)


_WARNED: list = []


def lookup(kind: str, key: str) -> tuple[Path, dict] | None:
    """The entry's directory and meta, every file checked against its digest; None when absent,
    unreadable (kept: perhaps another user's, or being removed) or failing the check (then removed,
    to be written again)."""
    if cache_limit() == 0:
        return None
    entry = cache_root() / kind / key
    if not entry.is_dir():
        return None
    try:
        meta = json.loads((entry / META).read_text())
        files = meta["files"]
        if not isinstance(files, dict) or not all(file_sha256(entry / f) == d for f, d in files.items()):
            raise ValueError("digest")
    except FileNotFoundError:  # incomplete: made again
        shutil.rmtree(entry, ignore_errors=True)
        return None
    except OSError:  # not readable here: left as it is
        return None
    except (ValueError, KeyError, TypeError):  # damaged: made again
        shutil.rmtree(entry, ignore_errors=True)
        return None
    try:
        os.utime(entry / META)  # recently used
    except OSError:  # a cache shared read-only: used as it is
        pass
    return entry, meta


def store(kind: str, key: str, meta: dict, write=None) -> Path | None:
    """Store the entry ``key``: ``write(directory)`` (if given) puts its files into a temporary
    directory, then ``meta`` plus each file's sha256 go beside them and the directory is renamed
    into place whole. Returns the entry's directory, or None when caching is off, the entry alone
    is larger than the limit (it would push out every other entry and still not fit; said once)
    or the cache could not be written (said once on stderr; an OSError of ``write`` counts as that)."""
    limit = cache_limit()
    if limit == 0:
        return None
    parent = cache_root() / kind
    tmp = parent / f".{key}.{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        tmp.mkdir(parents=True)
        if write is not None:
            write(tmp)
        size = _size(tmp)
        if size > limit:
            _say_once("too large", f"limloc: cache {cache_root()}: a {kind} entry of {size / 1e9:.2f} GB is more than "
                                   f"{CACHE_MAX_ENV}={limit / 1e9:g}, not kept")
            return None
        files = {p.name: file_sha256(p) for p in sorted(tmp.iterdir())}
        (tmp / META).write_text(json.dumps({**meta, "files": files}))
        try:
            os.rename(tmp, parent / key)
        except OSError:  # another process stored it first: theirs stays
            if not (parent / key / META).is_file():
                raise
        evict(keep=key)
        return parent / key
    except OSError as e:
        _warn("not writable", e)
        return None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _size(entry: Path) -> int:
    return sum(p.stat().st_size for p in entry.iterdir())


# What the cache owns under its root, and nothing else is touched there (the root may be a folder
# of the user's): the kinds' folders, entries named by their key, temporary ones by key and writer.
VIEWER = "viewer"
_ENTRY = re.compile(r"[0-9a-f]{32}")
_TEMPORARY = re.compile(r"\.[0-9a-f]{32}\.\d+-[0-9a-f]{8}")


def _owned(kind: str) -> tuple[list[Path], list[Path]]:
    """(entries, temporary entries) in the folder of ``kind`` (a kind of :data:`KINDS`)."""
    d = cache_root() / kind
    try:
        names = sorted(d.iterdir()) if d.is_dir() else []
    except OSError:
        return [], []
    return ([e for e in names if _ENTRY.fullmatch(e.name) and e.is_dir()],
            [e for e in names if _TEMPORARY.fullmatch(e.name) and e.is_dir()])


def entries() -> list[dict]:
    """Every entry under the cache root: kind, key, bytes, last_used (seconds since the epoch)
    and its meta without the digests; the viewer's maps as one entry of kind ``viewer``."""
    out = []
    viewer = cache_root() / VIEWER
    files = [p for p in viewer.rglob("*") if p.is_file()] if viewer.is_dir() else []
    if files:
        out.append({"kind": VIEWER, "key": "", "bytes": sum(p.stat().st_size for p in files),
                    "last_used": max(p.stat().st_mtime for p in files), "meta": {}})
    for kind in KINDS:
        for e in _owned(kind)[0]:
            try:
                meta = json.loads((e / META).read_text())
                meta = {k: v for k, v in meta.items() if k != "files"} if isinstance(meta, dict) else {}
                out.append({"kind": kind, "key": e.name, "bytes": _size(e),
                            "last_used": (e / META).stat().st_mtime, "meta": meta})
            except (OSError, ValueError):
                continue
    return sorted(out, key=lambda e: (e["kind"], e["key"]))


def clear() -> tuple[int, int]:
    """Remove every entry (the viewer's maps too); returns (entries, bytes) removed. Only what
    the cache owns goes: its kinds' entries and the viewer's folder."""
    gone = entries()
    for kind in KINDS:
        for e in sum(_owned(kind), []):
            shutil.rmtree(e, ignore_errors=True)
    shutil.rmtree(cache_root() / VIEWER, ignore_errors=True)
    return len(gone), sum(e["bytes"] for e in gone)


def evict(keep: str | None = None) -> None:
    """Remove the least recently used entries until the cache is within :func:`cache_limit`
    (the viewer's maps manage themselves)."""
    limit = cache_limit()
    found = []
    for kind in KINDS:
        done, temporary = _owned(kind)
        for e in done:
            try:
                found.append(((e / META).stat().st_mtime, _size(e), e))
            except OSError:
                continue
        for e in temporary:
            try:
                if time.time() - e.stat().st_mtime > STALE_S:  # a writer that never finished
                    shutil.rmtree(e, ignore_errors=True)
            except OSError:
                continue
    total = sum(size for _, size, _ in found)
    for _, size, e in sorted(found, key=lambda x: x[0]):
        if total <= limit:
            break
        if e.name == keep:
            continue
        shutil.rmtree(e, ignore_errors=True)
        total -= size


# ---------------------------------------------------------------------------- the cloud's spacing

SPACING = "spacing"
SPACING_FILE = "spacing.npy"
KINDS = (SPACING,)  # the kinds of entry, each a folder under the root


def spacing_key(cloud: str, given: float | None, mode: str) -> str:
    """The entry of a cloud's spacing: ``cloud`` names its points (:func:`array_identity`, or a
    tile store's fingerprint), ``given`` the configured spacing (None: estimated), ``mode`` the
    spacing mode (``local`` adds the per-point spacing)."""
    from . import blockstats, rows, tiled, tiles, virtual_image

    return entry_key({"cloud": cloud, "given": None if given is None else float(given), "mode": mode,
                      "code": code_stamp(virtual_image, tiled, tiles, rows, blockstats)})


def array_identity(xyz: np.ndarray) -> str:
    """``xyz``'s points as float64: a digest of their bytes in order."""
    h = hashlib.sha256()
    hash_array(h, np.asarray(xyz, np.float64))
    return f"points {h.hexdigest()}"


def cached_spacing(key: str, points: int, local: bool) -> tuple[float, Path | None] | None:
    """(the spacing, the path of the (points,) float64 per-point file when ``local``) of the entry
    ``key``, or None when there is none (or it does not fit: dropped)."""
    hit = lookup(SPACING, key)
    if hit is None:
        return None
    entry, meta = hit
    value = meta.get("spacing")
    path = entry / SPACING_FILE
    ok = isinstance(value, float) and np.isfinite(value) and value > 0
    if ok and local:
        try:
            arr = np.load(path, mmap_mode="r")
            ok = arr.dtype == np.float64 and arr.shape == (points,)
            del arr
        except (OSError, ValueError):
            ok = False
    if not ok:
        shutil.rmtree(entry, ignore_errors=True)
        return None
    return float(value), path if local else None


def place_file(src: Path, dst: Path) -> None:
    """``dst`` with ``src``'s contents: a hard link where the file system allows, else a copy."""
    dst.unlink(missing_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)
