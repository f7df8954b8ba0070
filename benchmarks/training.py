"""Leveraged-DNN training speed at the paper's largest setting, and GP policy throughput.

    python benchmarks/training.py           # 20,000 x 7-d, 512x512 tanh, 1,000 epochs
    python benchmarks/training.py --quick   # 100 epochs (times scaled to 1,000 as well)

Training: Adam (lr 0.01) on the leveraged cost, float32, full batch and minibatches of
256, through :func:`levjax.nn.train` (epochs inside jitted ``lax.scan`` chunks). The
baseline is the bare loop a user writes first: one jitted flax/optax step per epoch
(per minibatch) called from Python, timed on the same data in the same run. Achieved
GFLOP/s (matmul flops of forward + backward) is set against this machine's float32
matrix-multiply rate measured here (a 2,048 x 2,048 x 2,048 GEMM).

GP policy: posterior-mean queries per second of a GP policy on n = 4,000 training
points (:func:`levjax.baselines.apply_gp`), against scikit-learn's
``GaussianProcessRegressor.predict`` with the same kernel and weights.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, os.path.dirname(__file__))
from _util import table, timeit  # noqa: E402

from levjax import baselines, gp, nn  # noqa: E402


def matmul_rate(size=2048):
    a = jnp.asarray(np.random.default_rng(0).normal(size=(size, size)), jnp.float32)
    f = jax.jit(lambda a: a @ a)
    t = timeit(f, a, repeat=5)
    return 2 * size**3 / t / 1e9


def flops_per_epoch(n, d, hidden, p):
    sizes = [d, *hidden, p]
    layers = list(zip(sizes[:-1], sizes[1:], strict=True))
    fwd = sum(2 * n * i * o for i, o in layers)
    wgrad = fwd
    xgrad = sum(2 * n * i * o for i, o in layers[1:])  # no input gradient for layer 1
    return fwd + wgrad + xgrad


def bare_loop(x, y, gamma, hidden, epochs, batch_size):
    """The baseline: a jitted step per (mini)batch driven by a Python loop."""
    model = nn.MLP(hidden, y.shape[1])
    params = model.init(jax.random.PRNGKey(0), x[:1])["params"]
    opt = optax.adam(1e-2)
    state = opt.init(params)

    def loss(p, xb, yb, gb):
        return nn.leveraged_loss(lambda q, v: model.apply({"params": q}, v), p, xb, yb, gb)

    @jax.jit
    def step(p, s, xb, yb, gb):
        val, g = jax.value_and_grad(loss)(p, xb, yb, gb)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, val

    n = x.shape[0]
    rng = np.random.default_rng(0)
    jax.block_until_ready(step(params, state, x[:batch_size], y[:batch_size], gamma[:batch_size]))
    t0 = time.perf_counter()
    for _ in range(epochs):
        if batch_size == n:
            params, state, val = step(params, state, x, y, gamma)
        else:
            perm = rng.permutation(n)
            for b in range(n // batch_size):
                idx = perm[b * batch_size : (b + 1) * batch_size]
                params, state, val = step(params, state, x[idx], y[idx], gamma[idx])
    jax.block_until_ready(val)
    return time.perf_counter() - t0


def training_rows(epochs, baseline_epochs, peak):
    rng = np.random.default_rng(0)
    n, d, hidden = 20_000, 7, (512, 512)
    x = rng.normal(size=(n, d)).astype(np.float32)
    theta = 0.4 * np.tanh(x[:, 3] + 0.3 * x[:, 0] * x[:, 1])
    y = np.stack([np.cos(theta), np.sin(theta)], 1).astype(np.float32)
    gamma = rng.choice([1.0, 0.5, 0.0], n, p=[0.7, 0.15, 0.15]).astype(np.float32)
    fl = flops_per_epoch(n, d, hidden, 2)
    rows = []
    for label, bs in (("full batch", None), ("minibatch 256", 256)):
        key = jax.random.PRNGKey(0)
        # compile (and warm) on one chunk, then time the whole training
        nn.train(key, x, y, gamma, hidden=hidden, epochs=2, batch_size=bs, chunk=2)
        t0 = time.perf_counter()
        _, hist = nn.train(key, x, y, gamma, hidden=hidden, epochs=epochs, batch_size=bs)
        jax.block_until_ready(hist)
        t = time.perf_counter() - t0
        xs, ys, gs = jnp.asarray(x), jnp.asarray(y), jnp.asarray(gamma)
        tb = bare_loop(xs, ys, gs, hidden, baseline_epochs, n if bs is None else bs)
        per_epoch, per_epoch_b = t / epochs, tb / baseline_epochs
        rate = fl / per_epoch / 1e9
        rows.append(
            [
                label,
                epochs,
                f"{t:.1f}",
                f"{1000 * per_epoch:.0f}",
                f"{1000 * per_epoch_b:.0f}",
                f"{per_epoch_b / per_epoch:.2f}",
                f"{rate:.0f}",
                f"{rate / peak:.2f}",
                f"{hist[0]:.3g} -> {hist[-1]:.3g}",
            ]
        )
    return rows


def gp_rows():
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    rng = np.random.default_rng(1)
    n, d, q = 4000, 7, 10_000
    x = rng.normal(size=(n, d))
    y = np.stack([np.cos(x[:, 0]), np.sin(x[:, 1])], 1)
    params = gp.GPParams.create(0.5, 1.2, 0.05, dtype=jnp.float64)
    pol = baselines.gp_policy(x, y, params=params)
    z = (x - np.asarray(pol.scaler.mean)) / np.asarray(pol.scaler.std)
    xq = rng.normal(size=(q, d))
    f = jax.jit(baselines.apply_gp)
    t = timeit(f, pol, xq)
    kern = ConstantKernel(0.25, "fixed") * RBF(1.2, "fixed") + WhiteKernel(0.0025, "fixed")
    ref = GaussianProcessRegressor(kern, alpha=1e-10, optimizer=None).fit(z, y)
    zq = (xq - np.asarray(pol.scaler.mean)) / np.asarray(pol.scaler.std)
    t0 = time.perf_counter()
    ref_mean = ref.predict(zq)
    tr = time.perf_counter() - t0
    err = float(np.max(np.abs(np.asarray(f(pol, xq)) - ref_mean)))
    # one query at a time, as inside a rollout (vmapped over 1,024 parallel rollouts)
    single = jax.jit(jax.vmap(baselines.apply_gp, in_axes=(None, 0)))
    t1 = timeit(single, pol, xq[:1024])
    return [
        [
            "batched 10,000 queries",
            f"{q / t:,.0f}",
            f"{q / tr:,.0f}",
            f"{tr / t:.2f}",
            f"{err:.1e}",
        ],
        ["vmapped single queries (1,024)", f"{1024 / t1:,.0f}", "-", "-", "-"],
    ]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="100 epochs instead of 1,000")
    ap.add_argument("--skip-gp", action="store_true", help="only the training rows")
    args = ap.parse_args(argv)
    epochs = 100 if args.quick else 1000
    peak = matmul_rate()
    print(f"float32 matmul rate on this machine: {peak:.0f} GFLOP/s (2048^3 GEMM)\n")
    rows = training_rows(epochs, 10 if args.quick else 30, peak)
    print(
        "20,000 x 7-d, 512x512 tanh, Adam 0.01, float32 "
        "(baseline: Python loop of a jitted step, same run)"
    )
    print(
        table(
            [
                "batching",
                "epochs",
                "levjax s",
                "levjax ms/epoch (= s per 1,000)",
                "bare loop ms/epoch",
                "ratio",
                "GFLOP/s",
                "of matmul rate",
                "loss",
            ],
            rows,
        )
    )
    if not args.skip_gp:
        print("\nGP policy prediction, n = 4,000 training points, 7-d, float64")
        jax.config.update("jax_enable_x64", True)
        print(table(["queries", "levjax q/s", "sklearn q/s", "ratio", "max |diff|"], gp_rows()))


if __name__ == "__main__":
    main()
