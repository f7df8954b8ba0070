"""What ILEED and DWBC share: the Gaussian heading policy, checks, results."""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks, _trees
from levjax.nn import MLPPolicy

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__ = ["ACTIONS", "DWBC_ALPHA", "DWBC_ETA", "angle_log_density", "box_log_density"]

#: The authors' defaults of DWBC's loss weights (α, η).
DWBC_ALPHA, DWBC_ETA = 7.5, 0.5

_LOG_UNIFORM = float(-np.log(np.pi))  # u(θ) = 1/π on [-π/2, π/2]
_LOG_STD_RANGE = (-5.0, 2.0)


def angle_log_density(theta: ArrayLike, mu: ArrayLike, log_std: ArrayLike) -> Array:
    """``log N(θ; μ, s²)`` with the difference wrapped to ``(-π, π]`` and ``log s`` clipped
    to ``[-5, 2]`` (the Gaussian heading policy of both learners)."""
    ls = jnp.clip(log_std, *_LOG_STD_RANGE)
    d = jnp.arctan2(jnp.sin(theta - mu), jnp.cos(theta - mu))
    return -0.5 * (d / jnp.exp(ls)) ** 2 - ls - 0.5 * jnp.log(2 * jnp.pi)


def _heading(out):
    return jnp.arctan2(out[..., 1], out[..., 0])


def box_log_density(a: ArrayLike, mu: ArrayLike, log_std: ArrayLike) -> Array:
    """``Σ_j log N(a_j; μ_j, s²)`` over the action's dimensions, ``log s`` clipped to
    ``[-5, 2]`` (the Gaussian policy of both learners for ``actions="box"``)."""
    ls = jnp.clip(log_std, *_LOG_STD_RANGE)
    z = (a - mu) / jnp.exp(ls)
    return jnp.sum(-0.5 * z**2 - ls - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


#: the action models: ``"heading"``: ``y = (cos θ, sin θ)``, the policy a Gaussian on the
#: angle, the "random" action uniform on [-π/2, π/2]; ``"box"``: ``y`` in ``[-1, 1]^p``
#: (e.g. Gymnasium's continuous control), a diagonal Gaussian, uniform on the box
ACTIONS = ("heading", "box")


def action_targets(y, actions: str):
    """What the likelihood is of: the angle ``(n,)``, or the action itself ``(n, p)``."""
    return _heading(y) if actions == "heading" else y


def policy_out(y_dim: int, actions: str) -> int:
    return 2 if actions == "heading" else y_dim


def log_policy(out, target, log_std, actions: str):
    """``(log π(a | s), μ)`` of the network output ``out``."""
    if actions == "heading":
        return angle_log_density(target, _heading(out), log_std)
    return box_log_density(target, out, log_std)


def log_uniform(y_dim: int, actions: str) -> float:
    return _LOG_UNIFORM if actions == "heading" else float(-y_dim * np.log(2.0))


def masked_mean(v, w):
    return jnp.sum(v * w) / jnp.maximum(jnp.sum(w), 1.0)


def check_common(x, y, epochs, learning_rate, batch_size, hidden, schedule, actions="heading"):
    if schedule not in ("constant", "cosine"):
        raise ValueError(f"schedule must be 'constant' or 'cosine', got {schedule!r}")
    if actions not in ACTIONS:
        raise ValueError(f"actions must be one of {ACTIONS}, got {actions!r}")
    x, y, _, _ = _checks.training_data(x, y)
    if actions == "heading" and y.shape[1] != 2:
        raise ValueError(f"y must have 2 columns (cos θ, sin θ), got shape {tuple(y.shape)}")
    if actions == "box" and float(jnp.max(jnp.abs(y))) > 1.0:
        raise ValueError(
            "actions='box' needs y in [-1, 1] (the uniform 'random' action lives on that "
            f"box), got max |y| = {float(jnp.max(jnp.abs(y))):.3g}: rescale the actions"
        )
    hidden = _checks.check_widths("hidden", hidden)
    _checks.check_count("epochs", epochs)
    _checks.check_real("learning_rate", learning_rate, 0.0, lo_open=True)
    n = x.shape[0]
    if batch_size is not None:
        batch_size = _checks.check_count("batch_size", batch_size)
        if batch_size > n:
            raise ValueError(
                f"batch_size must be in [1, {n}] (the number of points), got {batch_size}"
            )
    return x, y, hidden, batch_size


def check_fit(cls_name: str, params, loss, learning_rate) -> None:
    """Refuse a fit that diverged: NaN or inf parameters for some key (per seed)."""
    leaves = [np.asarray(a) for a in jax.tree_util.tree_leaves(params)]
    bad = np.zeros(leaves[0].shape[0], bool)
    for a in leaves:
        bad |= ~np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1)
    if bad.any():
        raise ValueError(
            f"{cls_name} diverged: the parameters hold NaN or inf for seed(s) "
            f"{np.flatnonzero(bad).tolist()}; lower learning_rate (got {learning_rate:g}) "
            "or check the data's scale"
        )


# --------------------------------------------------------------------------------------
# ILEED
# --------------------------------------------------------------------------------------


def count_steps(n, epochs, batch_size):
    return epochs * (1 if batch_size is None else n // batch_size)


STATIC = ("hidden", "epochs", "batch_size", "dtype", "schedule", "actions")


def finish_result(cls, batched, keys, scaler, hidden, policy_params, **fields):
    S = keys.shape[0]
    d = scaler.mean.shape[-1]
    sc = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (S, d)), scaler)
    out = cls(MLPPolicy(policy_params, sc, hidden), **fields)
    return out if batched else _trees.index(out, 0)


# --------------------------------------------------------------------------------------
# DWBC
# --------------------------------------------------------------------------------------
