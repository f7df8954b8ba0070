"""Pytree slicing as one compiled program per tree (its structure and shapes), not one
eager operation per leaf: outside ``jit`` every eager operation compiles a small program
of its own (on a 2-core CPU ~20-30 ms each, below what the persistent compilation cache
keeps), and a policy, a training history or a batch of scenarios has tens of leaves."""

from __future__ import annotations

import functools
from typing import Any

import jax

__all__ = ["index", "rows", "split_leading"]


@functools.partial(jax.jit, static_argnums=1)
def index(tree: Any, i: int) -> Any:
    """Every leaf's entry ``i`` of its leading axis (``a[i]``).

    Examples:
        >>> import jax.numpy as jnp
        >>> from levjax import _trees
        >>> _trees.index({"a": jnp.arange(6).reshape(3, 2), "b": jnp.arange(3)}, 1)
        {'a': Array([2, 3], dtype=int32), 'b': Array(1, dtype=int32)}
    """
    return jax.tree_util.tree_map(lambda a: a[i], tree)


@jax.jit
def rows(tree: Any, idx: jax.Array) -> Any:
    """Every leaf's rows ``idx`` of its leading axis (``a[idx]``, ``idx`` an integer array).

    Examples:
        >>> import jax.numpy as jnp
        >>> from levjax import _trees
        >>> _trees.rows((jnp.arange(4), jnp.arange(8).reshape(4, 2)), jnp.array([3, 0]))
        (Array([3, 0], dtype=int32), Array([[6, 7],
               [0, 1]], dtype=int32))
    """
    return jax.tree_util.tree_map(lambda a: a[idx], tree)


@functools.partial(jax.jit, static_argnums=1)
def split_leading(tree: Any, shape: tuple) -> Any:
    """Every leaf's leading axis reshaped to ``shape`` (``a.reshape(shape + a.shape[1:])``).

    Examples:
        >>> import jax.numpy as jnp
        >>> from levjax import _trees
        >>> _trees.split_leading({"w": jnp.arange(6)}, (2, 3))["w"].shape
        (2, 3)
    """
    return jax.tree_util.tree_map(lambda a: a.reshape(tuple(shape) + a.shape[1:]), tree)
