"""What an ascent returns (:class:`LeverageResult`), in the convention that fixes what the
likelihood cannot (:func:`canonical_leverages`), and the inputs every entry point shares."""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import TYPE_CHECKING

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks, gp
from levjax._groups import canonical_slots, to_slots
from levjax.leverage._ascent import make_grid
from levjax.leverage._problem import canonical

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__ = [
    "LeverageResult",
    "canonical_leverages",
    "canonical_result",
    "exact_result",
    "canonical_args",
    "resolve_params",
    "to_canonical",
]


@flax.struct.dataclass
class LeverageResult:
    """Result of :func:`optimize` (leading partition axis ``P`` for :func:`optimize_partitions`).

    Attributes:
        gamma: ``(G,)`` optimised leverage of each group (the caller's ids; NaN when the
            inputs were unusable inside a ``jit``, see :mod:`levjax.leverage`).
        gamma_per_point: ``(n,)`` each point's leverage (``+1`` for padding points).
        lml: final log marginal likelihood (recomputed from scratch).
        lml_history: ``(max_iters + 1,)`` LML at the start and after every move; entries
            after the last move repeat the final value.
        num_iters: number of moves made.
        converged: True when the ascent stopped because no candidate improved the LML
            (False when ``max_iters`` stopped it).
        params: the GP hyperparameters used (fitted or given).
        num_moves: group moves made (the random-feature ascent moves many groups per
            iteration; the exact ascent one, so there it equals ``num_iters``).
    """

    gamma: jax.Array
    gamma_per_point: jax.Array
    lml: jax.Array
    lml_history: jax.Array
    num_iters: jax.Array
    converged: jax.Array
    params: gp.GPParams
    num_moves: jax.Array | None = None


def exact_result(out) -> LeverageResult:
    """The :class:`LeverageResult` of an exact ascent's outputs (one group moves per
    iteration, so ``num_moves`` is ``num_iters``)."""
    gamma, gpt, lml, hist, iters, done, params = out
    return LeverageResult(gamma, gpt, lml, hist, iters, done, params, num_moves=iters)


def canonical_leverages(gamma: ArrayLike, counts: ArrayLike) -> Array:
    r"""The convention that fixes what the likelihood cannot: the consensus at ``+1``.

    The leveraged kernel depends on leverages only through their differences
    (:math:`\cos(\pi/2\,(\gamma_i - \gamma_j))`, an even function), so ``γ`` and
    ``s γ + c`` (``s = ±1``, any shift ``c`` that keeps every leverage in ``[-1, 1]``)
    have the same log marginal likelihood: the ascent's answer is one of a family, and
    which one it returns would depend on the order of the group ids (which group moved
    first). This picks one member by the data alone:

    1. for each sign ``s``, shift ``s γ`` so that its largest leverage is ``+1``;
    2. keep the sign under which the **consensus** — the group with the most points (the
       mean of the largest groups when several tie) — has the larger leverage; on a tie,
       the larger point-weighted mean leverage; on a tie again, ``s = +1``.

    So the consensus sits at ``+1`` whenever it lies at either end of the leverages (always
    with two groups, and in every result of the ascent from all ``+1`` where it was not
    moved), and the answer never depends on how the ids are numbered. Empty groups
    (count 0) stay at ``+1`` and do not take part. :func:`optimize` and
    :func:`optimize_partitions` return canonical leverages; the LML is unchanged.

    Args:
        gamma: ``(G,)`` leverages in ``[-1, 1]`` (or ``(..., G)``: the convention applies
            per row).
        counts: ``(G,)`` (or ``gamma``'s shape) points per group, finite and ``>= 0``;
            another shape is refused, not broadcast.

    Returns:
        the canonical ``(..., G)`` leverages.

    Examples:
        A reversed demonstrator of 20 points at ``+1`` and the consensus of 40 at ``-1``
        describe the same fit as the other way round:

        >>> import numpy as np
        >>> from levjax import leverage
        >>> leverage.canonical_leverages(np.array([1.0, -1.0]), np.array([20, 40])).tolist()
        [-1.0, 1.0]
        >>> g = leverage.canonical_leverages(np.array([0.5, 0.9, -0.2]), np.array([5, 9, 5]))
        >>> [round(float(v), 3) for v in g]
        [0.6, 1.0, -0.1]
    """
    gamma = _checks.as_array("gamma", gamma, tuple(range(1, 33)))
    if gamma.shape[-1] == 0:
        raise ValueError("gamma must hold at least one group, got shape (..., 0)")
    counts = _checks.as_array("counts", counts, tuple(range(1, 33)))
    if counts.shape not in (gamma.shape, gamma.shape[-1:]):
        want = {tuple(gamma.shape), tuple(gamma.shape[-1:])}
        raise ValueError(
            f"counts must have shape {' or '.join(map(str, sorted(want)))} (gamma's or one "
            f"per group), got {tuple(counts.shape)}"
        )
    if not jnp.issubdtype(gamma.dtype, jnp.floating):
        gamma = gamma.astype(jnp.float32)
    _checks.check_leverage("gamma", gamma)
    _checks.check_values("counts", counts, 0.0)
    return canonical_rows(gamma, counts)


@jax.jit
def canonical_rows(gamma, counts):
    """:func:`canonical_leverages` without the checks (traceable; NaN stays NaN; one
    compiled program)."""
    counts = jnp.broadcast_to(counts, gamma.shape)
    flat = jax.vmap(canonical)(
        gamma.reshape(-1, gamma.shape[-1]), counts.reshape(-1, gamma.shape[-1])
    )
    return flat.reshape(gamma.shape)


@jax.jit
def canonical_result(res: LeverageResult, g, label=None) -> LeverageResult:
    """``res`` with its leverages in the convention of :func:`canonical_leverages`
    (``g`` ``(..., n)`` the group ids of ``res``'s groups, -1 padding; traceable).

    With ``label`` ``(..., G)`` (a canonical layout's, :func:`canonical_args`), ``res``
    holds the groups in canonical order and ``g`` canonical ids: the convention is applied
    in that order (its sums do not depend on the caller's numbering), and ``gamma`` comes
    back in the caller's order (``gamma[..., i]`` for caller id ``i``).

    One compiled program (called eagerly, its dozen small operations each compiled one
    by one for every new problem size)."""
    G = res.gamma.shape[-1]
    g = jnp.asarray(g)
    counts = jnp.sum(g[..., None] == jnp.arange(G), axis=-2)  # points per group (-1: none)
    gamma = canonical_rows(res.gamma, counts).astype(res.gamma.dtype)
    # a guarded (NaN) result stays NaN, empty groups included
    gamma = jnp.where(jnp.isnan(res.gamma), jnp.nan, gamma).astype(res.gamma.dtype)
    per_point = jnp.take_along_axis(gamma, jnp.maximum(g, 0), axis=-1)
    gpt = jnp.where(g >= 0, per_point, jnp.ones((), gamma.dtype))
    if label is not None:
        gamma = jnp.take_along_axis(gamma, jnp.asarray(label), axis=-1)
    return dataclasses.replace(
        res, gamma=gamma, gamma_per_point=gpt.astype(res.gamma_per_point.dtype)
    )


def resolve_params(params, x, y, d):
    """``params`` checked and cast to ``x``'s dtype, or (``None``) the median heuristic of
    the data; returns ``(params, fitted-by-default)``."""
    dtype = jnp.result_type(x)
    if params is None:
        if not _checks.is_concrete(x, y):
            raise ValueError(
                "params=None starts from the median heuristic of concrete data; inside a "
                "jit pass params (e.g. from levjax.gp.median_heuristic outside it)"
            )
        x, y = np.asarray(x).reshape(-1, d), np.asarray(y)
        return gp.median_heuristic(x, y).astype(dtype), True
    gp.check_params(params, d)
    return params.astype(dtype), False


def canonical_args(x, y, g, G, m, grid):
    """The arguments of both compiled ascents in the canonical slot layout
    (:func:`levjax._groups.canonical_slots`): ``x`` and ``y`` in slots, the member mask,
    every point's canonical group id (-1 padding) and the candidate grid; plus ``label``,
    the caller's ids' canonical positions. ``x`` ``(..., n, d)``, ``y`` ``(..., n, p)``
    and ``g`` ``(..., n)`` may carry one leading partition axis."""
    *slotted, label = _slot_args(x, y, jnp.asarray(g, jnp.int32), G, m)
    return (*slotted, make_grid(grid, x.dtype)), label


@partial(jax.jit, static_argnums=(3, 4))
def _slot_args(x, y, g, G, m):
    """:func:`canonical_args`' layout as one compiled program per problem size."""
    slots = partial(canonical_slots, num_groups=G, m=m)
    if g.ndim == 2:
        index, mmask, label = jax.vmap(slots)(x, y, g)
        xs, ys = jax.vmap(to_slots)(x, index), jax.vmap(to_slots)(y, index)
    else:
        index, mmask, label = slots(x, y, g)
        xs, ys = to_slots(x, index), to_slots(y, index)
    per_point = jnp.take_along_axis(label, jnp.maximum(g, 0), axis=-1)
    return xs, ys, mmask, jnp.where(g >= 0, per_point, -1), label


def to_canonical(values, label):
    """Per-group ``values`` ``(..., G)`` in the caller's order -> canonical order."""
    values = jnp.asarray(values)
    out = jnp.zeros_like(values)
    if values.ndim == 1:
        return out.at[label].set(values)
    rows = jnp.arange(values.shape[0])[:, None]
    return out.at[rows, label].set(values)
