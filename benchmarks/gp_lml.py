"""One float64 log marginal likelihood, from data, against scipy and tinygp, for the
squared-exponential and the Matérn 3/2 base kernel.

    python benchmarks/gp_lml.py            # n = 1,000 / 2,000 / 4,000 / 8,000
    python benchmarks/gp_lml.py --quick    # n = 1,000 / 2,000
    python benchmarks/gp_lml.py --large    # adds n = 20,000 (about 2 minutes, 10 GB)

Every side computes the leveraged GP's LML ``-½ yᵀK⁻¹y - ½ p log|K| - ½ np log 2π`` of the
*same* data (4-d inputs, ``p = 2`` outputs, leverages in [-1, 1]) from ``(x, y, γ)``:
Gram matrix, Cholesky, solve. levjax is ``gp.log_marginal_likelihood`` (its validation
included); scipy builds the Gram in NumPy and runs ``cho_factor`` / ``cho_solve``; tinygp
(the ``bench`` extra) runs a ``GaussianProcess`` with the kernel ``g² ExpSquared(x) ×
Cosine(γ, scale 4)`` — the leveraged kernel, since ``cos(π/2 (γ - γ'))`` is tinygp's
``Cosine`` with period 4 — one ``log_probability`` per output (``Matern32(x)`` in place
of ``ExpSquared`` for the Matérn rows; levjax takes ``kernels.Matern32`` as a value). All
three LMLs must agree to 1e-8 (relative); the table prints the largest difference. Times
are the best of several runs; the ratio is levjax over the faster peer. A second part times only the
factorisation and solve of a given Gram (levjax.linalg vs scipy; GFLOP/s counts n³/3); a
third the LML's gradient in the hyperparameters against autodiff through the Cholesky.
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

from levjax import gp, kernels, linalg  # noqa: E402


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


def _se_np(d2):
    return np.exp(-0.5 * d2)


def _matern32_np(d2):
    r = np.sqrt(3.0 * d2)
    return (1.0 + r) * np.exp(-r)


#: name -> (levjax kernel class, tinygp kernel name, the correlation of r² in NumPy)
KERNELS = {
    "SE": (kernels.SquaredExponential, "ExpSquared", _se_np),
    "Matérn 3/2": (kernels.Matern32, "Matern32", _matern32_np),
}


def scipy_full_lml(x, y, gamma, amplitude, lengthscale, noise_var, corr=_se_np):
    """The leveraged LML from data in NumPy / scipy (Gram by the kernel's formula)."""
    xs = x / lengthscale
    sq = np.sum(xs * xs, 1)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * xs @ xs.T, 0.0)
    half = 0.5 * np.pi * gamma
    k = amplitude**2 * corr(d2) * np.cos(half[:, None] - half[None, :])
    k[np.diag_indices_from(k)] += noise_var
    return scipy_lml(k, y)


def _space(row):
    return row[:-1]


def _leverage(row):
    return row[-1]


def tinygp_kernel(tinygp, amplitude, lengthscale, family="ExpSquared"):
    """The leveraged kernel in tinygp on ``(x, γ)`` rows. Module-level functions pick the
    parts: a ``Subspace`` keeps its axes as an array in static metadata, which JAX cannot
    compare when tinygp's inner programs are traced again at the next size (it raised at
    n = 4,000 and 8,000 with tinygp 0.3.1, equinox 0.13.8). tinygp's Matérn kernels
    measure the L1 distance unless told otherwise: here they get the Euclidean one, as
    levjax's (and scikit-learn's) have."""
    base = getattr(tinygp.kernels, family)(lengthscale)
    if family != "ExpSquared":
        base = getattr(tinygp.kernels, family)(
            lengthscale, distance=tinygp.kernels.distance.L2Distance()
        )
    return (
        amplitude**2
        * tinygp.transforms.Transform(_space, base)
        * tinygp.transforms.Transform(_leverage, tinygp.kernels.Cosine(4.0))
    )


def tinygp_lml_fn(family="ExpSquared"):
    """The same LML with tinygp (None when it is not installed: ``pip install '.[bench]'``)."""
    try:
        import tinygp
    except ImportError:
        return None

    def lml(x, y, gamma, amplitude, lengthscale, noise_var):
        kernel = tinygp_kernel(tinygp, amplitude, lengthscale, family)
        gp_ = tinygp.GaussianProcess(
            kernel, jnp.concatenate([x, gamma[:, None]], 1), diag=noise_var
        )
        return sum(gp_.log_probability(y[:, j]) for j in range(y.shape[1]))

    return jax.jit(lml)


def problem(n, seed=0, kernel=kernels.SquaredExponential):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-5, 5, size=(n, 4))
    y = np.stack([np.sin(x[:, 0]), np.cos(x[:, 1])], 1) + 0.1 * rng.normal(size=(n, 2))
    gamma = rng.uniform(-1, 1, n)
    params = gp.GPParams.create(noise=0.1, kernel=kernel(1.0, 1.5), dtype=jnp.float64)
    k = gp.noisy_gram(params, jnp.asarray(x), jnp.asarray(gamma), gp.default_jitter(jnp.float64))
    return params, x, y, gamma, k


_SCIPY_CHILD = """
import sys, time, numpy as np, scipy.linalg as sla
k = np.load(sys.argv[1]); y = np.load(sys.argv[2])
t = time.perf_counter(); c = sla.cho_factor(k, lower=True, check_finite=False)
a = sla.cho_solve(c, y, check_finite=False); print(time.perf_counter() - t)
"""


def _gradient_pair(xs, ys, gs, jitter):
    """Jitted value-and-gradient in the raw hyperparameters: levjax's, and autodiff's."""

    def closed(raw):
        return gp.masked_lml(gp.GPParams.from_unconstrained(raw), xs, ys, gs, jitter)

    def autodiff(raw):
        return lml_from_gram(gp.noisy_gram(gp.GPParams.from_unconstrained(raw), xs, gs, jitter), ys)

    return jax.jit(jax.value_and_grad(closed)), jax.jit(jax.value_and_grad(autodiff))


def gradient_rows(sizes):
    """LML and its gradient in the hyperparameters (what every Adam step of a fit needs):
    levjax's closed-form reverse mode (``gp.masked_lml`` / ``gp.gram_lml``) against JAX
    differentiating through the Cholesky (the same LML otherwise; the baseline). (tinygp's
    ``jax.grad`` is not timed: its ``Subspace`` transform keeps an index array as static
    metadata, which ``grad`` cannot compare.)"""
    rows = []
    for n in sizes:
        params, x, y, gamma, _ = problem(n)
        xs, ys, gs = jnp.asarray(x), jnp.asarray(y), jnp.asarray(gamma)
        jitter = gp.default_jitter(jnp.float64)
        raw = params.to_unconstrained()

        ours, base = _gradient_pair(xs, ys, gs, jitter)
        reps = 5 if n <= 2000 else 2
        t_ours, t_base = timeit(ours, raw, repeat=reps), timeit(base, raw, repeat=reps)
        g1 = np.concatenate([np.ravel(v) for v in jax.tree_util.tree_leaves(ours(raw)[1])])
        g2 = np.concatenate([np.ravel(v) for v in jax.tree_util.tree_leaves(base(raw)[1])])
        diff = float(np.max(np.abs(g1 - g2)) / np.max(np.abs(g2)))
        rows.append(
            [f"{n:,}", f"{t_ours:.3f}", f"{t_base:.3f}", f"{t_base / t_ours:.2f}", f"{diff:.1e}"]
        )
    return rows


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


def from_data_row(name, n, prob, corr, tiny):
    """One row of the from-data table: levjax's LML against scipy's and tinygp's."""
    params, x, y, gamma, _ = prob
    y = jnp.asarray(y)
    big = n > 8000
    reps, warm = (1, 0) if big else (5, 1)
    xs, gs = jnp.asarray(x), jnp.asarray(gamma)
    nv = float(gp.noise_variance(params, gp.default_jitter(jnp.float64)))
    amp, ell = float(params.amplitude), float(params.lengthscale)

    def ours():
        return gp.log_marginal_likelihood(params, xs, y, gs)

    t_ours = timeit(ours, repeat=reps, warmup=1)
    lml_ours = float(ours())
    peers, diffs = {}, []
    if not big:
        xn, yn, gn = np.asarray(x), np.asarray(y), np.asarray(gamma)
        args_s = (xn, yn, gn, amp, ell, nv, corr)
        peers["scipy"] = timeit(scipy_full_lml, *args_s, repeat=reps)
        diffs.append(abs(scipy_full_lml(*args_s) - lml_ours))
    if tiny is not None:
        args_t = (xs, y, gs, amp, ell, nv)
        peers["tinygp"] = timeit(tiny, *args_t, repeat=reps, warmup=warm)
        diffs.append(abs(float(tiny(*args_t)) - lml_ours))
    best = min(peers, key=peers.get) if peers else None
    rel = max(diffs) / abs(lml_ours) if diffs else float("nan")
    return [
        name,
        f"{n:,}",
        f"{t_ours:.3f}",
        f"{peers['scipy']:.3f}" if "scipy" in peers else "-",
        f"{peers['tinygp']:.3f}" if "tinygp" in peers else "not installed",
        "-" if best is None else f"{t_ours / peers[best]:.2f} ({best})",
        f"{rel:.1e}",
    ]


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
    full_rows, gram_rows = [], []
    for name, (cls, family, corr) in KERNELS.items():
        tiny = tinygp_lml_fn(family)
        for n in sizes:
            full_rows.append(from_data_row(name, n, problem(n, kernel=cls), corr, tiny))
    for n in sizes:
        params, x, y, gamma, k = problem(n)
        y = jnp.asarray(y)
        big = n > 8000
        reps, warm = (1, 0) if big else (5, 1)
        ct = compile_time(f, k, y)
        tj = timeit(f, k, y, repeat=reps, warmup=warm)
        if not big:
            kn, yn = np.asarray(k), np.asarray(y)
            ts = timeit(scipy_lml, kn, yn, repeat=reps)
            note = ""
        else:
            ts, note = scipy_in_subprocess(k, np.asarray(y))
        del k
        gram_rows.append(
            [
                f"{n:,}",
                f"{ct:.2f}",
                f"{tj:.3f}",
                "-" if ts is None else f"{ts:.3f}",
                "-" if ts is None else f"{tj / ts:.2f}",
                f"{n**3 / 3 / tj / 1e9:.1f}",
                note,
            ]
        )
        print(f"n={n} done", file=sys.stderr)
    when = time.strftime("%Y-%m-%d")
    print(
        f"float64 leveraged-GP LML from data, p = 2 outputs, jax {jax.__version__}, "
        f"{os.cpu_count()} cores, {when}"
    )
    print(
        table(
            [
                "kernel",
                "n",
                "levjax s",
                "scipy s",
                "tinygp s",
                "levjax / faster peer",
                "max rel. LML diff",
            ],
            full_rows,
        )
    )
    print("\nfactorisation + solve of a given Gram matrix (levjax.linalg vs scipy)")
    print(
        table(
            ["n", "compile s", "levjax s", "scipy s", "ratio", "levjax GFLOP/s", "note"],
            gram_rows,
        )
    )

    print("\nLML + gradient in (amplitude, lengthscale, noise), float64, p = 2")
    print(
        table(
            [
                "n",
                "levjax closed-form s",
                "autodiff through Cholesky s",
                "speed-up vs autodiff",
                "max rel. grad diff",
            ],
            gradient_rows([n for n in sizes if n <= 4000]),
        )
    )


if __name__ == "__main__":
    main()
