"""The reference line-search table: one ``n x n`` Cholesky per (group, candidate)."""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from levjax.leverage._problem import Problem, full_lml

__all__: list[str] = []


def naive_table(prob: Problem, gamma_groups, cand, first_group=0):
    """``(R, K)`` LML with group ``first_group + r`` set to ``cand[r, k]``, one full
    factorisation each, mapped sequentially (``R = G`` and ``first_group = 0`` for the
    whole table)."""
    R, K = cand.shape
    gi = first_group + jnp.repeat(jnp.arange(R), K)

    def one(args):
        g, v = args
        return full_lml(prob, gamma_groups.at[g].set(v))

    table = lax.map(one, (gi, cand.reshape(-1))).reshape(R, K)
    valid = lax.dynamic_slice_in_dim(jnp.any(prob.member_mask, axis=1), first_group, R)
    return jnp.where(valid[:, None], table, -jnp.inf)
