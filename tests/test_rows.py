"""limloc.rows: the column-by-column forms equal numpy's row reductions, NaN and infinities included."""

from __future__ import annotations

import numpy as np
import pytest

from limloc.rows import bounds, box_rows, finite_rows, in_box, medians, nanmedians


@pytest.mark.parametrize("cols", [2, 3])
def test_row_tests_and_bounds_equal_numpys(cols):
    rng = np.random.default_rng(3)
    a = rng.uniform(-2, 2, (4000, cols)).round(1)  # values on the box's faces too
    a[rng.integers(0, len(a), 40), rng.integers(0, cols, 40)] = np.nan
    a[rng.integers(0, len(a), 40), rng.integers(0, cols, 40)] = -np.inf
    lo, hi = np.full(cols, -0.5), np.linspace(0.3, 1.0, cols)
    want = ((a >= lo) & (a <= hi)).all(axis=1)
    assert 0 < want.sum() < len(a)
    assert np.array_equal(in_box(a, lo, hi), want)
    for first in range(cols):
        assert np.array_equal(box_rows(a, lo, hi, first), np.flatnonzero(want))
    assert np.array_equal(in_box(a, -0.5, 0.5), ((a >= -0.5) & (a <= 0.5)).all(axis=1))
    assert np.array_equal(finite_rows(a), np.isfinite(a).all(axis=1))
    clean = a[finite_rows(a)]
    got_lo, got_hi = bounds(clean)
    assert np.array_equal(got_lo, clean.min(axis=0)) and np.array_equal(got_hi, clean.max(axis=0))
    assert np.array_equal(bounds(a)[0], a.min(axis=0), equal_nan=True)  # NaN where a column holds one
    assert box_rows(a[:0], lo, hi).shape == (0,)


@pytest.mark.parametrize("cols", [1, 4, 9])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_row_medians_equal_numpys(cols, dtype):
    rng = np.random.default_rng(cols)
    a = rng.uniform(0, 3, (5000, cols)).round(2).astype(dtype)  # repeated values too
    a[rng.integers(0, len(a), 30), rng.integers(0, cols, 30)] = np.inf
    a[rng.integers(0, len(a), 30), rng.integers(0, cols, 30)] = np.nan
    got, want = medians(a), np.median(a, axis=1)
    assert got.dtype == want.dtype and np.isnan(want).any()
    assert np.array_equal(got, want, equal_nan=True)
    ints = rng.integers(0, 9, (100, cols))  # other dtypes (and even rows) are numpy's own
    assert np.array_equal(medians(ints), np.median(ints, axis=1))


@pytest.mark.parametrize("cols", [1, 2, 5, 8, 37])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_row_nanmedians_equal_numpys(cols, dtype):
    rng = np.random.default_rng(10 + cols)
    a = rng.uniform(0, 3, (3000, cols)).round(2).astype(dtype)  # repeated values too
    # Rows with every count of NaN, all-NaN rows and infinities among them.
    a[rng.random(a.shape) < rng.random((len(a), 1))] = np.nan
    a[:20] = np.nan
    a[rng.integers(0, len(a), 30), rng.integers(0, cols, 30)] = -np.inf
    a[rng.integers(0, len(a), 30), rng.integers(0, cols, 30)] = np.inf
    a[20] = np.finfo(dtype).max  # numpy's mean of the middle pair overflows: so does this
    with pytest.warns(RuntimeWarning):
        want = np.nanmedian(a, axis=1)
    got = nanmedians(a)
    assert got.dtype == want.dtype and np.isnan(want).any() and np.isfinite(want).sum() > len(a) // 4
    assert np.array_equal(got, want, equal_nan=True)
    assert nanmedians(a[:0]).shape == (0,) and np.isnan(nanmedians(np.zeros((3, 0)))).all()
    with pytest.raises(ValueError):
        nanmedians(np.zeros((3, 2), np.int64))


@pytest.mark.parametrize("n", [0, 1, 7, 5000])
def test_unique_rows_equals_numpys_unique_along_rows(n):
    from limloc.rows import unique_rows

    rng = np.random.default_rng(n)
    # A point index and three signed cell numbers, a third of the rows repeated.
    a = np.column_stack([rng.integers(0, 50, n), rng.integers(-3, 3, (n, 3))]).astype(np.int64)
    a[: n // 3] = a[n - n // 3:]
    uniq, inv = np.unique(a, axis=0, return_inverse=True)
    got_uniq, got_inv = unique_rows(a)
    assert np.array_equal(got_uniq, uniq) and np.array_equal(got_inv, inv.reshape(-1))
    assert got_uniq.shape == (len(uniq), 4) and got_inv.dtype == np.int64
    if n > 100:
        assert len(uniq) < n  # the repeats merged
    f = a[:, 1:] * 0.25  # the same as finite floats (the columns numpy's structured compare reads)
    uniq, inv = np.unique(f, axis=0, return_inverse=True)
    got_uniq, got_inv = unique_rows(f)
    assert np.array_equal(got_uniq, uniq) and np.array_equal(got_inv, inv.reshape(-1))
