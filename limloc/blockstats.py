"""Order statistics of a long float array read block by block (a per-point file of a tiled cloud).

A median or a percentile of N values needs them sorted or partitioned, that is, all of them in
memory. Here each value's bit pattern is mapped to an unsigned key that sorts as the floats do,
and the keys are selected 16 bits at a time: one pass over the blocks per 16 bits (2 for float32,
4 for float64), counting in 65536 bins the values that agree with the ranks' bits found so far.
Memory is one block plus the counts; the results are numpy's own (np.median, np.percentile with
the default linear method) to the bit. The values must not be NaN.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from itertools import chain

import numpy as np

from .errors import LimlocError

DIGIT_BITS = 16
_UINT = {np.dtype(np.float32): np.uint32, np.dtype(np.float64): np.uint64}


def _keys(values: np.ndarray) -> np.ndarray:
    """Unsigned keys of float values that sort as the values do (negatives flipped)."""
    u = _UINT[values.dtype]
    bits = values.view(u)
    top = u(1) << u(8 * values.dtype.itemsize - 1)
    return np.where(bits & top, ~bits, bits | top)


def _value(key: int, dtype: np.dtype) -> float:
    u = _UINT[dtype]
    k = u(key)
    top = u(1) << u(8 * dtype.itemsize - 1)
    bits = k ^ top if k & top else ~k
    return np.array([bits], u).view(dtype)[0]


def order_statistics(blocks: Callable[[], Iterable[np.ndarray]], ranks: Sequence[int]) -> dict[int, np.floating]:
    """The values at 0-based ``ranks`` of the sorted concatenation of the blocks.

    blocks: called once per pass, yields the (n_i,) float32 or float64 blocks, the same each time.
    Returns {rank: value} in the blocks' dtype.
    """
    # The first block gives the dtype; the first pass's counts give n (no pass of its own).
    first_pass = iter(blocks())
    first = next(first_pass, None)
    dtype = first.dtype if first is not None else np.dtype(np.float64)
    if dtype not in _UINT:
        raise LimlocError(f"order statistics need float32 or float64 blocks of one dtype, got {dtype}")
    bits = 8 * dtype.itemsize
    u = _UINT[dtype]
    # Per rank: the key bits found so far (prefix) and the rank left inside that prefix's values.
    state = {r: (0, r) for r in ranks}
    for shift in range(bits - DIGIT_BITS, -1, -DIGIT_BITS):
        top = shift + DIGIT_BITS == bits  # the first pass: every value has the empty prefix
        prefixes = sorted({p for p, _ in state.values()})
        counts = {p: np.zeros(1 << DIGIT_BITS, np.int64) for p in prefixes}
        for b in (chain([] if first is None else [first], first_pass) if top else blocks()):
            if b.dtype != dtype:
                raise LimlocError(f"order statistics need float32 or float64 blocks of one dtype, got {b.dtype}")
            k = _keys(np.ascontiguousarray(b))
            digit = ((k >> u(shift)) & u((1 << DIGIT_BITS) - 1)).astype(np.int64)
            if top:
                counts[0] += np.bincount(digit, minlength=1 << DIGIT_BITS)
                continue
            high = k >> u(shift + DIGIT_BITS)
            for p in prefixes:
                counts[p] += np.bincount(digit[high == u(p)], minlength=1 << DIGIT_BITS)
        if top:
            n = int(counts[0].sum())
            if any(not 0 <= r < n for r in ranks):
                raise LimlocError(f"ranks {list(ranks)} outside 0..{n - 1}")
        for r, (p, left) in state.items():
            cum = np.cumsum(counts[p])
            d = int(np.searchsorted(cum, left, side="right"))
            state[r] = ((p << DIGIT_BITS) | d, left - (int(cum[d - 1]) if d else 0))
    return {r: _value(p, dtype) for r, (p, _) in state.items()}


def median(blocks: Callable[[], Iterable[np.ndarray]], n: int) -> float:
    """np.median of the n values of the blocks."""
    if n <= 0:
        raise LimlocError("median of no values")
    ranks = (n // 2,) if n % 2 else (n // 2 - 1, n // 2)
    v = order_statistics(blocks, ranks)
    # np.median's arithmetic: the mean of the middle values in their dtype.
    return float(np.mean(np.array([v[r] for r in ranks])))


def percentiles(blocks: Callable[[], Iterable[np.ndarray]], n: int, q: Sequence[float]) -> np.ndarray:
    """np.percentile(values, q) (linear method) of the n float64 values of the blocks, (len(q),)."""
    if n <= 0:
        raise LimlocError("percentiles of no values")
    qs = np.true_divide(np.asarray(q, np.float64), 100)
    # numpy's linear method: virtual index (n - 1) q, a lerp between its two neighbours (both the
    # last value at the top), taken from b's side for t >= 0.5 as numpy does.
    virtual = (n - 1) * qs
    lo = np.floor(virtual)
    t = virtual - lo
    lo = lo.astype(np.int64)
    hi = lo + 1
    top = virtual >= n - 1
    lo[top] = hi[top] = n - 1
    v = order_statistics(blocks, sorted(set(lo.tolist()) | set(hi.tolist())))
    a = np.array([v[i] for i in lo.tolist()], np.float64)
    b = np.array([v[i] for i in hi.tolist()], np.float64)
    with np.errstate(invalid="ignore"):  # inf - inf, as in numpy
        diff = b - a
        out = a + diff * t
        np.subtract(b, diff * (1 - t), out=out, where=t >= 0.5)
    return out


def file_blocks(path, blocks: Sequence[slice]) -> Callable[[], Iterable[np.ndarray]]:
    """A ``blocks`` callable over slices of a (N,) .npy file, each slice mapped only while read."""
    def read():
        for s in blocks:
            m = np.load(path, mmap_mode="r")
            try:
                yield np.array(m[s])
            finally:
                del m
    return read


def array_blocks(a: np.ndarray, size: int = 1 << 22) -> Callable[[], Iterable[np.ndarray]]:
    """A ``blocks`` callable over an in-memory (N,) array, in blocks of ``size`` values."""
    a = np.asarray(a).reshape(-1)
    return lambda: (a[i:i + size] for i in range(0, max(len(a), 1), size))
