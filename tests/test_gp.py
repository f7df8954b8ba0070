import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import gp

AMP, LS, NOISE = 1.3, 0.7, 0.2


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    x = rng.uniform(-3, 3, size=(40, 2))
    y = np.stack([np.sin(x[:, 0]) + x[:, 1] ** 2 / 5, np.cos(x.sum(1))], 1)
    y = y + 0.1 * rng.normal(size=y.shape)
    xs = rng.uniform(-3, 3, size=(15, 2))
    return x, y, xs


@pytest.fixture(scope="module")
def params():
    return gp.GPParams.create(AMP, LS, NOISE, dtype=jnp.float64)


def sklearn_gpr(x, y):
    # imported here: scikit-learn takes ~2 s to import, in every worker that collects
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    jitter = gp.default_jitter(jnp.float64) * AMP**2
    kernel = ConstantKernel(AMP**2, "fixed") * RBF(LS, "fixed") + WhiteKernel(NOISE**2, "fixed")
    return GaussianProcessRegressor(kernel, alpha=jitter, optimizer=None).fit(x, y)


@pytest.mark.parametrize("outputs", ["vector", "matrix"])
def test_matches_sklearn_at_gamma_one(data, params, outputs):
    x, y, xs = data
    y = y[:, 0] if outputs == "vector" else y
    ref = sklearn_gpr(x, y)
    lml = gp.log_marginal_likelihood(params, x, y)
    np.testing.assert_allclose(lml, ref.log_marginal_likelihood_value_, rtol=1e-8)
    post = gp.posterior(params, x, y)
    mean, var = gp.predict(post, xs, include_noise=True)
    ref_mean, ref_std = ref.predict(xs, return_std=True)
    assert mean.shape == ref_mean.shape
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-8, atol=1e-12)
    ref_var = ref_std**2 if ref_std.ndim == 1 else ref_std[:, 0] ** 2
    np.testing.assert_allclose(var, ref_var, rtol=1e-8)
    _, latent_var = gp.predict(post, xs)
    np.testing.assert_allclose(latent_var, ref_var - NOISE**2, rtol=1e-7, atol=1e-12)


def test_identity2_sign_flip(data, params):
    x, y, xs = data
    rng = np.random.default_rng(3)
    gamma = np.where(rng.uniform(size=len(x)) < 0.3, -1.0, 1.0)
    lev = gp.predict(gp.posterior(params, x, y, gamma), xs)[0]
    flipped = gp.predict(gp.posterior(params, x, gamma[:, None] * y), xs)[0]
    np.testing.assert_allclose(lev, flipped, rtol=1e-9, atol=1e-12)


def test_gamma_star_argument(data, params):
    x, y, xs = data
    post = gp.posterior(params, x, y)
    # A query at gamma* = -1 against all-positive data predicts the negated mean.
    pos = gp.predict(post, xs)[0]
    neg = gp.predict(post, xs, gamma_star=-1.0)[0]
    np.testing.assert_allclose(neg, -pos, atol=1e-12)
    zero = gp.predict(post, xs, gamma_star=0.0)[0]
    np.testing.assert_allclose(zero, 0.0, atol=1e-12)


def test_zero_leverage_points_are_ignored(data, params):
    x, y, xs = data
    gamma = np.ones(len(x))
    gamma[:10] = 0.0
    with_zero = gp.predict(gp.posterior(params, x, y, gamma), xs)[0]
    without = gp.predict(gp.posterior(params, x[10:], y[10:]), xs)[0]
    np.testing.assert_allclose(with_zero, without, rtol=1e-9, atol=1e-12)


def test_float32(data):
    x, y, xs = (a.astype(np.float32) for a in data)
    params = gp.GPParams.create(AMP, LS, NOISE, dtype=jnp.float32)
    lml = gp.log_marginal_likelihood(params, x, y)
    assert lml.dtype == jnp.float32
    ref = sklearn_gpr(x.astype(np.float64), y.astype(np.float64))
    np.testing.assert_allclose(lml, ref.log_marginal_likelihood_value_, rtol=1e-4)
    mean, var = gp.predict(gp.posterior(params, x, y), xs)
    assert mean.dtype == jnp.float32 and var.dtype == jnp.float32
    np.testing.assert_allclose(mean, ref.predict(xs.astype(np.float64)), rtol=1e-3, atol=1e-3)


def test_jit_vmap_grad(data, params):
    x, y, _ = data
    rng = np.random.default_rng(4)
    gamma = rng.uniform(-1, 1, size=len(x))
    f = jax.jit(gp.log_marginal_likelihood)
    np.testing.assert_allclose(
        f(params, x, y, gamma), gp.log_marginal_likelihood(params, x, y, gamma)
    )
    # vmap over a batch of problems == a loop over them
    xb = jnp.stack([x, x[::-1], x * 0.5])
    yb = jnp.stack([y, y[::-1], y * 2])
    gb = jnp.stack([gamma, gamma[::-1], -gamma])
    batched = jax.vmap(gp.log_marginal_likelihood, in_axes=(None, 0, 0, 0))(params, xb, yb, gb)
    looped = [gp.log_marginal_likelihood(params, xb[i], yb[i], gb[i]) for i in range(3)]
    np.testing.assert_allclose(batched, looped, rtol=1e-12)
    # grad w.r.t. the hyperparameters, against central finite differences
    grad = jax.grad(gp.log_marginal_likelihood)(params, x, y, gamma)
    jax.tree_util.tree_map(lambda g: np.testing.assert_(np.all(np.isfinite(g))), grad)
    for name in ("amplitude", "lengthscale", "noise"):
        h = 1e-6
        up = params.replace(**{name: getattr(params, name) + h})
        dn = params.replace(**{name: getattr(params, name) - h})
        fd = (
            gp.log_marginal_likelihood(up, x, y, gamma)
            - gp.log_marginal_likelihood(dn, x, y, gamma)
        ) / (2 * h)
        np.testing.assert_allclose(getattr(grad, name), fd, rtol=1e-5)
    # grad w.r.t. the leverages, too
    gg = jax.grad(gp.log_marginal_likelihood, argnums=3)(params, x, y, jnp.asarray(gamma))
    e = np.zeros(len(x))
    e[5] = 1e-6
    fd = (
        gp.log_marginal_likelihood(params, x, y, gamma + e)
        - gp.log_marginal_likelihood(params, x, y, gamma - e)
    ) / 2e-6
    np.testing.assert_allclose(gg[5], fd, rtol=1e-5)


def test_closed_form_lml_gradient_equals_autodiff_through_the_cholesky(data):
    """gp.gram_lml's hand-written reverse-mode gradient (R&W eq. 5.9) against JAX
    differentiating the factorisation, with padding points and leverages: same value,
    same gradient in every hyperparameter to float64 round-off."""
    from levjax import linalg

    x, y, _ = data
    rng = np.random.default_rng(7)
    gamma = jnp.asarray(rng.uniform(-1, 1, len(x)))
    mask = jnp.arange(len(x)) < len(x) - 5
    jit = gp.default_jitter(jnp.float64)

    def closed(raw):
        return gp.masked_lml(gp.GPParams.from_unconstrained(raw), x, y, gamma, jit, mask)

    def autodiff(raw):
        k = gp.noisy_gram(gp.GPParams.from_unconstrained(raw), x, gamma, jit, mask)
        chol = linalg.cholesky(k)
        y2 = jnp.where(mask[:, None], y, 0.0)
        return gp.lml_from_chol(chol, True, y2, jnp.sum(mask).astype(y2.dtype))[0]

    # compiled: eager autodiff through the factorisation dispatches thousands of ops
    closed_vg, auto_vg = jax.jit(jax.value_and_grad(closed)), jax.jit(jax.value_and_grad(autodiff))
    for ls in (0.3, jnp.array([0.7, 2.0])):
        raw = gp.GPParams.create(AMP, ls, NOISE, dtype=jnp.float64).to_unconstrained()
        (v1, g1), (v2, g2) = closed_vg(raw), auto_vg(raw)
        np.testing.assert_allclose(v1, v2, rtol=1e-12)
        # each component of the gradient is a sum of n² terms of size |LML|/n²
        scale = 1e-10 * abs(float(v2))
        for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2), strict=True):
            np.testing.assert_allclose(a, b, atol=scale)
        # forward mode uses the same rule: a directional derivative = <gradient, direction>
        ones = jax.tree_util.tree_map(jnp.ones_like, raw)
        _, fwd = jax.jit(lambda r, t: jax.jvp(closed, (r,), (t,)))(raw, ones)
        total = sum(float(jnp.sum(v)) for v in jax.tree_util.tree_leaves(g2))
        np.testing.assert_allclose(fwd, total, atol=scale * 4)


def test_posterior_pytree_roundtrip(data, params):
    x, y, xs = data
    post = gp.posterior(params, x, y)
    leaves, tree = jax.tree_util.tree_flatten(post)
    again = jax.tree_util.tree_unflatten(tree, leaves)
    np.testing.assert_allclose(gp.predict(again, xs)[0], gp.predict(post, xs)[0])
    assert bool(post.ok)


def test_fit_hyperparameters_raises_lml():
    rng = np.random.default_rng(5)
    x = np.sort(rng.uniform(0, 10, 60))
    y = np.sin(x) + 0.2 * rng.normal(size=60)
    init = gp.median_heuristic(x, y)
    res = gp.fit_hyperparameters(x, y, steps=150, learning_rate=0.05)
    lml0 = gp.log_marginal_likelihood(init, x, y)
    lml1 = gp.log_marginal_likelihood(res.params, x, y)
    assert lml1 > lml0 + 1.0
    np.testing.assert_allclose(res.lml_history[0], lml0, rtol=1e-10)
    np.testing.assert_allclose(res.lml_history[-1], lml1, rtol=1e-10)
    assert 0.05 < float(res.params.noise) < 0.5


def test_fit_skips_steps_whose_lml_is_not_finite():
    """A Gram matrix that never factorises (identical points, no noise, no jitter): every
    step's LML is -inf and its gradient NaN, so every step is skipped and the fit returns
    its finite starting point, never NaN hyperparameters."""
    init = gp.GPParams.create(1.0, 1.0, 1e-20, dtype=jnp.float64)
    res = gp.fit_hyperparameters(np.zeros((20, 1)), np.ones(20), init=init, steps=5, jitter=0.0)
    assert not np.isfinite(np.asarray(res.lml_history)).any()
    for name in ("amplitude", "lengthscale", "noise"):
        np.testing.assert_allclose(getattr(res.params, name), getattr(init, name), rtol=1e-12)


def test_not_positive_definite_raises_and_flags():
    x = np.zeros((5, 1))  # identical points: rank-one kernel
    y = np.arange(5.0)
    params = gp.GPParams.create(1.0, 1.0, 1e-30, dtype=jnp.float64)
    with pytest.raises(gp.NotPositiveDefiniteError, match="positive definite"):
        gp.log_marginal_likelihood(params, x, y, jitter=0.0)
    with pytest.raises(gp.NotPositiveDefiniteError):
        gp.posterior(params, x, y, jitter=0.0)
    lml = jax.jit(lambda p: gp.log_marginal_likelihood(p, x, y, jitter=0.0))(params)
    assert lml == -jnp.inf
    post = jax.jit(lambda p: gp.posterior(p, x, y, jitter=0.0))(params)
    assert not bool(post.ok)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(y=np.zeros(7)), "same number of points"),
        (dict(gamma=np.ones(9)), "same number of points"),
        (dict(x=np.full((8, 2), np.nan)), "x contains NaN"),
        (dict(y=np.full(8, np.inf)), "y contains NaN"),
        (dict(gamma=np.full(8, 1.5)), r"gamma must lie in \[-1, 1\]"),
        (dict(gamma=np.full(8, np.nan)), "gamma contains NaN"),
        (dict(x=np.zeros((8, 2, 2))), "x must have 1 or 2 dimensions"),
        (dict(params=gp.GPParams.create(-1.0, 1.0, 0.1)), "params.amplitude must be positive"),
        (dict(params=gp.GPParams.create(1.0, 0.0, 0.1)), "params.lengthscale must be positive"),
        (dict(params=gp.GPParams.create(1.0, 1.0, -0.1)), "params.noise must be positive"),
        (dict(params=gp.GPParams.create(1.0, np.ones(3), 0.1)), "params.lengthscale must be"),
    ],
)
def test_bad_inputs_raise_value_error(kwargs, match):
    args = dict(
        params=gp.GPParams.create(1.0, 1.0, 0.1), x=np.zeros((8, 2)), y=np.zeros(8), gamma=None
    )
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        gp.log_marginal_likelihood(**args)
    with pytest.raises(ValueError, match=match):
        gp.posterior(**args)


def test_predict_bad_inputs(data, params):
    x, y, xs = data
    post = gp.posterior(params, x, y)
    with pytest.raises(ValueError, match="x_star must have 2 features"):
        gp.predict(post, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="x_star contains NaN"):
        gp.predict(post, np.full((3, 2), np.nan))
    with pytest.raises(ValueError, match="gamma_star must lie"):
        gp.predict(post, xs, gamma_star=2.0)
