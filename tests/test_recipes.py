"""recipes.estimate_leverages on data as users hold it: rows in any order, ids numbered
any way, a budget of points that is kept."""

import numpy as np
import pytest

from levjax import recipes


def _data(seed=0, n_per=30, interleave=False):
    """Four demonstrators of y = sin(x); the last reports -sin(x)."""
    rng = np.random.default_rng(seed)
    g = np.repeat(np.arange(4), n_per)
    x = rng.uniform(-3, 3, (g.size, 1))
    y = np.sin(x) * np.where(g == 3, -1.0, 1.0)[:, None] + 0.05 * rng.normal(size=(g.size, 1))
    if interleave:  # rows not grouped by demonstrator
        order = np.argsort(np.arange(g.size) % n_per, kind="stable")
        x, y, g = x[order], y[order], g[order]
    return x, y, g


@pytest.fixture(scope="module")
def grouped():
    x, y, g = _data()
    return recipes.estimate_leverages(x, y, g, max_points=60, steps=30, grid=11)


def test_interleaved_rows_keep_every_demonstrator(grouped):
    x, y, g = _data(interleave=True)
    assert np.all(g[:4] == np.arange(4))  # every row a different demonstrator than its neighbour
    est = recipes.estimate_leverages(x, y, g, max_points=60, steps=30, grid=11)
    assert est.gamma.shape == (4,)
    assert est.gamma[:3].min() > 0.8 and est.gamma[3] < -0.5, est.gamma
    np.testing.assert_allclose(est.gamma, grouped.gamma, atol=0.11)  # one grid step


def test_the_id_numbering_does_not_matter(grouped):
    x, y, g = _data()
    perm = np.array([2, 0, 3, 1])
    est = recipes.estimate_leverages(x, y, perm[g], max_points=60, steps=30, grid=11)
    np.testing.assert_allclose(est.gamma[perm], grouped.gamma, atol=1e-9)


@pytest.mark.parametrize("good_id", [0, 1])
def test_two_demonstrators_the_consensus_is_at_one(good_id):
    rng = np.random.default_rng(3)
    x = rng.uniform(-3, 3, (60, 1))
    good = np.arange(60) >= 20  # 40 good points, 20 reversed
    y = (np.sin(x[:, 0]) * np.where(good, 1.0, -1.0))[:, None] + 0.05 * rng.normal(size=(60, 1))
    g = np.where(good, good_id, 1 - good_id)
    est = recipes.estimate_leverages(x, y, g, rule="fit", steps=30, grid=11)
    assert est.gamma[good_id] == pytest.approx(1.0) and est.gamma[1 - good_id] < -0.5


def test_the_rule_sees_at_most_max_points(monkeypatch):
    from levjax import selection

    seen = []
    real = selection.select_hyperparameters

    def spy(x, y, groups, **kw):
        seen.append((x.shape[0], np.unique(groups).size))
        return real(x, y, groups, **kw)

    monkeypatch.setattr(selection, "select_hyperparameters", spy)
    x, y, g = _data(n_per=25)  # 100 points
    recipes.estimate_leverages(x, y, g, max_points=51, steps=5, grid=5)
    assert seen == [(51, 4)]  # never 2 m - 1, and every demonstrator kept
    with pytest.raises(ValueError, match="number of groups"):
        recipes.estimate_leverages(x, y, g, max_points=3, steps=5, grid=5)


def test_the_estimate_reports_each_demonstrators_support(grouped):
    """support: leverage.support of the standardised inputs with the ascent's
    lengthscale; a demonstrator that drives where nobody else does is near 0."""
    from levjax import leverage

    x, y, g = _data()
    z = np.asarray(grouped.scaler(x))
    want = leverage.support(grouped.params.lengthscale, z, g)
    np.testing.assert_allclose(grouped.support, want, rtol=1e-12)
    assert grouped.support.shape == (4,) and grouped.support.min() > 0.9
    far = x + np.where(g == 3, 50.0, 0.0)[:, None]  # demonstrator 3 elsewhere
    est = recipes.estimate_leverages(far, y, g, max_points=60, steps=30, grid=11)
    assert est.support[3] < 0.05 < 0.9 < est.support[:3].min()
