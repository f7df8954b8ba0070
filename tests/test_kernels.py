import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from levjax import kernels


def direct_leveraged(x1, g1, x2, g2, amp, ls):
    """Eq. (3) written out entry by entry (an independent reference)."""
    out = np.empty((len(x1), len(x2)))
    for i in range(len(x1)):
        for j in range(len(x2)):
            r2 = np.sum((x1[i] - x2[j]) ** 2) / ls**2
            out[i, j] = np.cos(np.pi / 2 * (g1[i] - g2[j])) * amp**2 * np.exp(-0.5 * r2)
    return out


def test_se_kernel_values_and_ard():
    rng = np.random.default_rng(0)
    x1, x2 = rng.normal(size=(5, 3)), rng.normal(size=(4, 3))
    k = np.asarray(kernels.se_kernel(jnp.asarray(x1), jnp.asarray(x2), 1.7, 0.8))
    ref = 1.7**2 * np.exp(-0.5 * ((x1[:, None] - x2[None]) ** 2).sum(-1) / 0.8**2)
    np.testing.assert_allclose(k, ref, rtol=1e-12)
    ls = np.array([0.5, 1.0, 2.0])
    k = np.asarray(kernels.se_kernel(jnp.asarray(x1), jnp.asarray(x2), 1.0, ls))
    ref = np.exp(-0.5 * (((x1[:, None] - x2[None]) / ls) ** 2).sum(-1))
    np.testing.assert_allclose(k, ref, rtol=1e-12)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_se_kernel_is_exactly_zero_where_products_would_be_subnormal(dtype):
    """Entries below sqrt(tiny) are 0 (their products would be subnormal numbers, which
    the CPU handles 10-100x slower); the entries just above stay the exact formula."""
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        pytest.skip("float64 needs jax_enable_x64")
    cut = -np.log(np.finfo(dtype).tiny)  # scaled squared distance of exp(-r²/2) = sqrt(tiny)
    r = np.sqrt(np.array([0.0, 1.0, 0.99 * cut, 1.01 * cut, 4.0 * cut]))
    x = jnp.asarray(r[:, None], dtype)
    k = np.asarray(kernels.se_kernel(x, jnp.zeros((1, 1), dtype), 1.0, 1.0))
    k = k[:, 0].astype(np.float64)
    ref = np.exp(-0.5 * r.astype(np.float64) ** 2)
    np.testing.assert_allclose(k[:3], ref[:3], rtol=200 * np.finfo(dtype).eps * cut)
    assert k[2] > 0 and np.all(k[3:] == 0.0)
    assert np.all(k[3:] <= np.sqrt(np.finfo(dtype).tiny))  # what was dropped is below it


def test_leverage_factor_shape_and_values():
    g = jnp.array([[-1.0, 0.0], [0.5, 1.0]])
    u = kernels.leverage_factor(g)
    assert u.shape == (2, 2, 2)
    np.testing.assert_allclose(u[1, 1], [0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(u[0, 0], [0.0, -1.0], atol=1e-15)
    np.testing.assert_allclose(u[0, 1], [1.0, 0.0], atol=1e-15)


#: one compiled program per shape (eagerly, every operation compiles per shape)
LEVERAGED_GRAM = jax.jit(kernels.leveraged_gram)


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(1, 12),
    seed=st.integers(0, 2**31 - 1),
    amp=st.floats(0.1, 3.0),
    ls=st.floats(0.2, 3.0),
)
def test_leveraged_gram_identity1_symmetric_psd(n, seed, amp, ls):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 2))
    g = rng.uniform(-1, 1, size=n)
    k = np.asarray(LEVERAGED_GRAM(jnp.asarray(x), jnp.asarray(g), x, g, amp, ls))
    np.testing.assert_allclose(k, direct_leveraged(x, g, x, g, amp, ls), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(k, k.T, rtol=0, atol=1e-14)
    assert np.linalg.eigvalsh(k).min() >= -1e-10 * np.trace(k)


def test_leveraged_gram_rectangular_and_float32():
    rng = np.random.default_rng(1)
    x1, x2 = rng.normal(size=(6, 2)), rng.normal(size=(3, 2))
    g1, g2 = rng.uniform(-1, 1, 6), rng.uniform(-1, 1, 3)
    k = kernels.leveraged_gram(
        jnp.asarray(x1, jnp.float32),
        jnp.asarray(g1, jnp.float32),
        jnp.asarray(x2, jnp.float32),
        jnp.asarray(g2, jnp.float32),
        1.3,
        0.9,
    )
    assert k.dtype == jnp.float32 and k.shape == (6, 3)
    np.testing.assert_allclose(k, direct_leveraged(x1, g1, x2, g2, 1.3, 0.9), rtol=1e-5, atol=1e-6)


def test_kernels_jit_and_vmap():
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(3, 5, 2)))
    g = jnp.asarray(rng.uniform(-1, 1, size=(3, 5)))
    f = jax.jit(jax.vmap(lambda x, g: kernels.leveraged_gram(x, g, x, g, 1.0, 1.0)))
    out = f(x, g)
    for b in range(3):
        np.testing.assert_allclose(out[b], kernels.leveraged_gram(x[b], g[b], x[b], g[b], 1.0, 1.0))


@pytest.mark.parametrize("g", [-1.0, 1.0])
def test_equal_leverages_give_plain_kernel(g):
    x = jnp.linspace(0, 1, 4)[:, None]
    gam = jnp.full(4, g)
    np.testing.assert_allclose(
        kernels.leveraged_gram(x, gam, x, gam, 1.0, 0.5), kernels.se_kernel(x, x, 1.0, 0.5)
    )


# --- kernels as values ---------------------------------------------------------------

EPS64 = float(np.finfo(np.float64).eps)
LS = np.array([0.5, 1.0, 2.0])


def _sklearn_pairs():
    from sklearn.gaussian_process import kernels as sk

    return [
        (kernels.SquaredExponential(2.0, LS), 4.0 * sk.RBF(LS)),
        (kernels.SquaredExponential(2.0, 0.7), 4.0 * sk.RBF(0.7)),
        (kernels.Matern12(2.0, LS), 4.0 * sk.Matern(LS, nu=0.5)),
        (kernels.Matern32(2.0, LS), 4.0 * sk.Matern(LS, nu=1.5)),
        (kernels.Matern52(2.0, 0.7), 4.0 * sk.Matern(0.7, nu=2.5)),
        (kernels.RationalQuadratic(2.0, 1.5, 0.7), 4.0 * sk.RationalQuadratic(1.5, 0.7)),
        (
            kernels.Matern32(1.0, LS) + kernels.SquaredExponential(0.5, 1.0),
            sk.Matern(LS, nu=1.5) + 0.25 * sk.RBF(1.0),
        ),
        (
            kernels.Matern52(1.0, 1.3) * kernels.RationalQuadratic(1.0, 0.8, 2.0),
            sk.Matern(1.3, nu=2.5) * sk.RationalQuadratic(0.8, 2.0),
        ),
    ]


def test_each_kernel_value_is_scikit_learns_kernel():
    """Every stationary kernel, scalar and per-dimension lengthscales, sums and
    products: the Gram of the same inputs as scikit-learn's, to a few ulps of the kernel's
    scale (both evaluate the same closed forms in float64), and its diagonal."""
    rng = np.random.default_rng(0)
    x, z = rng.normal(size=(9, 3)), rng.normal(size=(6, 3))
    both = jax.jit(lambda k, a, b: (k.gram(a, b), k.diag(a)))  # one program per kernel
    for ours, theirs in _sklearn_pairs():
        scale = float(theirs.diag(x).max())
        got, diag = (np.asarray(v) for v in both(ours, jnp.asarray(x), jnp.asarray(z)))
        np.testing.assert_allclose(got, theirs(x, z), rtol=0, atol=64 * EPS64 * scale)
        np.testing.assert_allclose(diag, theirs.diag(x), atol=8 * EPS64)
    se = kernels.SquaredExponential(1.3, LS)
    assert np.array_equal(np.asarray(se(x, z)), np.asarray(kernels.se_kernel(x, z, 1.3, LS)))


@pytest.mark.parametrize(
    "kernel",
    [
        kernels.SquaredExponential(1.5, LS),
        kernels.Matern12(1.5, 0.8),
        kernels.Matern32(1.5, LS),
        kernels.Matern52(1.5, 0.8),
        kernels.RationalQuadratic(1.5, LS, 1.5),
    ],
    ids=lambda k: type(k).__name__,
)
def test_random_features_converge_to_each_stationary_kernel(kernel):
    """Features from the kernel's spectral density (approx.frequencies(kernel=...)):
    with i.i.d. frequencies the estimate of k(x, x') is a mean of D/2 bounded terms, so
    its squared error falls as 1/D — measured over 120 pairs, 64x the features cut it
    by far more than 8x — and at D = 32,768 every pair is within 6 standard deviations
    (a² sqrt(2/D))."""
    from levjax import approx

    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(16, 3)) * 0.7)
    exact = np.asarray(kernel(x, x))
    mse = []
    for D in (512, 32_768):
        rf = approx.RandomFeatures(jax.random.key(3), num_features=D, orthogonal=False)
        om = approx.frequencies(rf, 3, jnp.float64, kernel=kernel)
        phi = approx.feature_map(kernel, om, x)
        err = np.asarray(phi @ phi.T) - exact
        mse.append(np.mean(err**2))
    assert np.abs(err).max() <= 6 * 1.5**2 * np.sqrt(2 / 32_768)
    assert mse[0] / mse[1] > 8


@flax.struct.dataclass
class Periodic(kernels.Kernel):
    """A kernel of a user's own (not in levjax): exp(-2 sin²(π|x - x'| / p) / l²)."""

    period: float = 1.0
    lengthscale: float = 1.0

    def gram(self, x1, x2):
        d = jnp.sqrt(kernels.sq_dist(x1, x2) + 1e-30)
        return jnp.exp(-2.0 * jnp.sin(jnp.pi * d / self.period) ** 2 / self.lengthscale**2)


def test_a_users_kernel_composes_jits_and_vmaps_like_levjaxs_own():
    """A kernel defined here sums with levjax's, goes through jit as an argument, and a
    vmap over a batch of kernel values equals a loop over them."""
    from sklearn.gaussian_process import kernels as sk

    x = jnp.asarray(np.random.default_rng(2).normal(size=(8, 1)))
    k = Periodic(2.0, 0.9) + kernels.Matern32(1.0, 0.5)
    want = sk.ExpSineSquared(0.9, 2.0)(np.asarray(x)) + sk.Matern(0.5, nu=1.5)(np.asarray(x))
    np.testing.assert_allclose(np.asarray(jax.jit(lambda k, x: k(x, x))(k, x)), want, atol=1e-7)
    batch = kernels.Matern52(jnp.array([1.0, 2.0, 0.5]), jnp.array([0.3, 1.0, 3.0]))
    gram = jax.jit(lambda k: k.gram(x, x))
    vm = jax.vmap(gram)(batch)
    for i in range(3):
        one = gram(kernels.Matern52(batch.amplitude[i], batch.lengthscale[i]))
        np.testing.assert_allclose(np.asarray(vm[i]), np.asarray(one), rtol=4 * EPS64)
    # the Matérn kernels differentiate at zero distance (their slope there is 0)
    g = jax.grad(
        lambda ls: kernels.Matern12(1.0, ls).diag(x).sum() + kernels.Matern32(1.0, ls)(x, x).sum()
    )(1.0)
    assert np.isfinite(float(g))


def test_feature_map_kernel_is_the_kernel_on_the_mapped_inputs():
    w = jnp.asarray(np.random.default_rng(4).normal(size=(3, 2)))
    x = jnp.asarray(np.random.default_rng(5).normal(size=(6, 3)))
    k = kernels.FeatureMap(kernels.Matern32(1.0, 0.7), lambda p, v: jnp.tanh(v @ p), w)
    want = kernels.Matern32(1.0, 0.7)(jnp.tanh(x @ w), jnp.tanh(x @ w))
    np.testing.assert_array_equal(np.asarray(k(x, x)), np.asarray(want))
    assert jax.tree_util.tree_leaves(k)[-1].shape == (3, 2)  # the map's weights are leaves


def test_kernel_values_refuse_bad_hyperparameters_and_operands():
    x = jnp.zeros((3, 2))
    for bad, match in (
        (kernels.Matern32(1.0, -1.0), "lengthscale"),
        (kernels.Matern32(0.0, 1.0), "amplitude"),
        (
            kernels.SquaredExponential(1.0, jnp.ones(3)),
            r"lengthscale must be a scalar or have shape \(2,\)",
        ),
        (kernels.RationalQuadratic(1.0, 1.0, 0.0), "alpha"),
        (kernels.RationalQuadratic(1.0, 1.0, float("nan")), "alpha"),
        (kernels.Matern12(1.0, 1.0) + kernels.Matern52(1.0, jnp.ones(5)), "lengthscale"),
    ):
        with pytest.raises(ValueError, match=match):
            bad(x, x)
    with pytest.raises(ValueError, match="other must be a levjax.kernels.Kernel"):
        kernels.Matern32() + 1.0
    with pytest.raises(ValueError, match="x1 and x2 must have the same number of features"):
        kernels.Matern32()(x, jnp.zeros((3, 4)))
    from levjax import approx

    rf = approx.RandomFeatures(jax.random.key(0), num_features=8)
    with pytest.raises(ValueError, match="random features need a stationary"):
        approx.frequencies(rf, 2, kernel=kernels.Matern32() + kernels.Matern12())
