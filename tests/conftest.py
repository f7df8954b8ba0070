"""Test configuration: float64 on (the library itself never sets it; tests opt in), no
persistent compilation cache, and the policies every learner trains once for all the
tests that need one."""

import os

import jax
import numpy as np
import pytest

# float64 for the suite; tests/test_float32.py reruns the float32 tests and every doctest
# in a fresh interpreter with LEVJAX_TEST_X64=0 (x64 off for that whole process: toggling
# it inside one process mixes programs traced under both settings)
X64 = os.environ.get("LEVJAX_TEST_X64", "1") != "0"
jax.config.update("jax_enable_x64", X64)
# Tests call the levjax command in this process: no persistent compilation cache for the
# suite (it would write every later test's programs to ~/.cache); the one test of the
# cache runs the command in subprocesses with its own folder.
os.environ["LEVJAX_COMPILE_CACHE"] = "none"

from levjax import baselines  # noqa: E402

NN = dict(hidden=(16, 16), epochs=60)


def truth(x):
    theta = 0.4 * np.tanh(x[:, 3] - 0.5 * x[:, 0] / 20)
    return np.stack([np.cos(theta), np.sin(theta)], 1)


@pytest.fixture(scope="session")
def policy_data():
    """Driving-like demonstrations: 130 good points, 30 with leverage 0."""
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(0, 40, (160, 3)), rng.normal(0, 1, 160)])
    y = truth(x) + 0.02 * rng.normal(size=(160, 2))
    gamma = np.where(np.arange(160) < 130, 1.0, 0.0)
    return x, y, gamma


@pytest.fixture(scope="session")
def trained(policy_data):
    """Every learner of make_policy trained once on policy_data (shared by the tests)."""
    x, y, gamma = policy_data
    out = {}
    for kind, uses in baselines.LEARNERS.items():
        opts = NN if kind in ("leveraged_dnn", "bc") else {}
        if kind in ("gp", "leveraged_gp", "robust_gp"):
            opts = dict(steps=50)
        if kind == "robust_gp":
            opts["iters"] = 5
        if kind == "leveraged_gp_rf":
            opts = dict(steps=50, num_features=400)
        if kind == "ileed":
            opts = NN | {"groups": np.arange(160) // 20}
        if kind == "dwbc_oracle":
            opts = NN | {"expert": np.arange(160) < 60}
        out[kind] = baselines.make_policy(
            kind, x, y, gamma if uses else None, key=jax.random.PRNGKey(1), **opts
        )
    return out
