import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import gp, linalg


def spd(n, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 3))
    return np.exp(-0.5 * ((x[:, None] - x[None]) ** 2).sum(-1)) + 1e-2 * np.eye(n)


@pytest.mark.parametrize("n, block", [(50, 16), (64, 16), (130, 64), (97, 97)])
def test_blocked_cholesky_and_solves_match_direct(n, block):
    a = spd(n)
    ref = np.linalg.cholesky(a)
    l_blk = jax.jit(lambda a: linalg.cholesky(a, block_size=block))(jnp.asarray(a))
    np.testing.assert_allclose(l_blk, ref, rtol=0, atol=1e-12)
    assert np.all(np.triu(np.asarray(l_blk), 1) == 0)
    rhs = np.random.default_rng(1).normal(size=(n, 3))
    for trans in (False, True):
        x = linalg.solve_lower(l_blk, rhs, block_size=block, trans=trans)
        np.testing.assert_allclose((ref.T if trans else ref) @ x, rhs, atol=1e-10)
    x = linalg.cho_solve(l_blk, rhs[:, 0], block_size=block)
    assert x.shape == (n,)
    np.testing.assert_allclose(a @ x, rhs[:, 0], atol=1e-10)
    np.testing.assert_allclose(linalg.chol_logdet(l_blk), np.linalg.slogdet(a)[1], rtol=1e-12)


@pytest.mark.parametrize("n, base", [(1, 4), (7, 4), (37, 8), (100, 16), (130, 128)])
def test_block_inverses_match_lapack(n, base):
    a = spd(n, seed=n)
    l = linalg.cholesky(jnp.asarray(a))
    li = jax.jit(lambda l: linalg.inv_lower(l, base_size=base))(l)
    np.testing.assert_allclose(li, np.linalg.inv(np.asarray(l)), rtol=0, atol=1e-9)
    assert np.all(np.triu(np.asarray(li), 1) == 0)
    m = jax.jit(lambda l: linalg.cho_inverse(l, base_size=base))(l)
    assert np.all(np.asarray(m) == np.asarray(m).T)  # exactly symmetric
    ref = np.asarray(linalg.cho_solve(l, jnp.eye(n)))
    np.testing.assert_allclose(m, ref, rtol=0, atol=1e-9 * np.abs(ref).max())
    np.testing.assert_allclose(np.asarray(m) @ a, np.eye(n), atol=1e-8)
    # float32 stays float32; a failed factor (NaN) gives NaN, not a crash
    l32 = linalg.cholesky(jnp.asarray(a, jnp.float32))
    assert linalg.cho_inverse(l32, base_size=base).dtype == jnp.float32
    bad = l.at[0, 0].set(jnp.nan)
    assert np.isnan(np.asarray(linalg.cho_inverse(bad, base_size=base))).any()


def test_block_inverses_reject_non_square():
    for f in (linalg.inv_lower, linalg.cho_inverse):
        with pytest.raises(ValueError, match="l must be a square"):
            f(jnp.ones((3, 2)))
        with pytest.raises(ValueError, match="l must be a square"):
            f(jnp.ones((2, 3, 3)))


def test_blocked_cholesky_flags_indefinite():
    a = spd(40)
    a[30, 30] = -5.0
    l_blk = linalg.cholesky(jnp.asarray(a), block_size=16)
    assert not bool(jnp.all(jnp.isfinite(jnp.diagonal(l_blk))))


@pytest.mark.large
def test_exact_leveraged_gp_at_20000_points():
    """Paper limit was 4,000; the blocked path must factorise 20,000 without crashing."""
    n = 20_000
    rng = np.random.default_rng(0)
    x = rng.uniform(-5, 5, size=(n, 4))
    y = np.stack([np.sin(x[:, 0]), np.cos(x[:, 1])], 1) + 0.1 * rng.normal(size=(n, 2))
    gamma = np.where(rng.uniform(size=n) < 0.8, 1.0, 0.0)
    params = gp.GPParams.create(1.0, 1.5, 0.1, dtype=jnp.float64)
    lml = gp.log_marginal_likelihood(params, x, y, gamma)
    assert np.isfinite(float(lml))
    post = gp.posterior(params, x, y, gamma)
    mean, var = gp.predict(post, x[:100])
    assert np.all(np.isfinite(mean)) and np.all(var >= 0)
    # Zero-leverage points drop out of a gamma* = 1 prediction: the mean recovers the clean
    # function from the positive points alone.
    clean = np.stack([np.sin(x[:100, 0]), np.cos(x[:100, 1])], 1)
    assert np.mean((np.asarray(mean) - clean) ** 2) < 0.01


_CONCURRENT_BATCHED_CHOLESKY = """
import jax, jax.numpy as jnp
@jax.jit
def f(a, b):
    return jnp.linalg.cholesky(a).sum() + jnp.linalg.cholesky(b).sum()
a = jnp.eye(100)[None].repeat(20, 0) * 2.0
for i in range(10):
    f(a, a + 1e-3 * i).block_until_ready()
print("ok")
"""


def test_installed_jax_does_not_deadlock_on_concurrent_batched_lapack():
    """Two batched Choleskys in one program, ten times: jaxlib 0.10.x hangs here now and
    then (each call waits for its chunks on the thread pool the other holds; 6 hangs in 60
    runs of this script with 0.10.2 on a loaded 2-core machine, none in 26 with 0.9.2),
    which is why locks/constraints.txt keeps 0.10.x out of the lock. A pass does not prove
    the installed jaxlib free of it; a hang proves it is not."""
    import subprocess
    import sys

    try:
        r = subprocess.run(
            [sys.executable, "-c", _CONCURRENT_BATCHED_CHOLESKY],
            capture_output=True,
            text=True,
            timeout=120,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"jax {jax.__version__}: two concurrent batched Choleskys deadlocked")
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr


def test_chol_ok_flags_failed_factorisations_per_batch_entry():
    good = jnp.eye(3) * 2.0
    bad = jnp.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # indefinite
    chol = jnp.linalg.cholesky(jnp.stack([good, bad]))
    assert linalg.chol_ok(chol).tolist() == [True, False]
    assert bool(linalg.chol_ok(linalg.cholesky(good)))


def _blas_threads_now():
    from threadpoolctl import threadpool_info

    return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]


def test_blas_threads_limits_inside_the_block_and_restores_after():
    from threadpoolctl import threadpool_limits

    jax.block_until_ready(linalg.cholesky(4.0 * jnp.eye(5)))  # every BLAS library loaded
    with threadpool_limits(limits=2, user_api="blas"):  # a known starting point
        before = _blas_threads_now()
        assert before and set(before) == {2}, "numpy/scipy load at least one BLAS library"
        with linalg.blas_threads(1):
            assert _blas_threads_now() == [1] * len(before)
            l = jax.block_until_ready(linalg.cholesky(4.0 * jnp.eye(5)))
        np.testing.assert_allclose(l, 2.0 * np.eye(5))
        assert _blas_threads_now() == before
        with linalg.blas_threads(None):  # leaves them alone
            assert _blas_threads_now() == before


@pytest.mark.parametrize("bad", [0, -2, 1.5, "1"])
def test_blas_threads_rejects_bad_limits(bad):
    with pytest.raises(ValueError, match="limit must be a positive int"):
        with linalg.blas_threads(bad):
            pass
