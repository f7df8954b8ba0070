"""The paper's Fig. 2: ordinary vs leveraged GP regression on four 1-D samples.

One sample (the red star) is a *negative* demonstration: leverage -1 says "not like this".
The ordinary GP interpolates it; the leveraged GP is pushed away from it.

    python examples/toy_regression.py --out out
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np

from levjax import gp


def reference(x):
    return np.sin(x) + 0.3 * x


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out", help="output directory (default: out/)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_enable_x64", True)

    x = np.array([-4.0, -1.5, 1.0, 3.5])
    y = reference(x)
    x_neg, y_neg = np.array([-0.2]), np.array([1.6])  # a bad sample, far off the function
    xs = np.concatenate([x, x_neg])
    ys = np.concatenate([y, y_neg])
    gamma = np.array([1.0, 1.0, 1.0, 1.0, -1.0])

    params = gp.GPParams.create(amplitude=1.0, lengthscale=1.2, noise=0.05)
    grid = np.linspace(-5, 5, 400)
    sgpr = gp.predict(gp.posterior(params, xs, ys), grid)
    lgpr = gp.predict(gp.posterior(params, xs, ys, gamma), grid)
    err = {
        "ordinary_gp_rmse": float(np.sqrt(np.mean((sgpr[0] - reference(grid)) ** 2))),
        "leveraged_gp_rmse": float(np.sqrt(np.mean((lgpr[0] - reference(grid)) ** 2))),
    }
    (out / "toy_regression.json").write_text(json.dumps(err, indent=2) + "\n")
    print(json.dumps(err, indent=2))

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed (pip install 'levjax[plot]'): figure skipped")
        return err
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(grid, reference(grid), "k--", label="reference function")
    ax.plot(grid, sgpr[0], "b-.", label="ordinary GP (SGPR)")
    ax.plot(grid, lgpr[0], "r-", label="leveraged GP (LGPR)")
    sd = np.sqrt(np.asarray(lgpr[1]))
    ax.fill_between(grid, lgpr[0] - 2 * sd, lgpr[0] + 2 * sd, color="r", alpha=0.1)
    ax.plot(x, y, "ko", mfc="none", ms=9, label="training samples (γ = +1)")
    ax.plot(x_neg, y_neg, "r*", ms=14, label="negative sample (γ = −1)")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("Ordinary vs leveraged GP regression (paper Fig. 2)")
    fig.tight_layout()
    path = out / "toy_regression.png"
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")
    return err


if __name__ == "__main__":
    main()
