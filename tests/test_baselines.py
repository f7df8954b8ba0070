import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import baselines, gp, sim


@pytest.mark.parametrize("kind", baselines.BUILTIN_LEARNERS)
def test_policy_interface(kind, trained, policy_data):
    x, _, _ = policy_data
    fn, params = trained[kind]
    batch = jax.jit(fn)(params, x[:7])
    assert batch.shape == (7, 2)
    assert np.all(np.isfinite(batch)) and np.all(np.linalg.norm(batch, axis=1) > 1e-3)
    one = jax.jit(fn)(params, x[2])
    assert one.shape == (2,)
    np.testing.assert_allclose(one, batch[2], rtol=1e-5, atol=1e-6)
    vm = jax.vmap(fn, in_axes=(None, 0))(params, x[:7])
    np.testing.assert_allclose(vm, batch, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("kind", ["gp", "knn", "leveraged_dnn"])
def test_policy_drives_in_simulator(kind, trained):
    fn, params = trained[kind]
    track = sim.straight(300.0)
    scen = sim.make_scenario([(120.0, 1)], start_lane=1)
    traj = jax.jit(lambda p: sim.rollout(fn, p, scen, track, features="front", horizon=40))(params)
    assert traj.actions.shape == (40, 2)
    assert np.all(np.isfinite(traj.actions))


def test_random_feature_policy_approaches_the_exact_leveraged_gp(trained, policy_data):
    x, y, gamma = policy_data
    fn, exact = trained["leveraged_gp"]
    params = exact.posterior.params
    ref = fn(exact, x)
    errs = []
    for D in (50, 3000):
        f, pol = baselines.make_policy(
            "leveraged_gp_rf", x, y, gamma, key=jax.random.PRNGKey(2), params=params, num_features=D
        )
        assert pol.posterior.chol.shape == (0, 0)  # the mean needs no factor
        errs.append(float(np.abs(f(pol, x) - ref).max()))
    assert errs[1] < 0.5 * errs[0] and errs[1] < 0.05, errs


def test_knn_equals_bruteforce_numpy(policy_data):
    x, y, _ = policy_data
    rng = np.random.default_rng(4)
    q = np.column_stack([rng.uniform(0, 40, (25, 3)), rng.normal(0, 1, 25)])
    mean, std = x.mean(0), x.std(0)
    for k in (1, 3, 8):
        pol = baselines.knn_policy(x, y, k=k)
        got = baselines.apply_knn(pol, q)
        d = np.sum((((q - mean) / std)[:, None, :] - ((x - mean) / std)[None, :, :]) ** 2, -1)
        idx = np.argsort(d, axis=1, kind="stable")[:, :k]
        np.testing.assert_allclose(got, y[idx].mean(1), rtol=1e-10)


def test_leveraged_gp_policy_sign_flip(policy_data):
    """Identity 2 through the policy: γ = ±1 equals the GP on (x, γ y)."""
    x, y, _ = policy_data
    gamma = np.where(np.arange(len(x)) % 4 == 0, -1.0, 1.0)
    params = gp.GPParams.create(0.5, np.ones(4), 0.05)
    lev = baselines.leveraged_gp_policy(x, y, gamma, params=params)
    flip = baselines.gp_policy(x, gamma[:, None] * y, params=params)
    np.testing.assert_allclose(
        baselines.apply_gp(lev, x[:20]), baselines.apply_gp(flip, x[:20]), rtol=1e-8, atol=1e-10
    )


def test_leveraged_gp_ignores_zero_leverage_points(policy_data):
    x, y, _ = policy_data
    gamma = np.where(np.arange(len(x)) < 120, 1.0, 0.0)
    y_bad = y.copy()
    y_bad[120:] = -y_bad[120:]
    params = gp.GPParams.create(0.5, np.ones(4), 0.05)
    a = baselines.leveraged_gp_policy(x, y, gamma, params=params)
    b = baselines.leveraged_gp_policy(x, y_bad, gamma, params=params)
    np.testing.assert_allclose(baselines.apply_gp(a, x), baselines.apply_gp(b, x), atol=1e-10)


def test_robust_gp_beats_gp_with_outliers():
    rng = np.random.default_rng(5)
    n = 200
    x = rng.uniform(-3, 3, (n, 1))
    clean = np.column_stack([np.sin(x[:, 0]), np.cos(x[:, 0])])
    y = clean + 0.05 * rng.normal(size=(n, 2))
    out = rng.choice(n, n // 5, replace=False)  # 20 % gross outliers
    y[out] += rng.choice([-1.0, 1.0], (len(out), 2)) * rng.uniform(1.5, 3.0, (len(out), 2))
    xt = np.linspace(-2.8, 2.8, 200)[:, None]
    truth = np.column_stack([np.sin(xt[:, 0]), np.cos(xt[:, 0])])
    plain = baselines.gp_policy(x, y)
    robust = baselines.robust_gp_policy(x, y)
    err_plain = np.sqrt(np.mean((baselines.apply_gp(plain, xt) - truth) ** 2))
    err_robust = np.sqrt(np.mean((baselines.apply_gp(robust, xt) - truth) ** 2))
    assert err_robust < 0.5 * err_plain
    # the EM weights single out the outliers
    w = np.asarray(robust.weights)
    inliers = np.setdiff1d(np.arange(n), out)
    assert np.median(w[out]) < 0.2 * np.median(w[inliers])


def test_make_policy_errors(policy_data):
    x, y, gamma = policy_data
    with pytest.raises(ValueError, match="unknown learner"):
        baselines.make_policy("svm", x, y)
    with pytest.raises(ValueError, match="gamma is required"):
        baselines.make_policy("leveraged_gp", x, y)
    with pytest.raises(ValueError, match="does not use leverages"):
        baselines.make_policy("knn", x, y, gamma)
    with pytest.raises(ValueError, match="k must be"):
        baselines.make_policy("knn", x, y, k=0)
    with pytest.raises(ValueError, match="unknown options"):
        baselines.make_policy("bc", x, y, k=3)
    with pytest.raises(ValueError, match="gamma"):
        baselines.make_policy("leveraged_gp", x, y, np.full(len(x), 2.0))
    with pytest.raises(ValueError, match="dof"):
        baselines.robust_gp_policy(x, y, dof=0.0)
    xn = x.copy()
    xn[0, 0] = np.inf
    with pytest.raises(ValueError, match="x contains NaN"):
        baselines.make_policy("gp", xn, y)


def test_float32_policies(policy_data):
    x, y, gamma = policy_data
    x32, y32 = jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)
    pol = baselines.leveraged_gp_policy(x32, y32, gamma, steps=20)
    out = baselines.apply_gp(pol, x32[:5])
    assert out.dtype == jnp.float32 and np.all(np.isfinite(out))
    knn = baselines.knn_policy(x32, y32)
    assert baselines.apply_knn(knn, x32[:5]).dtype == jnp.float32


def _apply_mean(params, features):
    f = jnp.asarray(features)
    return jnp.broadcast_to(params["mean"], f.shape[:-1] + params["mean"].shape)


def _train_mean(x, y, gamma, *, key, shrink=0.0):
    w = jnp.ones(len(y)) if gamma is None else jnp.clip(jnp.asarray(gamma), 0.0, 1.0)
    mean = jnp.sum(w[:, None] * jnp.asarray(y), axis=0) / jnp.sum(w)
    return {"mean": (1.0 - shrink) * mean}


@pytest.fixture
def user_learner():
    """A user's learner, registered for one test and removed after it."""
    spec = baselines.register_learner(
        baselines.Learner(
            "weighted_mean", _train_mean, _apply_mean, leverages=True, options={"shrink": 0.0}
        )
    )
    yield spec
    del baselines.LEARNERS[spec.name]


def test_a_registered_learner_is_trained_saved_and_loaded_like_a_builtin(
    user_learner, policy_data, tmp_path
):
    from levjax import policies

    x, y, gamma = policy_data
    fn, params = baselines.make_policy("weighted_mean", x, y, gamma, shrink=0.5)
    w = np.clip(gamma, 0, 1)
    np.testing.assert_allclose(params["mean"], 0.5 * (w @ y) / w.sum(), rtol=1e-12)
    assert fn(params, x[:3]).shape == (3, 2)
    card = policies.make_card("weighted_mean", "front", params, x=x, y=y, gamma=gamma)
    fn2, params2, card2 = policies.load(policies.save(tmp_path / "m.npz", fn, params, card))
    assert fn2 is _apply_mean and card2.learner == "weighted_mean"
    np.testing.assert_array_equal(params2["mean"], params["mean"])
    # its record decides what make_policy accepts
    with pytest.raises(ValueError, match=r"unknown options for 'weighted_mean': \['k'\]"):
        baselines.make_policy("weighted_mean", x, y, gamma, k=3)
    with pytest.raises(ValueError, match="gamma is required"):
        baselines.make_policy("weighted_mean", x, y)
    with pytest.raises(ValueError, match="already registered"):
        baselines.register_learner(user_learner)
    with pytest.raises(ValueError, match="unknown learner 'nope'"):
        baselines.make_policy("nope", x, y)


def test_learner_records_say_what_the_learners_need(policy_data):
    x, y, gamma = policy_data
    for name in baselines.BUILTIN_LEARNERS:
        spec = baselines.get_learner(name)
        assert spec.name == name and callable(spec.train) and callable(spec.apply)
    assert baselines.get_learner("ileed").requires == "groups"
    with pytest.raises(ValueError, match="needs expert="):
        baselines.make_policy("dwbc_oracle", x, y, epochs=1)
    with pytest.raises(ValueError, match="does not use leverages"):
        baselines.make_policy("knn", x, y, gamma)
    with pytest.raises(ValueError, match="requires 'labels'"):
        baselines.register_learner(
            baselines.Learner("bad", _train_mean, _apply_mean, requires="labels")
        )
