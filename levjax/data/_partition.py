"""Partitioning a data set by demonstrator (the paper's divide and conquer)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import numpy as np

from levjax import _checks

if TYPE_CHECKING:
    from jax.typing import ArrayLike

__all__ = ["partition"]


def partition(
    x: ArrayLike, y: ArrayLike, groups: ArrayLike, size: int, *, key: ArrayLike | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split a data set by group into partitions of about ``size`` points, groups kept whole.

    Groups are dealt (in a random order when ``key`` is given) into
    ``P = max(1, round(n / size))`` partitions, each new group to the currently smallest
    partition. The result is padded to a common length with group id ``-1`` (the padding
    scheme of :func:`levjax.leverage.optimize_partitions`), and group ids are renumbered
    ``0..G_p-1`` inside each partition.

    Args:
        x: ``(n, d)``; y: ``(n,)`` or ``(n, p)`` (finite, ``n >= 1``); groups: ``(n,)``
            integer or string ids.
        size: target partition size (points), an integer >= 1.
        key: optional PRNG key for the order in which groups are dealt.

    Returns:
        ``(x_parts (P, L, d), y_parts (P, L[, p]), group_parts (P, L), index (P, L))`` where
        ``index`` maps each slot back to its row in the input (``-1`` for padding).
    """
    x = np.asarray(x)
    y = np.asarray(y)
    g = np.asarray(groups)
    if x.ndim != 2 or y.ndim not in (1, 2):
        raise ValueError(f"x must be (n, d) and y (n,) or (n, p), got {x.shape} and {y.shape}")
    if x.shape[0] != y.shape[0] or g.shape != (x.shape[0],):
        raise ValueError(
            f"x, y and groups must share their first axis, got {x.shape}, {y.shape}, {g.shape}"
        )
    if x.shape[0] == 0:
        raise ValueError("x must hold at least one point, got 0")
    for name, a in (("x", x), ("y", y)):
        if a.dtype.kind not in "iuf" or not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must hold finite numbers (no NaN or inf), got {a.dtype}")
    if g.dtype.kind == "f" and not np.all(np.isfinite(g) & (g == np.round(g))):
        raise ValueError("groups must be integer (or string) ids, got NaN, inf or fractions")
    if g.dtype.kind not in "iufUS":
        raise ValueError(f"groups must be integer or string ids, got dtype {g.dtype}")
    size = _checks.check_count("size", size)
    ids, counts = np.unique(g, return_counts=True)
    order = np.arange(ids.size)
    if key is not None:
        order = np.asarray(jax.random.permutation(_checks.check_key("key", key), ids.size))
    P = max(1, int(round(x.shape[0] / size)))
    P = min(P, ids.size)
    loads = np.zeros(P, np.int64)
    assign = np.empty(ids.size, np.int64)
    for i in order:  # setup over groups (tens), not data points
        p = int(np.argmin(loads))
        assign[i] = p
        loads[p] += counts[i]
    L = int(loads.max())
    index = np.full((P, L), -1, np.int64)
    gparts = np.full((P, L), -1, np.int32)
    for p in range(P):
        mine = np.flatnonzero(assign == p)
        rows = np.flatnonzero(np.isin(g, ids[mine]))
        index[p, : rows.size] = rows
        gparts[p, : rows.size] = np.searchsorted(ids[mine], g[rows])
    safe = np.maximum(index, 0)
    xp = np.where((index >= 0)[..., None], x[safe], 0)
    yp = np.where((index >= 0).reshape(index.shape + (1,) * (y.ndim - 1)), y[safe], 0)
    return xp, yp, gparts, index
