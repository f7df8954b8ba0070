"""Test configuration: float64 on (the library itself never sets it; tests opt in), one
compilation cache shared by the run's processes, and the policies every learner trains
once for all the tests that need one."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

# float64 for the suite; tests/test_float32.py reruns itself and tests/test_doctests.py in
# one fresh interpreter with LEVJAX_TEST_X64=0, where the float32 tests and every
# doctest run (x64 off for that whole process: toggling it inside one process mixes
# programs traced under both settings)
X64 = os.environ.get("LEVJAX_TEST_X64", "1") != "0"
jax.config.update("jax_enable_x64", X64)
# One persistent compilation cache for every process of a run (both pytest-xdist workers
# and the interpreters tests start: the float32 pass, the two-device and two-process
# checks) and for the runs after it: a program another process or an earlier run compiled
# is read back in about a millisecond. Every program, as the levjax command's own cache
# keeps them: most of the suite's ~7,500 compilations are single operations that a test
# or the library runs eagerly (20-30 ms each to compile on 2 cores). Unbounded (max size
# -1, JAX's default): a bounded cache takes a lock and scans the whole folder on every
# write to evict the oldest entries, and writes a file on every read. A torn entry (two
# processes writing one key at once) is reported by JAX as a warning and compiled again.
# It lives in .pytest_cache/ (content-addressed: a changed program or jax version is a new
# entry; `make clean` deletes it). LEVJAX_TEST_XLA_CACHE=none runs without it. The levjax
# command that tests call in this process leaves the setting alone
# (LEVJAX_COMPILE_CACHE=none); the one test of its own cache runs the command in
# subprocesses with their own folder.
XLA_CACHE = os.environ.setdefault(
    "LEVJAX_TEST_XLA_CACHE", str(Path(__file__).resolve().parent.parent / ".pytest_cache" / "xla")
)
if XLA_CACHE.strip().lower() != "none":
    for name, value in (
        ("jax_compilation_cache_dir", XLA_CACHE),
        ("jax_persistent_cache_min_compile_time_secs", 0.0),
        ("jax_persistent_cache_min_entry_size_bytes", 0),
        ("jax_compilation_cache_max_size", -1),
    ):
        os.environ[name.upper()] = str(value)  # the interpreters tests start
        jax.config.update(name, value)
os.environ["LEVJAX_COMPILE_CACHE"] = "none"
# nor does the leverage cache of `levjax train` write to the user's folder (its own test
# points it at a temporary one)
os.environ["LEVJAX_LEVERAGE_CACHE"] = "none"
# Most of the suite's time is XLA compiling small programs once each. XLA's classic CPU
# emitters and LLVM optimisation level 1 compile them in about half the time (measured,
# 2 cores: the float32 doctests 95 -> 64 s, the whole suite 690 -> 390 s), and without
# LLVM's expensive passes a little faster again (the suite 544 -> 512 s, the float32 pass
# alone 59 -> 50 s); the code runs somewhat slower (a rollout 0-15 %), which a
# compile-bound suite does not feel. (Level 0 is faster still, but a stacked policy's
# members then score a few ulps away from the same policy alone.) The
# suite checks properties with tolerances that hold under any code generation (`make
# test-all` runs it under XLA's defaults). Set here, for the suite's processes and those
# they start, before JAX starts its CPU backend; LEVJAX_TEST_XLA_FLAGS replaces it
# (empty: XLA's defaults).
TEST_XLA_FLAGS = os.environ.setdefault(
    "LEVJAX_TEST_XLA_FLAGS",
    "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=1"
    " --xla_llvm_disable_expensive_passes=true",
)
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()

from levjax import baselines  # noqa: E402


def rerun_in_float32(*paths) -> None:
    """Run the test modules ``paths`` in one fresh interpreter with x64 off (JAX's
    default); fail with its output unless every test there passed."""
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *map(str, paths)],
        capture_output=True,
        text=True,
        env=dict(os.environ, LEVJAX_TEST_X64="0"),
        timeout=1200,
    )
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    last = run.stdout.strip().splitlines()[-1]
    assert " passed" in last and "failed" not in last, run.stdout[-500:]


# The files that take longest (measured: `pytest --durations=0`, summed per file), started
# first: `make test` hands whole files to two workers, and a long file started last keeps
# one worker busy while the other has nothing left (longest-processing-time-first; the
# Makefile turns off pytest-xdist's own order, by number of tests). A file not named here
# runs after these, in the usual order; a stale list costs only balance, never a result.
LONGEST_FIRST = (
    "test_float32.py",
    "test_experiment.py",
    "test_sim.py",
    "test_leverage.py",
    "test_data.py",
    "test_approx.py",
    "test_expertise.py",
    "test_linalg.py",
    "test_kernel_gp.py",
    "test_lidar.py",
    "test_highway.py",
    "test_nn.py",
    "test_ensembles.py",
    "test_baselines.py",
    "test_variants.py",
)


def pytest_collection_modifyitems(config, items):
    """Order the suite's files by :data:`LONGEST_FIRST` (stable inside each file)."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture(scope="session")
def float32_pass():
    """:func:`rerun_in_float32`, for the modules whose tests run in float32."""
    return rerun_in_float32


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
    for kind in baselines.BUILTIN_LEARNERS:
        spec = baselines.get_learner(kind)
        uses = spec.leverages
        opts = NN if spec.network else {}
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
        if kind.startswith("leveraged_dnn_distilled"):
            opts = NN | {"teacher_steps": 50}
        if "members" in spec.options and spec.network:  # the deep ensembles
            opts = opts | {"members": 2}
        if kind == "bcnd":
            opts = NN | {"members": 2, "rounds": 2}
        out[kind] = baselines.make_policy(
            kind, x, y, gamma if uses else None, key=jax.random.PRNGKey(1), **opts
        )
    return out
