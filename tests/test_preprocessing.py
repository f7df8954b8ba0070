"""The standardiser's statistics and the one subsampling rule every fit uses."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from levjax import preprocessing


def test_input_stats_survive_huge_values():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 3))
    mean, std = preprocessing.input_stats(x)
    big_mean, big_std = preprocessing.input_stats(x * 1e300)  # x**2 overflows float64
    assert np.all(np.isfinite(big_mean)) and np.all(np.isfinite(big_std))
    np.testing.assert_allclose(big_mean / 1e300, mean, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(big_std / 1e300, std, rtol=1e-12)
    z = (x * 1e300 - big_mean) / big_std
    np.testing.assert_allclose(z, (x - mean) / std, rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match=r"feature\(s\) \[1\]"):
        preprocessing.input_stats(np.array([[0.0, np.inf], [1.0, 2.0]]))


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(1, 80),
    num_ids=st.integers(1, 12),
    extra=st.integers(0, 90),
    seed=st.integers(0, 2**16),
)
def test_subsample_keeps_every_group_and_the_budget(n, num_ids, extra, seed):
    rng = np.random.default_rng(seed)
    g = rng.integers(0, num_ids, n) * 13 - 5  # any ids, interleaved rows
    G = np.unique(g).size
    m = G + extra
    idx = preprocessing.subsample(n, m, g)
    assert idx.size == min(m, n) and np.all(np.diff(idx) > 0)
    assert set(g[idx].tolist()) == set(g.tolist())
    # relabelling the ids (an order-reversing map) picks the same rows
    np.testing.assert_array_equal(preprocessing.subsample(n, m, -g), idx)


def test_subsample_shares_the_budget_in_proportion():
    g = np.repeat([0, 1, 2], [100, 50, 50])
    counts = np.bincount(g[preprocessing.subsample(200, 40, g)])
    assert counts.tolist() == [20, 10, 10]
    # contiguous equal groups: the same rows as a plain stride
    np.testing.assert_array_equal(
        preprocessing.subsample(200, 100, np.repeat(np.arange(4), 50)), np.arange(0, 200, 2)
    )
    np.testing.assert_array_equal(preprocessing.subsample(2000, 1000), np.arange(0, 2000, 2))
    assert preprocessing.subsample(1999, 1000).size == 1000  # never 2m - 1
    with pytest.raises(ValueError, match="number of groups"):
        preprocessing.subsample(10, 2, np.arange(10) % 3)
    with pytest.raises(ValueError, match="max_points"):
        preprocessing.subsample(10, 0)
