import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import nn
from levjax.nn import _train as nn_train

HIDDEN = (32, 32)


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(0)
    x = rng.uniform(-2, 2, (192, 3))
    y = np.stack([np.sin(x[:, 0]) + 0.3 * x[:, 2], np.cos(x[:, 1]) * x[:, 0] / 2], 1)
    return x, y


@pytest.fixture(scope="module")
def net(problem):
    x, y = problem
    model = nn.MLP(HIDDEN, 2)
    params = model.init(jax.random.PRNGKey(1), jnp.zeros((1, 3)))["params"]

    def apply_fn(p, xb):
        return model.apply({"params": p}, xb)

    return apply_fn, params


def test_loss_gamma_one_is_mse(problem, net):
    apply_fn, params = net
    x, y = problem
    mse = np.mean(np.sum((np.asarray(apply_fn(params, x)) - y) ** 2, 1))
    loss = nn.leveraged_loss(apply_fn, params, x, y, np.ones(len(x)))
    np.testing.assert_allclose(loss, mse, rtol=1e-6)


def test_loss_gamma_minus_one_is_mse_against_minus_y(problem, net):
    apply_fn, params = net
    x, y = problem
    a = nn.leveraged_loss(apply_fn, params, x, y, -np.ones(len(x)))
    b = nn.leveraged_loss(apply_fn, params, x, -y, np.ones(len(x)))
    np.testing.assert_allclose(a, b, rtol=1e-12)


def test_loss_weighting_is_eq10(problem, net):
    apply_fn, params = net
    x, y = problem
    gamma = np.random.default_rng(2).uniform(-1, 1, len(x))
    pred = np.asarray(apply_fn(params, x))
    ref = np.mean(np.abs(gamma) * np.sum((pred - gamma[:, None] * y) ** 2, 1))
    lam = 1e-3
    wn = sum(float(np.sum(np.asarray(v["kernel"]) ** 2)) for v in params.values())
    loss = nn.leveraged_loss(apply_fn, params, x, y, gamma, weight_decay=lam)
    np.testing.assert_allclose(loss, ref + lam * wn, rtol=1e-6)


def test_weight_decay_skips_biases(net):
    _, params = net
    biased = jax.tree_util.tree_map_with_path(
        lambda path, v: v + 5.0 if path[-1].key == "bias" else v, params
    )
    np.testing.assert_allclose(nn.weight_norm(biased), nn.weight_norm(params), rtol=1e-12)


def test_loss_accepts_a_bare_array_of_weights(problem):
    # a user's own linear model: params is one (d, p) array, no flax dict
    x, y = problem
    gamma = jnp.linspace(-1.0, 1.0, x.shape[0])
    w = jnp.ones((x.shape[1], y.shape[1]))
    loss = nn.leveraged_loss(lambda p, xb: xb @ p, w, x, y, gamma, weight_decay=0.5)
    bare = nn.leveraged_loss(lambda p, xb: xb @ p, w, x, y, gamma)
    np.testing.assert_allclose(loss - bare, 0.5 * float(jnp.sum(w**2)), rtol=1e-5)


def test_gamma_zero_points_have_no_effect(problem, net):
    apply_fn, params = net
    x, y = problem
    gamma = np.where(np.arange(len(x)) % 3 == 0, 0.0, 0.7)
    y_garbage = y.copy()
    y_garbage[gamma == 0] = 1e3  # what the ignored points say must not matter
    x_garbage = x.copy()
    x_garbage[gamma == 0] = -7.0

    def loss(p, xx, yy):
        return nn.leveraged_loss(apply_fn, p, xx, yy, gamma)

    l1, g1 = jax.value_and_grad(loss)(params, x, y)
    l2, g2 = jax.value_and_grad(loss)(params, x_garbage, y_garbage)
    np.testing.assert_allclose(l1, l2, rtol=1e-12)
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-10), g1, g2)


@pytest.fixture(scope="module")
def trained(problem):
    x, y = problem
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    policies, hist = nn.train(keys, x, y, hidden=HIDDEN, epochs=300, batch_size=64)
    return keys, policies, hist


def test_training_fits_smooth_function(problem, trained):
    x, y = problem
    _, policies, hist = trained
    assert hist.loss.shape == (2, 300) and hist.val_loss is None and hist.best_epoch is None
    assert np.all(hist.loss[:, -1] < 0.05 * hist.loss[:, 0])
    single = jax.tree_util.tree_map(lambda a: a[0], policies)
    rng = np.random.default_rng(9)
    xt = rng.uniform(-1.8, 1.8, (100, 3))
    yt = np.stack([np.sin(xt[:, 0]) + 0.3 * xt[:, 2], np.cos(xt[:, 1]) * xt[:, 0] / 2], 1)
    err = np.mean(np.sum((np.asarray(nn.apply_mlp(single, xt)) - yt) ** 2, 1))
    assert err < 0.02


def test_vmapped_seeds_equal_separate_training(problem):
    """vmap over seeds == one seed at a time (and chunked epochs == one scan).

    In float64: the batched and the single program reduce in different orders (vector
    width, batching), a relative difference of ~1e-16 per operation, which training
    amplifies (measured: at most 6e-16 after these 40 epochs, with the CPU's own and with
    SSE4.2-only code); float32 would start at 1e-7 and reach percent-level differences
    over hundreds of epochs on another CPU, so the equality is checked where it can hold,
    with a bound far above the measurement."""
    x, y = problem
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    kw = dict(hidden=HIDDEN, epochs=40, batch_size=64, dtype=jnp.float64)
    policies, hist = nn.train(keys, x, y, **kw)
    for i in range(2):
        pol, h = nn.train(keys[i], x, y, chunk=15, **kw)
        np.testing.assert_allclose(h.loss, hist.loss[i], rtol=1e-8)
        out_v = nn.apply_mlp(jax.tree_util.tree_map(lambda a, i=i: a[i], policies), x)
        np.testing.assert_allclose(nn.apply_mlp(pol, x), out_v, rtol=1e-8, atol=1e-10)


def test_full_batch_and_raw_inputs(problem):
    x, y = problem
    # raw inputs on a very different scale: standardisation inside the policy copes
    xs = x * np.array([100.0, 0.01, 1.0]) + np.array([500.0, 0.0, -3.0])
    pol, hist = nn.train(jax.random.PRNGKey(0), xs, y, hidden=HIDDEN, epochs=200)
    assert hist.loss.shape == (200,) and hist.loss[-1] < 0.1 * hist.loss[0]
    np.testing.assert_allclose(pol.scaler.mean, xs.mean(0), rtol=1e-5)
    # a single feature vector works (as in a rollout) and jit-compiles
    out = jax.jit(nn.apply_mlp)(pol, xs[0])
    assert out.shape == (2,)
    np.testing.assert_allclose(out, nn.apply_mlp(pol, xs[:1])[0], rtol=1e-5, atol=1e-6)


def test_cosine_schedule_carries_across_chunks(problem):
    """The schedule's step count lives in the optimiser state: chunking changes nothing,
    and the decayed run ends below the constant-rate run's final loss."""
    x, y = problem
    kw = dict(hidden=HIDDEN, epochs=120, batch_size=64, schedule="cosine")
    a, ha = nn.train(jax.random.PRNGKey(4), x, y, chunk=120, **kw)
    b, hb = nn.train(jax.random.PRNGKey(4), x, y, chunk=17, **kw)
    np.testing.assert_allclose(ha.loss, hb.loss, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(nn.apply_mlp(a, x), nn.apply_mlp(b, x), rtol=1e-4, atol=1e-5)
    assert ha.loss[-1] < 0.05 * ha.loss[0]


def test_leveraged_training_flips_negative_demonstrations(problem):
    x, y = problem
    gamma = np.where(x[:, 0] > 0, -1.0, 1.0)
    y_obs = gamma[:, None] * y  # bad demonstrators do the opposite of the truth
    pol, _ = nn.train(
        jax.random.PRNGKey(0), x, y_obs, gamma, hidden=HIDDEN, epochs=300, batch_size=64
    )
    err = np.mean(np.sum((np.asarray(nn.apply_mlp(pol, x)) - y) ** 2, 1))
    assert err < 0.02


def test_save_load_round_trip(tmp_path, trained, problem):
    x, _ = problem
    _, policies, _ = trained
    pol = jax.tree_util.tree_map(lambda a: a[1], policies)
    path = nn.save(tmp_path / "policy.msgpack", pol)
    back = nn.load(path)
    assert back.hidden == pol.hidden
    np.testing.assert_array_equal(nn.apply_mlp(back, x), nn.apply_mlp(pol, x))
    # a damaged file is refused and never half-overwrites a good one
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(b"not a policy")
    with pytest.raises(ValueError, match="not a levjax policy"):
        nn.load(bad)
    with pytest.raises(FileNotFoundError):
        nn.load(tmp_path / "missing.msgpack")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(epochs=0), "epochs"),
        (dict(batch_size=0), "batch_size"),
        (dict(batch_size=10_000), "batch_size"),
        (dict(hidden=()), "hidden"),
        (dict(learning_rate=-1.0), "learning_rate"),
        (dict(weight_decay=-1.0), "weight_decay"),
        (dict(schedule="linear"), "schedule"),
        (dict(objective="eq11"), "objective"),
        (dict(holdout=0.2), "groups"),
        (dict(holdout=1.0, groups=np.arange(192) % 4), "holdout"),
        (dict(holdout=0.2, groups=np.arange(10)), "groups must have shape"),
        (dict(holdout=0.5, groups=np.zeros(192)), "at least 2 demonstrators"),
        (dict(patience=5), "patience"),
        (dict(validation=(np.zeros((4, 2)), np.zeros((4, 2)), None)), "validation has 2"),
        (
            dict(holdout=0.2, groups=np.arange(192) % 4, validation=(np.zeros((4, 3)),) * 3),
            "either holdout",
        ),
    ],
)
def test_bad_options(problem, kwargs, match):
    x, y = problem
    with pytest.raises(ValueError, match=match):
        nn.train(jax.random.PRNGKey(0), x, y, **kwargs)


def test_bad_data(problem):
    x, y = problem
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="gamma"):
        nn.train(key, x, y, np.full(len(x), 1.5))
    xn = x.copy()
    xn[3, 1] = np.nan
    with pytest.raises(ValueError, match="x contains NaN"):
        nn.train(key, xn, y)
    with pytest.raises(ValueError, match="same number of points"):
        nn.train(key, x, y[:-1])
    with pytest.raises(ValueError, match="key"):
        nn.train(np.zeros(3), x, y)


def test_held_out_demonstrators_and_early_stopping(problem):
    """holdout holds whole demonstrators out, keeps the best-validation parameters and
    stops after `patience` epochs without improvement; validation= with the same points
    gives the same run; the validation loss is the leveraged loss of the policy."""
    x, y = problem
    groups = np.arange(192) // 24  # 8 demonstrators of 24 points
    gamma = np.where(groups == 7, -1.0, 1.0)
    yo = gamma[:, None] * y
    kw = dict(hidden=HIDDEN, epochs=400, batch_size=32, learning_rate=3e-2, chunk=5)
    pol, h = nn.train(
        jax.random.PRNGKey(2), x, yo, gamma, groups=groups, holdout=0.25, patience=15, **kw
    )
    ran = h.val_loss.shape[0]
    assert h.loss.shape == (ran,) and ran % 5 == 0
    best = int(h.best_epoch)
    assert float(h.val_loss[best]) == float(np.min(h.val_loss))
    assert ran < 400 and ran - 1 - best >= 15  # stopped early, after `patience` epochs
    # the same split passed explicitly: the same run
    held = nn_train._holdout_split(
        jax.random.fold_in(jax.random.PRNGKey(2), 7), groups, 0.25, x, yo, gamma
    )
    assert np.unique(groups[held]).size == 2
    v = (x[held], yo[held], gamma[held])
    pol2, h2 = nn.train(
        jax.random.PRNGKey(2),
        x[~held],
        yo[~held],
        gamma[~held],
        validation=v,
        patience=15,
        **kw,
    )
    np.testing.assert_allclose(h2.val_loss, h.val_loss, rtol=1e-5, atol=1e-7)
    # the policy holds the best epoch's parameters: its loss on the held-out points
    pred = np.asarray(nn.apply_mlp(pol, v[0]))
    own = np.mean(np.abs(v[2]) * np.sum((pred - v[2][:, None] * v[1]) ** 2, 1))
    np.testing.assert_allclose(own, float(h.val_loss[best]), rtol=1e-4)
    # a batch of seeds: one split, every seed its own best epoch
    pols, hs = nn.train(
        jax.random.split(jax.random.PRNGKey(2), 2),
        x,
        yo,
        gamma,
        groups=groups,
        holdout=0.25,
        **{**kw, "epochs": 20},
    )
    assert hs.val_loss.shape == (2, 20) and hs.best_epoch.shape == (2,)


def test_heads_loss_is_the_leverage_factor_mixture_of_two_heads(problem):
    """u(1) = (0, 1): the loss is the MSE of the second head; u(-1) = (0, -1): of minus
    it; u(0) = (1, 0): of the first head alone; any γ: cos(πγ/2) h₁ + sin(πγ/2) h₂."""
    x, y = problem
    heads = np.random.default_rng(3).normal(size=(len(x), 4))
    fn = lambda p, xb: jnp.asarray(heads)  # noqa: E731
    mse = lambda pred: np.mean(np.sum((pred - y) ** 2, 1))  # noqa: E731
    n = len(x)
    np.testing.assert_allclose(
        nn.leveraged_heads_loss(fn, None, x, y, np.ones(n)), mse(heads[:, 2:]), rtol=1e-6
    )
    np.testing.assert_allclose(
        nn.leveraged_heads_loss(fn, None, x, y, -np.ones(n)), mse(-heads[:, 2:]), rtol=1e-6
    )
    np.testing.assert_allclose(
        nn.leveraged_heads_loss(fn, None, x, y, np.zeros(n)), mse(heads[:, :2]), rtol=1e-6
    )
    g = np.random.default_rng(4).uniform(-1, 1, n)
    c, s = np.cos(np.pi * g / 2)[:, None], np.sin(np.pi * g / 2)[:, None]
    ref = mse(c * heads[:, :2] + s * heads[:, 2:])
    np.testing.assert_allclose(nn.leveraged_heads_loss(fn, None, x, y, g), ref, rtol=1e-6)


def test_heads_objective_does_not_shrink_a_sluggish_demonstrators_actions(problem, tmp_path):
    """A good demonstrator (γ = 1) and a sluggish one (γ = 0.5, half the good action) on
    the same states. Eq. 10's optimum is f = (y + 0.5 * 0.25 y) / 1.5 = 0.75 y, a
    shrunken action (error 0.25 |y|); the two-head cost can explain the sluggish one by
    h₁ and keep h₂ = y. The policy (the γ = 1 head) survives saving and loading."""
    x, y = problem
    x2, y2 = np.concatenate([x, x]), np.concatenate([y, 0.5 * y])
    g = np.concatenate([np.ones(len(x)), np.full(len(x), 0.5)])
    kw = dict(hidden=HIDDEN, epochs=300, batch_size=64, schedule="cosine")
    keys = jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(1)])
    eq10, _ = nn.train(keys, x2, y2, g, **kw)
    heads, _ = nn.train(keys, x2, y2, g, objective="heads", **kw)
    assert heads.heads == 2 and eq10.heads == 1
    scale = np.abs(y).max()
    for k in range(2):
        one = jax.tree_util.tree_map(lambda a, k=k: a[k], heads)
        e_heads = np.abs(np.asarray(nn.apply_mlp(one, x)) - y).max()
        e_eq10 = np.abs(
            np.asarray(nn.apply_mlp(jax.tree_util.tree_map(lambda a, k=k: a[k], eq10), x)) - y
        ).max()
        assert abs(e_eq10 - 0.25 * scale) < 0.1 * scale, e_eq10  # eq. 10's shrunken optimum
        assert e_heads < 0.1 * scale, e_heads
    back = nn.load(nn.save(tmp_path / "heads.msgpack", one))
    assert back.heads == 2
    np.testing.assert_array_equal(nn.apply_mlp(back, x), nn.apply_mlp(one, x))


def test_weighted_bc_loss_weights_each_point_by_its_positive_leverage(problem, net):
    apply_fn, params = net
    x, y = problem
    gamma = np.random.default_rng(6).uniform(-1, 1, len(x))
    pred = np.asarray(apply_fn(params, x))
    ref = np.mean(np.maximum(gamma, 0) * np.sum((pred - y) ** 2, 1))
    got = nn.weighted_bc_loss(apply_fn, params, x, y, gamma)
    np.testing.assert_allclose(got, ref, rtol=1e-6)
    ones = nn.weighted_bc_loss(apply_fn, params, x, y, np.ones(len(x)))
    np.testing.assert_allclose(ones, nn.leveraged_loss(apply_fn, params, x, y, np.ones(len(x))))
