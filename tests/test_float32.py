"""The main entry points with JAX's default float32 (x64 off), as a user without
``jax_enable_x64`` runs them: GP, leverage ascent, random features, every policy,
evaluate. The suite itself runs with x64 on (conftest), so these switch it off.

Tolerances follow from the computation: a float32 Cholesky-based result carries a
relative error of about ``κ ε₃₂`` (``κ`` the Gram matrix's condition number, computed
here in float64), so the LML is compared within a small multiple of that."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import approx, baselines, evaluate, gp, sim
from levjax import leverage as lv

EPS32 = float(np.finfo(np.float32).eps)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(5)
    x = rng.uniform(-2, 2, (80, 2))
    groups = np.repeat(np.arange(4), 20)
    y = np.stack([np.sin(x[:, 0]), np.cos(x[:, 1])], 1) + 0.05 * rng.normal(size=(80, 2))
    y[groups == 3] *= -1.0
    return x, y, groups


def test_gp_lml_and_predict_within_the_float32_error(data):
    x, y, _ = data
    params = gp.GPParams.create(1.0, 0.8, 0.1, dtype=jnp.float64)
    want = float(gp.log_marginal_likelihood(params, x, y))
    k = np.asarray(gp.noisy_gram(params, jnp.asarray(x), jnp.ones(80), 1e-10))
    kappa = np.linalg.cond(k)
    with jax.enable_x64(False):
        p32 = gp.GPParams.create(1.0, 0.8, 0.1)
        got = gp.log_marginal_likelihood(p32, np.float32(x), np.float32(y))
        post = gp.posterior(p32, np.float32(x), np.float32(y))
        mean, var = gp.predict(post, np.float32(x[:5]))
    assert got.dtype == jnp.float32 and mean.dtype == jnp.float32
    assert abs(float(got) - want) <= 20 * kappa * EPS32 * abs(want)
    assert np.all(np.isfinite(np.asarray(var)))


def test_leverage_ascent_in_float32_finds_the_reversed_demonstrator(data):
    x, y, groups = data
    with jax.enable_x64(False):
        res = lv.optimize(gp.GPParams.create(1.0, 0.8, 0.1), x, y, groups, grid=11)
        parts = lv.optimize_partitions(
            gp.GPParams.create(1.0, 0.8, 0.1),
            np.stack([x, x]),
            np.stack([y, y]),
            np.stack([groups, groups]),
            grid=11,
        )
    assert res.gamma.dtype == jnp.float32
    g = np.asarray(res.gamma)
    assert g[:3].min() > 0.8 and g[3] < -0.5, g
    np.testing.assert_array_equal(np.asarray(parts.gamma), np.stack([g, g]))


def test_random_features_in_float32(data):
    x, y, groups = data
    gamma = np.where(groups == 3, -1.0, 1.0)
    with jax.enable_x64(False):
        rf = approx.RandomFeatures(jax.random.key(0), num_features=300)
        params = gp.GPParams.create(1.0, 0.8, 0.1)
        post = approx.posterior(params, x, y, gamma, approx=rf)
        mean, _ = approx.predict(post, x)
        lml = approx.log_marginal_likelihood(params, x, y, gamma, approx=rf)
        res = lv.optimize(params, x, y, groups, approx=rf, grid=11)
    assert mean.dtype == jnp.float32 and np.isfinite(float(lml))
    clean = gamma[:, None] * y
    assert np.median(np.abs(np.asarray(mean) - clean)) < 0.1
    assert np.asarray(res.gamma)[3] < 0 < np.asarray(res.gamma)[:3].min()


@pytest.mark.parametrize("learner", sorted(baselines.LEARNERS))
def test_every_policy_trains_and_drives_in_float32(learner, policy_data):
    x, y, gamma = policy_data
    opts = {"hidden": (8,), "epochs": 5} if learner in ("leveraged_dnn", "bc") else {}
    if learner in ("gp", "leveraged_gp", "robust_gp", "leveraged_gp_rf"):
        opts = {"steps": 10}
    if learner == "robust_gp":
        opts["iters"] = 2
    if learner == "leveraged_gp_rf":
        opts["num_features"] = 100
    if learner == "ileed":
        opts = {"hidden": (8,), "epochs": 5, "groups": np.arange(160) // 20}
    if learner == "dwbc_oracle":
        opts = {"hidden": (8,), "epochs": 5, "expert": np.arange(160) < 60}
    with jax.enable_x64(False):
        fn, params = baselines.make_policy(
            learner,
            x,
            y,
            gamma if baselines.LEARNERS[learner] else None,
            key=jax.random.PRNGKey(0),
            **opts,
        )
        out = fn(params, jnp.asarray(x[:7], jnp.float32))
        scores = evaluate.evaluate(
            fn, params, sim.straight(200.0), num_cars=(2,), runs=2, key=jax.random.PRNGKey(1)
        )
    assert out.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(out)))
    assert scores.lane_deviation.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(scores.lane_deviation)))


def test_evaluate_in_float32_equals_float64_on_a_clear_road():
    keep = lambda params, feats: jnp.array([1.0, 0.0])  # noqa: E731
    args = dict(num_cars=(0, 3), runs=3, key=jax.random.PRNGKey(2))
    s64 = evaluate.evaluate(keep, None, sim.curved(300.0), **args)
    with jax.enable_x64(False):
        s32 = evaluate.evaluate(keep, None, sim.curved(300.0), **args)
    np.testing.assert_array_equal(s32.collided, s64.collided)
    np.testing.assert_allclose(s32.lane_deviation, s64.lane_deviation, atol=1e-4)
