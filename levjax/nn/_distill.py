"""A network taught by another policy on the data's states and a cloud around them."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks
from levjax.nn._model import MLPPolicy
from levjax.nn._train import TrainHistory, train

if TYPE_CHECKING:
    from jax.typing import ArrayLike

__all__ = ["distill", "teacher_targets"]

#: rows of the states a teacher answers at once (bounds a kernel teacher's memory)
CHUNK = 2048


@partial(jax.jit, static_argnums=(0,))
def _answers(policy_fn, params, xs):
    n, d = xs.shape
    pad = (-n) % CHUNK
    xp = jnp.concatenate([xs, jnp.broadcast_to(xs[:1], (pad, d))]).reshape(-1, CHUNK, d)
    out = jax.lax.map(lambda xb: policy_fn(params, xb), xp)
    return out.reshape(-1, out.shape[-1])[:n]


def teacher_targets(policy_fn: Callable[..., Any], params: Any, xs: ArrayLike) -> jax.Array:
    """``policy_fn(params, xs)`` for ``(n, d)`` states, in chunks of :data:`CHUNK` rows
    (a GP teacher's cross-kernel never holds more than ``CHUNK x n_train``); a
    ``ValueError`` unless every answer is finite and of shape ``(n, p)``."""
    xs = _checks.as_array("xs", xs, (2,))
    chunk = jax.ShapeDtypeStruct((CHUNK, xs.shape[1]), xs.dtype)
    one = jax.eval_shape(policy_fn, params, chunk)  # what one chunk's answer will be
    if len(one.shape) != 2 or one.shape[0] != CHUNK:
        raise ValueError(
            f"the teacher must answer (B, p) for (B, d) states, got {tuple(one.shape)} for "
            f"{(CHUNK, xs.shape[1])}"
        )
    out = _answers(policy_fn, params, xs)
    if not bool(jnp.all(jnp.isfinite(out))):
        raise ValueError("the teacher's actions are not all finite (NaN or inf)")
    return out


def distill(
    key: ArrayLike,
    policy_fn: Callable[..., Any],
    params: Any,
    x: ArrayLike,
    scale: ArrayLike,
    *,
    copies: int = 1,
    cloud_key: ArrayLike | None = None,
    groups: ArrayLike | None = None,
    **train_options: Any,
) -> tuple[MLPPolicy, TrainHistory]:
    r"""Train an :class:`MLP` to act as a teacher policy does, on the states ``x`` and
    on a Gaussian cloud around them.

    The training inputs are ``x`` and ``copies`` perturbed copies
    :math:`x_i + s \odot \varepsilon`, :math:`\varepsilon \sim \mathcal N(0, I)`; the
    targets are the teacher's actions there (:func:`teacher_targets`), and the cost is
    plain behaviour cloning on them. A network fitted to demonstrations alone is free
    wherever the data do not pin it — between and beyond the demonstrations — and
    different initialisations fill those gaps differently; the cloud makes it follow the
    teacher there too. With a kernel teacher, ``scale`` its lengthscale: the distance
    over which the teacher's actions change.

    Args:
        key: a PRNG key, or a batch of ``S`` keys (``S`` networks, one ``vmap``), as for
            :func:`train`.
        policy_fn, params: the teacher, ``policy_fn(params, (B, d)) -> (B, p)``.
        x: ``(n, d)`` raw states.
        scale: the cloud's standard deviation per feature, raw units: a scalar or ``(d,)``,
            finite and >= 0.
        copies: perturbed copies of every state (an integer >= 0; 0: the states alone).
        cloud_key: the cloud's draw (default ``PRNGKey(0)``): the same cloud for every
            network of a batch of keys, so each is what its key alone would train.
        groups: ``(n,)`` demonstrator ids (for ``holdout``): a perturbed state belongs to
            its state's demonstrator, so a held-out demonstrator's cloud is held out too.
        train_options: :func:`train`'s options (``hidden``, ``epochs``, ``holdout``, ...;
            not ``gamma``, ``objective`` or ``validation``: the teacher's actions are the
            targets).

    Returns:
        ``(policy, history)`` as :func:`train`.

    Raises:
        ValueError: ``scale`` of another shape, negative or not finite; ``copies`` not an
            integer >= 0; ``groups`` not ``(n,)``; a teacher whose actions are not finite
            or not ``(n, p)``; whatever :func:`train` refuses.

    Examples:
        A network taught by a smooth policy, here ``θ = 0.3 tanh(x)``:

        >>> import jax, jax.numpy as jnp
        >>> from levjax import nn
        >>> def teacher(params, x):
        ...     th = 0.3 * jnp.tanh(x[:, 0])
        ...     return jnp.stack([jnp.cos(th), jnp.sin(th)], axis=1)
        >>> x = jnp.linspace(-1.0, 1.0, 64)[:, None]
        >>> net, _ = nn.distill(jax.random.PRNGKey(0), teacher, None, x, 0.2,
        ...                     hidden=(16,), epochs=300)
        >>> bool(jnp.allclose(nn.apply_mlp(net, x), teacher(None, x), atol=0.05))
        True
    """
    refused = sorted({"gamma", "objective", "validation"} & set(train_options))
    if refused:
        raise ValueError(f"distill's targets are the teacher's actions: {refused} not taken")
    x = _checks.as_array("x", x, (2,))
    _checks.check_finite("x", x)
    n, d = x.shape
    s = _checks.as_array("scale", scale, (0, 1))
    if s.ndim == 1 and s.shape[0] != d:
        raise ValueError(f"scale must be a scalar or ({d},) (one per feature), got {s.shape}")
    if not bool(jnp.all(jnp.isfinite(s))) or bool(jnp.any(s < 0)):
        raise ValueError(f"scale must be finite and >= 0, got {np.asarray(s).tolist()}")
    copies = _checks.check_count("copies", copies, minimum=0)
    cloud_key = jax.random.PRNGKey(0) if cloud_key is None else cloud_key
    cloud_key = _checks.check_key("cloud_key", cloud_key)
    eps = jax.random.normal(cloud_key, (copies, n, d), x.dtype)
    xs = jnp.concatenate([x, (x[None] + s * eps).reshape(-1, d)])
    if groups is not None:
        g = np.asarray(groups)
        if g.shape != (n,):
            raise ValueError(f"groups must be ({n},) (one id per state), got {g.shape}")
        train_options["groups"] = np.tile(g, copies + 1)
    ts = teacher_targets(policy_fn, params, xs)
    return train(key, xs, ts, None, objective="weighted", **train_options)
