"""What the policies share: input rows, standardised training data, ensembles."""

from __future__ import annotations

from functools import lru_cache

import jax
import jax.numpy as jnp

from levjax import _checks, nn
from levjax.preprocessing import standardize

__all__ = ["apply_mlp_ensemble", "ensemble", "prepare", "rows"]


def rows(x, features: int | None = None):
    """``(F,) -> ((1, F), True)``, ``(B, F) -> ((B, F), False)``; with ``features`` the
    policy's ``F``, any other shape is a ``ValueError`` (a static check, so also inside a
    rollout's ``jit``), never a broadcast against the policy's statistics."""
    x = x if isinstance(x, jax.Array) else _checks.as_array("features", x, (1, 2))
    if x.ndim not in (1, 2) or (features is not None and x.shape[-1] != features):
        want = f"({features},) or (B, {features})" if features is not None else "(F,) or (B, F)"
        raise ValueError(f"features must have shape {want}, got {tuple(x.shape)}")
    return (x[None], True) if x.ndim == 1 else (x, False)


def prepare(x, y, gamma=None):
    x, y, gamma, _ = _checks.training_data(x, y, gamma)
    z, scaler = standardize(x, x.dtype)
    return z, y, gamma, scaler


@lru_cache(maxsize=64)
def ensemble(policy_fn):
    """The ensemble of ``K`` policies stacked on a leading axis: ``ensemble(policy_fn)
    (stacked_params, features)`` is the mean of the members' outputs (for headings
    ``(cos θ, sin θ)``, whose angle is all a rollout uses, the circular mean direction).

    The same ``policy_fn`` always gives the same function (cached), so rollouts of an
    ensemble compile once.

    Examples:
        >>> import jax, jax.numpy as jnp
        >>> from levjax import baselines, nn
        >>> x = jnp.linspace(-1, 1, 32)[:, None]
        >>> y = jnp.concatenate([jnp.cos(x), jnp.sin(x)], 1)
        >>> keys = jax.random.split(jax.random.PRNGKey(0), 5)  # 5 initialisations
        >>> nets, _ = nn.train(keys, x, y, hidden=(8,), epochs=20)
        >>> mean = baselines.ensemble(nn.apply_mlp)(nets, x)
        >>> each = jax.vmap(nn.apply_mlp, (0, None))(nets, x)
        >>> mean.shape, bool(jnp.allclose(mean, each.mean(0)))
        ((32, 2), True)
    """

    def mean_policy(stacked, features, **kwargs):
        _checks.stack_size("ensemble: the stacked policy parameters", stacked)
        return jnp.mean(jax.vmap(lambda p: policy_fn(p, features, **kwargs))(stacked), axis=0)

    return mean_policy


def apply_mlp_ensemble(params, features):
    """The policy of the ensemble learners (``leveraged_dnn_ensemble``,
    ``leveraged_dnn_distilled_ensemble``): the mean output of the networks stacked on
    the leading axis of ``params`` (:func:`ensemble` of :func:`levjax.nn.apply_mlp`),
    ``(F,) -> (p,)``, ``(B, F) -> (B, p)``.

    Examples:
        >>> import jax, jax.numpy as jnp
        >>> from levjax import baselines
        >>> x = jnp.linspace(-1, 1, 32)[:, None]
        >>> y = jnp.concatenate([jnp.cos(x), jnp.sin(x)], 1)
        >>> fn, nets = baselines.make_policy("leveraged_dnn_ensemble", x, y, jnp.ones(32),
        ...     members=3, hidden=(8,), epochs=20)
        >>> fn is baselines.apply_mlp_ensemble, fn(nets, x).shape, fn(nets, x[0]).shape
        (True, (32, 2), (2,))
    """
    return ensemble(nn.apply_mlp)(params, features)
