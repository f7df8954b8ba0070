"""A fusion barrier that XLA's CPU compiler keeps.

XLA fuses elementwise producers into their consumers, and where a consumer broadcasts
or gathers, the producer is re-evaluated inside it: the ``2n`` cosines of a leveraged
Gram matrix end up evaluated ``n²`` times in the ``n x n`` loop, and a rollout step's
dynamics are recomputed inside each of its consumers. ``lax.optimization_barrier`` is
removed before fusion on CPU, a sort is never fused, so
:func:`materialize` sorts its arrays by a constant key: the permutation is the identity,
the values are untouched (bit for bit, gradients included), and they are computed once.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

__all__: list[str] = []


def materialize(*arrays):
    """``arrays`` (equal shapes, any rank) unchanged, computed once: a fusion barrier."""
    shape = jnp.shape(arrays[0])
    flat = [jnp.reshape(a, shape + (1,)) if len(shape) == 0 else a for a in arrays]
    key = lax.broadcasted_iota(jnp.int32, jnp.shape(flat[0]), len(jnp.shape(flat[0])) - 1)
    out = lax.sort((key, *flat), dimension=-1, num_keys=1, is_stable=True)[1:]
    out = [jnp.reshape(o, shape) for o in out]
    return out[0] if len(out) == 1 else tuple(out)
