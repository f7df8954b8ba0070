"""Many partitions in one compiled call: ``vmap`` or ``lax.map`` per device, ``shard_map``
across devices."""

from __future__ import annotations

import functools
from functools import partial

import jax
import numpy as np
from jax import lax

from levjax._sharding import shard_map as _shard_map
from levjax.leverage._ascent import STATIC, optimize_core

__all__: list[str] = []


def batched_core(shared, xb, yb, mmb, gb, *, vectorize, **static):
    """``optimize_core`` over a leading partition axis (``shared`` is broadcast):
    ``vmap`` (one batched ascent) or ``lax.map`` (the partitions one after another)."""
    params, grid, jitter, ones = shared

    def one(xi, yi, mi, gi):
        return optimize_core(params, xi, yi, mi, gi, grid, jitter, ones, **static)

    if vectorize == "vmap":
        return jax.vmap(one)(xb, yb, mmb, gb)
    return lax.map(lambda a: one(*a), (xb, yb, mmb, gb))


batched_jit = jax.jit(batched_core, static_argnames=(*STATIC, "vectorize"))


@functools.lru_cache(maxsize=16)
def sharded_fn(devices: tuple, static: tuple):
    """A jitted, ``shard_map``-ped ``batched_core`` over ``devices`` (cached, so repeated
    calls with the same configuration do not recompile)."""
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as Spec

    mesh = Mesh(np.array(devices), ("partitions",))
    run = partial(batched_core, **dict(static))
    spec = Spec("partitions")

    def fn(shared, *arrays):
        shared_specs = jax.tree_util.tree_map(lambda _: Spec(), shared)
        in_specs = (shared_specs, *(spec for _ in arrays))
        return _shard_map(run, mesh, spec, in_specs)(shared, *arrays)

    return jax.jit(fn)


def global_call(run, devices, shared, arrays):
    """``run(shared, *arrays)`` over devices of several processes (``jax.distributed``).

    Every process holds the same full host arrays (it called ``optimize_partitions`` with
    the same arguments); each global array is assembled from the shards of the local
    devices only, ``shared`` is replicated, and the sharded result is gathered back to
    every process as host arrays.
    """
    from jax.experimental import multihost_utils
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as Spec

    mesh = Mesh(np.array(devices), ("partitions",))

    def put(a, spec):
        a = np.asarray(a)
        return jax.make_array_from_callback(a.shape, NamedSharding(mesh, spec), lambda i: a[i])

    shared = jax.tree_util.tree_map(lambda a: put(a, Spec()), shared)
    arrays = [put(a, Spec("partitions")) for a in arrays]
    out = run(shared, *arrays)
    return multihost_utils.process_allgather(out, tiled=True)
