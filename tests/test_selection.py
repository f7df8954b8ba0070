import jax.numpy as jnp
import numpy as np
import pytest

from levjax import gp, leverage, selection
from levjax.kernels import leveraged_gram

PARAMS = gp.GPParams.create(0.9, jnp.array([0.7, 1.3]), 0.15, dtype=jnp.float64)


def problem(seed, G=5, m=6, unequal=False):
    rng = np.random.default_rng(seed)
    groups = np.repeat(np.arange(G), m)
    if unequal:
        groups = np.concatenate([np.arange(G), rng.integers(0, G, G * (m - 1))])
    rng.shuffle(groups)
    x = rng.normal(size=(groups.size, 2))
    y = rng.normal(size=(groups.size, 2))
    return x, y, groups


def naive_cv(params, x, y, groups, gamma, per_point=False):
    """log p(y_B | y_R) per point, from the joint Gaussian (test-side, NumPy); or each
    point's marginal held-out log density."""
    n = x.shape[0]
    gp_ = gamma[groups]
    k = np.asarray(leveraged_gram(x, gp_, x, gp_, params.amplitude, params.lengthscale))
    k = k + (float(params.noise) ** 2 + 1e-10 * float(params.amplitude) ** 2) * np.eye(n)
    out = []
    for b in range(int(groups.max()) + 1):
        B, R = groups == b, groups != b
        krr_inv = np.linalg.inv(k[np.ix_(R, R)])
        mu = k[np.ix_(B, R)] @ krr_inv @ y[R]
        cov = k[np.ix_(B, B)] - k[np.ix_(B, R)] @ krr_inv @ k[np.ix_(R, B)]
        r = y[B] - mu
        if per_point:
            v = np.diag(cov)[:, None]
            out.append(np.sum(-0.5 * r**2 / v - 0.5 * np.log(2 * np.pi * v), axis=1))
            continue
        _, logdet = np.linalg.slogdet(cov)
        quad = np.sum(r * np.linalg.solve(cov, r))
        p = y.shape[1]
        m = int(B.sum())
        out.append((-0.5 * quad - 0.5 * p * logdet - 0.5 * m * p * np.log(2 * np.pi)) / m)
    return np.concatenate(out) if per_point else np.array(out)


@pytest.mark.parametrize("unequal", [False, True])
def test_group_cv_scores_match_the_joint_gaussian(unequal):
    x, y, g = problem(0, unequal=unequal)
    rng = np.random.default_rng(1)
    gamma = rng.uniform(-1, 1, 5)
    for gam in (np.ones(5), gamma):
        got = np.asarray(selection.group_cv_scores(PARAMS, x, y, g, gam))
        np.testing.assert_allclose(got, naive_cv(PARAMS, x, y, g, gam), rtol=1e-8)


def test_group_cv_scores_bad_input():
    x, y, g = problem(0)
    with pytest.raises(ValueError, match="gamma"):
        selection.group_cv_scores(PARAMS, x, y, g, np.ones(4))
    with pytest.raises(ValueError, match="gamma"):
        selection.group_cv_scores(PARAMS, x, y, g, np.full(5, 1.5))
    with pytest.raises(ValueError, match="groups"):
        selection.group_cv_scores(PARAMS, x, y, g[:-1])
    with pytest.raises(ValueError, match="x"):
        selection.group_cv_scores(PARAMS, np.where(x > 1, np.nan, x), y, g)


def test_select_is_the_argmax_of_its_grid():
    x, y, g = problem(2, G=6, m=8)
    base = gp.GPParams.create(0.8, jnp.array([1.0, 1.0]), 0.3, dtype=jnp.float64)
    grid = dict(lengthscale_scales=(0.5, 2.0), noise_scales=(0.5, 1.0, 2.0))
    sel = selection.select_hyperparameters(x, y, g, base=base, **grid)
    by_group = selection.select_hyperparameters(x, y, g, base=base, aggregate="group", **grid)
    assert sel.scores.shape == (2, 3)
    for i, a in enumerate((0.5, 2.0)):
        for j, b in enumerate((0.5, 1.0, 2.0)):
            p = base.replace(lengthscale=base.lengthscale * a, noise=base.noise * b)
            want = np.median(naive_cv(p, x, y, g, np.ones(6), per_point=True))
            assert sel.scores[i, j] == pytest.approx(want, rel=1e-8)
            want = np.median(np.asarray(selection.group_cv_scores(p, x, y, g)))
            assert by_group.scores[i, j] == pytest.approx(want, rel=1e-10)
    i, j = np.unravel_index(np.argmax(sel.scores), sel.scores.shape)
    assert sel.best == (i, j)
    np.testing.assert_allclose(
        np.asarray(sel.params.lengthscale), np.asarray(base.lengthscale) * (0.5, 2.0)[i]
    )
    assert float(sel.params.noise) == pytest.approx(float(base.noise) * (0.5, 1.0, 2.0)[j])
    for bad in (dict(noise_scales=()), dict(lengthscale_scales=(1.0, -2.0))):
        with pytest.raises(ValueError, match="scales"):
            selection.select_hyperparameters(x, y, g, base=base, **bad)
    with pytest.raises(ValueError, match="aggregate"):
        selection.select_hyperparameters(x, y, g, base=base, aggregate="mean")


def offset_problem(seed):
    """12 groups: 8 good, 2 shifted by a small constant, 2 reversed (no simulator)."""
    rng = np.random.default_rng(seed)
    G, m = 12, 25
    x = rng.uniform(-2, 2, (G * m, 2))
    g = np.repeat(np.arange(G), m)
    f = np.sin(2 * x[:, 0]) * np.cos(x[:, 1])
    y = f + 0.03 * rng.standard_normal(G * m)
    y[(g >= 8) & (g < 10)] += 0.25
    y[g >= 10] = -y[g >= 10]
    return x, y - y.mean(), g


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shifted_groups_lie_between_good_and_reversed(seed):
    """The rule's hyperparameters, fitted from the data (base = ARD LML fit): groups that
    differ only by a small offset get leverages strictly between the majority's and those
    of reversed groups."""
    x, y, g = offset_problem(seed)
    sel = selection.select_hyperparameters(x, y, g, fit_steps=100)
    gam = np.asarray(leverage.optimize(sel.params, x, y, g).gamma)
    good, shifted, reversed_ = gam[:8], gam[8:10], gam[10:]
    assert good.min() > shifted.max() and shifted.min() > reversed_.max()
    assert good.min() >= 0.9 and reversed_.max() <= -0.5


def test_alternation_never_lowers_the_joint_lml():
    x, y, g = offset_problem(3)
    start = gp.GPParams.create(0.5, jnp.array([0.3, 0.3]), 0.3, dtype=jnp.float64)
    res = selection.alternate(start, x, y, g, max_rounds=3, fit_steps=30)
    hist = res.lml_history
    assert hist.shape == (2 * res.rounds + 1,)
    assert np.all(np.diff(hist) >= -1e-9 * np.abs(hist[:-1]))
    # the recorded history is the true joint LML of the returned state
    final = float(gp.log_marginal_likelihood(res.params, x, y, jnp.asarray(res.gamma)[g]))
    assert final == pytest.approx(hist[-1], rel=1e-9)
    assert hist[-1] > hist[0]
    assert np.all(np.asarray(res.gamma)[10:] < 0)
