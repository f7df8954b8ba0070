"""Many partitions in one compiled call: ``vmap`` or ``lax.map`` per device, ``shard_map``
across devices."""

from __future__ import annotations

import functools
from functools import partial

import jax
import numpy as np
from jax import lax

from levjax._sharding import shard_map as _shard_map
from levjax.leverage._ascent import _STATIC, _optimize_core

__all__: list[str] = []


def _batched_core(shared, xb, yb, mmb, gb, *, vectorize, **static):
    """``_optimize_core`` over a leading partition axis (``shared`` is broadcast):
    ``vmap`` (one batched ascent) or ``lax.map`` (the partitions one after another)."""
    params, grid, jitter, ones = shared

    def one(xi, yi, mi, gi):
        return _optimize_core(params, xi, yi, mi, gi, grid, jitter, ones, **static)

    if vectorize == "vmap":
        return jax.vmap(one)(xb, yb, mmb, gb)
    return lax.map(lambda a: one(*a), (xb, yb, mmb, gb))


_batched_impl = jax.jit(_batched_core, static_argnames=(*_STATIC, "vectorize"))


@functools.lru_cache(maxsize=16)
def _sharded_fn(devices: tuple, static: tuple):
    """A jitted, ``shard_map``-ped ``_batched_core`` over ``devices`` (cached, so repeated
    calls with the same configuration do not recompile)."""
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as Spec

    mesh = Mesh(np.array(devices), ("partitions",))
    run = partial(_batched_core, **dict(static))
    spec = Spec("partitions")

    def fn(shared, *arrays):
        return _shard_map(partial(run, shared), mesh, spec)(*arrays)

    return jax.jit(fn)
