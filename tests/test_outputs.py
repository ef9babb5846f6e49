"""No run corrupts another: one writer per output (a lock a killed run does not leave behind), a
read-only or full output is a one-line error with nothing written, and ``evaluate`` / ``reduce``
resume after a SIGKILL to the results of an uninterrupted run.

The disk cases mount a tmpfs (read-only, or filled up) and need root; they skip without it.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from limloc.atomic import (
    atomic_directory, canonical_path, lock_path, output_lock, replace_directory, set_aside_path,
)
from limloc.cli import main
from limloc.executors import checkpoint_dir
from tests.test_bad_input import assert_fails_cleanly

CLI = [sys.executable, "-m", "limloc.cli"]


def wait_for(predicate, proc: subprocess.Popen, timeout: float = 120.0, what: str = "") -> None:
    t0 = time.monotonic()
    while not predicate():
        if proc.poll() is not None:
            raise AssertionError(f"the run ended (rc {proc.returncode}) before {what}: {proc.stderr.read()}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def kill(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


# ---------------------------------------------------------------------------- replacing an output


def tree(d: Path) -> dict:
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_an_output_is_replaced_whole_and_kept_when_the_rename_fails(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.txt").write_text("old")
    with atomic_directory(out, overwrite=True) as tmp:
        (tmp / "b.txt").write_text("new")
    assert tree(out) == {"b.txt": b"new"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no .out.old, no .out.partial left
    # A replacement that cannot be renamed into place (here: gone) puts the old output back.
    with pytest.raises(FileNotFoundError):
        replace_directory(tmp_path / "missing", out)
    assert tree(out) == {"b.txt": b"new"} and sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    # A link at the output is replaced by the directory, its target left as it was.
    target = tmp_path / "target"
    target.mkdir()
    (target / "c.txt").write_text("kept")
    link = tmp_path / "linked"
    link.symlink_to(target)
    new = tmp_path / "new"
    new.mkdir()
    (new / "d.txt").write_text("d")
    with pytest.raises(FileNotFoundError):  # a failed rename puts the link back as it was
        replace_directory(tmp_path / "missing", link)
    assert link.is_symlink() and link.resolve() == target.resolve()
    replace_directory(new, link)
    assert not link.is_symlink() and tree(link) == {"d.txt": b"d"} and tree(target) == {"c.txt": b"kept"}


def test_a_replacement_killed_between_its_renames_is_recovered(pristine, pristine_map, tmp_path, capfd):
    # Killed after setting the old output aside, before the new one landed: the old one comes back,
    # and a second writer without --overwrite is refused as with any existing output.
    out = tmp_path / "map"
    shutil.copytree(pristine_map, set_aside_path(out))
    before = tree(set_aside_path(out))
    assert main(["build-map", str(pristine), str(out), "--quiet"]) == 2
    assert "output exists" in capfd.readouterr().err
    assert tree(out) == before and not set_aside_path(out).exists()
    # Killed after the new one landed, before the old one was removed: the leftover goes.
    shutil.copytree(out, set_aside_path(out))
    with atomic_directory(tmp_path / "map", overwrite=True) as tmp:
        (tmp / "x.txt").write_text("x")
    assert tree(out) == {"x.txt": b"x"} and not set_aside_path(out).exists()
    # A link set aside (a refined dataset's cloud) and left over goes as the link, its target kept.
    target = tmp_path / "target"
    target.mkdir()
    (target / "t.txt").write_text("t")
    set_aside_path(out).symlink_to(target)
    with atomic_directory(out, overwrite=True) as tmp:
        (tmp / "y.txt").write_text("y")
    assert tree(out) == {"y.txt": b"y"} and not set_aside_path(out).is_symlink() and tree(target) == {"t.txt": b"t"}


# ---------------------------------------------------------------------------- the lock


def test_every_spelling_of_an_output_names_one_lock(tmp_path, monkeypatch):
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    monkeypatch.chdir(tmp_path)
    spellings = ["real/out", str(tmp_path / "real" / "out"), "link/out", "real/../real/out", "./real/out/"]
    assert {lock_path(s) for s in spellings} == {lock_path(tmp_path / "real" / "out")}
    assert canonical_path("link/not/yet/made") == (tmp_path / "real" / "not" / "yet" / "made").resolve()
    assert lock_path("real/out") != lock_path("real/out2")


def test_a_second_writer_fails_at_start_and_a_killed_one_leaves_no_lock(demo_dataset, pristine, tmp_path, capfd):
    out = tmp_path / "map"
    first = subprocess.Popen([*CLI, "build-map", str(demo_dataset), str(out), "--quiet"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    lock = lock_path(out)
    try:
        # Holding the lock once its pid is in the lock file.
        wait_for(lambda: lock.exists() and lock.read_text().strip() == str(first.pid), first, what="the lock")
        for argv in (["build-map", str(pristine), str(out), "--quiet"], ["triangulate", str(pristine), str(out), "--quiet"]):
            rc = main(argv)
            err = [ln for ln in capfd.readouterr().err.splitlines() if ln.strip()]
            assert rc == 2 and err == [f"error: {out} is being written by pid {first.pid} (lock {lock}); "
                                       "wait for it or stop it"], err
        # Another output is not blocked.
        assert main(["reduce", str(pristine), str(tmp_path / "r.json")]) == 0
    finally:
        kill(first)
    assert not out.exists()
    # The kernel dropped the killed run's lock: the output is free at once.
    with output_lock(out) as held:
        assert held.read_text().strip() == str(os.getpid())
    assert not lock.exists()


def test_the_lock_is_released_after_an_error(pristine, tmp_path, capfd):
    out = tmp_path / "loc"
    assert main(["localize", str(tmp_path / "no-map"), str(pristine), str(out)]) == 2
    capfd.readouterr()
    with output_lock(out):
        pass


# ---------------------------------------------------------------------------- read-only and full disks


def mount_tmpfs(path: Path, options: str) -> None:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")


@pytest.fixture
def read_only_dir(tmp_path):
    d = tmp_path / "ro"
    mount_tmpfs(d, "size=1m,ro")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], check=True)


@pytest.fixture
def full_dir(tmp_path):
    """A tmpfs with every block taken by one file outside the outputs' way (``.filler``)."""
    d = tmp_path / "full"
    mount_tmpfs(d, "size=256k")
    try:
        with open(d / ".filler", "wb", buffering=0) as f:
            try:
                while True:
                    f.write(b"\0" * 4096)
            except OSError:
                pass
        assert os.statvfs(d).f_bavail == 0
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], check=True)


def writing_commands(ds: Path, map_dir: Path, where: Path) -> dict[str, tuple[list[str], Path]]:
    """Every command that writes an output, pointed at ``where``."""
    return {
        "build-map": (["build-map", str(ds), str(where / "map"), "--quiet", "--max-keypoints", "300"], where / "map"),
        "triangulate": (["triangulate", str(ds), str(where / "tri"), "--quiet"], where / "tri"),
        "reduce": (["reduce", str(ds), str(where / "r.json")], where / "r.json"),
        "localize": (["localize", str(map_dir), str(ds), str(where / "loc"), "--quiet"], where / "loc"),
        "evaluate": (["evaluate", str(ds), str(where / "ev"), "--methods", "limloc", "--max-keypoints", "300"],
                     where / "ev"),
        "qa": (["qa", str(map_dir), str(ds), str(where / "qa"), "--quiet"], where / "qa"),
        "refine-poses": (["refine-poses", str(ds), str(where / "rp"), "--quiet"], where / "rp"),
        "make-demo-scene": (["make-demo-scene", str(where / "scene"), "--quiet"], where / "scene"),
    }


COMMANDS = ["build-map", "triangulate", "reduce", "localize", "evaluate", "qa", "refine-poses", "make-demo-scene"]


@pytest.mark.parametrize("command", COMMANDS)
def test_read_only_output(command, pristine, pristine_map, read_only_dir, capfd):
    argv, out = writing_commands(pristine, pristine_map, read_only_dir)[command]
    assert_fails_cleanly(argv, capfd, out, "is on a read-only file system")


@pytest.mark.parametrize("command", [c for c in COMMANDS if c != "make-demo-scene"])
def test_full_disk(command, pristine, pristine_map, full_dir, capfd):
    argv, out = writing_commands(pristine, pristine_map, full_dir)[command]
    line = assert_fails_cleanly(argv, capfd, out, "No space left on device")
    assert str(full_dir) in line
    assert not checkpoint_dir(out).exists()


# ---------------------------------------------------------------------------- resuming after a kill


def without_timings(d):
    """results.json / the reduce report minus what a second run cannot repeat: times, and the
    map paths (the same relative layout under another OUT)."""
    if isinstance(d, dict):
        return {k: without_timings(v) for k, v in d.items()
                if "seconds" not in k and k not in ("timings", "map_dir", "reused")}
    if isinstance(d, list):
        return [without_timings(v) for v in d]
    return d


def done_steps(out: Path) -> dict:
    try:
        return json.loads((checkpoint_dir(out) / "checkpoint.json").read_text())["done"]
    except (OSError, ValueError):
        return {}


def test_evaluate_resumes_after_sigkill(demo_dataset, tmp_path):
    args = ["--methods", "limloc,image-only", "--max-queries", "3", "--reference-every", "2"]
    whole = tmp_path / "whole"
    assert main(["evaluate", str(demo_dataset), str(whole), *args]) == 0

    out = tmp_path / "killed"
    argv = [*CLI, "evaluate", str(demo_dataset), str(out), *args]
    per_image = checkpoint_dir(out) / "maps" / checkpoint_dir(Path("limloc")).name
    # Killed inside the first map's build, with some of its images finished ...
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: len(list(per_image.glob("*.npz"))) >= 3, proc, what="3 finished images")
    kill(proc)
    assert not out.exists() and "maps/limloc" not in done_steps(out)
    # ... then, resumed, killed again once that map and its queries are done ...
    proc = subprocess.Popen([*argv, "--resume"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: "runs/limloc" in done_steps(out), proc, what="the LiM-Loc run")
    kill(proc)
    assert not out.exists()
    # ... and resumed to the end.
    r = subprocess.run([*argv, "--resume"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "resuming from" in r.stdout and "steps finished" in r.stdout
    a = json.loads((whole / "results.json").read_text())
    b = json.loads((out / "results.json").read_text())
    assert without_timings(a) == without_timings(b)
    assert b["methods"]["limloc"]["map_dir"] == str(out / "maps" / "limloc")
    assert (out / "runs" / "limloc" / "results.txt").read_text() == (whole / "runs" / "limloc" / "results.txt").read_text()
    assert not checkpoint_dir(out).exists() and not (out / "checkpoint.json").exists()
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in whole.iterdir())


def test_evaluate_refuses_a_resume_of_other_settings_and_an_existing_output(demo_dataset, tmp_path, capfd):
    out = tmp_path / "ev"
    state = checkpoint_dir(out)
    state.mkdir()
    (state / "checkpoint.json").write_text(json.dumps({"key": "another run", "done": {"rir": {}}}))
    assert main(["evaluate", str(demo_dataset), str(out), "--methods", "limloc", "--resume"]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds a evaluate run of other settings or data" in err[0], err
    (state / "checkpoint.json").write_text("{not json")
    assert main(["evaluate", str(demo_dataset), str(out), "--methods", "limloc", "--resume"]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a evaluate checkpoint" in err[0], err
    assert not out.exists()
    out.mkdir()
    assert main(["evaluate", str(demo_dataset), str(out), "--methods", "limloc"]) == 2
    assert "output exists (pass --overwrite to replace it)" in capfd.readouterr().err


def test_reduce_resumes_after_sigkill(demo_dataset, tmp_path):
    whole = tmp_path / "whole.json"
    assert main(["reduce", str(demo_dataset), str(whole)]) == 0
    out = tmp_path / "killed.json"
    argv = [*CLI, "reduce", str(demo_dataset), str(out)]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: len([k for k in done_steps(out) if k.startswith("features/")]) >= 5, proc,
             what="5 images' features")
    kill(proc)
    finished = {k for k in done_steps(out) if k.startswith("features/")}
    assert not out.exists() and len(finished) >= 5
    r = subprocess.run([*argv, "--resume"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    a, b = json.loads(whole.read_text()), json.loads(out.read_text())
    assert without_timings(a) == without_timings(b)
    # The resumed run took the killed one's features and extracted only the rest.
    assert a["reused"] == {"features": 0, "pairs": 0} and b["reused"]["features"] == len(finished)
    assert not checkpoint_dir(out).exists()
