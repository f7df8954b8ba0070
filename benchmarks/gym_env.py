"""Gymnasium interface throughput: the vector env against the single env.

    python benchmarks/gym_env.py           # 256 and 2,048 sub-envs
    python benchmarks/gym_env.py --quick   # 256 sub-envs

Both envs drive the 1,000 m straight track with 15 cars and random actions in
``[-0.3, 0.3]`` rad (episodes end and autoreset), float32. The baseline is the single
``TrackDriveEnv`` stepped in a Python loop (one compiled JAX call per step, as any
Gymnasium env); the vector env steps all sub-envs in one compiled call. Compile time is
excluded (a warm-up of 1 step for the single env, 200 for the vector env, whose
autoreset compiles once per padded count of ending sub-envs, a power of two).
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

from levjax.gym import TrackDriveEnv, TrackDriveVectorEnv  # noqa: E402


def single_rate(steps: int) -> float:
    env = TrackDriveEnv(num_cars=15)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    env.step(np.zeros(1, np.float32))
    t0 = time.perf_counter()
    for _ in range(steps):  # the baseline's step loop
        _, _, term, trunc, _ = env.step(rng.uniform(-0.3, 0.3, 1).astype(np.float32))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def vector_rate(n: int, steps: int) -> float:
    envs = TrackDriveVectorEnv(n, num_cars=15)
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    warm = 200  # compiles the autoreset for every padded size it meets (powers of two)
    actions = rng.uniform(-0.3, 0.3, (warm + steps, n, 1)).astype(np.float32)
    for a in actions[:warm]:
        envs.step(a)
    t0 = time.perf_counter()
    for a in actions[warm:]:
        envs.step(a)
    return n * steps / (time.perf_counter() - t0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="256 sub-envs only")
    args = ap.parse_args(argv)
    base = single_rate(300 if args.quick else 1000)
    rows = [["TrackDriveEnv (loop)", "1", f"{base:,.0f}", "1x"]]
    for n in [256] if args.quick else [256, 2048]:
        rate = vector_rate(n, 50 if args.quick else 100)
        rows.append(["TrackDriveVectorEnv", f"{n:,}", f"{rate:,.0f}", f"{rate / base:.0f}x"])
    print(
        f"gymnasium envs, 15 cars, jax {jax.__version__}, {os.cpu_count()} cores, "
        f"{time.strftime('%Y-%m-%d')}"
    )
    print(table(["env", "sub-envs", "env-steps/s", "ratio"], rows))


if __name__ == "__main__":
    main()
