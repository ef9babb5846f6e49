"""limloc.heap: a build process reuses the heap it freed instead of faulting fresh pages in."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from limloc.heap import MMAP_THRESHOLD, TRIM_THRESHOLD

ROOT = Path(__file__).resolve().parents[1]

# Allocate, write and free BLOCKS arrays of BLOCK bytes (a frustum's worth, each under the mmap
# threshold, together over glibc's default trim threshold) twice; report the second round's faults.
ROUNDS = """
import ctypes, json, resource, sys
from limloc.heap import keep_heap
kept = keep_heap() if sys.argv[1] == "1" else None
libc = ctypes.CDLL("libc.so.6")
libc.prctl(41, 1, 0, 0, 0)  # PR_SET_THP_DISABLE: one fault per 4 KiB page, whatever the kernel's THP mode
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
BLOCK, BLOCKS = int(sys.argv[2]), int(sys.argv[3])
def allocate_and_free():
    blocks = [libc.malloc(BLOCK) for _ in range(BLOCKS)]
    for b in blocks:
        ctypes.memset(b, 1, BLOCK)
    for b in blocks:
        libc.free(b)
allocate_and_free()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
allocate_and_free()
print(json.dumps({"kept": kept, "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before}))
"""


def _second_round_faults(keep: bool, block: int, blocks: int) -> dict:
    # glibc's defaults, not whatever malloc settings this test process was started with
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    env["PYTHONPATH"] = str(ROOT)
    out = subprocess.run([sys.executable, "-c", ROUNDS, "1" if keep else "0", str(block), str(blocks)],
                         env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def _glibc() -> bool:
    try:
        return (os.confstr("CS_GNU_LIBC_VERSION") or "").startswith("glibc")
    except (ValueError, OSError, AttributeError):  # no such name: not glibc
        return False


@pytest.mark.skipif(not _glibc(), reason="glibc's mallopt only")
def test_keep_heap_reuses_freed_frustum_sized_arrays():
    block, blocks = 16 << 20, 12  # 192 MiB in blocks under MMAP_THRESHOLD, beyond glibc's 64 MiB trim
    assert block < MMAP_THRESHOLD and block * blocks < TRIM_THRESHOLD
    pages = block * blocks // os.sysconf("SC_PAGE_SIZE")
    default = _second_round_faults(False, block, blocks)
    kept = _second_round_faults(True, block, blocks)
    assert kept["kept"] is True
    # glibc's defaults hand most of it back and fault it in again; kept, the pages are reused
    assert default["faults"] > pages // 2, default
    assert kept["faults"] < pages // 50, kept
