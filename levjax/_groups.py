"""Group ids and the slot layout: the host-side bookkeeping every grouped problem shares.

A problem in *slot layout* permutes the points so that every group is contiguous and padded
to the largest group size ``m`` (a padding slot holds no point); every per-group block is
then a reshape or a dynamic slice, never a gather. Used by :mod:`levjax.leverage` and
:mod:`levjax.selection`.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks

__all__ = ["canonical_slots", "integer_ids", "slot_layout", "to_slots", "validate_groups"]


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
    out = a[jnp.maximum(jnp.asarray(index), 0)]
    keep = (index >= 0).reshape((-1,) + (1,) * (a.ndim - 1))
    return jnp.where(keep, out, jnp.zeros((), a.dtype))


def integer_ids(name: str, groups, shape: tuple[int, ...]) -> np.ndarray:
    """Concrete integer ids of the given shape as ``int64``; integral floats (``2.0``) are
    accepted as the integers they equal. Refused (``ValueError`` naming ``name``): a traced
    array (ids decide the problem's static layout), another shape, bools, strings,
    non-integral, non-finite or out-of-``int64`` values."""
    if isinstance(groups, jax.core.Tracer):
        raise ValueError(
            f"{name} must be a concrete array (not traced under jit): group ids decide the "
            "problem's static layout; close over them instead of passing them as a jit argument"
        )
    if groups is None:
        raise ValueError(f"{name} must be an array of integer ids, got None")
    try:
        g = np.asarray(groups)
    except (TypeError, ValueError, OverflowError) as err:
        raise ValueError(f"{name} must be an array of integer ids: {err}") from None
    if g.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {g.shape}")
    if g.dtype.kind == "f":
        whole = np.isfinite(g) & (g == np.round(g))
        if not np.all(whole):
            bad = g[~whole][:3].tolist()
            raise ValueError(f"{name} must hold integer group ids, got non-integral values {bad}")
        if g.size and np.abs(g).max() >= 2.0**63:
            raise ValueError(f"{name} must hold integer group ids, got {np.abs(g).max():.3g}")
        return g.astype(np.int64)
    if g.dtype.kind == "u" and g.size and g.max() > np.iinfo(np.int64).max:
        raise ValueError(f"{name} has ids beyond the int64 range")
    if g.dtype.kind not in "iu":
        raise ValueError(f"{name} must hold integer group ids, got dtype {g.dtype}")
    return g.astype(np.int64)


def validate_groups(groups, n: int, num_groups: int | None, *, allow_padding: bool, where=""):
    """Group ids in ``[0, G)`` (``-1`` for a padding point where ``allow_padding``) with
    ``G = num_groups`` or ``max + 1``; every id non-empty unless ``allow_padding``, at least
    two groups with points. Returns ``(ids as int32, G)``."""
    g = integer_ids(f"groups{where}", groups, (n,))
    if num_groups is not None:
        num_groups = _checks.check_count("num_groups", num_groups)
    lo = -1 if allow_padding else 0
    if g.size and g.min() < lo:
        what = "-1 (padding) or a group id >= 0" if allow_padding else "group ids >= 0"
        raise ValueError(f"groups{where} must hold {what}, got {g.min()}")
    real = g[g >= 0]
    if real.size == 0:
        raise ValueError(f"groups{where} has no real points")
    top = int(real.max())
    if num_groups is None and not allow_padding and top >= real.size:
        # more ids than points: some id in [0, max] has no point (and bincount would
        # allocate max + 1 counters for an arbitrary integer)
        raise ValueError(
            f"groups{where} must number the groups 0..G-1, every id with points; got id "
            f"{top} among only {real.size} points"
        )
    G = top + 1 if num_groups is None else num_groups
    if top >= G:
        raise ValueError(f"groups{where} has id {top} but num_groups is {G} (ids in [0, {G}))")
    if allow_padding and G > n:
        raise ValueError(
            f"groups{where}: {G} group ids for partitions of {n} points (ids must lie in [0, {n}))"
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


@partial(jax.jit, static_argnames=("num_groups", "m"))
def canonical_slots(x, y, groups, *, num_groups: int, m: int):
    """The slot layout of a problem in its *canonical order*, so that the computation does
    not depend on how the caller ordered the rows or numbered the groups (traceable; ``x``
    and ``y`` may be traced, e.g. inside a user's ``jit``).

    Rows are sorted lexicographically by their values (``x`` then ``y``; padding rows,
    id ``-1``, last), and groups are numbered by their first row in that order (groups
    without points last); every group's rows keep that order in its slots. Rows equal in
    every value are interchangeable within a group; only between groups does their
    original order break the tie.

    Args:
        x: ``(n, d)``; y: ``(n, p)``; groups: ``(n,)`` ids in ``[0, num_groups)`` or ``-1``.
        num_groups: ``G``; m: slots per group (at least the largest group).

    Returns:
        ``index (G*m,)`` (the input row in each slot, -1 for a padding slot),
        ``member_mask (G, m)`` and ``label (G,)``: the canonical position of each of the
        caller's ids (caller id ``i`` is group ``label[i]`` of the layout).
    """
    n = x.shape[0]
    g = jnp.asarray(groups, jnp.int32)
    real = g >= 0
    keys = [y[:, j] for j in range(y.shape[1] - 1, -1, -1)]
    keys += [x[:, j] for j in range(x.shape[1] - 1, -1, -1)]
    order = jnp.lexsort([*keys, ~real]).astype(jnp.int32)  # the last key is the primary one
    pos = jnp.zeros((n,), jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
    gid = jnp.where(real, g, num_groups)  # padding rows: an extra segment, dropped
    first = jax.ops.segment_min(pos, gid, num_groups + 1)[:num_groups]
    counts = jax.ops.segment_sum(real.astype(jnp.int32), gid, num_groups + 1)[:num_groups]
    first = jnp.where(counts > 0, first, n)
    canon = jnp.argsort(first, stable=True).astype(jnp.int32)  # caller id at each position
    label = (
        jnp.zeros((num_groups,), jnp.int32).at[canon].set(jnp.arange(num_groups, dtype=jnp.int32))
    )
    k = jnp.where(real, label[jnp.maximum(g, 0)], num_groups)
    final = jnp.lexsort([pos, k]).astype(jnp.int32)  # by canonical group, then by value
    k_sorted = k[final]
    ccounts = counts[canon]
    starts = jnp.cumsum(ccounts) - ccounts
    rank = jnp.arange(n, dtype=jnp.int32) - starts[jnp.minimum(k_sorted, num_groups - 1)]
    slot = jnp.where(k_sorted < num_groups, k_sorted * m + rank, num_groups * m)
    index = jnp.full((num_groups * m,), -1, jnp.int32).at[slot].set(final, mode="drop")
    mmask = jnp.arange(m)[None, :] < ccounts[:, None]
    return index, mmask, label
