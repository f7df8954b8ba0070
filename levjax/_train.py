"""The epoch loop every network learner shares (:func:`levjax.nn.train`,
:mod:`levjax.expertise`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["scan_epochs"]


def scan_epochs(update, carry, data, *, epochs: int, batch_size: int | None):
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
