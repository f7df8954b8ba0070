"""Leveraged-DNN training speed at the paper's largest setting, and GP policy throughput.

    python benchmarks/training.py           # recipes + the epoch loop, 1,000 epochs
    python benchmarks/training.py --quick   # the paper recipe at 100 epochs only

**Time to the paper recipe's held-out loss.** 20,000 demonstrations of 20 simulated
demonstrators per partition (10 partitions of 2,000, 7-d features, the pipeline's
collection settings), leverages from the true modes (safe +1, inexperienced +0.5,
aggressive -1), a 512 x 512 tanh network, float32. One demonstrator in five (4 per
partition, every mode among them) is held out. The paper recipe (Adam 0.01, full batch,
1,000 epochs) sets the target: its leveraged loss on the held-out demonstrators. The
pipeline's default recipe (``levjax.experiment.Config``: minibatches of 512, Adam 3e-3
with a cosine decay over at most 60 epochs, early stopping with patience 10 on the
held-out loss) and two neighbours of it (sensitivity) then run with that validation
set, and the table gives the time until their held-out loss first reaches the target.
Compile time is excluded (each recipe is compiled on a 2-epoch run first).

**The epoch loop.** Full batch and minibatches of 256 through :func:`levjax.nn.train`
(epochs inside jitted ``lax.scan`` chunks) against the bare loop a user writes first: one
jitted flax/optax step per epoch (per minibatch) called from Python, on the same data in
the same run. Achieved GFLOP/s (matmul flops of forward + backward) is set against this
machine's float32 and bfloat16 matrix-multiply rates measured here (2,048³ GEMMs).

**GP policy:** posterior-mean queries per second of a GP policy on n = 4,000 training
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


def matmul_rate(size=2048, dtype=jnp.float32):
    a = jnp.asarray(np.random.default_rng(0).normal(size=(size, size)), dtype)
    f = jax.jit(lambda a: jnp.matmul(a, a, preferred_element_type=jnp.float32))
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


#: The recipes raced against the paper's: the pipeline's default first.
RECIPES = {
    "default (pipeline)": dict(
        epochs=60, batch_size=512, learning_rate=3e-3, schedule="cosine", patience=10
    ),
    "batch 256, lr 1e-3": dict(epochs=60, batch_size=256, learning_rate=1e-3, schedule="cosine"),
    "batch 1024, lr 3e-3": dict(epochs=60, batch_size=1024, learning_rate=3e-3, schedule="cosine"),
}


def simulated_data():
    """Paper-scale 7-d demonstrations: ``(x, y, gamma, held_out)`` (float32)."""
    from levjax import data, sim
    from levjax.experiment import config_for, keys

    cfg = config_for("paper")
    demos = data.collect_partitions(
        jax.random.PRNGKey(0),
        10,
        sim.straight(cfg.track_length),
        dict(cfg.mix),
        per_demonstrator=cfg.per_demonstrator,
        features="front_back",
        **keys.collect_options(cfg),
    )
    mode = np.asarray(demos.mode).reshape(-1)
    gamma = np.select([mode == sim.SAFE, mode == sim.INEXPERIENCED], [1.0, 0.5], -1.0)
    held = (np.asarray(demos.demonstrator) % 5 == 4).reshape(-1)
    x = np.asarray(demos.x, np.float32).reshape(-1, 7)
    y = np.asarray(demos.y, np.float32).reshape(-1, 2)
    return x, y, gamma.astype(np.float32), held


def recipe_rows(paper_epochs):
    x, y, g, held = simulated_data()
    tr, va = (x[~held], y[~held], g[~held]), (x[held], y[held], g[held])
    hidden, key = (512, 512), jax.random.PRNGKey(0)

    def run(**kw):
        nn.train(key, *tr, hidden=hidden, **{**kw, "epochs": 2, "chunk": 1})  # compile
        t0 = time.perf_counter()
        pol, hist = nn.train(key, *tr, hidden=hidden, **kw)
        jax.block_until_ready(pol)
        return pol, hist, time.perf_counter() - t0

    paper, _, t_paper = run(epochs=paper_epochs, learning_rate=1e-2)
    pred = np.asarray(nn.apply_mlp(paper, va[0]))
    target = float(np.mean(np.abs(va[2]) * np.sum((pred - va[2][:, None] * va[1]) ** 2, 1)))
    rows = [
        [
            "paper (full batch, Adam 0.01)",
            paper_epochs,
            f"{t_paper:.1f}",
            f"{target:.5f}",
            f"{t_paper:.1f}",
            "1.0x",
            "-",
        ]
    ]
    for name, kw in RECIPES.items():
        _, h, t = run(validation=va, chunk=2, **kw)
        vl = np.asarray(h.val_loss)
        hit = np.nonzero(vl <= target)[0]
        t_hit = t * (hit[0] + 1) / vl.size if hit.size else None
        rows.append(
            [
                name,
                vl.size,
                f"{t:.1f}",
                f"{vl.min():.5f} (epoch {int(h.best_epoch)})",
                "not reached" if t_hit is None else f"{t_hit:.1f} (epoch {hit[0]})",
                "-" if t_hit is None else f"{t_paper / t_hit:.0f}x",
                f"{t_paper / t:.0f}x",
            ]
        )
    return rows, x.shape[0] - int(held.sum()), int(held.sum())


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
                f"{hist.loss[0]:.3g} -> {hist.loss[-1]:.3g}",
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
    ap.add_argument("--quick", action="store_true", help="the paper recipe at 100 epochs")
    ap.add_argument("--skip-gp", action="store_true", help="only the training rows")
    ap.add_argument("--skip-loop", action="store_true", help="skip the epoch-loop rows")
    args = ap.parse_args(argv)
    paper_epochs = 100 if args.quick else 1000
    rows, n_train, n_val = recipe_rows(paper_epochs)
    print(
        f"time to the paper recipe's held-out loss: {n_train:,} training / {n_val:,} held-out "
        f"7-d demonstrations (one demonstrator in five held out), 512x512, float32, "
        f"jax {jax.__version__}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}"
    )
    print(
        table(
            [
                "recipe",
                "epochs run",
                "train s",
                "held-out loss (best)",
                "s to the paper's loss",
                "speed-up",
                "whole run vs paper",
            ],
            rows,
        )
    )
    if not args.skip_loop:
        epochs = 100 if args.quick else 1000
        peak = matmul_rate()
        peak16 = matmul_rate(dtype=jnp.bfloat16)
        print(
            f"\nmatmul rate on this machine: float32 {peak:.0f} GFLOP/s, bfloat16 "
            f"{peak16:.0f} GFLOP/s (2048^3 GEMM)\n"
        )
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
