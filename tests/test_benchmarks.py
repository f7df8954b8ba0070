"""The benchmarks' independent baselines compute what levjax computes (the speed tables
themselves are for `make bench`, never timed here). Each benchmark is a script in
``benchmarks/``, loaded by path."""

import importlib.util
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from levjax import gp

BENCH = Path(__file__).resolve().parent.parent / "benchmarks"


def _script(name):
    sys.path.insert(0, str(BENCH))  # the scripts import their _util helper
    try:
        spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(BENCH))
    return module


def test_gp_lml_peers_agree_with_levjax_at_every_size():
    """scipy's and tinygp's leveraged LML equal levjax's at several sizes from one tinygp
    program, and two of its kernels compare as pytrees: JAX compares the static parts of
    cached programs' inputs when it traces again, and tinygp's ``Subspace`` (an array of
    axes) made that raise at n = 4,000 and 8,000 — at random, when two cache keys met."""
    tinygp = pytest.importorskip("tinygp")
    import jax

    bench = _script("gp_lml")
    a, b = (bench.tinygp_kernel(tinygp, 1.0, ell) for ell in (1.5, 2.0))
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    with pytest.warns(UserWarning, match="static"):  # equinox says so itself
        old = [
            tinygp.transforms.Subspace(np.arange(4), tinygp.kernels.ExpSquared(e)) for e in (1, 2)
        ]
    with pytest.raises(ValueError):  # what the check above guards against
        jax.tree_util.tree_structure(old[0]) == jax.tree_util.tree_structure(old[1])  # noqa: B015
    tiny = bench.tinygp_lml_fn()
    for n in (30, 50, 70):
        params, x, y, gamma, _ = bench.problem(n, seed=n)
        ours = float(gp.log_marginal_likelihood(params, jnp.asarray(x), jnp.asarray(y), gamma))
        nv = float(gp.noise_variance(params, gp.default_jitter(jnp.float64)))
        amp, ell = float(params.amplitude), float(params.lengthscale)
        theirs = [
            bench.scipy_full_lml(x, y, gamma, amp, ell, nv),
            float(tiny(jnp.asarray(x), jnp.asarray(y), jnp.asarray(gamma), amp, ell, nv)),
        ]
        # float64 Cholesky-based LMLs of well-conditioned n <= 70 systems: ~1e-13 apart
        np.testing.assert_allclose(theirs, ours, rtol=1e-10)
