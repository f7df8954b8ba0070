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
    k = np.asarray(kernels.leveraged_gram(jnp.asarray(x), jnp.asarray(g), x, g, amp, ls))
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
