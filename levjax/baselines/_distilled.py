"""The leveraged GP's network: a network taught by the leveraged GP (see
:func:`distilled_dnn_policy`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import jax
import numpy as np

from levjax import _checks, gp, nn
from levjax.baselines._gp import (
    FeatureGPPolicy,
    GPPolicy,
    apply_feature_gp,
    apply_gp,
    leveraged_gp_policy,
)
from levjax.preprocessing import subsample

if TYPE_CHECKING:
    from jax.typing import ArrayLike

__all__ = ["distillation_teacher", "distilled_dnn_policy"]


def distillation_teacher(
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike,
    *,
    teacher_points: int = 4000,
    teacher_params: gp.GPParams | None = None,
    teacher_steps: int | None = None,
    groups: ArrayLike | None = None,
) -> GPPolicy:
    """The teacher :func:`distilled_dnn_policy` fits when it is given none: the leveraged
    GP policy on at most ``teacher_points`` of the demonstrations, evenly spread over them
    (and over the demonstrators ``groups``), with ``teacher_params`` or hyperparameters
    fitted there (:data:`~levjax.baselines.FIT_DEFAULTS`, ``teacher_steps`` steps).

    Examples:
        >>> import jax.numpy as jnp
        >>> from levjax import baselines
        >>> x = jnp.linspace(-1.0, 1.0, 60)[:, None]
        >>> y = jnp.concatenate([jnp.cos(x), jnp.sin(x)], axis=1)
        >>> t = baselines.distillation_teacher(x, y, jnp.ones(60), teacher_points=20,
        ...                                    teacher_steps=20)
        >>> t.posterior.x.shape, baselines.apply_gp(t, x).shape
        ((20, 1), (60, 2))
    """
    x, y, gamma, _ = _checks.training_data(x, y, gamma)
    teacher_points = _checks.check_count("teacher_points", teacher_points)
    n = x.shape[0]
    if groups is not None and np.shape(groups) != (n,):
        raise ValueError(f"groups must be ({n},) (one id per point), got {np.shape(groups)}")
    fit = {} if teacher_steps is None else {"steps": teacher_steps}
    idx = subsample(n, min(teacher_points, n), groups)
    return leveraged_gp_policy(x[idx], y[idx], gamma[idx], params=teacher_params, **fit)


def distilled_dnn_policy(
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike,
    *,
    key: ArrayLike,
    teacher_points: int = 4000,
    teacher_params: gp.GPParams | None = None,
    teacher_steps: int | None = None,
    teacher: Any = None,
    copies: int = 1,
    radius: float | None = None,
    groups: ArrayLike | None = None,
    **train_options: Any,
) -> nn.MLPPolicy:
    r"""The leveraged network levjax recommends: an MLP taught by the leveraged GP.

    1. **The teacher** (:func:`distillation_teacher`): the leveraged GP policy
       (:func:`leveraged_gp_policy`, posterior mean at :math:`\gamma^* = 1`) on at most
       ``teacher_points`` of the demonstrations,
       evenly spread over them (and over the demonstrators, with ``groups``), with
       ``teacher_params`` or hyperparameters fitted on them.
    2. **The pupil**: an MLP trained (:func:`levjax.nn.distill`) on the teacher's actions
       at every demonstrated state and at ``copies`` Gaussian perturbations of each: by
       default every feature perturbed by one of the teacher's own per-feature
       lengthscales (so a perturbation lies about ``sqrt(d)`` lengthscales away), with
       ``radius`` scaled to lie about ``radius`` lengthscales away in any dimension
       ``d``.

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
        teacher: a trained leveraged GP policy to teach the network instead of one
            fitted here (then ``teacher_points``, ``teacher_params`` and ``teacher_steps``
            are unused): the exact one (what ``make_policy("leveraged_gp", ...)`` returns
            second, e.g. the leveraged GP a pipeline already trained and scored) or the
            random-feature one (``make_policy("leveraged_gp_rf", ...)``: a teacher of
            every demonstration, whatever their number).
        copies: perturbed copies of every state (an integer >= 0).
        radius: the perturbations' root-mean-square distance from their state, in the
            teacher's lengthscales (finite, > 0; default ``sqrt(d)``: one lengthscale per
            feature).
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
    n = x.shape[0]
    if groups is not None and np.shape(groups) != (n,):
        raise ValueError(f"groups must be ({n},) (one id per point), got {np.shape(groups)}")
    if radius is not None:
        radius = _checks.check_real("radius", radius, 0.0, lo_open=True)
    if teacher is None:
        teacher = distillation_teacher(
            x,
            y,
            gamma,
            teacher_points=teacher_points,
            teacher_params=teacher_params,
            teacher_steps=teacher_steps,
            groups=groups,
        )
    elif not isinstance(teacher, (GPPolicy, FeatureGPPolicy)):
        raise ValueError(
            "teacher must be a leveraged GP policy (make_policy('leveraged_gp', ...) or "
            f"make_policy('leveraged_gp_rf', ...)), got {type(teacher).__name__}"
        )
    apply = apply_gp if isinstance(teacher, GPPolicy) else apply_feature_gp
    width = teacher.scaler.mean.shape[-1]
    if width != x.shape[1]:
        raise ValueError(f"teacher takes {width} features, the data has {x.shape[1]}")
    lengthscale = np.asarray(teacher.posterior.params.lengthscale) * np.asarray(teacher.scaler.std)
    scale = lengthscale if radius is None else lengthscale * radius / np.sqrt(x.shape[1])
    policy, _ = nn.distill(
        key, apply, teacher, x, scale, copies=copies, groups=groups, **train_options
    )
    return jax.block_until_ready(policy)
