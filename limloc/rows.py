"""Per-row tests, medians and per-column bounds of (N, C) arrays, computed one column at a time.

numpy reduces an (N, 3) array over its rows (``a.min(axis=0)``, ``(a >= lo).all(axis=1)``) several
times slower than it reduces each strided column (70 ms against 8 ms for 2M points here): the
inner loop runs over 3 values. Clouds, pixels and tiles pass through these on every image.
"""

from __future__ import annotations

import numpy as np


def bounds(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo (C,), hi (C,)) = a.min(axis=0), a.max(axis=0) of an (N, C) array, N >= 1 (NaN where
    a column holds one, as numpy's)."""
    a = np.asarray(a)
    return (np.array([a[:, c].min() for c in range(a.shape[1])]),
            np.array([a[:, c].max() for c in range(a.shape[1])]))


def in_box(a: np.ndarray, lo, hi) -> np.ndarray:
    """(N,) bool: ((a >= lo) & (a <= hi)).all(axis=1) for an (N, C) array and (C,) bounds."""
    a = np.asarray(a)
    lo, hi = np.broadcast_to(lo, a.shape[1:]), np.broadcast_to(hi, a.shape[1:])
    out = np.ones(len(a), bool)
    for c in range(a.shape[1]):
        col = a[:, c]
        out &= (col >= lo[c]) & (col <= hi[c])
    return out


def box_rows(a: np.ndarray, lo, hi, first: int = 0) -> np.ndarray:
    """(m,) int64 ascending rows of ``a`` (N, C) inside [lo, hi] (:func:`in_box`), column ``first``
    tested on every row and the others only on its survivors: a box cutting a thin slab of the
    rows across that column (a halo around a neighbouring tile) costs little more than one
    column's pass."""
    a = np.asarray(a)
    lo, hi = np.broadcast_to(lo, a.shape[1:]), np.broadcast_to(hi, a.shape[1:])
    col = a[:, first]
    rows = np.flatnonzero((col >= lo[first]) & (col <= hi[first]))
    rest = [c for c in range(a.shape[1]) if c != first]
    if rest and len(rows):
        rows = rows[in_box(a[rows][:, rest], lo[rest], hi[rest])]
    return rows


def finite_rows(a: np.ndarray) -> np.ndarray:
    """(N,) bool: np.isfinite(a).all(axis=1) for an (N, C) array."""
    a = np.asarray(a)
    out = np.ones(len(a), bool)
    for c in range(a.shape[1]):
        out &= np.isfinite(a[:, c])
    return out


def medians(a: np.ndarray) -> np.ndarray:
    """(N,) np.median(a, axis=1) of an (N, C) array, the same values (NaN for a row that holds one).

    For odd C the middle value is one selection of a single position: np.median partitions at two
    (the middle and the last, where it looks for NaN), about three times slower on short rows
    (1.9M rows of 9: 0.34 s against 0.11 s here); its NaN check is done column by column instead.
    """
    a = np.asarray(a)
    if a.ndim != 2 or a.shape[1] % 2 == 0 or not np.issubdtype(a.dtype, np.floating):
        return np.median(a, axis=1)
    mid = a.shape[1] // 2
    out = np.partition(a, mid, axis=1)[:, mid]
    nan = np.isnan(a[:, 0])
    for c in range(1, a.shape[1]):
        nan |= np.isnan(a[:, c])
    out[nan] = np.nan
    return out


def nanmedians(a: np.ndarray) -> np.ndarray:
    """(N,) np.nanmedian(a, axis=1) of an (N, C) float array, the same values (NaN for a row of
    NaN only, without the warning).

    One sort of the rows (NaN sorts last) and the middle of each row's count: np.nanmedian goes
    through masked arrays on short rows, about seven times slower (1,500 rows of 37: 2.6 ms
    against 0.35 ms).
    """
    a = np.asarray(a)
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"nanmedians: expected an (N, C) float array, got {a.dtype} {a.shape}")
    if a.shape[1] == 0:
        return np.full(len(a), np.nan, a.dtype)
    s = np.sort(a, axis=1)
    count = a.shape[1] - np.isnan(a).sum(axis=1)
    lo = np.take_along_axis(s, np.maximum((count - 1) // 2, 0)[:, None], 1)[:, 0]
    hi = np.take_along_axis(s, (count // 2).clip(0, a.shape[1] - 1)[:, None], 1)[:, 0]
    # The mean of the two middle values, as numpy takes it (a single middle value too).
    with np.errstate(over="ignore", invalid="ignore"):
        out = (lo + hi) / 2
    out[count == 0] = np.nan
    return out


def unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(uniq (U, C), inverse (N,) int64) = np.unique(a, axis=0, return_inverse=True) of an (N, C)
    integer or finite float array: the same rows in the same order (of rows equal but for the sign
    of a zero, either may stand for them, as in numpy's unstable sort).

    np.unique sorts the rows as one structured field each, several times slower than a lexsort of
    the columns (600k rows of four integers: 1.7 s against 0.5 s here; of three floats 0.85 s
    against 0.23 s).
    """
    a = np.asarray(a)
    if a.ndim != 2 or not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise ValueError(f"unique_rows: needs an (N, C) integer or float array, got {a.dtype} {a.shape}")
    order = np.lexsort(a.T[::-1])  # column 0 first, as numpy compares the rows
    s = a[order]
    first = np.empty(len(a), bool)
    if len(a):
        first[0] = True
        np.any(s[1:] != s[:-1], axis=1, out=first[1:])
    inverse = np.empty(len(a), np.int64)
    inverse[order] = np.cumsum(first) - 1
    return s[first], inverse
