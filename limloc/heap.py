"""glibc's heap thresholds for the processes that build maps.

Each reference image allocates and frees arrays the size of its frustum (tens of MB) several times
over. With glibc's defaults the heap's top goes back to the kernel whenever more than twice the
(dynamic, at most 32 MiB) mmap threshold of it is free, and the next image faults the same pages in
again, zeroed: on 7-Scenes 1.4M minor faults and ~5 s of system time in a 113-image build (2 workers,
28 s). distributed's nanny is worse: it starts workers with ``MALLOC_TRIM_THRESHOLD_=65536``, which
also freezes the mmap threshold at 128 KiB, so every such array is a fresh mapping (47M-point city,
2 workers: 2.26 s per image and 13 s of system time against 1.32 s and 6 s).

:func:`keep_heap` makes arrays up to :data:`MMAP_THRESHOLD` come from the heap and keeps up to
:data:`TRIM_THRESHOLD` of freed heap for the next image. It costs some peak memory (what a process
keeps, and the heap's fragments): 7-Scenes, 2 workers, 27.7 / 28.6 s -> 26.4 / 26.8 s, 1.4-1.8M ->
0.17M minor faults, the largest process 0.61 -> 0.68 GB; 289M-point city by tiles, 30 references,
two pairs: 0.43 / 0.41 -> 0.34 / 0.39 s per image without features, peak 1.29 / 1.18 -> 1.45 / 1.34 GB.
"""

from __future__ import annotations

import functools

# glibc's own ceiling for its dynamic mmap threshold (DEFAULT_MMAP_THRESHOLD_MAX on 64 bits): larger
# arrays (a city frustum's columns) stay separate mappings, handed back as soon as they are freed.
MMAP_THRESHOLD = 32 << 20
# Freed heap kept for reuse: as fast as 2 GiB on 7-Scenes; on the city (30 references) the peak grew
# 0.3 GB at 1 GiB and 0.16 GB at this; a 200-reference build of the 289M city 1.70 -> 2.20 GB.
TRIM_THRESHOLD = 256 << 20

_M_TRIM_THRESHOLD = -1  # mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3


@functools.cache  # once per process
def keep_heap() -> bool:
    """Set this process's glibc mmap threshold to MMAP_THRESHOLD and trim threshold to
    TRIM_THRESHOLD. Returns False where the C library is not glibc (nothing is changed)."""
    import ctypes

    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) & bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
