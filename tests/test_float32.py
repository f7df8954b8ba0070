"""The main entry points with JAX's default float32 (x64 off), as a user without
``jax_enable_x64`` runs them: GP, leverage ascent, random features, every policy,
evaluate, the data files, and the float32 cases of the hostile-input pass (the block
ascent's drift with relabelled ids, an overflow to inf); every doctest runs in float32
too (tests/test_doctests.py). One float32 interpreter for all of them, both modules: each
interpreter costs an import and its own compilations.

x64 is a process-wide setting, and switching it inside one process mixes programs traced
under both; so the suite (float64) runs this module and tests/test_doctests.py once
more in one fresh interpreter with
``LEVJAX_TEST_X64=0`` (:func:`test_the_float32_pass`), where the tests below run; in the
float64 process they are skipped.

Tolerances follow from the computation: a float32 Cholesky-based result carries a
relative error of about ``κ ε₃₂`` (``κ`` the Gram matrix's condition number, computed
here in float64 NumPy), so the LML is compared within a small multiple of that."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import approx, baselines, data, evaluate, experiment, gp, recipes, sim
from levjax import leverage as lv

EPS32 = float(np.finfo(np.float32).eps)
in_float32 = pytest.mark.skipif(
    jax.config.jax_enable_x64, reason="runs in the float32 interpreter (test_the_float32_pass)"
)


@pytest.mark.skipif(not jax.config.jax_enable_x64, reason="the float32 process itself")
def test_the_float32_pass(float32_pass):
    """This module's float32 tests and every doctest (tests/test_doctests.py) in one
    float32 interpreter: they share its imports and compiled programs (measured: 112 s
    together against 153 s in two interpreters)."""
    float32_pass(__file__, Path(__file__).with_name("test_doctests.py"))


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(5)
    x = rng.uniform(-2, 2, (80, 2))
    groups = np.repeat(np.arange(4), 20)
    y = np.stack([np.sin(x[:, 0]), np.cos(x[:, 1])], 1) + 0.05 * rng.normal(size=(80, 2))
    y[groups == 3] *= -1.0
    return x, y, groups


@in_float32
def test_gp_lml_and_predict_within_the_float32_error(problem):
    x, y, _ = problem
    params = gp.GPParams.create(1.0, 0.8, 0.1)
    got = gp.log_marginal_likelihood(params, x, y)
    # the float64 reference, in NumPy (JAX is float32 in this process)
    d2 = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    k = np.exp(-0.5 * d2 / 0.64) + 0.01 * np.eye(80)
    _, logdet = np.linalg.slogdet(k)
    want = -0.5 * np.sum(y * np.linalg.solve(k, y)) - logdet - 80 * np.log(2 * np.pi)
    kappa = np.linalg.cond(k)
    post = gp.posterior(params, x, y)
    mean, var = gp.predict(post, x[:5])
    assert got.dtype == jnp.float32 and mean.dtype == jnp.float32
    assert abs(float(got) - want) <= 20 * kappa * EPS32 * abs(want), (float(got), want, kappa)
    assert np.all(np.isfinite(np.asarray(var)))


@in_float32
def test_leverage_ascent_in_float32_finds_the_reversed_demonstrator(problem):
    x, y, groups = problem
    params = gp.GPParams.create(1.0, 0.8, 0.1)
    res = lv.optimize(params, x, y, groups, grid=11)
    parts = lv.optimize_partitions(
        params, np.stack([x, x]), np.stack([y, y]), np.stack([groups, groups]), grid=11
    )
    assert res.gamma.dtype == jnp.float32
    g = np.asarray(res.gamma)
    assert g[:3].min() > 0.8 and g[3] < -0.5, g
    np.testing.assert_array_equal(np.asarray(parts.gamma), np.stack([g, g]))


@in_float32
def test_random_features_in_float32(problem):
    x, y, groups = problem
    gamma = np.where(groups == 3, -1.0, 1.0)
    rf = approx.RandomFeatures(jax.random.key(0), num_features=300)
    params = gp.GPParams.create(1.0, 0.8, 0.1)
    post = approx.posterior(params, x, y, gamma, approx=rf)
    mean, _ = approx.predict(post, x)
    lml = approx.log_marginal_likelihood(params, x, y, gamma, approx=rf)
    res = lv.optimize(params, x, y, groups, approx=rf, grid=11)
    assert mean.dtype == jnp.float32 and np.isfinite(float(lml))
    assert np.median(np.abs(np.asarray(mean) - gamma[:, None] * y)) < 0.1
    assert np.asarray(res.gamma)[3] < 0 < np.asarray(res.gamma)[:3].min()


@in_float32
def test_random_feature_posterior_with_a_tiny_noise_level():
    """Noise-free outputs: the fitted noise is ~5e-5, Λ's entries ~4e7; the normal
    equations' float32 Cholesky failed there, the streamed QR does not."""
    x = jnp.linspace(-1.0, 1.0, 60)[:, None]
    y = jnp.concatenate([jnp.cos(x), jnp.sin(x)], axis=1)
    gamma = jnp.where(jnp.arange(60) < 45, 1.0, -1.0)
    pol = baselines.leveraged_gp_rf_policy(x, gamma[:, None] * y, gamma, num_features=200)
    out = baselines.apply_feature_gp(pol, x)
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(out, y, atol=0.05)


@in_float32
@pytest.mark.parametrize("learner", sorted(baselines.BUILTIN_LEARNERS))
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
    if learner.startswith("leveraged_dnn_distilled"):
        opts = {"hidden": (8,), "epochs": 5, "teacher_steps": 10}
    if learner == "leveraged_dnn_ensemble":
        opts = {"hidden": (8,), "epochs": 5}
    if learner.endswith("_ensemble"):
        opts["members"] = 2
    if learner == "bcnd":
        opts = {"hidden": (8,), "epochs": 5, "members": 2, "rounds": 2}
    fn, params = baselines.make_policy(
        learner,
        x,
        y,
        gamma if baselines.get_learner(learner).leverages else None,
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


@in_float32
def test_evaluate_in_float32_on_an_empty_road():
    """A lane keeper on an empty straight road: no failure and a lane deviation of
    exactly 0, as in float64."""
    keep = lambda params, feats: jnp.array([1.0, 0.0])  # noqa: E731
    s = evaluate.evaluate(
        keep, None, sim.straight(300.0), num_cars=(0,), runs=3, key=jax.random.PRNGKey(2)
    )
    assert np.asarray(s.collided).tolist() == [[False] * 3]
    assert float(s.lane_deviation[0]) == 0.0


@in_float32
def test_files_keep_their_dtype_without_x64(tmp_path):
    # regression: load used to return float32 unless x64 was on
    z = np.zeros(3, np.int32)
    d = data.Demonstrations(np.zeros((3, 4)), np.ones((3, 2)), z, z)
    back = data.load(data.save(tmp_path / "d.npz", d))
    assert (back.x.dtype, back.y.dtype) == (np.float64, np.float64)


@in_float32
def test_the_pipeline_refuses_to_run_in_float32(tmp_path):
    # regression: the CLI switched float64 on but experiment.run silently ran in float32
    with pytest.raises(ValueError, match="jax_enable_x64"):
        experiment.run(experiment.config_for("demo"), tmp_path)
    assert not any(tmp_path.iterdir())


@in_float32
def test_pipeline_threads_compute_in_the_callers_float64():
    """The pipeline needs float64; a caller may give it by a thread-local
    ``with jax.enable_x64(True)`` block, which the feature sets' threads must keep."""
    from levjax.experiment import pipeline

    def dtype(_):
        return str(jnp.asarray(1.0).dtype)

    with jax.enable_x64(True):
        assert pipeline._in_threads(dtype, ["front", "front_back"], 2) == ["float64"] * 2
    assert pipeline._in_threads(dtype, ["front", "front_back"], 2) == ["float32"] * 2


# ------------------------------------------------------------------ bad input in float32
# (tests/test_bad_input_core.py has the float64 ones)

P_NOISE = gp.GPParams(amplitude=1.0, lengthscale=1.0, noise=0.1)


def _noise_problem():
    """4 x 25 points: groups 0-1 ``sin``, group 2 ``-sin``, group 3 N(0, 1) noise."""
    rng = np.random.default_rng(0)
    G, m = 4, 25
    x = rng.uniform(-3, 3, (G * m, 1))
    g = np.repeat(np.arange(G), m)
    s = np.sin(x[:, 0])
    y = np.where(g < 2, s, np.where(g == 2, -s, rng.normal(size=G * m)))[:, None]
    y = y + 0.05 * rng.normal(size=y.shape) * (g < 3)[:, None]
    return x, y, g, rng.permutation(G * m)


def _three_orders(method):
    x, y, g, shuffle = _noise_problem()
    perm = np.array([2, 0, 3, 1])
    runs = [
        lv.optimize(P_NOISE, x, y, g, grid=11, method=method),
        lv.optimize(P_NOISE, x, y, perm[g], grid=11, method=method),
        lv.optimize(P_NOISE, x[shuffle], y[shuffle], g[shuffle], grid=11, method=method),
    ]
    gammas = [np.asarray(runs[0].gamma), np.asarray(runs[1].gamma)[perm], np.asarray(runs[2].gamma)]
    return runs, gammas


@pytest.mark.parametrize("method", ["block", "naive"])
def test_leverages_do_not_depend_on_the_ids_or_the_row_order(method):
    """Relabelled ids and shuffled rows run the same computation: equal to the bit (in
    float32 the block method gave the noise group -0.08 / -0.40 / +0.16). Runs in both
    processes: float64 here, float32 in the float32 pass."""
    runs, gammas = _three_orders(method)
    for r, gam in zip(runs[1:], gammas[1:], strict=True):
        np.testing.assert_array_equal(gam, gammas[0])
        assert float(r.lml) == float(runs[0].lml)
        assert int(r.num_iters) == int(runs[0].num_iters)
    assert gammas[0][:2].min() > 0.9 and gammas[0][2] < -0.9 and abs(gammas[0][3]) < 0.3


@in_float32
def test_float32_block_ascent_agrees_with_naive_and_tracks_the_exact_lml():
    (block, *_), (gb, *_) = _three_orders("block")
    (naive, *_), (gn, *_) = _three_orders("naive")
    np.testing.assert_allclose(gb, gn, atol=1e-6)
    np.testing.assert_allclose(float(block.lml), float(naive.lml), rtol=1e-6)
    # the history's last move is the exact LML (it drifted by 1.2-2.9 nats)
    it = int(block.num_iters)
    assert float(block.lml_history[it]) == pytest.approx(float(block.lml), abs=1e-3)
    assert np.all(np.diff(np.asarray(block.lml_history)) >= 0)


@in_float32
def test_float32_block_table_is_as_accurate_as_the_naive_one():
    """The block table in float32 was off by up to 77 nats (the explicit inverse cannot
    resolve the noise level); compared with a float64 NumPy reference here. Far from the
    maximum each entry is held to the forward-error bound of a solve in float32,
    ``2 eps cond(K) y^T K^-1 y / 2`` (the quadratic term dominates there: 600-2,000 nats,
    cond(K) about 2,000-3,800): measured up to 0.77 of that bound with the suite's XLA
    flags, 0.38 with XLA's defaults (0.54 nats at most, on a CPU where an earlier fixed
    0.5 nats failed); the old error of 77 nats is 52 times the largest bound."""
    x, y, g, _ = _noise_problem()
    grid = np.linspace(-1, 1, 11)

    def lml64(gam):
        gpt = gam[g]
        k = np.exp(-0.5 * (x - x.T) ** 2) * np.cos(np.pi / 2 * (gpt[:, None] - gpt[None, :]))
        k = k + (0.01 + 1e-6) * np.eye(x.shape[0])
        chol = np.linalg.cholesky(k)
        z = np.linalg.solve(chol, y)
        quad = 0.5 * np.sum(z * z)
        lml = -quad - np.sum(np.log(np.diag(chol))) - 50 * np.log(2 * np.pi)
        return lml, 2 * np.finfo(np.float32).eps * np.linalg.cond(k) * max(quad, 1.0)

    gam = np.array([1.0, 1.0, -1.0, -0.08])
    ref, bound = np.array(
        [[lml64(np.where(np.arange(4) == b, v, gam)) for v in grid] for b in range(4)]
    ).transpose(2, 0, 1)
    block = np.asarray(lv.line_search_table(P_NOISE, x, y, g, gam, grid))
    naive = np.asarray(lv.line_search_table(P_NOISE, x, y, g, gam, grid, method="naive"))
    near = ref > ref.max() - 50
    assert np.abs(naive - ref)[near].max() < 0.1
    assert np.abs(block - ref)[near].max() < 0.1, np.abs(block - ref).max()
    assert np.all(np.abs(block - ref) <= bound), (np.abs(block - ref) / bound).max()


@in_float32
def test_float32_overflow_is_named_as_such():
    x, y, g, _ = _noise_problem()
    for fn in (
        lambda a: gp.log_marginal_likelihood(P_NOISE, a, y),
        lambda a: lv.optimize(P_NOISE, a, y, g, grid=5),
    ):
        with pytest.raises(ValueError, match="x has values too large for float32"):
            fn(x * 1e39)
    with pytest.raises(ValueError, match="y has values too large for float32"):
        recipes.estimate_leverages(x, y * 1e39, g, rule="fit", steps=10, grid=5)
