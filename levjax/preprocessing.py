"""The input standardisation every policy shares.

A policy stores the :class:`Standardizer` of its training inputs and applies it to raw
features before its learner sees them, so ``policy_fn(params, features)`` always takes the
simulator's (or your) raw features.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike, DTypeLike

__all__ = ["Standardizer", "input_stats", "standardize", "subsample"]


def input_stats(x: ArrayLike) -> tuple[Array, Array]:
    """Per-feature mean and standard deviation of ``x`` ``(n, d)`` as float64 NumPy
    arrays (a constant feature gets std 1, so standardising never divides by zero).

    Features whose squares overflow (values near float64's limit, ``1e300``) are computed
    on the feature divided by its largest magnitude, so they still get their true,
    finite statistics (other features keep the plain formula, bit for bit). A
    ``ValueError`` names the feature when ``x`` holds NaN or inf.
    """
    xn = np.asarray(x, np.float64)
    if xn.ndim != 2 or xn.shape[0] == 0:
        raise ValueError(f"x must be (n, d) with n >= 1, got shape {xn.shape}")
    bad = ~np.all(np.isfinite(xn), axis=0)
    if bad.any():
        raise ValueError(f"x holds NaN or inf in feature(s) {np.flatnonzero(bad).tolist()}")
    with np.errstate(over="ignore", invalid="ignore"):
        mean, std = xn.mean(0), xn.std(0)
    huge = ~(np.isfinite(mean) & np.isfinite(std))
    if huge.any():  # the sum or the squares overflowed: rescale those features first
        scale = np.max(np.abs(xn[:, huge]), axis=0)
        u = xn[:, huge] / scale
        mean[huge], std[huge] = u.mean(0) * scale, u.std(0) * scale
    return mean, np.where(std > 1e-12 * np.maximum(1.0, np.abs(mean)), std, 1.0)


def subsample(n: int, max_points: int, groups: ArrayLike | None = None) -> np.ndarray:
    """Indices (sorted) of at most ``max_points`` of ``n`` points, evenly spread.

    Without ``groups``: every ``n / max_points``-th point. With ``groups`` ``(n,)`` (any
    ids, in any row order): every group keeps at least one point, and the budget is
    shared in proportion to the groups' sizes (largest remainders), each group's points
    evenly spread over its own rows — so interleaved rows never lose a group, and the
    choice does not depend on how the ids are numbered. A ``ValueError`` when there are
    more groups than ``max_points``, and when ``n`` or ``max_points`` is not an integer
    (``n >= 0``, ``max_points >= 1``; bools and floats refused).

    Examples:
        >>> import numpy as np
        >>> from levjax.preprocessing import subsample
        >>> subsample(10, 4).tolist()
        [0, 2, 5, 7]
        >>> g = np.arange(12) % 3  # three interleaved groups
        >>> idx = subsample(12, 6, g); idx.tolist(), np.bincount(g[idx]).tolist()
        ([0, 1, 2, 6, 7, 8], [2, 2, 2])
    """
    n = _checks.check_count("n", n, minimum=0)
    m = _checks.check_count("max_points", max_points)
    if groups is None:
        if m >= n:
            return np.arange(n)
        return (np.arange(m) * n) // m
    g = np.asarray(groups)
    if g.shape != (n,):
        raise ValueError(f"groups must have shape ({n},), got {np.shape(groups)}")
    if m >= n:
        return np.arange(n)
    _, first, inv, counts = np.unique(g, return_index=True, return_inverse=True, return_counts=True)
    G = counts.size
    if G > m:
        raise ValueError(
            f"max_points ({m}) must be at least the number of groups ({G}): every group "
            "keeps at least one point"
        )
    # at least one each; the rest in proportion to the points beyond the first
    rest = counts - 1
    share = (m - G) * rest / max(int(rest.sum()), 1)
    quota = np.floor(share).astype(np.int64)
    left = (m - G) - int(quota.sum())
    if left > 0:  # largest remainders; ties by size, then by first row (not by id)
        quota[np.lexsort((first, -counts, -(share - quota)))[:left]] += 1
    quota = np.minimum(quota + 1, counts)
    rows = np.argsort(inv.reshape(-1), kind="stable")  # each group's rows, in row order
    starts = np.cumsum(counts) - counts
    owner = np.repeat(np.arange(G), quota)
    rank = np.arange(owner.size) - np.repeat(np.cumsum(quota) - quota, quota)
    return np.sort(rows[starts[owner] + (rank * counts[owner]) // quota[owner]])


def _float_dtype(dtype) -> None:
    """Refuse a dtype that would truncate standardised values (an integer one)."""
    try:
        ok = jnp.issubdtype(jnp.dtype(dtype), jnp.floating)
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(f"dtype must be a floating dtype, got {dtype!r:.40}")


@flax.struct.dataclass
class Standardizer:
    """``x -> (x - mean) / std``, feature by feature (a pytree: it batches and jits).

    Attributes:
        mean: ``(d,)`` (or ``(S, d)`` for a batch of policies) training-input means.
        std: ``(d,)`` standard deviations (1 for a constant feature).

    Examples:
        >>> import numpy as np
        >>> from levjax.preprocessing import Standardizer
        >>> scaler = Standardizer.fit(np.array([[0.0, 5.0], [2.0, 5.0]]))
        >>> scaler(np.array([[1.0, 5.0], [3.0, 6.0]])).tolist()
        [[0.0, 0.0], [2.0, 1.0]]
    """

    mean: jax.Array
    std: jax.Array

    @classmethod
    def fit(cls, x, dtype=jnp.float32) -> Standardizer:
        """Statistics of ``x`` ``(n, d)`` (computed in float64, stored as ``dtype``, a
        floating dtype)."""
        _float_dtype(dtype)
        mean, std = input_stats(x)
        return cls(jnp.asarray(mean, dtype), jnp.asarray(std, dtype))

    def __call__(self, x):
        """Standardised ``x`` ``(..., d)``; traceable."""
        return (x - self.mean) / self.std


def standardize(x: ArrayLike, dtype: DTypeLike) -> tuple[Array, Standardizer]:
    """``(z, scaler)``: ``x`` standardised with :func:`input_stats` (the arithmetic in
    float64, ``z`` returned as a ``dtype`` array, a floating dtype) and the
    :class:`Standardizer` used."""
    _float_dtype(dtype)
    mean, std = input_stats(x)
    z = (np.asarray(x, np.float64) - mean) / std
    return jnp.asarray(z, dtype), Standardizer(jnp.asarray(mean, dtype), jnp.asarray(std, dtype))
