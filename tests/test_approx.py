"""The random-feature leveraged GP (levjax.approx) and its leverage ascent: exact against
dense references built from the same features, converging to the exact GP as D grows."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import _groups, approx, gp, kernels
from levjax import leverage as lv
from levjax._blr import feature_stats, lml_from_stats
from levjax.leverage import _blocks, _features

PARAMS = gp.GPParams.create(1.0, 0.9, 0.2, dtype=jnp.float64)


def problem(seed=0, G=5, m=8, d=2, equal=True):
    rng = np.random.default_rng(seed)
    if equal:
        groups = np.repeat(np.arange(G), m)
    else:
        groups = np.concatenate([np.arange(G), rng.integers(0, G, G * (m - 1))])
        rng.shuffle(groups)
    x = rng.uniform(-2, 2, (groups.size, d))
    y = np.stack([np.sin(x[:, 0]), np.cos(x[:, 1])], 1) + 0.1 * rng.normal(size=(groups.size, 2))
    y[groups == G - 1] *= -1  # one reversed demonstrator
    return x, y, groups


def psi(params, rf, x, gamma):
    """The leveraged feature matrix, built densely."""
    phi = approx.feature_map(params, approx.frequencies(rf, x.shape[1], x.dtype), x)
    u = kernels.leverage_factor(gamma)
    return jnp.concatenate([u[:, :1] * phi, u[:, 1:] * phi], axis=1)


def dense_lml(params, rf, x, y, gamma):
    """The LML of the GP with kernel ΨΨᵀ (n x n, the reference)."""
    p = psi(params, rf, jnp.asarray(x), jnp.asarray(gamma))
    nv = gp.noise_variance(params, gp.default_jitter(jnp.float64))
    chol = jnp.linalg.cholesky(p @ p.T + nv * jnp.eye(p.shape[0]))
    return gp.lml_from_chol(chol, True, jnp.asarray(y).reshape(len(x), -1), len(x))[0]


RF = approx.RandomFeatures(jax.random.key(0), num_features=40, chunk_points=16)


@pytest.mark.parametrize("orthogonal", [True, False])
def test_features_approximate_the_se_kernel_better_with_more_features(orthogonal):
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(30, 3)))
    params = gp.GPParams.create(1.3, jnp.array([0.8, 1.2, 2.0]), 0.1, dtype=jnp.float64)
    exact = kernels.se_kernel(x, x, params.amplitude, params.lengthscale)
    errs = []
    for D in (50, 5000):
        # average over keys: the error of one draw is random
        e = []
        for k in range(4):
            rf = approx.RandomFeatures(jax.random.key(k), num_features=D, orthogonal=orthogonal)
            phi = approx.feature_map(params, approx.frequencies(rf, 3, x.dtype), x)
            e.append(float(jnp.abs(phi @ phi.T - exact).max()))
        errs.append(np.mean(e))
    assert errs[1] < 0.35 * errs[0] and errs[1] < 0.1, errs
    # the diagonal is exact for the paired cos/sin features: g² (cos² + sin²)
    np.testing.assert_allclose(jnp.diag(phi @ phi.T), 1.3**2, rtol=1e-12)


def test_lml_equals_dense_reference_and_chunking_does_not_matter():
    x, y, groups = problem(0)
    gamma = np.random.default_rng(2).uniform(-1, 1, len(x))
    ref = dense_lml(PARAMS, RF, x, y, gamma)
    for chunk in (7, 16, 1000):
        rf = approx.RandomFeatures(RF.key, num_features=40, chunk_points=chunk)
        got = approx.log_marginal_likelihood(PARAMS, x, y, gamma, approx=rf)
        np.testing.assert_allclose(got, ref, rtol=1e-10)


def test_posterior_equals_dense_gp_with_the_feature_kernel():
    x, y, _ = problem(1)
    gamma = np.random.default_rng(3).uniform(-1, 1, len(x))
    post = approx.posterior(PARAMS, x, y, gamma, approx=RF)
    xs = np.random.default_rng(4).uniform(-2, 2, (6, 2))
    mean, var = approx.predict(post, xs, 0.4)
    # dense: k(*, X) K⁻¹ y and k(*,*) - k(*, X) K⁻¹ k(X, *)
    P, Ps = (
        psi(PARAMS, RF, jnp.asarray(x), gamma),
        psi(PARAMS, RF, jnp.asarray(xs), 0.4 * jnp.ones(6)),
    )
    nv = gp.noise_variance(PARAMS, gp.default_jitter(jnp.float64))
    K = P @ P.T + nv * jnp.eye(len(x))
    ks = Ps @ P.T
    np.testing.assert_allclose(mean, ks @ jnp.linalg.solve(K, y), rtol=1e-8, atol=1e-10)
    dvar = jnp.sum(Ps * Ps, 1) - jnp.sum(ks * jnp.linalg.solve(K, ks.T).T, 1)
    np.testing.assert_allclose(var, dvar, rtol=1e-6, atol=1e-10)
    _, var_n = approx.predict(post, xs, 0.4, include_noise=True)
    np.testing.assert_allclose(var_n - var, nv, rtol=1e-10)


@pytest.mark.parametrize("equal", [True, False])
def test_group_table_equals_dense_lml_of_every_candidate(equal):
    """Identity: the Woodbury leave-group-out table == one dense LML per entry."""
    G = 5
    x, y, groups = problem(2, G=G, equal=equal)
    index, mm = _groups.slot_layout(groups, G)
    xs, ys = _groups.to_slots(jnp.asarray(x), index), _groups.to_slots(jnp.asarray(y), index)
    mm = jnp.asarray(mm)
    gg = jnp.asarray(np.random.default_rng(5).uniform(-1, 1, G))
    om = approx.frequencies(RF, 2, jnp.float64)
    nv = gp.noise_variance(PARAMS, gp.default_jitter(jnp.float64))
    u = kernels.leverage_factor(jnp.repeat(gg, mm.shape[1]))
    phi = approx.feature_map(PARAMS, om, xs) * mm.reshape(-1, 1)
    st = feature_stats(lambda f: f, phi, ys, u[:, 0], u[:, 1], mm.reshape(-1), 16)
    lml, chol, _ = lml_from_stats(st, nv)
    np.testing.assert_allclose(lml, dense_lml(PARAMS, RF, x, y, np.asarray(gg)[groups]), rtol=1e-10)
    proj = _features.projections(chol, st.psy, nv)
    pre = _features.chunk_pre(phi, proj, nv, lml, ys, mm, gg)
    cand = jnp.linspace(-1, 1, 5)
    table = _blocks.block_candidates(pre, jnp.broadcast_to(cand, (G, 5)), mm)
    ref = [
        [dense_lml(PARAMS, RF, x, y, np.asarray(gg.at[g].set(v))[groups]) for v in cand]
        for g in range(G)
    ]
    np.testing.assert_allclose(table, np.array(ref), rtol=1e-9)


@pytest.fixture(scope="module")
def ascent():
    x, y, groups = problem(3, G=6, m=20)
    rf = approx.RandomFeatures(jax.random.key(1), num_features=800, chunk_points=40)
    res = lv.optimize(PARAMS, x, y, groups, approx=rf, grid=11)
    return x, y, groups, rf, res


def test_ascent_is_monotone_and_reports_the_model_lml(ascent):
    x, y, groups, rf, res = ascent
    hist = np.asarray(res.lml_history)
    assert np.all(np.diff(hist) >= 0)
    assert hist[0] < hist[-1]
    assert bool(res.converged) and int(res.num_moves) >= int(res.num_iters) >= 1
    got = approx.log_marginal_likelihood(PARAMS, x, y, res.gamma_per_point, approx=rf)
    np.testing.assert_allclose(res.lml, got, rtol=1e-10)
    np.testing.assert_array_equal(res.gamma_per_point, np.asarray(res.gamma)[groups])
    assert float(np.max(res.gamma)) == 1.0  # the gauge: best demonstrator at +1


def test_lml_depends_on_leverage_differences_only():
    """The invariance the ascent's gauge rests on (exact and random-feature models)."""
    x, y, _ = problem(5)
    gamma = np.random.default_rng(9).uniform(-0.6, 0.4, len(x))
    a = approx.log_marginal_likelihood(PARAMS, x, y, gamma, approx=RF)
    b = approx.log_marginal_likelihood(PARAMS, x, y, gamma + 0.55, approx=RF)
    np.testing.assert_allclose(a, b, rtol=1e-10)
    e1 = gp.log_marginal_likelihood(PARAMS, x, y, gamma)
    np.testing.assert_allclose(
        e1, gp.log_marginal_likelihood(PARAMS, x, y, gamma + 0.55), rtol=1e-10
    )


def test_ascent_agrees_with_exact_leverages(ascent):
    x, y, groups, rf, res = ascent
    exact = lv.optimize(PARAMS, x, y, groups, grid=11)
    np.testing.assert_allclose(res.gamma, exact.gamma, atol=0.1)
    assert float(res.gamma[-1]) < -0.5 and float(res.gamma[:-1].min()) > 0.8


def test_ascent_moves_many_groups_per_iteration():
    # 12 demonstrators, 4 of them reversed: most iterations move several groups
    rng = np.random.default_rng(7)
    G, m = 12, 10
    groups = np.repeat(np.arange(G), m)
    x = rng.uniform(-2, 2, (G * m, 1))
    y = np.sin(2 * x[:, 0]) * np.where(groups >= 8, -1.0, 1.0) + 0.05 * rng.normal(size=G * m)
    rf = approx.RandomFeatures(jax.random.key(0), num_features=200, chunk_points=30)
    res = lv.optimize(PARAMS, x, y, groups, approx=rf, grid=11)
    assert int(res.num_moves) > int(res.num_iters)
    assert np.all(np.asarray(res.gamma)[8:] < -0.5) and np.all(np.asarray(res.gamma)[:8] > 0.5)
    assert np.all(np.diff(np.asarray(res.lml_history)) >= 0)


def test_fits_hyperparameters_on_a_subsample():
    x, y, groups = problem(4, G=4, m=15)
    res = lv.optimize(None, x, y, groups, approx=RF, grid=5, fit_points=30, fit_steps=20)
    assert res.params.noise.shape == () and bool(jnp.isfinite(res.lml))


def test_bad_inputs_name_the_argument():
    x, y, groups = problem(0)
    with pytest.raises(ValueError, match="num_features"):
        approx.RandomFeatures(jax.random.key(0), num_features=7).checked()
    with pytest.raises(ValueError, match="approx"):
        lv.optimize(PARAMS, x, y, groups, approx="rff")
    with pytest.raises(ValueError, match="key"):
        approx.frequencies(approx.RandomFeatures(0, num_features=8), 2)
    with pytest.raises(ValueError, match="gamma"):
        approx.log_marginal_likelihood(PARAMS, x, y, 2.0 * np.ones(len(x)), approx=RF)
    post = approx.posterior(PARAMS, x, y, approx=RF)
    with pytest.raises(ValueError, match="x_star"):
        approx.predict(post, np.zeros((3, 5)))
    with pytest.raises(ValueError, match="groups"):
        lv.optimize(PARAMS, x, y, groups[:-1], approx=RF)
    # exact-ascent options the random-feature ascent cannot use are refused, not ignored
    for option in ({"method": "naive"}, {"refresh_every": 5}):
        with pytest.raises(ValueError, match=f"{next(iter(option))}.*do not apply with approx"):
            lv.optimize(PARAMS, x, y, groups, approx=RF, **option)


def test_recipe_estimates_all_partitions_in_one_model():
    from levjax import recipes

    rng = np.random.default_rng(8)
    P, G, m = 2, 4, 15
    g = np.tile(np.repeat(np.arange(G), m), (P, 1))
    x = rng.uniform(-2, 2, (P, G * m, 2))
    y = np.stack([np.sin(x[..., 0]), np.cos(x[..., 1])], -1) + 0.05 * rng.normal(size=(P, G * m, 2))
    y[0, g[0] == 3] *= -1  # one reversed demonstrator in partition 0 only
    g[1, g[1] == 2] = 1  # id 2 has no points in partition 1
    rf = approx.RandomFeatures(jax.random.key(3), num_features=300)
    est = recipes.estimate_leverages(x, y, g, rule="fit", steps=30, grid=11, approx=rf)
    assert est.gamma.shape == (P, G) and est.lml.shape == (P,)
    assert est.gamma[0, 3] < -0.5 and np.all(est.gamma[0, :3] > 0.5)
    assert np.isnan(est.gamma[1, 2])  # absent from partition 1: no leverage there
    # == one optimize over the flattened data with (partition, id) as the demonstrator
    ids = (np.arange(P)[:, None] * G + g).reshape(-1)
    present, dense = np.unique(ids, return_inverse=True)
    z = (x - est.scaler.mean) / est.scaler.std
    direct = lv.optimize(
        est.params, z.reshape(-1, 2), (y - est.y_mean).reshape(-1, 2), dense, approx=rf, grid=11
    )
    np.testing.assert_allclose(est.gamma.reshape(-1)[present], direct.gamma, atol=1e-12)


def test_the_streamed_qr_factor_is_the_precision_cholesky():
    """The float32 route's factor (a QR of [I; Ψ/σ] over chunks) equals the Cholesky of
    the normal-equation precision, checked in float64 where both are accurate."""
    from functools import partial

    from levjax import _blr
    from levjax.approx import feature_map, frequencies
    from levjax.kernels import leverage_factor

    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.normal(size=(50, 2)))
    y2 = jnp.asarray(rng.normal(size=(50, 2)))
    u = leverage_factor(jnp.asarray(rng.uniform(-1, 1, 50)))
    params = gp.GPParams.create(1.0, 0.9, 0.3, dtype=jnp.float64)
    rf = approx.RandomFeatures(jax.random.key(1), num_features=16)
    feat = partial(feature_map, params, frequencies(rf, 2, jnp.float64))
    mask = jnp.ones(50, bool)
    nv = gp.noise_variance(params, 1e-10)
    st = _blr.feature_stats(feat, x, y2, u[:, 0], u[:, 1], mask, 16)
    lam = _blr.weight_precision(st, nv)
    chol = _blr.qr_factor(feat, x, u[:, 0], u[:, 1], mask, nv, 16)  # 4 chunks, padded
    np.testing.assert_allclose(chol @ chol.T, lam, rtol=1e-10, atol=1e-10 * float(lam.max()))
    np.testing.assert_allclose(chol, jnp.linalg.cholesky(lam), rtol=1e-8, atol=1e-10)
