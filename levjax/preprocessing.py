"""The input standardisation every policy shares.

A policy stores the :class:`Standardizer` of its training inputs and applies it to raw
features before its learner sees them, so ``policy_fn(params, features)`` always takes the
simulator's (or your) raw features.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Standardizer", "input_stats", "standardize"]


def input_stats(x):
    """Per-feature mean and standard deviation of ``x`` ``(n, d)`` as float64 NumPy
    arrays (a constant feature gets std 1, so standardising never divides by zero)."""
    xn = np.asarray(x, np.float64)
    mean = xn.mean(0)
    std = xn.std(0)
    return mean, np.where(std > 1e-12 * np.maximum(1.0, np.abs(mean)), std, 1.0)


@flax.struct.dataclass
class Standardizer:
    """``x -> (x - mean) / std``, feature by feature (a pytree: it batches and jits).

    Attributes:
        mean: ``(d,)`` (or ``(S, d)`` for a batch of policies) training-input means.
        std: ``(d,)`` standard deviations (1 for a constant feature).

    Examples:
        >>> import numpy as np
        >>> from levjax.preprocessing import Standardizer
        >>> scaler = Standardizer.fit(np.array([[0.0, 5.0], [2.0, 5.0]]))
        >>> scaler(np.array([[1.0, 5.0], [3.0, 6.0]])).tolist()
        [[0.0, 0.0], [2.0, 1.0]]
    """

    mean: jax.Array
    std: jax.Array

    @classmethod
    def fit(cls, x, dtype=jnp.float32) -> Standardizer:
        """Statistics of ``x`` ``(n, d)`` (computed in float64, stored as ``dtype``)."""
        mean, std = input_stats(x)
        return cls(jnp.asarray(mean, dtype), jnp.asarray(std, dtype))

    def __call__(self, x):
        """Standardised ``x`` ``(..., d)``; traceable."""
        return (x - self.mean) / self.std


def standardize(x, dtype):
    """``(z, scaler)``: ``x`` standardised with :func:`input_stats` (the arithmetic in
    float64, ``z`` returned as a ``dtype`` array) and the :class:`Standardizer` used."""
    mean, std = input_stats(x)
    z = (np.asarray(x, np.float64) - mean) / std
    return jnp.asarray(z, dtype), Standardizer(jnp.asarray(mean, dtype), jnp.asarray(std, dtype))
