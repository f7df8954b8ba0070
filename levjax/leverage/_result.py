"""What an ascent returns (:class:`LeverageResult`), in the convention that fixes what the
likelihood cannot (:func:`canonical_leverages`), and the inputs every entry point shares."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from levjax import gp
from levjax._groups import to_slots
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
    "resolve_params",
    "slot_args",
]


@flax.struct.dataclass
class LeverageResult:
    """Result of :func:`optimize` (leading partition axis ``P`` for :func:`optimize_partitions`).

    Attributes:
        gamma: ``(G,)`` optimised leverage of each group.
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
        gamma: ``(G,)`` leverages (or ``(..., G)``: the convention applies per row).
        counts: ``(G,)`` (``(..., G)``) points per group.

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
    gamma = jnp.asarray(gamma)
    counts = jnp.broadcast_to(jnp.asarray(counts), gamma.shape)
    flat = jax.vmap(canonical)(
        gamma.reshape(-1, gamma.shape[-1]), counts.reshape(-1, gamma.shape[-1])
    )
    return flat.reshape(gamma.shape)


def canonical_result(res: LeverageResult, g) -> LeverageResult:
    """``res`` with its leverages in the convention of :func:`canonical_leverages`
    (``g`` ``(..., n)`` the group ids, -1 padding)."""
    G = res.gamma.shape[-1]
    g = np.asarray(g)
    counts = (g[..., None] == np.arange(G)).sum(-2)  # points per group (-1 padding: none)
    gamma = canonical_leverages(res.gamma, counts).astype(res.gamma.dtype)
    per_point = jnp.take_along_axis(gamma, jnp.asarray(np.maximum(g, 0)), axis=-1)
    gpt = jnp.where(jnp.asarray(g) >= 0, per_point, jnp.ones((), gamma.dtype))
    return dataclasses.replace(
        res, gamma=gamma, gamma_per_point=gpt.astype(res.gamma_per_point.dtype)
    )


def resolve_params(params, x, y, d):
    dtype = jnp.result_type(x)
    if params is None:
        x, y = np.asarray(x).reshape(-1, d), np.asarray(y)
        return gp.median_heuristic(x, y).astype(dtype), True
    gp.check_params(params, d)
    return params.astype(dtype), False


def slot_args(x, y, g, index, mmask, grid):
    """The slot-layout arguments of both compiled ascents: ``x`` and ``y`` in slots, the
    member mask, the group ids in the caller's order and the candidate grid."""
    xs, ys = to_slots(x, index), to_slots(y, index)
    return xs, ys, jnp.asarray(mmask), jnp.asarray(g), make_grid(grid, x.dtype)
