"""Group ids and the slot layout: the host-side bookkeeping every grouped problem shares.

A problem in *slot layout* permutes the points so that every group is contiguous and padded
to the largest group size ``m`` (a padding slot holds no point); every per-group block is
then a reshape or a dynamic slice, never a gather. Used by :mod:`levjax.leverage` and
:mod:`levjax.selection`.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["slot_layout", "to_slots", "validate_groups"]


def slot_layout(groups: np.ndarray, num_groups: int, m_max: int | None = None):
    """Slot layout of a concrete group-id vector (-1 = padding point, dropped).

    Returns ``index (G*m,)``: the input row in each slot (-1 for a padding slot), and
    ``member_mask (G, m)``.
    """
    counts = np.bincount(groups[groups >= 0], minlength=num_groups)
    m = max(int(counts.max()) if m_max is None else int(m_max), 1)
    order = np.argsort(np.where(groups >= 0, groups, num_groups), kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(m)[None, :]
    mmask = rank < counts[:, None]
    index = np.where(mmask, order[np.minimum(starts[:, None] + rank, len(order) - 1)], -1)
    return index.reshape(-1), mmask


def to_slots(a, index):
    """Rows of ``a`` (leading axis) placed in slots; zero in padding slots (traceable)."""
    out = a[np.maximum(index, 0)]
    keep = (index >= 0).reshape((-1,) + (1,) * (a.ndim - 1))
    return jnp.where(keep, out, jnp.zeros((), a.dtype))


def validate_groups(groups, n: int, num_groups: int | None, *, allow_padding: bool, where=""):
    g = np.asarray(groups)
    if g.ndim != 1 or g.shape[0] != n:
        raise ValueError(f"groups{where} must have shape ({n},), got {g.shape}")
    if not np.issubdtype(g.dtype, np.integer):
        if (
            np.issubdtype(g.dtype, np.floating)
            and np.all(np.isfinite(g))
            and np.all(g == np.round(g))
        ):
            g = g.astype(np.int64)
        else:
            raise ValueError(f"groups{where} must hold integer group ids, got dtype {g.dtype}")
    lo = -1 if allow_padding else 0
    if g.size and g.min() < lo:
        what = "-1 (padding) or a group id >= 0" if allow_padding else "group ids >= 0"
        raise ValueError(f"groups{where} must hold {what}, got {g.min()}")
    real = g[g >= 0]
    if real.size == 0:
        raise ValueError(f"groups{where} has no real points")
    G = int(real.max()) + 1 if num_groups is None else int(num_groups)
    if real.max() >= G:
        raise ValueError(
            f"groups{where} has id {real.max()} but num_groups is {G} (ids in [0, {G}))"
        )
    counts = np.bincount(real, minlength=G)
    if not allow_padding and np.any(counts == 0):
        empty = np.flatnonzero(counts == 0)[:5].tolist()
        raise ValueError(f"groups{where}: group ids {empty} are empty (no points)")
    if np.count_nonzero(counts) < 2:
        raise ValueError(
            f"groups{where} has a single group: leverages are only identifiable relative to "
            "other groups (need at least 2)"
        )
    return g.astype(np.int32), G
