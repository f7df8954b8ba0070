"""What a leverage can see: how much of a demonstrator's states the others also visit."""

from __future__ import annotations

from functools import partial
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks
from levjax._groups import integer_ids

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__ = ["support", "support_partitions"]

BLOCK = 512


@partial(jax.jit, static_argnames=("num_groups",))
def support_core(z, g, lengthscale, *, num_groups):
    """``(P, G)`` support of ``z`` ``(P, n, d)``, ``g`` ``(P, n)``: the rows of every
    partition in blocks, one ``lax.map`` over all partitions' blocks (each block compared
    with its own partition's points)."""
    zs = z / lengthscale
    P, n, d = zs.shape
    B = min(BLOCK, n)
    pad = (-n) % B
    nb = (n + pad) // B
    zp = jnp.pad(zs, ((0, 0), (0, pad), (0, 0))).reshape(P * nb, B, d)
    gb_all = jnp.pad(g, ((0, 0), (0, pad)), constant_values=-1).reshape(P * nb, B)
    part = jnp.repeat(jnp.arange(P), nb)
    sq = jnp.sum(zs**2, axis=-1)

    def block(args):
        zb, gb, p = args
        d2 = jnp.sum(zb**2, axis=1)[:, None] - 2.0 * zb @ zs[p].T + sq[p][None]
        other = (g[p][None, :] != gb[:, None]) & (g[p][None, :] >= 0)
        k = jnp.where(other, jnp.exp(-0.5 * jnp.maximum(d2, 0.0)), 0.0)
        return jnp.max(k, axis=1)

    best = jax.lax.map(block, (zp, gb_all, part)).reshape(P, nb * B)[:, :n]
    valid = g >= 0
    ids = (jnp.where(valid, g, 0) + num_groups * jnp.arange(P)[:, None]).reshape(-1)
    w = valid.reshape(-1).astype(z.dtype)
    sums = jax.ops.segment_sum(w * best.reshape(-1), ids, P * num_groups)
    counts = jax.ops.segment_sum(w, ids, P * num_groups)
    out = jnp.where(counts > 0, sums / jnp.maximum(counts, 1.0), jnp.nan)
    return out.reshape(P, num_groups)


def support(
    lengthscale: ArrayLike, x: ArrayLike, groups: ArrayLike, *, num_groups: int | None = None
) -> Array:
    r"""How much each demonstrator's states are also visited by the others, in the
    kernel's own units: for every point the largest correlation
    :math:`\exp(-\lVert (x_i - x_j) / \ell \rVert^2 / 2)` with a point of *another*
    demonstrator, averaged over the demonstrator's points.

    A leverage is identified only where other demonstrators show what should have been
    done: a demonstrator whose states nobody else visits (support near 0; e.g. one that
    tilts and crashes early) fits the leveraged GP equally well at any leverage, so its
    estimate (which starts, and stays, at +1) says nothing about its quality. Read its
    leverage together with this number.

    Args:
        lengthscale: the kernel's lengthscale (scalar or ``(d,)``), for the inputs ``x``
            as given (e.g. standardised ones with the estimate's ``params.lengthscale``).
        x: ``(n, d)`` inputs; groups: ``(n,)`` int demonstrator ids in
            ``[0, num_groups)`` (``-1``: padding, ignored).
        num_groups: ``G``; default ``max(groups) + 1``.

    Refused as :func:`support_partitions` says.

    Returns:
        ``(G,)`` support in ``[0, 1]`` (NaN for a group with no points).

    Examples:
        Two demonstrators share the interval [0, 1], a third drives far away:

        >>> import numpy as np
        >>> from levjax import leverage
        >>> x = np.concatenate([np.linspace(0, 1, 20), np.linspace(0, 1, 20) + 0.02,
        ...                     np.linspace(5, 6, 20)])[:, None]
        >>> g = np.repeat([0, 1, 2], 20)
        >>> s = np.asarray(leverage.support(0.5, x, g)); s.round(2).tolist()
        [1.0, 1.0, 0.0]
    """
    x = _checks.as_array("x", x, (2,))
    g = integer_ids("groups", groups, (x.shape[0],))
    return support_partitions(lengthscale, x[None], g[None], num_groups=num_groups)[0]


def support_partitions(
    lengthscale: ArrayLike, x: ArrayLike, groups: ArrayLike, *, num_groups: int | None = None
) -> Array:
    """:func:`support` of every partition of ``x`` ``(P, n, d)``, ``groups`` ``(P, n)``
    (one compiled call); returns ``(P, G)``.

    Refused (``ValueError``): ``x`` with NaN/inf or no points; ``groups`` of another
    shape, not integers (integral floats pass) or outside ``[0, G)`` apart from ``-1``
    (padding); ``num_groups`` not an integer >= 1; a ``lengthscale`` that is not a
    positive finite scalar or ``(d,)`` vector."""
    x = _checks.as_array("x", x, (3,))
    if x.shape[1] == 0:
        raise ValueError("x must hold at least one point, got 0")
    _checks.check_finite("x", x)
    g = integer_ids("groups", groups, tuple(x.shape[:2]))
    if num_groups is None:
        G = int(g.max()) + 1
        if G > g.shape[1] or G < 1:
            raise ValueError(
                f"groups must number the demonstrators 0..G-1 (or -1: padding), got ids in "
                f"[{g.min()}, {g.max()}] for {g.shape[1]} points"
            )
    else:
        G = _checks.check_count("num_groups", num_groups)
    if g.min() < -1 or g.max() >= G:
        raise ValueError(f"groups must lie in [0, {G}) (or -1), got [{g.min()}, {g.max()}]")
    ls = _checks.as_array("lengthscale", lengthscale, (0, 1), x.dtype)
    if ls.ndim == 1 and ls.shape[0] != x.shape[-1]:
        raise ValueError(
            f"lengthscale must be a scalar or have shape ({x.shape[-1]},), got {tuple(ls.shape)}"
        )
    if _checks.is_concrete(ls) and not bool(np.all(np.isfinite(ls) & (np.asarray(ls) > 0))):
        raise ValueError(f"lengthscale must be positive and finite, got {np.asarray(ls).tolist()}")
    ls = jnp.broadcast_to(ls, (x.shape[-1],))
    return support_core(x, jnp.asarray(g, jnp.int32), ls, num_groups=G)
