"""Leverage optimisation: the block line search (identity 3) against the naive one.

    python benchmarks/leverage.py           # n = 2,000 (G = 20) and n = 1,000 (G = 10)
    python benchmarks/leverage.py --quick   # n = 500, 10 groups (under a minute)

Rows (float64, p = 2 outputs, K = 21 grid values), for each problem size:
1. one line-search table from scratch, naive (one n x n Cholesky per entry, ``lax.map``)
   vs block;
2. one coordinate-ascent iteration inside ``optimize`` (run time / iterations, refine
   on, every fixed cost of the call included) vs one naive iteration (= one naive table);
   and the marginal iteration: the difference between ``optimize`` and the same call
   capped at half the moves, per move (the start state and the final LML cancel);
3. one full ``optimize`` of a partition: run seconds (best of 3), iterations, compile
   seconds apart;
then, at the first size:
4. the per-datum table (every point its own group, m = 1); the naive side is measured on
   the first rows of the table and scaled linearly (it is a sequential ``lax.map``);
5. ``optimize_partitions`` over 10 partitions in one call vs a Python loop of ``optimize``;
6. per base kernel (squared exponential, Matérn 3/2): the line-search table against
   tinygp computing the same ``G x K`` LMLs (its ``GaussianProcess`` with the leveraged
   kernel ``g² k(x) × Cosine(γ, period 4)``, one ``log_probability`` per output,
   ``lax.map`` over the entries; the ``bench`` extra), and one full ``optimize``.
Compile time is excluded from every run time and printed apart.

BLAS threads: levjax's rows run under ``levjax.linalg.blas_threads(N)`` (``--blas-threads``,
default 1, as the ``levjax`` command runs); the naive table is timed both at the BLAS
library's own setting and with one thread, and the faster counts (which one wins changes
with the machine's load: 25 vs 33 s for the n = 2,000 table on one day, 9-11 vs 6 s at
n = 1,000 on another). ``--blas-threads 0`` runs levjax at the library's setting.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

sys.path.insert(0, os.path.dirname(__file__))
from _util import limited, table, timeit  # noqa: E402

from levjax import gp, kernels  # noqa: E402
from levjax import leverage as lv  # noqa: E402


def demonstrations(seed, G, m, d=4):
    """G demonstrators x m points: 70 % clean, 15 % shifted, 15 % reversed."""
    rng = np.random.default_rng(seed)
    groups = np.repeat(np.arange(G), m)
    x = rng.uniform(-3, 3, size=(G * m, d))
    y = np.stack([np.sin(x[:, 0]), np.cos(x[:, 1])], 1) + 0.1 * rng.normal(size=(G * m, 2))
    n_shift, n_rev = int(round(0.15 * G)), int(round(0.15 * G))
    first_bad = G - n_shift - n_rev
    y[(groups >= first_bad) & (groups < first_bad + n_shift)] += 0.5
    y[groups >= G - n_rev] *= -1
    return x, y, groups


class Rows(list):
    """The table's rows, each also printed to stderr as soon as it is measured."""

    def append(self, row):
        print(" | ".join(str(c) for c in row), file=sys.stderr, flush=True)
        super().append(row)


def first_and_rest(fn, *args, repeat=1):
    """``(compile s, run s)``: the first call minus the best of ``repeat`` later ones."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    run = timeit(fn, *args, repeat=repeat, warmup=0)
    return max(first - run, 0.0), run


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="n = 500 (G = 10) only")
    ap.add_argument(
        "--sizes",
        nargs="+",
        default=None,
        metavar="GxM",
        help="problem sizes as groups x points per group (default: 20x100 10x100)",
    )
    ap.add_argument(
        "--vectorize",
        nargs="+",
        default=["map", "vmap"],
        choices=["map", "vmap"],
        help="which optimize_partitions strategies to time (default: both)",
    )
    ap.add_argument("--partitions-only", action="store_true", help="only the last row")
    ap.add_argument("--skip-partitions", action="store_true", help="no optimize_partitions rows")
    ap.add_argument("--skip-per-datum", action="store_true", help="no per-datum row")
    ap.add_argument("--skip-kernels", action="store_true", help="no per-kernel rows")
    ap.add_argument(
        "--blas-threads",
        type=int,
        default=1,
        help="BLAS threads of the levjax rows (default 1; 0 = the library's own setting)",
    )
    args = ap.parse_args(argv)
    blas = args.blas_threads or None  # None: the BLAS library's own setting
    jax.config.update("jax_enable_x64", True)
    if args.sizes:
        sizes = [tuple(int(v) for v in sz.lower().split("x")) for sz in args.sizes]
    else:
        sizes = [(10, 50)] if args.quick else [(20, 100), (10, 100)]
    n_datum = 200 if args.quick else 1000
    K = 21
    params = gp.GPParams.create(1.0, 1.5, 0.1, dtype=jnp.float64)
    rows = Rows()
    for G, m in [] if args.partitions_only else sizes:
        size_rows(rows, params, G, m, K, blas)
    G, m = sizes[0]
    if not (args.partitions_only or args.skip_per_datum):
        per_datum_row(rows, params, n_datum, K, args.quick, blas)
    if not args.skip_partitions:
        partitions_rows(rows, params, G, m, K, args.vectorize, blas)
    if not (args.partitions_only or args.skip_kernels):
        kernel_rows(rows, *sizes[-1], K, blas)
    when = time.strftime("%Y-%m-%d")
    print(
        f"leverage optimisation, float64, p=2, K={K}, jax {jax.__version__}, "
        f"{os.cpu_count()} cores, levjax BLAS threads {blas or 'default'}, {when}"
    )
    print(table(["what", "naive / baseline s", "levjax s", "ratio", "note"], rows))


def size_rows(rows, params, G, m, K, blas):
    """Rows 1-3 for one problem size."""
    x, y, groups = demonstrations(0, G, m)
    gamma = np.ones(G)

    def tab(method):
        fn = lambda: lv.line_search_table(params, x, y, groups, gamma, K, method=method)  # noqa: E731
        return limited(fn, blas) if method == "block" else fn

    ct_b, t_block = first_and_rest(tab("block"))
    ct_n, t_default = first_and_rest(tab("naive"))
    t0 = time.perf_counter()
    naive_table = limited(tab("naive"), 1)()  # timed, and kept for the check below
    t_one = time.perf_counter() - t0
    t_naive, naive_blas = min((t_default, "default"), (t_one, "1"))
    np.testing.assert_allclose(tab("block")(), naive_table, rtol=1e-8)
    rows.append(
        [
            f"table from scratch, n={G * m}, G={G}, m={m}",
            f"{t_naive:.2f}",
            f"{t_block:.3f}",
            f"{t_naive / t_block:.1f}x",
            f"compile {ct_n:.1f} / {ct_b:.1f} s",
        ]
    )

    opt = limited(lambda: lv.optimize(params, x, y, groups, grid=K), blas)

    ct_o, t_opt = first_and_rest(opt, repeat=3)  # this 2-core machine varies by ~10 %
    res = opt()
    iters = int(res.num_iters)
    per_iter = t_opt / max(iters, 1)
    rows.append(
        [
            f"one ascent iteration, n={G * m}, G={G} (amortised over {iters})",
            f"{t_naive:.2f}",
            f"{per_iter:.3f}",
            f"{t_naive / per_iter:.1f}x",
            f"naive iteration = one naive table (BLAS threads {naive_blas}: "
            f"{t_default:.2f} s default, {t_one:.2f} s one)",
        ]
    )
    # The marginal iteration: the same ascent capped at half the moves, and the time
    # difference per move (the one-off start state and final LML cancel, as the naive
    # iteration, one table, has none of its own).
    half = iters // 2
    if half >= 1:
        opt_half = limited(lambda: lv.optimize(params, x, y, groups, grid=K, max_iters=half), blas)
        _, t_half = first_and_rest(opt_half, repeat=3)
        marginal = (t_opt - t_half) / (iters - half)
        rows.append(
            [
                f"one ascent iteration, n={G * m}, G={G} (marginal: {iters} vs {half} moves)",
                f"{t_naive:.2f}",
                f"{marginal:.3f}",
                f"{t_naive / marginal:.1f}x" if marginal > 0 else "-",
                f"optimize {t_opt:.3f} s - capped at {half} moves {t_half:.3f} s, per move",
            ]
        )
    print(
        f"one full optimize, n={G * m}: compile {ct_o:.1f} s, run {t_opt:.2f} s, "
        f"{iters} moves, converged={bool(res.converged)}, "
        f"leverages {np.round(np.asarray(res.gamma), 2).tolist()}",
        file=sys.stderr,
    )
    rows.append(
        [
            f"one full optimize, n={G * m}, G={G}",
            "-",
            f"{t_opt:.2f}",
            "-",
            f"{iters} moves, best of 3, compile {ct_o:.1f} s",
        ]
    )


def per_datum_row(rows, params, n_datum, K, quick, blas):
    """Row 4: per-datum leverages (m = 1)."""
    xd, yd, _ = demonstrations(1, n_datum, 1)
    gd = np.arange(n_datum)
    ones = np.ones(n_datum)
    block_d = limited(lambda: lv.line_search_table(params, xd, yd, gd, ones, K), blas)
    ct_d, t_block_d = first_and_rest(block_d)
    # The naive table is a sequential lax.map over G*K entries: time the first rows.
    sub = 20 if quick else 10
    xs, ys = jnp.asarray(xd), jnp.asarray(yd)
    cand = jnp.broadcast_to(jnp.linspace(-1, 1, K), (n_datum, K))

    @jax.jit
    def naive_rows(c):
        """Row r, entry k: the LML with datum r's leverage set to ``c[r, k]``, one
        ``gp.log_marginal_likelihood`` (one n x n Cholesky) each, mapped sequentially."""
        rows, k = jnp.repeat(jnp.arange(c.shape[0]), K), c.reshape(-1)

        def one(rv):
            gamma = jnp.ones(n_datum).at[rv[0]].set(rv[1])
            return gp.log_marginal_likelihood(params, xs, ys, gamma)

        return lax.map(one, (rows, k)).reshape(c.shape)

    _, t_naive_sub = first_and_rest(naive_rows, cand[:sub])
    t_naive_d = t_naive_sub * n_datum / sub
    np.testing.assert_allclose(block_d()[:sub], naive_rows(cand[:sub]), rtol=1e-8)
    rows.append(
        [
            f"per-datum table, n={n_datum} (m=1)",
            f"{t_naive_d:.1f} (scaled from {sub} rows)",
            f"{t_block_d:.3f}",
            f"{t_naive_d / t_block_d:.0f}x",
            f"compile {ct_d:.1f} s",
        ]
    )


def partitions_rows(rows, params, G, m, K, strategies, blas):
    """Row 5: ten partitions in one call vs a Python loop of ``optimize``."""
    P = 10
    data = [demonstrations(10 + i, G, m) for i in range(P)]
    xp = np.stack([d[0] for d in data])
    yp = np.stack([d[1] for d in data])
    gp_ = np.stack([d[2] for d in data])

    def batched(vectorize):
        fn = lambda: lv.optimize_partitions(params, xp, yp, gp_, grid=K, vectorize=vectorize)  # noqa: E731
        return limited(fn, blas)

    # the baseline is the same library called in a loop: same BLAS setting
    looped = limited(
        lambda: [lv.optimize(params, xp[i], yp[i], gp_[i], grid=K) for i in range(P)], blas
    )

    t_loop = timeit(looped, repeat=1, warmup=1)  # warm-up compiles ``optimize``
    loop = looped()
    for name in ("map", "vmap"):
        if name not in strategies:
            continue
        fn = batched(name)
        ct_p, t_batched = first_and_rest(fn)
        out = fn()
        same = all(np.allclose(out.gamma[i], loop[i].gamma) for i in range(P))
        iters = np.asarray(out.num_iters)
        rows.append(
            [
                f"optimize_partitions({name}), P={P} x n={G * m}",
                f"{t_loop:.1f} (loop)",
                f"{t_batched:.1f}",
                f"{t_loop / t_batched:.2f}x",
                f"same leverages: {same}; moves {iters.min()}-{iters.max()}; "
                f"compile {ct_p:.1f} s; {jax.device_count()} device(s)",
            ]
        )


def tinygp_table_fn(family):
    """The line-search table by tinygp (None when it is not installed): entry ``(g, k)``
    is the LML with group ``g``'s leverage set to ``grid[k]``, the others at ``gamma``."""
    try:
        import tinygp
    except ImportError:
        return None
    from gp_lml import tinygp_kernel

    @jax.jit
    def table_(x, y, groups, gamma, grid, amplitude, lengthscale, noise_var):
        G, K = gamma.shape[0], grid.shape[0]
        kernel = tinygp_kernel(tinygp, amplitude, lengthscale, family)

        def one(gk):
            g_pts = jnp.where(jnp.arange(G) == gk[0], grid[gk[1]], gamma)[groups]
            gp_ = tinygp.GaussianProcess(
                kernel, jnp.concatenate([x, g_pts[:, None]], 1), diag=noise_var
            )
            return sum(gp_.log_probability(y[:, j]) for j in range(y.shape[1]))

        gk = jnp.stack(jnp.meshgrid(jnp.arange(G), jnp.arange(K), indexing="ij"), -1)
        return lax.map(one, gk.reshape(-1, 2)).reshape(G, K)

    return table_


def kernel_rows(rows, G, m, K, blas):
    """Row 6: the table against tinygp's, and one optimize, per base kernel."""
    x, y, groups = demonstrations(0, G, m)
    gamma = np.linspace(1.0, 0.5, G)  # not all ones: every entry's Gram differs
    grid = np.asarray(lv.make_grid(K, jnp.float64))
    for name, cls, family in (
        ("SE", kernels.SquaredExponential, "ExpSquared"),
        ("Matérn 3/2", kernels.Matern32, "Matern32"),
    ):
        params = gp.GPParams.create(noise=0.1, kernel=cls(1.0, 1.5), dtype=jnp.float64)
        ours = limited(lambda p=params: lv.line_search_table(p, x, y, groups, gamma, K), blas)
        ct_b, t_block = first_and_rest(ours)
        tiny = tinygp_table_fn(family)
        note = f"compile {ct_b:.1f} s"
        if tiny is None:
            t_tiny, ratio = "not installed", "-"
        else:
            nv = float(gp.noise_variance(params, gp.default_jitter(jnp.float64)))
            args = (x, y, groups, gamma, grid, 1.0, 1.5, nv)
            _, t = first_and_rest(tiny, *args)
            np.testing.assert_allclose(ours(), tiny(*args), rtol=1e-8)
            t_tiny, ratio = f"{t:.2f} (tinygp)", f"{t / t_block:.1f}x"
            note += "; tables agree to 1e-8"
        rows.append([f"{name}: table, n={G * m}, G={G}", t_tiny, f"{t_block:.3f}", ratio, note])
        opt = limited(lambda p=params: lv.optimize(p, x, y, groups, grid=K), blas)
        ct_o, t_opt = first_and_rest(opt, repeat=3)
        res = opt()
        rows.append(
            [
                f"{name}: one full optimize, n={G * m}, G={G}",
                "-",
                f"{t_opt:.2f}",
                "-",
                f"{int(res.num_iters)} moves, compile {ct_o:.1f} s, "
                f"leverages {np.round(np.asarray(res.gamma), 1).tolist()}",
            ]
        )


if __name__ == "__main__":
    main()
