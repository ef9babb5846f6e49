"""Running a build's per-image work: in this process, in local worker processes, or on a dask
cluster, and keeping finished results in a checkpoint so an interrupted build can be resumed.

None of it changes the map: :mod:`limloc.build` merges the results in reference order.

* ``workers=N``: N local processes (forked by a 'forkserver' that imported the stages once,
  :mod:`limloc.workers`, started by the command line before it imports the commands, else when the
  build starts; 'spawn' where there is none), each memory-mapping the cloud from a ``.npy`` written
  once into the map's temporary directory, so the cloud is not sent with every task, and the
  cloud's spatial index, built once by this process while the workers start. Their results come
  back as files in that directory, not through the pool's pipe. Callers of build_map
  with workers > 1 in a script need the usual ``if __name__ == "__main__":`` guard of multiprocessing.
* ``executor="dask"``: the same work units on a dask.distributed cluster; the cloud is broadcast
  to the workers once, and the workers read the images and depth maps at the dataset's paths
  (a shared filesystem, or the dataset copied to the same path on every machine) with the same
  limloc version installed.
* a tile store (limloc.tiled.TiledCloud) goes to local and dask workers as itself, a path and a
  frame: each worker reads the tiles its images see, nothing is broadcast, and consecutive images
  go to one worker in runs of AFFINITY_RUN (dask: placed tasks; local: one task per run).
* checkpoints: each finished result is stored in ``OUT.partial/`` under a key of the config, the
  cloud, the image's camera, pose and file contents; a resumed build reuses the matching ones.

A runner yields ``(i, (ImageResult, ReferenceStages or None))`` in index order; the stages come
back (without their frustum columns and shelled points) only when a hook wants them. ``run`` takes
the images' features when they are already extracted (pose refinement's re-lifts).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import shutil
import time
import uuid
import weakref
from dataclasses import replace
from pathlib import Path

import numpy as np

from .atomic import write_npz_atomic
from .cache import hash_array, hash_file
from .errors import LimlocError
from .features import FeatureConfig, Features
from .heap import keep_heap
from .stages import BuildConfig, ImageResult, run_reference, stage_features
from .tiled import TiledCloud
from .workers import SINGLE_THREAD_ENV, WORKER_MODULES, start_workers, worker_context  # noqa: F401  (re-exported)

EXECUTORS = ("local", "dask")
CHECKPOINT_SUFFIX = ".partial"
# Results buffered ahead of the next one in reference order, per worker (bounds parent memory).
WINDOW_PER_WORKER = 3
# A build on workers sends consecutive images (neighbours on a capture's trajectory, which read the same
# tiles) to one worker in runs of this many, so that the worker's tile cache serves them.
AFFINITY_RUN = 4
DASK_CONNECT_TIMEOUT_S = 20


def check_run_options(workers: int, executor: str, scheduler: str | None) -> None:
    """Raise LimlocError for a bad ``--workers`` / ``--executor`` / ``--scheduler`` combination."""
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise LimlocError(f"workers must be an integer >= 1, got {workers!r}")
    if executor not in EXECUTORS:
        raise LimlocError(f"unknown executor {executor!r} (known: {', '.join(EXECUTORS)})")
    if executor == "dask" and not scheduler:
        raise LimlocError("the dask executor needs a scheduler address (--scheduler tcp://HOST:PORT)")
    if executor != "dask" and scheduler:
        raise LimlocError("a scheduler address is only used with the dask executor (--executor dask)")


def checkpoint_dir(out_dir: str | os.PathLike) -> Path:
    """Where a build of ``out_dir`` keeps its finished per-image results: ``OUT.partial/``."""
    out = Path(out_dir)
    return out.with_name(out.name + CHECKPOINT_SUFFIX)


def remove_empty_checkpoint(out_dir: str | os.PathLike) -> int:
    """After a failed build: a checkpoint without a finished result is removed (nothing to resume).
    Returns how many finished results it keeps."""
    root = checkpoint_dir(out_dir)
    kept = len(list(root.glob("*.npz"))) if root.is_dir() else 0
    if root.is_dir() and not kept:
        shutil.rmtree(root, ignore_errors=True)
    return kept


def _hash_file(h, path: Path | None) -> None:
    if path is None:
        h.update(b"-")
    else:
        hash_file(h, path)


def build_key(config: BuildConfig, xyz, with_ground_truth: bool) -> str:
    """Identity of everything a per-image result depends on besides the image itself: the code
    version, the config (with the spacing resolved), the ground-truth switch and the (P, 3) cloud
    (or a limloc.tiled.TiledCloud: its store's index and tile files)."""
    from . import __version__

    h = hashlib.sha256()
    h.update(json.dumps({"version": __version__, "config": config.to_dict(), "gt": bool(with_ground_truth)},
                        sort_keys=True).encode())
    if isinstance(xyz, TiledCloud):
        h.update(f"tiles:{xyz.fingerprint()}".encode())
    else:
        hash_array(h, np.asarray(xyz, np.float64))
    return h.hexdigest()


def image_key(key: str, view, with_ground_truth: bool) -> str:
    """Identity of one reference image's result: the build key, its name, camera, pose and the
    bytes of its image (and depth map when ground truth is measured)."""
    cam = view.camera
    h = hashlib.sha256()
    h.update(json.dumps([key, view.name, cam.model, cam.width, cam.height,
                         [float(p) for p in cam.params]]).encode())
    hash_array(h, np.asarray(view.pose.R, np.float64))
    hash_array(h, np.asarray(view.pose.t, np.float64))
    _hash_file(h, Path(view.image_path))
    _hash_file(h, Path(view.depth_path) if with_ground_truth and view.depth_path is not None else None)
    return h.hexdigest()


class ResultStore:
    """Finished per-image results of a build, one ``<image key>.npz`` each (written to a temporary
    sibling and renamed, so a file that exists is complete). A changed config, cloud, pose or
    image changes the key, so stale results are never reused."""

    def __init__(self, root: Path, keep: bool):
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise LimlocError(f"{self.root}: checkpoint path exists and is not a directory")
        if not keep:
            shutil.rmtree(self.root, ignore_errors=True)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        return self.root / f"{key[:40]}.npz"

    def has(self, key: str) -> bool:
        return self.path(key).is_file()

    def save(self, key: str, r: ImageResult) -> None:
        f = r.features
        meta = {"key": key, "name": r.name, "image_size": list(f.image_size), "frustum_points": r.frustum_points,
                "visible_points": r.visible_points, "seconds": r.seconds, "timings": r.timings,
                "vis_counts": r.vis_counts}
        arrays = {"keypoints": f.keypoints, "descriptors": f.descriptors, "scores": f.scores,
                  "point_idx": r.point_idx, "reason": r.reason,
                  "meta": np.frombuffer(json.dumps(meta).encode(), np.uint8)}
        if r.lift_errors is not None:
            arrays["lift_errors"] = r.lift_errors
        if r.xyz is not None:
            arrays["xyz"] = r.xyz
        if r.fates is not None:
            arrays["fates"] = r.fates
        if r.edge_risk is not None:
            arrays["edge_risk"] = r.edge_risk
        write_npz_atomic(self.path(key), **arrays)

    def load(self, key: str, name: str) -> ImageResult | None:
        """The stored result, or None when it is missing or unreadable (it is then recomputed)."""
        try:
            with np.load(self.path(key), allow_pickle=False) as z:
                meta = json.loads(z["meta"].tobytes().decode())
                if meta["key"] != key or meta["name"] != name or "fates" not in z.files \
                        or "edge_risk" not in z.files:
                    return None
                feats = Features(z["keypoints"], z["descriptors"], z["scores"], tuple(meta["image_size"]))
                vis = meta["vis_counts"]
                return ImageResult(
                    name=name, features=feats, point_idx=z["point_idx"], reason=z["reason"],
                    frustum_points=int(meta["frustum_points"]), visible_points=int(meta["visible_points"]),
                    seconds=float(meta["seconds"]), timings=dict(meta["timings"]),
                    vis_counts=None if vis is None else {k: tuple(v) for k, v in vis.items()},
                    lift_errors=z["lift_errors"] if "lift_errors" in z.files else None,
                    xyz=z["xyz"] if "xyz" in z.files else None,
                    fates=z["fates"], edge_risk=z["edge_risk"],
                )
        except (OSError, ValueError, KeyError, LimlocError):
            return None

    def remove(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)


def _pack(stages, keep_stages: bool):
    """What a worker sends back: the result, and the stages only when a hook wants them (without
    the frustum columns and shell-compressed points, which nothing downstream reads)."""
    return stages.result(), (stages.slim() if keep_stages else None)


# Per-process state of a local worker, set once by _init_worker (the cloud and its spatial index
# are memory-mapped, so all workers share one copy in the page cache).
_WORKER: dict = {}


def _init_worker(cloud_npy: str, config: BuildConfig, with_gt: bool, spacing: float | str | None,
                 keep_stages: bool, index_dir: str | None = None, results_dir: str | None = None,
                 environ: dict[str, str] | None = None) -> None:
    import cv2

    if environ is not None:
        # The build process's environment now (a forked worker has the fork server's, from when it
        # started), as a spawned worker would inherit it: LIMLOC_* settings, the cache root.
        os.environ.clear()
        os.environ.update(environ)

    cv2.setNumThreads(1)  # OpenCV's own thread pool, for the same reason as SINGLE_THREAD_ENV
    keep_heap()
    if isinstance(spacing, str):  # per-point spacing, mapped like the cloud
        spacing = np.load(spacing, mmap_mode="r")
    # A tiled cloud comes as itself (a path and a frame): the worker reads its own tiles.
    xyz = np.load(cloud_npy, mmap_mode="r") if isinstance(cloud_npy, str) else cloud_npy
    _WORKER.update(xyz=xyz, config=config, with_gt=with_gt, spacing=spacing,
                   keep_stages=keep_stages, index_dir=index_dir, results_dir=results_dir)


def _local_task(view, features: Features | None = None):
    w = _WORKER
    if w.get("index_dir"):
        # The parent's index, written while this worker started (before any task was sent).
        from .spatial import load_index
        from .visibility import remember_index

        remember_index(w["xyz"], load_index(w.pop("index_dir")))
    # keep_shelled=False: _pack drops the shelled points anyway.
    return _pack(run_reference(view, w["xyz"], w["config"], w["with_gt"], w["spacing"], keep_shelled=False,
                               features=features), w["keep_stages"])


def _local_run(views, features):
    """:func:`_local_task` over consecutive images in one worker (a tiled cloud's tile cache serves
    them): (the file holding the packed results (:func:`send_by_file`), this worker's pid, the
    tiles it has decoded so far)."""
    out = [_local_task(v, f) for v, f in zip(views, features)]
    xyz = _WORKER["xyz"]
    return send_by_file(out, _WORKER["results_dir"]), os.getpid(), xyz.reads if isinstance(xyz, TiledCloud) else None


def send_by_file(obj, directory: str) -> str:
    """Pickle obj into a new file in ``directory`` and return its path (:func:`receive_by_file`).

    A local worker's results (megabytes of descriptors per image) travel this way rather than
    through the pool's pipe: there, the receiving thread spent ~25 ms per image in 64 KiB pipe
    reads (page frees and lock spinning; 3.0 CPU-s over the 113 7-Scenes images, 9.6 over a
    200-image city), on the cores the workers need; by file, 0.8 CPU-s over the 7-Scenes images.
    """
    import pickle

    path = os.path.join(directory, f"{os.getpid()}-{uuid.uuid4().hex}.pkl")
    with open(path, "wb") as f:
        pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)
    return path


def receive_by_file(path: str):
    """The object :func:`send_by_file` wrote to ``path``; the file is removed."""
    import pickle

    with open(path, "rb") as f:
        obj = pickle.load(f)
    os.unlink(path)
    return obj


def _settle(images: list, run) -> None:
    """Complete the images' futures from their run's (the run's results read back from its file)."""
    if run.cancelled():
        for image in images:
            image.cancel()
        return
    try:
        out = receive_by_file(run.result()[0])
    except BaseException as e:  # the run's own failure, or its file unreadable
        for image in images:
            image.set_exception(e)
        return
    for image, result in zip(images, out):
        image.set_result(result)


# A dask worker's aligned copies of the broadcast arrays: {id: (weak reference to the array, copy)}.
_ALIGNED: dict[int, tuple[weakref.ref, np.ndarray]] = {}


def aligned(arr):
    """``arr`` itself when it is aligned (or not an array); else an aligned copy, made once and
    kept while ``arr`` lives (the same copy for every task given that object).

    dask deserializes a scattered array in place in its message frames, which can leave it
    unaligned; numpy's gathers then copy such an array whole on each call (7-Scenes with two
    dask workers: visibility 0.36 s per image against 0.11 s in local workers, the same map).
    """
    if not isinstance(arr, np.ndarray) or arr.flags.aligned:
        return arr
    hit = _ALIGNED.get(id(arr))
    if hit is not None and hit[0]() is arr:
        return hit[1]
    copy = np.require(arr, requirements="A")
    _ALIGNED[id(arr)] = (weakref.ref(arr, lambda _, k=id(arr): _ALIGNED.pop(k, None)), copy)
    return copy


def _dask_task(view, xyz, config: BuildConfig, with_gt: bool, spacing: float | None, keep_stages: bool,
               features: Features | None = None):
    # xyz is the worker's copy of the broadcast cloud: the same object for every task on that
    # worker (its aligned copy too), so limloc.visibility's per-array index cache builds the index
    # once per worker.
    import cv2
    from distributed import get_worker

    # One task thread per worker process (dask worker --nthreads 1, as many processes as cores):
    # OpenCV's own pool spinning in one worker steals the core of the other, as in the local
    # workers (distributed's nanny already sets OMP/MKL/OPENBLAS_NUM_THREADS=1 for BLAS).
    cv2.setNumThreads(1)
    keep_heap()  # distributed's nanny leaves every frustum-sized array a fresh mapping
    xyz, spacing = aligned(xyz), aligned(spacing)
    packed = _pack(run_reference(view, xyz, config, with_gt, spacing, keep_shelled=False, features=features),
                   keep_stages)
    # Where it ran, and the tiles that worker has decoded so far (its cache misses).
    return packed, get_worker().address, xyz.reads if isinstance(xyz, TiledCloud) else None


def _in_order(n: int, submit, wait_first, window: int, on_done):
    """Run tasks 0..n-1 with at most ``window`` ahead of the next one due; yield (i, result) in
    index order. ``submit(i)`` returns a future, ``wait_first(futures)`` the done ones;
    ``on_done(i, result)`` sees each result as soon as it completes (any order)."""
    running: dict = {}
    done: dict[int, object] = {}
    next_submit = next_yield = 0
    while next_yield < n:
        while next_submit < n and next_submit < next_yield + window:
            running[submit(next_submit)] = next_submit
            next_submit += 1
        if next_yield not in done:
            for fut in wait_first(list(running)):
                i = running.pop(fut)
                done[i] = fut.result()
                on_done(i, done[i])
        while next_yield in done:
            yield next_yield, done.pop(next_yield)
            next_yield += 1


def threaded(fn, items, threads: int):
    """fn over items on a pool of ``threads`` threads (for work whose kernels release the GIL),
    results yielded in the items' order through the builds' own window (:func:`_in_order`: a few
    ahead at most, so memory stays a few items' worth). One thread runs them in this one."""
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

    items = list(items)
    n = max(1, int(threads))
    if n == 1:
        yield from map(fn, items)
        return
    with ThreadPoolExecutor(n) as pool:
        for _, out in _in_order(len(items), lambda i: pool.submit(fn, items[i]),
                                lambda fs: wait(fs, return_when=FIRST_COMPLETED).done, n + 1, lambda i, out: None):
            yield out


def make_runner(workers: int, client, n: int, args: tuple, scratch: Path):
    """The runner for n images (None when there is nothing to compute). client: a dask Client or
    None (local); args: (xyz, config, with_gt, spacing, keep_stages); scratch: a directory for the
    local workers' cloud file."""
    if n == 0:
        return None
    if client is not None:
        return _DaskPool(client, *args)
    if workers > 1 and n > 1:
        return _LocalPool(min(workers, n), *args, scratch)
    return _Sequential(*args)


def _timed_features(view, config: FeatureConfig) -> tuple[Features, float]:
    t0 = time.perf_counter()
    feats = stage_features(view, config)
    return feats, time.perf_counter() - t0


class _Sequential:
    """Runs the images one after the other in this process.

    Without given features, the next image's are extracted on a second thread while this image's
    geometric stages run (torch, OpenCV and numpy release the GIL in their kernels). The image's
    timings still count its extraction. (Giving torch one core fewer meanwhile did not pay: ALIKED's
    113-image 7-Scenes map took 90.9 s against 91.2 s, DISK's 122.4 s against 103.5 s.)
    """

    workers = 1

    def __init__(self, xyz, config, with_gt, spacing, keep_stages):
        self.args = (xyz, config, with_gt, spacing)
        self.keep_stages = keep_stages

    def run(self, views, on_done, features=None):
        from concurrent.futures import ThreadPoolExecutor

        views = list(views)
        config: BuildConfig = self.args[1]
        with ThreadPoolExecutor(1) as ahead:
            pending = ahead.submit(_timed_features, views[0], config.features) if features is None and views else None
            for i, view in enumerate(views):
                if pending is not None:
                    feats, secs = pending.result()
                    pending = ahead.submit(_timed_features, views[i + 1], config.features) if i + 1 < len(views) else None
                else:  # given features (pending is set for every image otherwise)
                    feats, secs = features[i], None
                st = run_reference(view, *self.args, keep_shelled=self.keep_stages, features=feats)
                if secs is not None:
                    st = replace(st, timings={**st.timings, "features": secs},
                                 seconds=st.seconds - st.timings["features"] + secs)
                out = (st.result(), st if self.keep_stages else None)
                on_done(i, out)
                yield i, out

    def close(self, wait: bool = True):
        pass


class _LocalPool:
    """Worker processes on this machine (:func:`worker_context`: forked from a server process that
    has no thread pools or locks of this one) that map the cloud from a .npy file instead of
    receiving it with every task."""

    def __init__(self, workers, xyz, config, with_gt, spacing, keep_stages, scratch: Path):
        from concurrent.futures import ProcessPoolExecutor

        from .spatial import build_index, save_index
        from .visibility import LAZY_INDEX_MIN_POINTS

        self.workers = workers
        self.npy = scratch / "cloud.npy"
        self.spacing_npy = self.index_dir = None
        self.tiled = isinstance(xyz, TiledCloud)
        self.tile_reads: dict[str, int] = {}  # worker -> tiles it decoded (a tiled cloud)
        self.placed: dict[int, str] = {}  # image position -> the worker that ran it (a tiled cloud)
        self.results = scratch / "worker-results"  # the workers' results, each read back once
        self.results.mkdir(exist_ok=True)
        if self.tiled:
            cloud = xyz  # each worker reads the tiles its images see
        else:
            xyz = np.ascontiguousarray(xyz, np.float64)
            np.save(self.npy, xyz)
            cloud = str(self.npy)
            if np.ndim(spacing):
                self.spacing_npy = scratch / "spacing.npy"
                np.save(self.spacing_npy, np.asarray(spacing))
                spacing = str(self.spacing_npy)
            # One spatial index for all workers, memory-mapped like the cloud (as compute_visibility
            # would build it lazily in each).
            self.index_dir = scratch / "cloud-index" if len(xyz) >= LAZY_INDEX_MIN_POINTS else None
        # Spawned workers (no fork server) start on submit and inherit the environment then: keep it
        # until close; a fork server not running yet starts with it.
        self.env = {k: os.environ.get(k) for k in SINGLE_THREAD_ENV if k not in os.environ}
        os.environ.update({k: "1" for k in self.env})
        try:
            start_workers(workers)
            ctx = worker_context()
            self.pool = ProcessPoolExecutor(
                workers, mp_context=ctx, initializer=_init_worker,
                initargs=(cloud, config, with_gt, spacing, keep_stages,
                          None if self.index_dir is None else str(self.index_dir), str(self.results),
                          dict(os.environ)))
            # Spawned workers import everything themselves: start them first, their imports overlap
            # the index build. A fork server forks only once its own imports are done (a start waits
            # for them): build the index while it finishes, then start the workers.
            spawned = ctx.get_start_method() == "spawn"
            for _ in range(workers if spawned else 0):
                self.pool.submit(os.getpid)
            if self.index_dir is not None:
                save_index(build_index(xyz), self.index_dir)
            for _ in range(0 if spawned else workers):
                self.pool.submit(os.getpid)
        except BaseException:
            self.close()
            raise

    def run(self, views, on_done, features=None):
        from concurrent.futures import FIRST_COMPLETED, Future, wait

        def feats(i):
            return None if features is None else features[i]

        def wait_first(fs):
            return wait(fs, return_when=FIRST_COMPLETED).done

        # A tile store: runs of AFFINITY_RUN consecutive images (neighbours on the trajectory, which
        # see the same tiles) go to one worker as one task, so that its tile cache serves them
        # rather than every worker decoding every tile (as the dask runs do). In memory: one image.
        length = AFFINITY_RUN if self.tiled else 1
        pending: dict = {}

        def submit(i):
            if i not in pending:
                run = range(i, min(i + length, len(views)))
                task = self.pool.submit(_local_run, [views[j] for j in run], [feats(j) for j in run])
                if self.tiled:
                    task.add_done_callback(functools.partial(self._ran, list(run)))
                for j in run:
                    pending[j] = Future()
                task.add_done_callback(functools.partial(_settle, [pending[j] for j in run]))
            return pending.pop(i)

        # Tiled: two runs per worker in flight, so a worker that finishes its run takes the next at once.
        window = 2 * AFFINITY_RUN * self.workers if self.tiled else WINDOW_PER_WORKER * self.workers
        yield from _in_order(len(views), submit, wait_first, window, on_done)

    def _ran(self, images: list[int], run) -> None:
        """Where a run of images ran (the worker's pid) and the tiles that worker has decoded."""
        if not run.cancelled() and run.exception() is None:
            _, pid, reads = run.result()
            worker = f"pid {pid}"
            self.placed.update(dict.fromkeys(images, worker))
            self.tile_reads[worker] = max(reads, self.tile_reads.get(worker, 0))

    def close(self, wait: bool = True):
        """Stop the workers and remove their files; again, nothing. wait=False (every result is in):
        the workers wind down on their own while the caller goes on (the join took 0.14 s)."""
        if getattr(self, "closed", False):
            return
        self.closed = True
        try:
            if hasattr(self, "pool"):
                self.pool.shutdown(wait=wait, cancel_futures=True)
        finally:
            for k in self.env:
                os.environ.pop(k, None)
            self.npy.unlink(missing_ok=True)
            if getattr(self, "spacing_npy", None) is not None:
                self.spacing_npy.unlink(missing_ok=True)
            if self.index_dir is not None:
                shutil.rmtree(self.index_dir, ignore_errors=True)
            if hasattr(self, "results"):  # results of runs cancelled or never read
                shutil.rmtree(self.results, ignore_errors=True)


def connect_dask(scheduler: str):
    """A dask.distributed Client of the scheduler at ``scheduler``, or LimlocError."""
    try:
        from distributed import Client
    except ImportError as e:
        raise LimlocError("the dask executor needs the 'distributed' package (pip install "
                          "'dask[distributed]')") from e
    try:
        return Client(scheduler, timeout=f"{DASK_CONNECT_TIMEOUT_S}s")
    except (OSError, TimeoutError, ValueError) as e:
        raise LimlocError(f"cannot connect to the dask scheduler at {scheduler} ({e})") from e


class _DaskPool:
    """Tasks on a dask.distributed cluster. The cloud is broadcast once to every worker; images and
    depth maps are read by the workers, so they must see the dataset at the same path."""

    def __init__(self, client, xyz, config, with_gt, spacing, keep_stages):
        self.client = client
        self.addresses = sorted(client.scheduler_info(n_workers=-1).get("workers", {}))
        self.workers = max(len(self.addresses), 1)  # sizes the submission window and the runs
        self.placed: dict[int, str] = {}  # image position -> the worker that ran it
        self.tile_reads: dict[str, int] = {}  # worker -> tiles it decoded (a tiled cloud)
        # A tiled cloud is a path and a frame: each worker keeps one copy and reads its own tiles.
        tiled = isinstance(xyz, TiledCloud)
        self.cloud = client.scatter(xyz if tiled else np.ascontiguousarray(xyz, np.float64), broadcast=True)
        if np.ndim(spacing):  # per-point spacing: broadcast once like the cloud, not with every task
            spacing = client.scatter(np.asarray(spacing), broadcast=True)
        self.args = (config, with_gt, spacing, keep_stages)
        self.futures: list = []

    def run(self, views, on_done, features=None):
        from distributed import wait

        def submit(i):
            # Runs of AFFINITY_RUN images per worker, in turn; a worker that leaves does not
            # strand its runs (allow_other_workers).
            where = [self.addresses[(i // AFFINITY_RUN) % len(self.addresses)]] if self.addresses else None
            fut = self.client.submit(_dask_task, views[i], self.cloud, *self.args,
                                     None if features is None else features[i], pure=False,
                                     key=f"limloc-build-{i}-{uuid.uuid4().hex}", workers=where,
                                     allow_other_workers=True)
            self.futures.append(fut)
            return fut

        def done(i, out):
            packed, address, reads = out
            self.placed[i] = address
            if reads is not None:
                self.tile_reads[address] = max(reads, self.tile_reads.get(address, 0))
            on_done(i, packed)

        # The window holds a run for every worker, so that each has its next images queued.
        window = max(WINDOW_PER_WORKER, AFFINITY_RUN) * self.workers
        for i, out in _in_order(len(views), submit, lambda fs: wait(fs, return_when="FIRST_COMPLETED").done,
                                window, done):
            yield i, out[0]

    def close(self, wait: bool = True):
        # The client belongs to build_map, which closes it.
        if getattr(self, "closed", False):
            return
        self.closed = True
        self.client.cancel([f for f in self.futures if not f.done()] + [self.cloud])
