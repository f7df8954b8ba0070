"""Small helpers shared by the benchmark scripts (timing, tables)."""

from __future__ import annotations

import time

import jax


def timeit(fn, *args, repeat: int = 3, warmup: int = 1):
    """Best wall time of ``fn(*args)`` over ``repeat`` runs (outputs blocked on)."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def compile_time(jitted, *args):
    """Seconds to lower and compile a ``jax.jit`` function for these arguments."""
    t0 = time.perf_counter()
    jitted.lower(*args).compile()
    return time.perf_counter() - t0


def table(headers, rows) -> str:
    """A markdown table."""
    cells = [[str(c) for c in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) for i, h in enumerate(headers)]
    fmt = "| " + " | ".join(f"{{:{w}}}" for w in widths) + " |"
    lines = [fmt.format(*headers), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    lines += [fmt.format(*r) for r in cells]
    return "\n".join(lines)


def limited(fn, limit):
    """``fn`` run (and blocked on) under :func:`levjax.linalg.blas_threads` ``(limit)``."""
    from levjax import linalg

    def run(*args):
        with linalg.blas_threads(limit):
            return jax.block_until_ready(fn(*args))

    return run
