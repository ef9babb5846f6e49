"""Order statistics by blocks are numpy's: the tiled spacing pass and the map's spacing summary
read per-point files tile by tile and must give the whole array's np.median / np.percentile."""

from __future__ import annotations

import numpy as np
import pytest

from limloc.blockstats import array_blocks, file_blocks, median, order_statistics, percentiles
from limloc.errors import LimlocError

KINDS = {
    "uniform": lambda rng, n: rng.random(n),
    "ties": lambda rng, n: rng.choice([0.0, 0.05, 0.05, 0.1, np.inf], n),
    "signed": lambda rng, n: rng.standard_normal(n) * 1e3,
    "constant": lambda rng, n: np.full(n, 0.0499),
    "raised": lambda rng, n: np.where(rng.random(n) < 0.1, 0.05 + rng.random(n), 0.05),
}


def _cuts(rng, n: int) -> list[slice]:
    edges = [0, *np.sort(rng.integers(0, n + 1, 3)).tolist(), n]
    return [slice(x, y) for x, y in zip(edges[:-1], edges[1:])]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("kind", list(KINDS))
def test_median_and_percentiles_by_blocks_are_numpys(tmp_path, kind, dtype):
    rng = np.random.default_rng(list(KINDS).index(kind))
    for n in (1, 2, 7, 1000, 4097):
        a = KINDS[kind](rng, n).astype(dtype)
        np.save(tmp_path / "a.npy", a)
        from_file = file_blocks(tmp_path / "a.npy", _cuts(rng, n))
        assert median(from_file, n) == float(np.median(a))
        assert median(array_blocks(a, size=int(rng.integers(1, n + 1))), n) == float(np.median(a))
        if dtype == np.float64:
            q = [0, 33.3, 50, 90, 99, 100]
            with np.errstate(invalid="ignore"):
                expect = np.percentile(a, q)
            assert np.array_equal(percentiles(from_file, n, q), expect, equal_nan=True)


def test_order_statistics_are_the_sorted_values():
    rng = np.random.default_rng(7)
    a = np.concatenate([rng.standard_normal(3000), [-0.0, 0.0, np.inf, -np.inf]])
    ranks = [0, 1, 1500, len(a) - 1]
    got = order_statistics(array_blocks(a, size=500), ranks)
    assert [got[r] for r in ranks] == [np.sort(a)[r] for r in ranks]


def test_order_statistics_refuse_what_they_cannot_rank():
    with pytest.raises(LimlocError, match="float32 or float64"):
        order_statistics(array_blocks(np.arange(5)), [0])
    with pytest.raises(LimlocError, match="outside"):
        order_statistics(array_blocks(np.ones(3)), [3])
    with pytest.raises(LimlocError, match="no values"):
        median(array_blocks(np.zeros(0)), 0)
