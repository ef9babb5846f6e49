"""Outputs that appear whole or not at all, and one writer per output at a time."""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path

from .errors import LimlocError

# Errors of the file system, not of the program: a full disk, a read-only or forbidden output.
WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG})
LOCK_DIR_ENV = "LIMLOC_LOCK_DIR"


def check_output(out: str | os.PathLike, overwrite: bool, directory: bool = False) -> Path:
    """``out`` as a Path, refused (one line) when it exists and ``overwrite`` is not given, or,
    for a ``directory`` output, when it is something else; a replacement of it killed half-way is
    finished first (:func:`recover_set_aside`)."""
    out = Path(out)
    recover_set_aside(out)
    if directory and out.exists() and not out.is_dir():
        raise LimlocError(f"{out}: exists and is not a directory, not replaced")
    if (out.exists() or out.is_symlink()) and not overwrite:
        raise LimlocError(f"{out}: output exists (pass --overwrite to replace it)")
    return out


@contextmanager
def atomic_directory(out: str | os.PathLike, overwrite: bool = False):
    """Yield a fresh, empty temporary sibling directory of ``out`` (``.<name>.partial``) to write into.

    Leaving the block normally replaces ``out`` with it; an exception removes it and leaves any
    existing ``out`` untouched. An existing ``out`` without ``overwrite`` is refused before
    anything is created.
    """
    out = check_output(out, overwrite, directory=True)
    tmp = out.with_name(f".{out.name}.partial")
    # The parents this creates, removed again when the block fails (when still empty).
    made = [d for d in tmp.parents if not d.exists()]
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    done = False
    try:
        yield tmp
        replace_directory(tmp, out)
        done = True
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        for d in made if not done else ():
            try:
                d.rmdir()
            except OSError:
                break


def set_aside_path(out: Path) -> Path:
    """Where :func:`replace_directory` keeps the output it replaces until the new one is in place."""
    return out.with_name(f".{out.name}.old")


def recover_set_aside(out: str | os.PathLike) -> None:
    """Finish a replacement that was killed between its two renames: with ``out`` missing, the
    output set aside goes back in place; with ``out`` there (the new one landed), it is removed."""
    out = Path(out)
    old = set_aside_path(out)
    if not old.exists() and not old.is_symlink():
        return
    if out.exists() or out.is_symlink():
        _remove(old)
    else:
        os.replace(old, out)


def _remove(path: Path) -> None:
    """Remove a directory tree, or a file or link (never what a link points to)."""
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        path.unlink(missing_ok=True)
    else:
        shutil.rmtree(path, ignore_errors=True)


def replace_directory(new: Path, out: Path) -> None:
    """Rename the complete directory ``new`` onto ``out``. An existing ``out`` is set aside first
    (:func:`set_aside_path`) and removed only once ``new`` is in place, or put back when the rename
    fails: at every moment one whole ``out`` exists or can be recovered (:func:`recover_set_aside`,
    run by every writer before it starts). A link at ``out`` (a refined dataset links its source's
    cloud) is replaced, never followed, and put back as it was when the rename fails."""
    old = None
    if out.exists() or out.is_symlink():
        old = set_aside_path(out)
        _remove(old)
        os.replace(out, old)  # a link is renamed as the link
    try:
        os.replace(new, out)
    except BaseException:
        if old is not None:
            os.replace(old, out)
        raise
    if old is not None:
        _remove(old)


@contextmanager
def _replaced(path: Path):
    """A temporary sibling of ``path`` to write, renamed onto it when the block ends normally and
    removed either way: a file at ``path`` is always complete."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_json_atomic(path: str | os.PathLike, data) -> Path:
    """``data`` as JSON at ``path``, whole or not at all (the directory must exist)."""
    path = Path(path)
    if not path.parent.is_dir():
        raise LimlocError(f"{path.parent}: output directory does not exist")
    with _replaced(path) as tmp:
        tmp.write_text(json.dumps(data, indent=1))
    return path


def write_npz_atomic(path: str | os.PathLike, **arrays) -> Path:
    """``arrays`` as an uncompressed ``.npz`` at ``path``, whole or not at all."""
    import numpy as np

    path = Path(path)
    with _replaced(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def run_key(spec: dict) -> str:
    """Identity of a run for ``--resume``: the code version and ``spec`` (settings, data stamps)."""
    from . import __version__

    return hashlib.sha256(json.dumps({"version": __version__, **spec}, sort_keys=True).encode()).hexdigest()


def lock_dir() -> Path:
    """Where output locks live: ``$LIMLOC_LOCK_DIR`` or ``<tmp>/limloc-locks`` (one per machine)."""
    return Path(os.environ.get(LOCK_DIR_ENV) or Path(tempfile.gettempdir()) / "limloc-locks")


def canonical_path(path: str | os.PathLike) -> Path:
    """``path`` absolute, with its existing part's links resolved, so every spelling of one output
    (relative, through a link, not created yet) names the same lock."""
    p = Path(os.path.abspath(path))
    head, tail = p, []
    while not head.exists() and head != head.parent:
        tail.append(head.name)
        head = head.parent
    return head.resolve().joinpath(*reversed(tail))


def lock_path(out: str | os.PathLike) -> Path:
    key = hashlib.sha256(os.fsencode(canonical_path(out))).hexdigest()[:24]
    return lock_dir() / f"{key}.lock"


def check_writable(out: str | os.PathLike) -> None:
    """One-line error, before any work, when ``out`` cannot be created or replaced: the nearest
    existing directory above it is read-only or forbidden."""
    p = canonical_path(out)
    head = p if p.is_dir() else p.parent
    while not head.exists() and head != head.parent:
        head = head.parent
    if not os.access(head, os.W_OK | os.X_OK):
        why = "is on a read-only file system" if _read_only(head) else "is not writable"
        raise LimlocError(f"{out}: cannot write the output: {head} {why}")


def _read_only(path: Path) -> bool:
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except OSError:
        return False


def _read_pid(fd: int) -> str:
    # The holder writes its pid just after taking the lock: wait a moment for it.
    for _ in range(20):
        text = os.pread(fd, 64, 0).decode(errors="replace").strip()
        if text:
            return text
        time.sleep(0.01)
    return "?"


@contextmanager
def output_lock(out: str | os.PathLike):
    """Hold the write lock of ``out`` for the block; a second writer of the same output fails at
    once with "OUT is being written by pid N".

    An ``flock`` on a file named after the output's canonical path (:func:`lock_path`): the kernel
    releases it when its holder exits, however it exits, so a killed run never leaves a stale lock.
    """
    d = lock_dir()
    d.mkdir(parents=True, exist_ok=True)
    path = lock_path(out)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _read_pid(fd)
            os.close(fd)
            raise LimlocError(f"{out} is being written by pid {pid} (lock {path}); wait for it or stop it") from None
        # A holder that just finished unlinks the file it locked: lock the file now at the path.
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield path
    finally:
        try:
            os.unlink(path)
        finally:
            os.close(fd)


@contextmanager
def writing(outputs) -> None:
    """The lock of every output in ``outputs`` (paths; None entries skipped), after checking each
    can be written: what a command holds while it writes."""
    outs = sorted({os.fspath(o) for o in outputs if o is not None}, key=lambda o: os.fspath(canonical_path(o)))
    for o in outs:
        check_writable(o)
    with ExitStack() as stack:
        for o in outs:
            stack.enter_context(output_lock(o))
        yield


def write_error_message(e: OSError, outputs=()) -> str | None:
    """One line for an OSError of the file system (full disk, read-only, forbidden) naming the file,
    else the outputs being written; None for other errors."""
    code = e.errno
    text = str(e)
    if code is None:  # h5py and friends put the C library's errno in their message
        for c in WRITE_ERRNOS:
            if f"errno = {c}," in text or os.strerror(c) in text:
                code = c
                break
    if code not in WRITE_ERRNOS:
        return None
    where = e.filename or ", ".join(os.fspath(o) for o in outputs if o is not None)
    return f"{where}: {os.strerror(code)}" if where else os.strerror(code)


class Checkpoint:
    """What an interrupted run finished, for ``--resume``: a directory (``OUT.partial/``) with the
    run's files so far and ``checkpoint.json``, the run's key (its settings and data) and its
    finished steps, each with what the run needs of it later (times, names). A step is marked only
    once its files are complete, so a killed run resumes after its last finished step; a resume
    with another key is refused, a run without ``resume`` starts over.
    """

    FILE = "checkpoint.json"

    def __init__(self, root: str | os.PathLike, key: str, resume: bool, command: str):
        self.root, self.key, self.resuming = Path(root), key, bool(resume)
        self.done: dict[str, dict] = {}
        state = self.root / self.FILE
        if resume and state.is_file():
            try:
                saved = json.loads(state.read_text())
                ok = isinstance(saved, dict) and isinstance(saved.get("done"), dict)
            except (OSError, ValueError):
                ok = False
            if not ok:
                raise LimlocError(f"{state}: not a {command} checkpoint; run without --resume to start over")
            if saved.get("key") != key:
                raise LimlocError(f"{self.root}: holds a {command} run of other settings or data; "
                                  "run without --resume to start over")
            self.done = saved["done"]
            return
        if state.is_file():
            print(f"{command}: starting over; the interrupted run in {self.root} is discarded "
                  "(--resume continues it)", file=sys.stderr)
        if self.root.is_dir() and not self.root.is_symlink():
            shutil.rmtree(self.root)
        elif self.root.exists() or self.root.is_symlink():
            self.root.unlink()
        self.root.mkdir(parents=True)
        try:
            self.save()
        except BaseException:
            self.remove()
            raise

    def get(self, step: str) -> dict | None:
        return self.done.get(step)

    def mark(self, step: str, info: dict | None = None, save: bool = True) -> None:
        """Record a finished step; ``save=False`` defers writing to the next :meth:`save`."""
        self.done[step] = info or {}
        if save:
            self.save()

    def finish(self) -> None:
        """The run is complete: its directory no longer resumes anything."""
        (self.root / self.FILE).unlink(missing_ok=True)

    def remove(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)

    def save(self) -> None:
        write_json_atomic(self.root / self.FILE, {"key": self.key, "done": self.done})
