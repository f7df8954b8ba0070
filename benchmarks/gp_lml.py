"""Time one float64 log marginal likelihood (Cholesky + solve) against scipy.

    python benchmarks/gp_lml.py            # n = 1,000 / 2,000 / 4,000 / 8,000
    python benchmarks/gp_lml.py --quick    # n = 1,000 / 2,000
    python benchmarks/gp_lml.py --large    # adds n = 20,000 (about 2 minutes, 10 GB)

Both sides factorise the *same* noisy leveraged Gram matrix ``K`` and compute
``-½ yᵀK⁻¹y - ½ p log|K| - ½ np log 2π`` for ``p = 2`` outputs: levjax with
``levjax.linalg`` (one LAPACK call up to ``DIRECT_MAX``, the blocked algorithm beyond),
scipy with ``cho_factor`` / ``cho_solve``. GFLOP/s counts the Cholesky's n³/3 flops.
At n = 20,000 scipy runs in a subprocess: multi-threaded OpenBLAS ``potrf`` has been seen
to segfault at that size, and the benchmark reports that instead of crashing.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla

sys.path.insert(0, os.path.dirname(__file__))
from _util import compile_time, table, timeit  # noqa: E402

from levjax import gp, linalg  # noqa: E402


def lml_from_gram(k, y):
    chol = linalg.cholesky(k)
    alpha = linalg.cho_solve(chol, y)
    n, p = y.shape
    return (
        -0.5 * jnp.sum(alpha * y)
        - 0.5 * p * linalg.chol_logdet(chol)
        - 0.5 * n * p * np.log(2 * np.pi)
    )


def scipy_lml(k, y):
    c, low = sla.cho_factor(k, lower=True, check_finite=False)
    alpha = sla.cho_solve((c, low), y, check_finite=False)
    n, p = y.shape
    return (
        -0.5 * np.sum(alpha * y) - p * np.sum(np.log(np.diag(c))) - 0.5 * n * p * np.log(2 * np.pi)
    )


def problem(n, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-5, 5, size=(n, 4))
    y = np.stack([np.sin(x[:, 0]), np.cos(x[:, 1])], 1) + 0.1 * rng.normal(size=(n, 2))
    gamma = rng.uniform(-1, 1, n)
    params = gp.GPParams.create(1.0, 1.5, 0.1, dtype=jnp.float64)
    k = gp.noisy_gram(params, jnp.asarray(x), jnp.asarray(gamma), gp.default_jitter(jnp.float64))
    return params, x, y, gamma, k


_SCIPY_CHILD = """
import sys, time, numpy as np, scipy.linalg as sla
k = np.load(sys.argv[1]); y = np.load(sys.argv[2])
t = time.perf_counter(); c = sla.cho_factor(k, lower=True, check_finite=False)
a = sla.cho_solve(c, y, check_finite=False); print(time.perf_counter() - t)
"""


def scipy_in_subprocess(k, y):
    with tempfile.TemporaryDirectory() as d:
        kp, yp = os.path.join(d, "k.npy"), os.path.join(d, "y.npy")
        np.save(kp, np.asarray(k))
        np.save(yp, y)
        r = subprocess.run(
            [sys.executable, "-c", _SCIPY_CHILD, kp, yp], capture_output=True, text=True
        )
    if r.returncode != 0:
        return None, f"crashed (exit {r.returncode})"
    return float(r.stdout.strip().splitlines()[-1]), ""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only n = 1,000 and 2,000")
    ap.add_argument("--large", action="store_true", help="add n = 20,000")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    sizes = [1000, 2000] if args.quick else [1000, 2000, 4000, 8000]
    if args.large:
        sizes.append(20_000)
    f = jax.jit(lml_from_gram)
    full = jax.jit(gp._lml_impl)
    rows = []
    for n in sizes:
        params, x, y, gamma, k = problem(n)
        y = jnp.asarray(y)
        reps = 3 if n <= 8000 else 1
        ct = compile_time(f, k, y)
        tj = timeit(f, k, y, repeat=reps, warmup=1 if n <= 8000 else 0)
        jitter = gp.default_jitter(jnp.float64)
        xs, gs = jnp.asarray(x), jnp.asarray(gamma)
        tfull = timeit(full, params, xs, y, gs, jitter, repeat=reps, warmup=1 if n <= 8000 else 0)
        note = ""
        if n <= 8000:
            kn, yn = np.asarray(k), np.asarray(y)
            ts = timeit(scipy_lml, kn, yn, repeat=reps)
            diff = abs(float(f(k, y)) - scipy_lml(kn, yn)) / abs(scipy_lml(kn, yn))
            note = f"rel. diff {diff:.1e}"
        else:
            ts, note = scipy_in_subprocess(k, np.asarray(y))
        del k
        gf = n**3 / 3 / tj / 1e9
        rows.append(
            [
                f"{n:,}",
                f"{ct:.2f}",
                f"{tj:.3f}",
                f"{tfull:.3f}",
                "-" if ts is None else f"{ts:.3f}",
                "-" if ts is None else f"{tj / ts:.2f}",
                f"{gf:.1f}",
                note,
            ]
        )
        print(f"n={n} done", file=sys.stderr)
    when = time.strftime("%Y-%m-%d")
    print(f"float64 LML, p = 2 outputs, jax {jax.__version__}, {os.cpu_count()} cores, {when}")
    print(
        table(
            [
                "n",
                "compile s",
                "levjax chol+solve s",
                "levjax full LML s",
                "scipy s",
                "ratio levjax/scipy",
                "GFLOP/s",
                "note",
            ],
            rows,
        )
    )


if __name__ == "__main__":
    main()
