"""Training time of ILEED and DWBC against the leveraged DNN, at the same size.

    python benchmarks/expertise.py           # 20,000 x 7-d, 512x512 tanh, 100 epochs
    python benchmarks/expertise.py --quick   # 5,000 x 7-d, 256x256, 50 epochs

All three: Adam (lr 0.01), full batch, float32, one compiled ``lax.scan`` over the
epochs; the leveraged DNN (:func:`levjax.nn.train`, the baseline of the ratio column) is
timed in the same run on the same data. ILEED trains a policy and a state-feature
network of the same width plus the embeddings; DWBC a policy and a discriminator.
Compile time is excluded (the second of two identical calls is timed); times scale
linearly with epochs.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _util import table  # noqa: E402

from levjax import expertise, nn  # noqa: E402


def timed(fn):
    jax.block_until_ready(fn())
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="5,000 points, 256x256, 50 epochs")
    args = ap.parse_args(argv)
    n, hidden, epochs = (5000, (256, 256), 50) if args.quick else (20000, (512, 512), 100)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(n, 7))
    th = 0.3 * np.tanh(x[:, 0] - x[:, 3])
    y = np.stack([np.cos(th), np.sin(th)], 1)
    groups = np.repeat(np.arange(n // 100), 100)
    gamma = np.where(groups % 5 == 0, 0.0, 1.0)
    key = jax.random.PRNGKey(0)
    opts = dict(hidden=hidden, epochs=epochs)
    base = timed(lambda: nn.train(key, x, y, gamma, chunk=epochs, **opts)[0].params)
    rows = [["leveraged DNN (nn.train)", f"{base:.2f}", f"{1e3 * base / epochs:.1f}", "1.0x"]]
    for name, fn in (
        ("ILEED", lambda: expertise.train_ileed(key, x, y, groups, **opts).expertise),
        ("DWBC oracle", lambda: expertise.train_dwbc(key, x, y, gamma > 0, **opts).expert_score),
    ):
        t = timed(fn)
        rows.append([name, f"{t:.2f}", f"{1e3 * t / epochs:.1f}", f"{t / base:.1f}x"])
    print(
        f"{n:,} x 7-d, {hidden[0]}x{hidden[1]} tanh, {epochs} full-batch epochs, float32, "
        f"jax {jax.__version__}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}"
    )
    print(table(["learner", "train s", "ms/epoch", "time vs leveraged DNN"], rows))


if __name__ == "__main__":
    main()
