"""Parallel map builds (local processes, a dask cluster) give the sequential build's map, and the
per-image hook (rerun recording) sees every image in reference order."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest

from limloc import build, executors, visibility
from limloc.build import BuildConfig, build_map
from limloc.cli import main
from limloc.dataset import load_dataset
from limloc.errors import LimlocError
from limloc.features import FeatureConfig
from limloc.lift import LiftConfig

from test_build import run_of, small_dataset
from test_rerun_log import n_instances, read_rrd

NAMES = ["ref_000.jpg", "ref_001.jpg", "ref_002.jpg"]
CONFIG = BuildConfig(lift=LiftConfig(max_px=4.0), features=FeatureConfig(max_keypoints=150))


def h5_content(path) -> dict[str, tuple]:
    """{dataset path: (dtype, shape, raw bytes, attributes)} of every dataset in the file."""
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                a = obj[()]
                out[name] = (a.dtype.str, a.shape, np.asarray(a).tobytes(), dict(obj.attrs))
        f.visititems(visit)
    return out


def model_content(map_dir) -> tuple[dict, dict]:
    """({point3D id: (xyz, rgb, sorted track of (image name, keypoint index))},
    {image name: (N,) point3D id per keypoint, -1 none})."""
    rec = pycolmap.Reconstruction(str(map_dir / "sfm"))
    name_of = {iid: im.name for iid, im in rec.images.items()}
    points = {pid: (tuple(p.xyz), tuple(p.color),
                    tuple(sorted((name_of[e.image_id], e.point2D_idx) for e in p.track.elements)))
              for pid, p in rec.points3D.items()}
    ids = {im.name: np.array([p.point3D_id if p.has_point3D() else -1 for p in im.points2D])
           for im in rec.images.values()}
    return points, ids


def assert_same_map(a, b):
    assert h5_content(a / "features.h5") == h5_content(b / "features.h5")
    pa, ia = model_content(a)
    pb, ib = model_content(b)
    assert pa == pb
    assert ia.keys() == ib.keys()
    for name in ia:
        np.testing.assert_array_equal(ia[name], ib[name])
    sa, sb = (json.loads((m / "stats.json").read_text()) for m in (a, b))
    for key in ("keypoints", "lifted", "visible_points", "frustum_points"):
        assert {n: s[key] for n, s in sa["images"].items()} == {n: s[key] for n, s in sb["images"].items()}
    assert sa.get("visibility") == sb.get("visibility")
    # Ground-truth diagnostics only (not the map): BLAS may round the last bit differently per process.
    assert ("lift_error_m" in sa) == ("lift_error_m" in sb)
    if "lift_error_m" in sa:
        assert sa["lift_error_m"] == pytest.approx(sb["lift_error_m"], rel=1e-12)


@pytest.fixture(scope="module")
def demo(demo_dataset):
    return load_dataset(demo_dataset)


@pytest.fixture(scope="module")
def sequential(demo, tmp_path_factory):
    out = tmp_path_factory.mktemp("seq") / "map"
    calls = []
    stats = build_map(demo, out, CONFIG, progress=False, names=NAMES,
                      on_result=lambda *a: calls.append(a))
    return out, stats, calls


def test_local_workers_give_the_sequential_map(demo, sequential, tmp_path):
    ref, ref_stats, ref_calls = sequential
    calls = []
    out = tmp_path / "map"
    env = {k: os.environ.get(k) for k in executors.SINGLE_THREAD_ENV}
    stats = build_map(demo, out, CONFIG, progress=False, names=NAMES, workers=2,
                      on_result=lambda *a: calls.append(a))
    assert {k: os.environ.get(k) for k in executors.SINGLE_THREAD_ENV} == env  # the workers' settings only
    assert run_of(stats) == {"executor": "local", "workers": 2, "reused": 0, "computed": 3, "lifted_before": 0}
    assert_same_map(ref, out)
    # The scratch cloud file of the workers is not part of the map.
    assert sorted(p.name for p in out.iterdir()) == ["features.h5", "sfm", "stats.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map"]
    # The hook runs in the parent, in reference order, with the stage outputs (compacted).
    assert [c[0] for c in calls] == [0, 1, 2] and [c[1].name for c in calls] == NAMES
    for (i, view, r, st), (_, _, r0, st0) in zip(calls, ref_calls):
        assert r.features.descriptors.shape == (len(r.point_idx), 128)
        np.testing.assert_array_equal(r.point_idx, r0.point_idx)
        np.testing.assert_array_equal(r.fates, r0.fates)
        np.testing.assert_array_equal(st.visibility.visible_idx, st0.visibility.visible_idx)
        assert st.visibility.shelled is None and st0.visibility.shelled is not None
        assert st.frustum is None and st0.frustum is not None
        np.testing.assert_array_equal(st.vimg.depth, st0.vimg.depth)


def test_sequential_hook(sequential):
    _, stats, calls = sequential
    assert [c[0] for c in calls] == [0, 1, 2]
    for i, view, r, st in calls:
        assert view.name == r.name == st.name == NAMES[i]
        assert len(st.visibility.visible_idx) == r.visible_points == stats["images"][r.name]["visible_points"]
        assert st.vimg.depth.shape == (view.camera.height, view.camera.width)
        assert r.fate_counts == stats["images"][r.name]["fates"]


def test_dask_cluster_gives_the_local_map(demo, sequential, tmp_path):
    distributed = pytest.importorskip("distributed")
    ref, _, _ = sequential
    out = tmp_path / "map"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  silence_logs=logging.ERROR) as cluster:
        stats = build_map(demo, out, CONFIG, progress=False, names=NAMES, executor="dask",
                          scheduler=cluster.scheduler_address)
    assert stats["run"]["executor"] == "dask" and stats["run"]["workers"] == 2
    assert_same_map(ref, out)


def test_worker_maps_the_cloud_and_builds_its_index_once(demo, tmp_path, monkeypatch):
    """A local worker reads the cloud from a memory-mapped .npy once and reuses its index."""
    npy = tmp_path / "cloud.npy"
    np.save(npy, demo.cloud.xyz)
    built = Counter()
    real = visibility.build_index

    def counting(xyz, *a, **k):
        built[id(xyz)] += 1
        return real(xyz, *a, **k)

    monkeypatch.setattr(visibility, "LAZY_INDEX_MIN_POINTS", 0)
    monkeypatch.setattr(visibility, "build_index", counting)
    monkeypatch.setattr(executors, "_WORKER", {})
    executors._init_worker(str(npy), CONFIG, False, 0.0125, False)
    assert isinstance(executors._WORKER["xyz"], np.memmap)
    results = [executors._local_task(demo.reference(n)) for n in NAMES[:2]]
    assert sum(built.values()) == 1
    assert all(stages is None for _, stages in results)


def test_workers_share_the_parents_index(demo, tmp_path, monkeypatch):
    """With an index directory the worker maps the parent's index instead of building one."""
    from limloc.spatial import build_index, save_index

    npy = tmp_path / "cloud.npy"
    np.save(npy, demo.cloud.xyz)
    save_index(build_index(demo.cloud.xyz), tmp_path / "index")

    def no_build(*a, **k):
        raise AssertionError("index rebuilt in the worker")

    monkeypatch.setattr(visibility, "LAZY_INDEX_MIN_POINTS", 0)
    monkeypatch.setattr(visibility, "_INDEX_CACHE", {})
    monkeypatch.setattr(visibility, "build_index", no_build)
    monkeypatch.setattr(executors, "_WORKER", {})
    executors._init_worker(str(npy), CONFIG, False, 0.0125, False, str(tmp_path / "index"))
    got = [executors._local_task(demo.reference(n))[0] for n in NAMES[:2]]
    monkeypatch.setattr(visibility, "build_index", build_index)
    for r, n in zip(got, NAMES[:2]):
        want = build.process_reference_image(demo.reference(n), demo.cloud.xyz, CONFIG, False, 0.0125)
        np.testing.assert_array_equal(r.point_idx, want.point_idx)


def test_a_workers_results_come_back_by_file_and_the_file_goes(demo, tmp_path, monkeypatch):
    """A local worker's run writes its packed results to one file in the results directory; reading
    them back gives each image's result as the stage computes it, and removes the file."""
    npy = tmp_path / "cloud.npy"
    np.save(npy, demo.cloud.xyz)
    results = tmp_path / "results"
    results.mkdir()
    monkeypatch.setattr(executors, "_WORKER", {})
    executors._init_worker(str(npy), CONFIG, False, 0.0125, False, None, str(results))
    views = [demo.reference(n) for n in NAMES[:2]]
    path, pid, reads = executors._local_run(views, [None, None])
    assert (pid, reads) == (os.getpid(), None)
    assert [p.name for p in results.iterdir()] == [Path(path).name]
    got = executors.receive_by_file(path)
    assert not any(results.iterdir())
    assert [stages for _, stages in got] == [None, None]
    for (r, _), v in zip(got, views):
        want = build.process_reference_image(v, demo.cloud.xyz, CONFIG, False, 0.0125)
        assert r.name == v.name
        np.testing.assert_array_equal(r.point_idx, want.point_idx)
        np.testing.assert_array_equal(r.features.descriptors, want.features.descriptors)


def test_local_workers_leave_no_result_files(demo, tmp_path):
    """Every result file is read back and removed; the directory goes with the pool."""
    from limloc.executors import make_runner

    scratch = tmp_path / "scratch"
    scratch.mkdir()
    views = [demo.reference(n) for n in NAMES[:3]]
    runner = make_runner(2, None, len(views), (demo.cloud.xyz, CONFIG, False, 0.0125, False), scratch)
    try:
        seen = [i for i, _ in runner.run(views, lambda i, out: None)]
        assert seen == [0, 1, 2]
        assert not any((scratch / "worker-results").iterdir())
    finally:
        runner.close()
    assert not (scratch / "worker-results").exists()


def test_an_unaligned_broadcast_array_gets_one_aligned_copy_while_it_lives(monkeypatch):
    """dask can hand a task an unaligned array; the task works on one aligned copy per array object."""
    import gc

    monkeypatch.setattr(executors, "_ALIGNED", {})
    raw = np.random.default_rng(0).random((1000, 3))
    buf = bytearray(raw.nbytes + 1)
    xyz = np.frombuffer(buf, np.float64, offset=1).reshape(-1, 3)  # data one byte past alignment
    xyz[:] = raw
    assert not xyz.flags.aligned
    got = executors.aligned(xyz)
    assert got.flags.aligned and got.flags.c_contiguous and got is not xyz
    np.testing.assert_array_equal(got, raw)
    assert executors.aligned(xyz) is got  # once per object, not per task
    assert executors.aligned(raw) is raw and executors.aligned(0.0125) == 0.0125
    del xyz, got
    gc.collect()
    assert executors._ALIGNED == {}  # the copy goes with its array


def test_bad_run_options(demo, tmp_path, capsys):
    for kwargs, match in (({"workers": 0}, "workers"), ({"workers": 1.5}, "workers"),
                          ({"executor": "dask"}, "scheduler"), ({"executor": "spark"}, "executor"),
                          ({"scheduler": "tcp://x:1"}, "only used with the dask")):
        with pytest.raises(LimlocError, match=match):
            build_map(demo, tmp_path / "m", CONFIG, progress=False, names=NAMES[:1], **kwargs)
    base = ["build-map", str(demo.root), str(tmp_path / "m"), "--quiet"]
    assert main(base + ["--workers", "0"]) == 2
    assert "workers" in capsys.readouterr().err
    assert main(base + ["--executor", "dask"]) == 2
    assert "--scheduler" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_unreachable_scheduler(demo, tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setattr(executors, "DASK_CONNECT_TIMEOUT_S", 1)
    with pytest.raises(LimlocError, match="cannot connect"):
        build_map(demo, tmp_path / "m", CONFIG, progress=False, names=NAMES[:1], executor="dask",
                  scheduler="tcp://127.0.0.1:1")
    assert not (tmp_path / "m").exists()


def test_cli_rerun_recording(demo_dataset, tmp_path, capsys):
    ds = small_dataset(demo_dataset, tmp_path / "ds", NAMES[:2], with_depth=False)
    out, rrd = tmp_path / "map", tmp_path / "build.rrd"
    argv = ["build-map", str(ds), str(out), "--max-keypoints", "120", "--max-px", "4", "--quiet",
            "--rerun", str(rrd)]
    assert main(argv) == 0
    assert str(rrd) in capsys.readouterr().out
    stats = json.loads((out / "stats.json").read_text())
    data = read_rrd(rrd)
    assert n_instances(data["/world/cloud"]["Points3D:positions"]) > 0
    for name, s in stats["images"].items():
        kp = data[f"/world/refs/{name}/image/keypoints"]
        assert n_instances(kp["Points2D:positions"]) == s["keypoints"]
        assert f"/world/refs/{name}/image/virtual_image" in data
        assert n_instances(data[f"/world/refs/{name}/visible"]["Points3D:positions"]) > 0
    assert data["/metrics/image/lift_ratio"]["image"] == [0, 1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["build.rrd", "ds", "map"]


def test_cli_bad_rerun_path_fails_before_any_work(demo_dataset, tmp_path, capsys):
    ds = small_dataset(demo_dataset, tmp_path / "ds", NAMES[:1], with_depth=False)
    out = tmp_path / "map"
    for bad in (tmp_path / "missing" / "x.rrd", tmp_path / "x.txt"):
        assert main(["build-map", str(ds), str(out), "--quiet", "--rerun", str(bad)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and len(err.strip().splitlines()) == 1
    # Checked before the dataset is even read.
    assert main(["build-map", str(tmp_path / "no-dataset"), str(out), "--rerun", str(tmp_path / "x.txt")]) == 2
    assert ".rrd" in capsys.readouterr().err
    # Nothing at all was written: no map, no checkpoint, no partial recording.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


FORK_SERVER_PROBE = """
import os, sys, threading
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import forkserver
from limloc import executors
for k in executors.SINGLE_THREAD_ENV:
    os.environ.pop(k, None)
executors.start_workers(2)
assert not any(k in os.environ for k in executors.SINGLE_THREAD_ENV), "parent environment changed"
with ProcessPoolExecutor(2, mp_context=executors.worker_context()) as pool:
    env = [pool.submit(os.getenv, k).result() for k in executors.SINGLE_THREAD_ENV]
    threads = pool.submit(threading.active_count).result()
    server = f"/proc/{forkserver._forkserver._forkserver_pid}"
    with open(f"{server}/maps") as f:
        maps = f.read()
    with open(f"{server}/status") as f:
        server_threads = next(line.split()[1] for line in f if line.startswith("Threads:"))
print(env, threads, server_threads, "_qhull" in maps, "cv2" in maps)
"""


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="reads the fork server's /proc maps")
def test_local_workers_fork_from_a_server_that_imported_the_stages():
    """The workers come from a fork server started with SINGLE_THREAD_ENV (the parent's environment
    untouched) that has loaded scipy's Qhull and OpenCV before forking, on one thread: each worker
    starts with them imported and runs one thread."""
    proc = subprocess.run([sys.executable, "-c", FORK_SERVER_PROBE], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["['1',", "'1',", "'1']", "1", "1", "True", "True"]


def test_local_workers_see_the_environment_of_the_build_not_of_the_fork_server(demo, tmp_path, monkeypatch):
    """A variable set after the fork server started (as a later build of the same process would)
    reaches the workers; the thread settings the server started with stay where the user left none."""
    from limloc.executors import make_runner

    executors.start_workers(2)
    monkeypatch.setenv("LIMLOC_PROBE_SETTING", str(tmp_path))
    for k in executors.SINGLE_THREAD_ENV:
        monkeypatch.delenv(k, raising=False)
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    runner = make_runner(2, None, 2, (demo.cloud.xyz, CONFIG, False, 0.0125, False), scratch)
    try:
        assert runner.pool.submit(os.getenv, "LIMLOC_PROBE_SETTING").result() == str(tmp_path)
        assert [runner.pool.submit(os.getenv, k).result() for k in executors.SINGLE_THREAD_ENV] == ["1"] * 3
    finally:
        runner.close()
    assert all(k not in os.environ for k in executors.SINGLE_THREAD_ENV)


CLI_EARLY_PROBE = """
import sys
from multiprocessing import forkserver
from limloc import cli
seen = {}
build_parser = cli.build_parser
def probe():
    # What the command line has done before it imports the commands and the stages.
    seen["server"] = forkserver._forkserver._forkserver_pid is not None
    seen["stages"] = "limloc.stages" in sys.modules
    return build_parser()
cli.build_parser = probe
code = cli.main(sys.argv[1:])
print(seen["server"], seen["stages"], code)
"""


@pytest.mark.parametrize("extra, started", [(["--workers", "2"], True), (["--workers=2"], True),
                                            ([], False), (["--workers", "1"], False),
                                            (["--workers", "2", "--executor", "dask"], False)])
def test_command_line_starts_the_workers_fork_server_before_importing_the_commands(tmp_path, extra, started):
    """With local workers asked for, the fork server is running before the command line imports the
    commands (so its imports run beside the command line's); without them, none starts. The command
    itself then fails as it would (a missing dataset: exit 2)."""
    args = ["build-map", str(tmp_path / "no-dataset"), str(tmp_path / "map"), "--quiet", *extra]
    proc = subprocess.run([sys.executable, "-c", CLI_EARLY_PROBE, *args], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == [str(started), "False", "2"]
    assert proc.stderr.startswith("error: ") and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "map").exists()


@pytest.mark.parametrize("argv, workers", [
    (["build-map", "D", "M", "--workers", "3"], 3), (["build-map", "D", "M", "--workers=2"], 2),
    (["refine-poses", "D", "O", "--workers", "2"], 2), (["build-map", "D", "M"], 1),
    (["build-map", "D", "M", "--workers", "2", "--executor", "dask"], 1),
    (["build-map", "D", "M", "--executor=local", "--workers", "2"], 2),
    (["build-map", "D", "M", "--workers", "2", "--help"], 1), (["build-map", "D", "M", "--workers", "two"], 1),
    (["build-map", "D", "M", "--workers"], 1), (["build-map", "--", "--workers", "2"], 1),
])
def test_requested_workers_reads_the_command_line_as_the_parser_will(argv, workers):
    from limloc.cli import requested_workers

    assert requested_workers(argv) == workers


def test_no_dask_import_unless_asked():
    code = ("import sys, limloc.build, limloc.cli\n"
            "limloc.cli.build_parser()\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


@pytest.mark.parametrize("executor", ["local", "dask"])
def test_workers_refuse_a_truncated_image_as_the_build_does(executor, tmp_path, capfd):
    """The image checks run where the pixels are read: in a worker process the message is the
    sequential build's, one line, nothing written."""
    from tests.test_bad_input import REF0, make_tiny_dataset, truncate_file

    ds = make_tiny_dataset(tmp_path / "ds")
    truncate_file(ds / "reference" / "images" / REF0)
    expect = f"error: {ds / 'reference' / 'images' / REF0}: image data is corrupt or truncated"
    out = tmp_path / "map"
    assert main(["build-map", str(ds), str(out), "--quiet"]) == 2
    sequential = capfd.readouterr().err.strip()
    assert sequential.startswith(expect) and "\n" not in sequential
    if executor == "local":
        assert main(["build-map", str(ds), str(out), "--quiet", "--workers", "2"]) == 2
    else:
        distributed = pytest.importorskip("distributed")
        # The workers' own log of the failed task goes to their stderr, here the test's: not ours.
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                      silence_logs=logging.CRITICAL) as cluster:
            assert main(["build-map", str(ds), str(out), "--quiet", "--executor", "dask",
                         "--scheduler", cluster.scheduler_address]) == 2
    err = [ln for ln in capfd.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith(sequential), err
    # Images other workers finished first stay for --resume, and the line says so.
    left = sorted(p.name for p in tmp_path.iterdir())
    if err[0] == sequential:
        assert left == ["ds"]
    else:
        assert left == ["ds", "map.partial"] and err[0].endswith(f"kept in {tmp_path / 'map.partial'} for --resume")
