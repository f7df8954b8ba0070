"""What every network learner shares (:func:`levjax.nn.train`, :mod:`levjax.expertise`):
the epoch loop, the optimiser, a batch of PRNG keys."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import optax

if TYPE_CHECKING:
    from jax import Array

__all__ = ["key_batch", "make_optimizer", "scan_epochs"]


def scan_epochs(
    update: Callable[..., Any], carry: Any, data: tuple, *, epochs: int, batch_size: int | None
) -> tuple[Any, Array]:
    """``epochs`` epochs of ``update`` as one ``lax.scan``; traceable.

    ``carry = (params, opt_state, key)``; ``data`` a tuple of ``(n, ...)`` arrays;
    ``update(params, opt_state, *batch) -> (params, opt_state, loss)``. With
    ``batch_size=None`` every epoch is one full-batch step, else the data are shuffled
    (``key``) into ``n // batch_size`` minibatches. Returns ``(carry, loss per epoch)``.
    Shared by every network learner (:func:`train`, :mod:`levjax.expertise`).
    """
    n = data[0].shape[0]

    def epoch(carry, _):
        params, state, key = carry
        if batch_size is None:
            params, state, loss = update(params, state, *data)
            return (params, state, key), loss
        key, k = jax.random.split(key)
        nb = n // batch_size
        perm = jax.random.permutation(k, n)[: nb * batch_size].reshape(nb, batch_size)

        def mb(c, idx):
            p_, s_ = c
            p_, s_, loss = update(p_, s_, *(a[idx] for a in data))
            return (p_, s_), loss

        (params, state), losses = jax.lax.scan(mb, (params, state), perm)
        return (params, state, key), jnp.mean(losses)

    return jax.lax.scan(epoch, carry, None, length=epochs)


def make_optimizer(lr, schedule: str, total_steps: int):
    """Adam at ``lr``, constant or (``schedule="cosine"``) decayed to 0 over ``total_steps``."""
    if schedule == "cosine":
        return optax.adam(optax.cosine_decay_schedule(lr, total_steps))
    return optax.adam(lr)


def key_batch(key):
    """``(keys (S, ...), batched)``: accepts one PRNG key or a non-empty batch of them
    (typed keys, or raw ``uint32`` key data); anything else is a ``ValueError``."""
    try:
        key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    except TypeError:
        raise ValueError(f"key must be a PRNG key or a batch of keys, got {key!r:.60}") from None
    typed = jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
    raw = tuple(jax.random.key_data(jax.random.key(0)).shape)
    single = key.ndim == (0 if typed else len(raw))
    if not typed and (
        key.dtype != jnp.uint32
        or key.ndim not in (len(raw), len(raw) + 1)
        or tuple(key.shape[key.ndim - len(raw) :]) != raw
    ):
        raise ValueError(
            f"key must be a PRNG key or a batch of keys (jax.random.PRNGKey: uint32 of "
            f"shape {raw}, a batch (S, {', '.join(map(str, raw))})), got {key.dtype} of "
            f"shape {key.shape}"
        )
    if typed and key.ndim > 1:
        raise ValueError(f"key must be a PRNG key or a batch of keys, got shape {key.shape}")
    if not single and key.shape[0] == 0:
        raise ValueError(f"key must hold at least one key, got an empty batch of shape {key.shape}")
    return (key[None] if single else key), not single
