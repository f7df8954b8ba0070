"""The leveraged GP's network: a network taught by the leveraged GP (see
:func:`distilled_dnn_policy`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import jax
import numpy as np

from levjax import _checks, gp, nn
from levjax.baselines._gp import apply_gp, leveraged_gp_policy
from levjax.preprocessing import subsample

if TYPE_CHECKING:
    from jax.typing import ArrayLike

__all__ = ["distilled_dnn_policy"]


def distilled_dnn_policy(
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike,
    *,
    key: ArrayLike,
    teacher_points: int = 4000,
    teacher_params: gp.GPParams | None = None,
    teacher_steps: int | None = None,
    copies: int = 1,
    groups: ArrayLike | None = None,
    **train_options: Any,
) -> nn.MLPPolicy:
    r"""The leveraged network levjax recommends: an MLP taught by the leveraged GP.

    1. **The teacher**: the leveraged GP policy (:func:`leveraged_gp_policy`, posterior
       mean at :math:`\gamma^* = 1`) on at most ``teacher_points`` of the demonstrations,
       evenly spread over them (and over the demonstrators, with ``groups``), with
       ``teacher_params`` or hyperparameters fitted on them.
    2. **The pupil**: an MLP trained (:func:`levjax.nn.distill`) on the teacher's actions
       at every demonstrated state and at ``copies`` perturbations of each, drawn with
       the teacher's own (per-feature) lengthscale.

    Why: a network fitted to the demonstrations themselves (eq. 10, or behaviour cloning
    weighted by the leverages) is pinned only at the demonstrated states; between and
    just beyond them, where a closed loop soon drives it, each initialisation extrapolates
    its own way, and at paper scale some of them collide where the leveraged GP on the
    same leverages never does (docs/diagnosis.md). The teacher's actions on the cloud
    pin the network there to the leveraged GP's smooth interpolation, which already
    discounts the demonstrators of low leverage.

    Args:
        x: ``(n, d)`` raw features; y: ``(n, p)`` actions; gamma: ``(n,)`` leverages.
        key: a PRNG key or a batch of them (one network each; the teacher and the cloud
            are the same for all of them).
        teacher_points: the teacher's training points at most (an integer >= 1; the
            exact leveraged GP costs ``O(m^3)`` in them).
        teacher_params: the teacher's hyperparameters for its standardised inputs
            (default: fitted, :data:`levjax.baselines.FIT_DEFAULTS`).
        teacher_steps: the steps of that fit (default: :data:`~levjax.baselines.FIT_DEFAULTS`'s).
        copies: perturbed copies of every state (an integer >= 0).
        groups: ``(n,)`` demonstrator ids: the teacher's points are spread over them, and
            :func:`levjax.nn.train`'s ``holdout`` holds whole demonstrators out.
        train_options: :func:`levjax.nn.train`'s network options (``hidden``,
            ``epochs``, ``learning_rate``, ``batch_size``, ``holdout``, ...).

    Returns:
        an :class:`levjax.nn.MLPPolicy` (a batch of them for a batch of keys), applied by
        :func:`levjax.nn.apply_mlp` like every network.

    Examples:
        >>> import jax, jax.numpy as jnp
        >>> from levjax import baselines, nn
        >>> x = jnp.linspace(-1.0, 1.0, 60)[:, None]
        >>> y = jnp.concatenate([jnp.cos(x), jnp.sin(x)], axis=1)
        >>> gamma = jnp.where(jnp.arange(60) < 45, 1.0, -1.0)  # the last 15 reversed
        >>> net = baselines.distilled_dnn_policy(x, gamma[:, None] * y, gamma,
        ...     key=jax.random.PRNGKey(0), hidden=(16,), epochs=1000, teacher_steps=50)
        >>> bool(jnp.allclose(nn.apply_mlp(net, x[:5]), y[:5], atol=0.05))
        True
    """
    if gamma is None:
        raise ValueError("gamma is required for the distilled leveraged network")
    x, y, gamma, _ = _checks.training_data(x, y, gamma)
    teacher_points = _checks.check_count("teacher_points", teacher_points)
    n = x.shape[0]
    if groups is not None and np.shape(groups) != (n,):
        raise ValueError(f"groups must be ({n},) (one id per point), got {np.shape(groups)}")
    fit = {} if teacher_steps is None else {"steps": teacher_steps}
    idx = subsample(n, min(teacher_points, n), groups)
    teacher = leveraged_gp_policy(x[idx], y[idx], gamma[idx], params=teacher_params, **fit)
    scale = np.asarray(teacher.posterior.params.lengthscale) * np.asarray(teacher.scaler.std)
    policy, _ = nn.distill(
        key, apply_gp, teacher, x, scale, copies=copies, groups=groups, **train_options
    )
    return jax.block_until_ready(policy)
