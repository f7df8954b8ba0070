"""``shard_map`` over one leading axis, shared by the leverage ascent (partitions) and the
simulator (rollouts)."""

from __future__ import annotations

import jax

__all__: list[str] = []


def shard_map(fn, mesh, spec, in_specs=None):
    """``shard_map`` without the replication check (the per-shard work is a plain vmap;
    while-loop carries start unvarying, which that check rejects).

    ``spec`` is the output's spec and, unless ``in_specs`` says otherwise, every input's.
    Arrays the shards share go in as arguments with a replicated spec, never closed over:
    a global array closed over inside the manual region carries its own (automatic) mesh,
    which current JAX refuses to index there.
    """
    ins = spec if in_specs is None else in_specs
    sm = getattr(jax, "shard_map", None)
    if sm is not None:
        return sm(fn, mesh=mesh, in_specs=ins, out_specs=spec, check_vma=False)
    from jax.experimental.shard_map import shard_map as sm_old  # older JAX

    return sm_old(fn, mesh=mesh, in_specs=ins, out_specs=spec, check_rep=False)
