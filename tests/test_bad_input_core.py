"""Hostile inputs to the learning core (leverages, GPs, recipes, linear algebra, random
features, baselines): every one is a ``ValueError`` naming the argument, or a result that
cannot be mistaken for a real one; never a dropped point, an invented leverage, a silent
broadcast or a crash inside JAX.

They run in the suite's float64 process; the float32 defects of the same kinds (the block
ascent's drift with relabelled ids, an overflow to inf) are tested in tests/test_float32.py."""

import jax
import numpy as np
import pytest

from levjax import approx, baselines, gp, kernels, linalg, recipes
from levjax import leverage as lv

P = gp.GPParams(amplitude=1.0, lengthscale=1.0, noise=0.1)


def _demos(G=4, m=15, seed=0):
    """``G`` demonstrators of ``sin x``, the last one reversed."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-3, 3, (G * m, 1))
    g = np.repeat(np.arange(G), m)
    y = (np.sin(x[:, 0]) * np.where(g == G - 1, -1, 1) + 0.05 * rng.normal(size=G * m))[:, None]
    return x, y, g


EST = dict(rule="fit", steps=10, grid=5)


@pytest.fixture(scope="module")
def dense():
    x, y, g = _demos()
    return recipes.estimate_leverages(x, y, g, **EST)


# ------------------------------------------------------------------ ids of estimate_leverages


def test_a_demonstrator_id_of_minus_one_is_an_ordinary_id(dense):
    x, y, g = _demos()
    est = recipes.estimate_leverages(x, y, g - 1, **EST)
    assert est.gamma.shape == (4,) and est.ids.tolist() == [-1, 0, 1, 2]
    np.testing.assert_array_equal(est.gamma, dense.gamma)
    assert est.gamma[3] < 0 < est.gamma[:3].min()


def test_sparse_ids_get_one_leverage_each_never_invented_ones(dense):
    x, y, g = _demos()
    ids = np.array([0, 2, 5, 9])
    est = recipes.estimate_leverages(x, y, ids[g], **EST)
    assert est.gamma.shape == (4,) and est.ids.tolist() == [0, 2, 5, 9]
    np.testing.assert_array_equal(est.gamma, dense.gamma)
    np.testing.assert_array_equal(est.support, dense.support)
    with pytest.raises(ValueError, match=r"ids \[1, 3, 4, 6, 7\] .* have no points"):
        recipes.estimate_leverages(x, y, ids[g], num_groups=10, **EST)
    with pytest.raises(ValueError, match=r"groups must lie in \[0, num_groups=4\)"):
        recipes.estimate_leverages(x, y, ids[g], num_groups=4, **EST)


def test_an_id_absent_from_a_partition_has_no_leverage_there():
    x, y, g = _demos(m=12)
    xp, yp, gp_ = np.stack([x, x[::-1]]), np.stack([y, y[::-1]]), np.stack([g, g[::-1]])
    gp_[1, gp_[1] == 1] = 0  # id 1 has no points in partition 1
    est = recipes.estimate_leverages(xp, yp, gp_, **EST)
    assert est.gamma.shape == (2, 4) and np.isnan(est.gamma[1, 1])
    assert np.isfinite(np.delete(est.gamma.reshape(-1), 5)).all()


def test_integral_float_ids_are_the_integers_they_equal(dense):
    x, y, g = _demos()
    est = recipes.estimate_leverages(x, y, g.astype(float), **EST)
    np.testing.assert_array_equal(est.gamma, dense.gamma)
    for fn in (
        lambda gg: recipes.estimate_leverages(x, y, gg, **EST),
        lambda gg: lv.optimize(P, x, y, gg, grid=5),
        lambda gg: lv.support(1.0, x, gg),
    ):
        with pytest.raises(ValueError, match="integer group ids"):
            fn(g + 0.5)
        with pytest.raises(ValueError, match="integer group ids"):
            fn(g > 1)  # bools are no ids


# ------------------------------------------------------------------ order and id invariance


# ------------------------------------------------------------------ under jit


@pytest.mark.parametrize("bad", ["y_nan", "x_inf"])
def test_jitted_optimize_with_unusable_data_gives_nan_leverages(bad):
    x, y, g = _demos()
    if bad == "y_nan":
        y = y.copy()
        y[3, 0] = np.nan
    else:
        x = x.copy()
        x[7, 0] = np.inf
    res = jax.jit(lambda a, b: lv.optimize(P, a, b, g, grid=5))(x, y)
    assert np.isnan(np.asarray(res.gamma)).all() and np.isnan(np.asarray(res.gamma_per_point)).all()
    assert not bool(res.converged)


def test_jitted_random_feature_ascent_with_nan_gives_nan_leverages():
    x, y, g = _demos()
    y = y.copy()
    y[0, 0] = np.nan
    rf = approx.RandomFeatures(jax.random.key(0), num_features=20)
    res = jax.jit(lambda a, b: lv.optimize(P, a, b, g, grid=5, approx=rf))(x, y)
    assert np.isnan(np.asarray(res.gamma)).all() and not bool(res.converged)


def test_under_jit_what_cannot_be_traced_is_a_named_error():
    x, y, g = _demos()
    with pytest.raises(ValueError, match="groups must be a concrete array"):
        jax.jit(lambda gg: lv.optimize(P, x, y, gg, grid=5))(g)
    with pytest.raises(ValueError, match="params=None"):
        jax.jit(lambda a: lv.optimize(None, a, y, g, grid=5))(x)
    with pytest.raises(ValueError, match="jitter must be"):
        jax.jit(lambda j: gp.log_marginal_likelihood(P, x, y, jitter=j))(1e-6)


# ------------------------------------------------------------------ numbers and counts


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(fit_steps=-3), "fit_steps must be an integer >= 1"),
        (dict(fit_steps=2.5, fit_params=True), "fit_steps must be an integer"),
        (dict(grid=True), "grid must be an odd int .* got True"),
        (dict(grid=5.0), "grid must be an odd int >= 3 or a 1-d"),
        (dict(grid=[[0.0, 1.0]]), "grid must be an odd int >= 3 or a 1-d"),
        (dict(grid="11"), "grid must be"),
        (dict(max_iters=2.5), "max_iters must be an integer"),
        (dict(max_iters=True), "max_iters must be an integer"),
        (dict(refresh_every="3"), "refresh_every must be an integer"),
        (dict(num_groups=4.5), "num_groups must be an integer"),
        (dict(tol=float("nan")), "tol must be a finite number >= 0"),
        (dict(tol=-1.0), "tol must be a finite number >= 0"),
        (dict(refine="no"), "refine must be True or False"),
        (dict(jitter=-1.0), "jitter must be a finite number >= 0"),
        (dict(jitter=float("nan")), "jitter must be a finite number >= 0"),
        (dict(jitter=True), "jitter must be"),
    ],
)
def test_optimize_refuses_bad_numbers(kwargs, match):
    x, y, g = _demos()
    with pytest.raises(ValueError, match=match):
        lv.optimize(P, x, y, g, **kwargs)


def test_arbitrary_large_ids_are_refused_before_anything_is_allocated():
    x, y, g = _demos()
    big = np.where(g == 3, 2**40, g)
    with pytest.raises(ValueError, match="must number the groups 0..G-1"):
        lv.optimize(P, x, y, big)
    with pytest.raises(ValueError, match="integer group ids"):
        lv.optimize(P, x, y, np.where(g == 3, 1e30, g))
    with pytest.raises(ValueError, match=r"lie in \[0, 4\)"):
        lv.support_partitions(1.0, np.stack([x, x]), np.stack([g, g + 1]), num_groups=4)


def test_partitions_refuse_bad_numbers():
    x, y, g = _demos()
    xp, yp, gp_ = np.stack([x, x]), np.stack([y, y]), np.stack([g, g])
    with pytest.raises(ValueError, match="fit_steps must be an integer >= 1"):
        lv.optimize_partitions(P, xp, yp, gp_, fit_steps=0, grid=5)
    with pytest.raises(ValueError, match="num_groups must be an integer"):
        lv.optimize_partitions(P, xp, yp, gp_, num_groups=True, grid=5)
    with pytest.raises(ValueError, match="devices must be a non-empty sequence"):
        lv.optimize_partitions(P, xp, yp, gp_, devices=[], grid=5)
    with pytest.raises(ValueError, match=r"groups\[1\] has a single group"):
        lv.optimize_partitions(P, xp, yp, np.stack([g, np.where(g >= 0, 0, 0)]), grid=5)


def test_recipe_counts_and_rule_are_checked_first():
    x, y, g = _demos()
    for kwargs, match in [
        (dict(steps=2.5), "steps must be an integer"),
        (dict(max_points=0), "max_points must be an integer >= 1"),
        (dict(rule="cv2"), "rule must be one of"),
        (dict(num_groups=4.0), "num_groups must be an integer"),
        (dict(grid=4), "odd int"),
    ]:
        with pytest.raises(ValueError, match=match):
            recipes.estimate_leverages(x, y, g, **{**EST, **kwargs})
    with pytest.raises(ValueError, match="single demonstrator"):
        recipes.estimate_leverages(x, y, np.zeros_like(g), **EST)


def test_gp_functions_refuse_bad_numbers_and_shapes():
    x, y, _ = _demos()
    post = gp.posterior(P, x, y)
    with pytest.raises(ValueError, match=r"gamma_star must be a scalar or have shape \(5,\)"):
        gp.predict(post, x[:5], np.ones(3))
    with pytest.raises(ValueError, match="jitter must be a finite number >= 0"):
        gp.log_marginal_likelihood(P, x, y, jitter=-1e-3)
    with pytest.raises(ValueError, match="jitter must be a finite number >= 0"):
        gp.posterior(P, x, y, jitter=float("nan"))
    with pytest.raises(ValueError, match="steps must be an integer"):
        gp.fit_hyperparameters(x, y, steps=2.5)
    with pytest.raises(ValueError, match="learning_rate must be"):
        gp.fit_hyperparameters(x, y, steps=2, learning_rate=-0.1)
    with pytest.raises(ValueError, match="max_points must be an integer >= 1"):
        gp.median_heuristic(x, y, max_points=0)  # was ZeroDivisionError
    with pytest.raises(ValueError, match="x contains NaN"):
        gp.median_heuristic(np.full_like(x, np.nan), y)
    with pytest.raises(ValueError, match="params.amplitude must be positive"):
        gp.log_marginal_likelihood(gp.GPParams("1", 1.0, 0.1), x, y)
    with pytest.raises(ValueError, match="noise must be a positive number"):
        gp.GPParams.create(1.0, 1.0, "0.1")


def test_random_features_refuse_bad_options_and_key_batches():
    x, y, g = _demos()
    key = jax.random.key(0)
    for rf, match in [
        (approx.RandomFeatures(key, num_features=10.5), "num_features must be an integer"),
        (approx.RandomFeatures(key, num_features=True), "num_features must be an integer"),
        (approx.RandomFeatures(key, num_features=10, chunk_points=True), "chunk_points"),
        (approx.RandomFeatures(jax.random.split(key, 0), num_features=10), "key must be"),
        (approx.RandomFeatures(jax.random.split(key, 3), num_features=10), "key must be"),
    ]:
        with pytest.raises(ValueError, match=match):
            approx.log_marginal_likelihood(P, x, y, approx=rf)
    rf = approx.RandomFeatures(key, num_features=10)
    post = approx.posterior(P, x, y, approx=rf)
    with pytest.raises(ValueError, match=r"gamma_star must be a scalar or have shape \(4,\)"):
        approx.predict(post, x[:4], np.ones(3))
    with pytest.raises(ValueError, match="fit_points must be an integer >= 2"):
        lv.optimize(None, x, y, g, approx=rf, fit_points=2.5, fit_steps=2)


def test_support_and_the_convention_refuse_bad_inputs():
    x, _, g = _demos()
    with pytest.raises(ValueError, match="lengthscale must be positive and finite"):
        lv.support(np.inf, x, g)
    with pytest.raises(ValueError, match=r"lengthscale must be a scalar or have shape \(1,\)"):
        lv.support(np.ones(3), x, g)
    with pytest.raises(ValueError, match="x must hold at least one point"):
        lv.support(1.0, x[:0], g[:0])
    with pytest.raises(ValueError, match=r"counts must have shape \(3,\)"):
        lv.canonical_leverages(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="counts must be a finite number >= 0"):
        lv.canonical_leverages(np.ones(2), np.array([3, -1]))


def test_kernels_and_linalg_refuse_shapes_instead_of_broadcasting():
    x = np.zeros((4, 2))
    with pytest.raises(ValueError, match="gamma1 must have shape"):
        kernels.leveraged_gram(x, np.ones(1), x, np.ones(4), 1.0, 1.0)  # was broadcast
    with pytest.raises(ValueError, match="same number of features"):
        kernels.se_kernel(x, np.zeros((3, 3)), 1.0, 1.0)
    with pytest.raises(ValueError, match=r"lengthscale must be a scalar or have shape \(2,\)"):
        kernels.se_kernel(x, x, 1.0, np.ones(3))
    with pytest.raises(ValueError, match="square"):
        linalg.cholesky(np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"rhs must have shape \(3,\)"):
        linalg.solve_lower(np.eye(3), np.ones(4))
    with pytest.raises(ValueError, match="block_size must be an integer"):
        linalg.cholesky(np.eye(3), block_size=1.5)
    with pytest.raises(ValueError, match="limit must be a positive int"):
        with linalg.blas_threads(True):
            pass


def test_policies_refuse_bad_counts_features_and_keys(policy_data):
    x, y, gamma = policy_data
    x, y, gamma = x[:40], y[:40], gamma[:40]
    for kwargs, match in [(dict(k=True), "k must be an integer"), (dict(k=2.5), "k must be")]:
        with pytest.raises(ValueError, match=match):
            baselines.make_policy("knn", x, y, **kwargs)
    with pytest.raises(ValueError, match="iters must be an integer"):
        baselines.make_policy("robust_gp", x, y, iters=2.5)
    with pytest.raises(ValueError, match="dof must be a finite number"):
        baselines.make_policy("robust_gp", x, y, dof=float("inf"))
    with pytest.raises(ValueError, match="num_features must be an integer"):
        baselines.make_policy("leveraged_gp_rf", x, y, gamma, num_features=10.5)
    empty = jax.random.split(jax.random.PRNGKey(0), 0)
    with pytest.raises(ValueError, match="key must hold at least one key"):
        baselines.make_policy("bc", x, y, key=empty, epochs=1)  # was IndexError
    with pytest.raises(ValueError, match="key must be a PRNG key"):
        baselines.make_policy("leveraged_gp_rf", x, y, gamma, key=empty, num_features=10)
    fn, pol = baselines.make_policy("knn", x, y, k=3)
    with pytest.raises(ValueError, match=r"features must have shape \(4,\) or \(B, 4\)"):
        fn(pol, x[:5, :1])  # one column: was broadcast against the 4 features' statistics
    fn, pol = baselines.make_policy("gp", x, y, params=gp.GPParams.create(1.0, 1.0, 0.1))
    with pytest.raises(ValueError, match=r"features must have shape \(4,\)"):
        fn(pol, x[:5, :1])
    with pytest.raises(ValueError, match="leading axis K >= 1"):
        baselines.ensemble(baselines.apply_gp)(
            jax.tree_util.tree_map(lambda a: a[None][:0], pol), x
        )


# ------------------------------------------------------------------ float32 overflow


def test_empty_widths_and_partitions_and_unknown_fit_options_are_named():
    x, y, g = _demos()
    with pytest.raises(ValueError, match="y must have at least one column"):
        lv.optimize(P, x, y[:, :0], g, grid=5)  # no outputs: every leverage would stay +1
    with pytest.raises(ValueError, match="x must hold at least one partition"):
        lv.optimize_partitions(P, x[None][:0], y[None][:0], g[None][:0], grid=5)
    with pytest.raises(ValueError, match="x must hold at least one partition"):
        recipes.estimate_leverages(x[None][:0], y[None][:0], g[None][:0], **EST)
    with pytest.raises(ValueError, match=r"unknown fit options \['stpes'\]"):
        baselines.gp_policy(x, y, stpes=3)  # was a TypeError from the fit
    with pytest.raises(ValueError, match="d must be an integer"):
        approx.frequencies(approx.RandomFeatures(jax.random.key(0), num_features=4), 2.5)


def test_a_gram_matrix_that_does_not_factorise_is_an_error_eagerly_and_nan_under_jit():
    x, y, g = _demos(m=10)
    same = np.zeros_like(x)  # identical inputs, no noise: a rank-one Gram matrix
    bad = gp.GPParams.create(1.0, 1.0, 1e-30)
    with pytest.raises(gp.NotPositiveDefiniteError, match="leverage.optimize"):
        lv.optimize(bad, same, y, g, grid=5, jitter=0.0)
    res = jax.jit(lambda p: lv.optimize(p, same, y, g, grid=5, jitter=0.0))(bad)
    assert np.isnan(np.asarray(res.gamma)).all() and not bool(res.converged)
    yp = np.stack([y, y])
    yp[1, 0, 0] = np.nan  # only partition 1 is unusable
    out = jax.jit(
        lambda b: lv.optimize_partitions(P, np.stack([x, x]), b, np.stack([g, g]), grid=5)
    )(yp)
    assert np.isfinite(np.asarray(out.gamma[0])).all() and np.isnan(np.asarray(out.gamma[1])).all()
    assert np.asarray(out.converged).tolist() == [True, False]


def test_predicting_a_variance_without_the_factor_is_named():
    x, y, _ = _demos()
    pol = baselines.make_policy("gp", x, y, params=gp.GPParams.create(1.0, 1.0, 0.1))[1]
    light = pol.without_factor().posterior
    with pytest.raises(ValueError, match="post has no Cholesky factor"):
        gp.predict(light, x[:3])
    pol = baselines.make_policy("leveraged_gp_rf", x, y, np.ones(len(x)), num_features=10)[1]
    with pytest.raises(ValueError, match="post has no Cholesky factor"):
        approx.predict(pol.posterior, x[:3])
