"""The network and its costs: :class:`MLP`, :class:`MLPPolicy`, eq. 10 and its variants."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import flax.linen as fnn
import flax.struct
import jax
import jax.numpy as jnp

from levjax import _checks
from levjax.kernels import leverage_factor
from levjax.preprocessing import Standardizer

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike, DTypeLike

__all__ = [
    "MLP",
    "MLPPolicy",
    "OBJECTIVES",
    "apply_mlp",
    "init_mlp",
    "leveraged_heads_loss",
    "leveraged_loss",
    "weight_norm",
    "weighted_bc_loss",
]


class MLP(fnn.Module):
    """Fully connected network: ``tanh`` hidden layers, a linear output of size ``out``."""

    hidden: Sequence[int] = (256, 256)
    out: int = 2

    @fnn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = jnp.tanh(fnn.Dense(width)(x))
        return fnn.Dense(self.out)(x)


@flax.struct.dataclass
class MLPPolicy:
    """A trained network with the input standardisation it was trained with.

    Attributes:
        params: flax parameters of :class:`MLP`.
        scaler: the :class:`levjax.preprocessing.Standardizer` of the training inputs;
            the network sees ``scaler(x)``.
        hidden: static tuple of hidden widths.
        heads: static; ``1`` for a network whose output is the policy, ``2`` for one
            trained with ``objective="heads"`` (outputs ``[h₁, h₂]``; the policy is
            ``h₂``, the leverage ``+1`` head).
    """

    params: dict
    scaler: Standardizer
    hidden: tuple = flax.struct.field(pytree_node=False, default=(256, 256))
    heads: int = flax.struct.field(pytree_node=False, default=1)


def apply_mlp(
    policy: MLPPolicy, x: ArrayLike, key: ArrayLike | None = None, step: ArrayLike | None = None
) -> Array:
    """The policy's action for raw inputs ``x`` ``(..., d)`` -> ``(..., p)`` (the
    network's output, or its ``γ = 1`` head when ``policy.heads == 2``); jit/vmap-safe
    (``key`` and ``step`` are accepted and ignored). ``x`` must end in the policy's
    ``d`` features, and ``heads`` (1 or 2) must divide the network's outputs: otherwise a
    ``ValueError`` (never a silently broadcast input or a narrower action)."""
    heads, outs = policy.heads, out_dim(policy.params)
    if heads not in (1, 2) or outs % heads:
        raise ValueError(
            f"policy.heads must be 1 or 2 and divide the network's {outs} outputs, got {heads!r}"
        )
    d = jnp.shape(policy.scaler.mean)[-1]
    if jnp.ndim(x) < 1 or jnp.shape(x)[-1] != d:
        raise ValueError(f"x must have shape (..., {d}) (the policy's inputs), got {jnp.shape(x)}")
    z = policy.scaler(x)
    out = MLP(tuple(policy.hidden), outs).apply(
        {"params": policy.params}, z.astype(policy.scaler.mean.dtype)
    )
    # the policy is the last head (the only one, or the γ = +1 head of objective="heads")
    return out[..., -(outs // heads) :]


def out_dim(params) -> int:
    last = params[f"Dense_{len(params) - 1}"]["bias"]
    return int(last.shape[-1])


def weight_norm(params: Any) -> jax.Array:
    """``‖W‖²``: the sum of squares of every ``kernel`` leaf (biases excluded); a bare
    array (e.g. the weights of a user's own linear model) counts as one kernel."""
    leaves = jax.tree_util.tree_flatten_with_path(params)[0]

    def name(path):
        return getattr(path[-1], "key", getattr(path[-1], "name", None)) if path else "kernel"

    sq = [jnp.sum(leaf**2) for path, leaf in leaves if name(path) == "kernel"]
    return sum(sq) if sq else jnp.zeros(())


def leveraged_loss(
    apply_fn: Callable,
    params: Any,
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike,
    *,
    weight_decay: float = 0.0,
    weights: ArrayLike | None = None,
) -> Array:
    r"""The leveraged cost (eq. 10).

    .. math::

        L(\theta) = \frac{1}{n}\sum_i |\gamma_i|\,\lVert f_\theta(x_i) - \gamma_i y_i\rVert^2
            + \lambda \sum_{\text{layers}} \lVert W_\ell \rVert_F^2

    Args:
        apply_fn: ``apply_fn(params, x) -> (n, p)``.
        params: the network parameters (a pytree; ``kernel`` leaves are penalised).
        x: ``(n, d)`` inputs; y: ``(n, p)`` outputs; gamma: ``(n,)`` leverages.
        weight_decay: ``λ``.
        weights: optional ``(n,)`` 0/1 mask (minibatch padding); ``n`` then counts the
            real points only.

    Returns:
        Scalar loss.

    Shapes are checked (``ValueError``): ``apply_fn`` must return ``y``'s shape
    ``(n, p)``, ``gamma`` and ``weights`` be ``(n,)``.
    """
    pred = apply_fn(params, x)
    gamma = _loss_inputs(pred, y, gamma, weights, jnp.shape(y))
    err = jnp.sum((pred - gamma[:, None] * y) ** 2, axis=-1)
    w = jnp.abs(gamma)
    if weights is None:
        data = jnp.mean(w * err)
    else:
        data = jnp.sum(weights * w * err) / jnp.maximum(jnp.sum(weights), 1.0)
    return data + weight_decay * weight_norm(params)


def leveraged_heads_loss(
    apply_fn: Callable,
    params: Any,
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike,
    *,
    weight_decay: float = 0.0,
    weights: ArrayLike | None = None,
) -> Array:
    r"""The leveraged kernel's structure as a network cost (``objective="heads"``).

    A leveraged GP models a demonstrator of leverage :math:`\gamma` as
    :math:`u(\gamma)^\top [h_1(x), h_2(x)]` with two independent latent functions and
    :math:`u(\gamma) = (\cos\frac{\pi\gamma}{2}, \sin\frac{\pi\gamma}{2})`
    (:func:`levjax.kernels.leverage_factor`; identity 1): the policy is :math:`h_2`
    (:math:`\gamma = 1`), a demonstrator at 0 is explained by :math:`h_1` alone and one at
    -1 by :math:`-h_2`. The network outputs both heads from one trunk (the deep
    counterpart of the random-feature model :math:`u(\gamma) \otimes \phi(x)`):

    .. math::

        L(\theta) = \frac{1}{n}\sum_i \lVert \cos\tfrac{\pi\gamma_i}{2}\, h_1(x_i)
            + \sin\tfrac{\pi\gamma_i}{2}\, h_2(x_i) - y_i \rVert^2
            + \lambda \sum_{\text{layers}} \lVert W_\ell \rVert_F^2

    Unlike eq. 10 (:func:`leveraged_loss`), which fits :math:`f(x) \approx \gamma y`, a
    demonstrator at :math:`0 < \gamma < 1` does not pull the policy towards a shrunken
    action :math:`\gamma y`: what the good head does not explain goes to :math:`h_1`.

    Args:
        apply_fn: ``apply_fn(params, x) -> (n, 2 p)``: ``[h₁, h₂]``.
        params, x, y, gamma, weight_decay, weights: as for :func:`leveraged_loss`.

    Returns:
        Scalar loss.

    Examples:
        A sluggish demonstrator (half the good action, γ = 0.5) leaves the good head
        alone where both heads can explain it:

        >>> import jax.numpy as jnp
        >>> from levjax import nn
        >>> y = jnp.array([[1.0, 0.0], [0.5, 0.0]])
        >>> gamma = jnp.array([1.0, 0.5])
        >>> c = jnp.cos(jnp.pi / 4)
        >>> heads = jnp.array([[9.0, 9.0, 1.0, 0.0], [(0.5 - c) / c, 0.0, 1.0, 0.0]])
        >>> float(nn.leveraged_heads_loss(lambda p, x: heads, None, None, y, gamma)) < 1e-12
        True
    """
    out = apply_fn(params, x)
    p = jnp.shape(y)[-1]
    gamma = _loss_inputs(out, y, gamma, weights, jnp.shape(y)[:-1] + (2 * p,))
    u = leverage_factor(gamma)
    pred = u[:, :1] * out[:, :p] + u[:, 1:] * out[:, p:]
    err = jnp.sum((pred - y) ** 2, axis=-1)
    if weights is None:
        data = jnp.mean(err)
    else:
        data = jnp.sum(weights * err) / jnp.maximum(jnp.sum(weights), 1.0)
    return data + weight_decay * weight_norm(params)


def weighted_bc_loss(
    apply_fn: Callable,
    params: Any,
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike,
    *,
    weight_decay: float = 0.0,
    weights: ArrayLike | None = None,
) -> Array:
    r"""Behaviour cloning weighted by the leverages (``objective="weighted"``):
    :math:`\frac{1}{n}\sum_i \max(\gamma_i, 0)\, \lVert f_\theta(x_i) - y_i\rVert^2 +
    \lambda \sum \lVert W \rVert^2` — every demonstrator's own action as the target,
    trusted in proportion to its leverage (negative ones ignored). The baseline between
    plain BC (every weight 1) and thresholding the leverages.

    Args:
        apply_fn, params, x, y, gamma, weight_decay, weights: as for :func:`leveraged_loss`.

    Returns:
        Scalar loss.
    """
    pred = apply_fn(params, x)
    w = jnp.maximum(_loss_inputs(pred, y, gamma, weights, jnp.shape(y)), 0.0)
    err = jnp.sum((pred - y) ** 2, axis=-1)
    if weights is None:
        data = jnp.mean(w * err)
    else:
        data = jnp.sum(weights * w * err) / jnp.maximum(jnp.sum(weights), 1.0)
    return data + weight_decay * weight_norm(params)


def _loss_inputs(pred, y, gamma, weights, want):
    """``gamma`` in ``pred``'s dtype, once the shapes agree: ``y`` ``(n, p)``, the
    network output ``want``, ``gamma`` and ``weights`` ``(n,)``."""
    if jnp.ndim(y) != 2:
        raise ValueError(f"y must have shape (n, p), got {jnp.shape(y)}")
    if jnp.shape(pred) != tuple(want):
        raise ValueError(
            f"apply_fn must return shape {tuple(want)} for y of shape {jnp.shape(y)}, got "
            f"{jnp.shape(pred)}"
        )
    n = jnp.shape(y)[0]
    for name, v in (("gamma", gamma), ("weights", weights)):
        if v is not None and jnp.shape(v) != (n,):
            raise ValueError(f"{name} must have shape ({n},), got {jnp.shape(v)}")
    return jnp.asarray(gamma, pred.dtype)


#: ``objective`` of :func:`train` -> (its cost, network outputs per action dimension)
OBJECTIVES = {
    "eq10": (leveraged_loss, 1),
    "heads": (leveraged_heads_loss, 2),
    "weighted": (weighted_bc_loss, 1),
}


def init_mlp(
    key: ArrayLike, d: int, p: int, hidden: Sequence[int], dtype: DTypeLike = jnp.float32
) -> dict:
    """Fresh parameters of an :class:`MLP` with ``d`` inputs and ``p`` outputs, cast to
    ``dtype`` (traceable; what every network learner starts from). ``d``, ``p`` and every
    width must be integers >= 1 and ``dtype`` float32 or float64 (``ValueError``).

    Examples:
        >>> import jax
        >>> from levjax import nn
        >>> params = nn.init_mlp(jax.random.PRNGKey(0), 4, 2, (8,))
        >>> sorted(params), params["Dense_1"]["kernel"].shape
        (['Dense_0', 'Dense_1'], (8, 2))
    """
    d, p = _checks.check_count("d", d), _checks.check_count("p", p)
    dtype = _checks.check_float_dtype("dtype", dtype)
    model = MLP(_checks.check_widths("hidden", hidden), p)
    params = model.init(key, jnp.zeros((1, d), dtype))["params"]
    return jax.tree_util.tree_map(lambda a: a.astype(dtype), params)
