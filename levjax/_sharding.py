"""``shard_map`` over one leading axis, shared by the leverage ascent (partitions) and the
simulator (rollouts)."""

from __future__ import annotations

import jax

__all__: list[str] = []


def shard_map(fn, mesh, spec):
    """``shard_map`` without the replication check (the per-shard work is a plain vmap;
    while-loop carries start unvarying, which that check rejects)."""
    sm = getattr(jax, "shard_map", None)
    if sm is not None:
        return sm(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    from jax.experimental.shard_map import shard_map as sm_old  # older JAX

    return sm_old(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_rep=False)
