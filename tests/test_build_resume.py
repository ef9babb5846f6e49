"""Interrupted builds: per-image results are kept in OUT.partial/, --resume reuses exactly those
that match the build, and the map appears only when complete."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from limloc.build import BuildConfig, build_map, checkpoint_dir
from limloc.camera import Pose
from limloc.cli import main
from limloc.dataset import load_dataset
from limloc.errors import LimlocError
from limloc.features import FeatureConfig
from limloc.lift import LiftConfig
from limloc.mapio import load_map

from test_build import run_of, small_dataset
from test_build_parallel import assert_same_map

NAMES = [f"ref_{i:03d}.jpg" for i in range(5)]
CONFIG = BuildConfig(lift=LiftConfig(max_px=4.0), features=FeatureConfig(max_keypoints=100))


def result_file(out, name: str):
    """The checkpoint file holding image ``name``'s result."""
    for f in checkpoint_dir(out).glob("*.npz"):
        with np.load(f) as z:
            if json.loads(z["meta"].tobytes().decode())["name"] == name:
                return f
    raise AssertionError(f"no stored result for {name}")


class Stop(Exception):
    pass


def interrupted_build(ds, out, config=CONFIG, after: int = 1, **kwargs) -> None:
    """A build that fails while handling image ``after`` (images 0..after are finished by then)."""
    def hook(i, *_):
        if i == after:
            raise Stop

    with pytest.raises(Stop):
        build_map(ds, out, config, progress=False, checkpoint=True, on_result=hook, **kwargs)
    assert not out.exists()
    assert len(list(checkpoint_dir(out).glob("*.npz"))) == after + 1


@pytest.fixture(scope="module")
def small(demo_dataset, tmp_path_factory):
    root = small_dataset(demo_dataset, tmp_path_factory.mktemp("ds") / "ds", NAMES, with_depth=False)
    return root, load_dataset(root)


@pytest.fixture(scope="module")
def uninterrupted(small, tmp_path_factory):
    _, ds = small
    out = tmp_path_factory.mktemp("full") / "map"
    build_map(ds, out, CONFIG, progress=False)
    return out


def test_kill_and_resume(small, uninterrupted, tmp_path, capsys):
    root, _ = small
    out = tmp_path / "map"
    argv = ["build-map", str(root), str(out), "--max-keypoints", "100", "--max-px", "4", "--quiet"]
    proc = subprocess.Popen([sys.executable, "-m", "limloc.cli", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    done = lambda: len(list(checkpoint_dir(out).glob("*.npz")))  # noqa: E731
    deadline = time.monotonic() + 300
    try:
        while done() < 2:
            assert proc.poll() is None, f"the build ended before it was killed: {proc.stderr.read().decode()}"
            assert time.monotonic() < deadline, "no per-image result appeared"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
        proc.stderr.close()
    finished = done()
    assert 2 <= finished < len(NAMES)
    # No map (not even a partial one) under the output name.
    assert not out.exists()
    with pytest.raises(LimlocError):
        load_map(out)

    capsys.readouterr()
    assert main(argv + ["--resume"]) == 0
    printed = capsys.readouterr().out
    assert f"reused {finished} of {len(NAMES)} images" in printed
    stats = json.loads((out / "stats.json").read_text())
    assert stats["run"]["reused"] == finished and stats["run"]["computed"] == len(NAMES) - finished
    assert_same_map(uninterrupted, out)
    # Complete: the checkpoint and the writer's temporary directory are gone.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map"]


def test_resume_reuses_only_matching_results(small, uninterrupted, tmp_path):
    _, ds = small
    out = tmp_path / "map"
    interrupted_build(ds, out)
    stats = build_map(ds, out, CONFIG, progress=False, resume=True)
    assert stats["run"]["reused"] == 2
    assert_same_map(uninterrupted, out)
    assert not checkpoint_dir(out).exists()

    # A changed parameter: nothing is reused.
    out2 = tmp_path / "map2"
    interrupted_build(ds, out2, names=NAMES[:3])
    other = replace(CONFIG, features=FeatureConfig(max_keypoints=90))
    stats = build_map(ds, out2, other, progress=False, names=NAMES[:3], resume=True)
    assert stats["run"]["reused"] == 0
    assert max(s["keypoints"] for s in stats["images"].values()) <= 90


def test_moved_pose_or_unreadable_result_is_recomputed(small, tmp_path):
    _, ds = small
    out = tmp_path / "map"
    names = NAMES[:4]
    interrupted_build(ds, out, after=2, names=names)
    # Image 0's result file is damaged, image 1's pose moved: only image 2's result still holds.
    refs = list(ds.references)
    p = refs[1].pose
    refs[1] = replace(refs[1], pose=Pose(p.R, p.t + 0.01))
    moved = replace(ds, references=tuple(refs))
    result_file(out, NAMES[0]).write_bytes(b"not an npz")
    stats = build_map(moved, out, CONFIG, progress=False, names=names, resume=True)
    assert stats["run"]["reused"] == 1


def test_without_resume_the_checkpoint_is_discarded(small, tmp_path):
    _, ds = small
    out = tmp_path / "map"
    interrupted_build(ds, out, names=NAMES[:2], after=0)
    stats = build_map(ds, out, CONFIG, progress=False, names=NAMES[:2], checkpoint=True)
    assert stats["run"]["reused"] == 0


def test_resume_with_workers(small, uninterrupted, tmp_path):
    _, ds = small
    out = tmp_path / "map"
    interrupted_build(ds, out)
    stats = build_map(ds, out, CONFIG, progress=False, resume=True, workers=2)
    assert run_of(stats) == {"executor": "local", "workers": 2, "reused": 2, "computed": len(NAMES) - 2,
                            "lifted_before": 0}
    assert_same_map(uninterrupted, out)
