"""How local worker processes start: forked from a server process that imported the stages once
('forkserver'), else spawned.

Standard library only, so that the command line can start the server before it imports the
commands and the stages (:func:`limloc.cli.main`): the server's imports then run beside this
process's own. :mod:`limloc.executors` runs the workers.
"""

from __future__ import annotations

import os

# Set for the local workers (unless the user set them): N processes already fill the cores, and
# idle BLAS threads spinning in one worker steal the core of the other (measured: 2x per image).
SINGLE_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


# What a local worker imports before its first task (numpy, scipy, OpenCV and the stages: 0.7-1.1 s
# here): imported once by the fork server, whose forked workers start with them in place, instead
# of by each spawned worker while the others compete for the same cores.
WORKER_MODULES = ("cv2", "limloc.executors", "limloc.stages")


def worker_context():
    """The multiprocessing context of the local workers: 'forkserver' (a single-threaded server
    process that has imported WORKER_MODULES, started with SINGLE_THREAD_ENV), else 'spawn'.

    The server is one per process and lives as long as this process. Libraries that read the
    environment once, when loaded (BLAS thread pools), keep what the server started with; the
    workers take on the build process's environment when their pool starts
    (:func:`limloc.executors._init_worker`)."""
    import multiprocessing

    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(WORKER_MODULES))
    return ctx


def start_workers(workers: int, executor: str = "local") -> None:
    """Start the local workers' fork server now (workers > 1, local executor) with SINGLE_THREAD_ENV,
    so that its imports run while this process does its own (the command line, before it imports the
    commands) or loads the cloud (:func:`limloc.build.build_map`); a no-op otherwise, where there is
    no fork server, or when it is running. Returns at once: the server imports on its own. This
    process's environment is left as it was."""
    if workers <= 1 or executor != "local":
        return
    ctx = worker_context()
    if ctx.get_start_method() != "forkserver":
        return
    from multiprocessing import forkserver

    unset = [k for k in SINGLE_THREAD_ENV if k not in os.environ]
    os.environ.update({k: "1" for k in unset})
    try:
        forkserver.ensure_running()
    finally:
        for k in unset:
            os.environ.pop(k, None)
