"""ILEED for continuous headings (see :mod:`levjax.expertise`)."""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from levjax import _checks
from levjax._train import key_batch, make_optimizer, scan_epochs
from levjax.expertise._common import (
    STATIC,
    action_targets,
    check_common,
    check_fit,
    count_steps,
    finish_result,
    log_policy,
    log_uniform,
    policy_out,
)
from levjax.nn import MLP, MLPPolicy, init_mlp
from levjax.preprocessing import standardize

if TYPE_CHECKING:
    from jax.typing import ArrayLike, DTypeLike

__all__ = ["ILEEDResult", "train_ileed"]


class ILEEDResult(NamedTuple):
    """Result of :func:`train_ileed` (a leading axis ``S`` with a batch of keys).

    Attributes:
        policy: the :class:`levjax.nn.MLPPolicy` (its mean heading).
        expertise: ``(G,)`` mean :math:`\\sigma_i(s)` over each demonstrator's states.
        log_std: the policy's learned log standard deviation (rad).
        loss: ``(epochs,)`` negative log-likelihood per epoch.
    """

    policy: MLPPolicy
    expertise: jax.Array
    log_std: jax.Array
    loss: jax.Array


def _ileed_nll(params, z, target, g, *, hidden, embed, actions, p):
    out = MLP(hidden, policy_out(p, actions)).apply({"params": params["policy"]}, z)
    h = MLP(hidden, embed).apply({"params": params["feat"]}, z)
    logit = jnp.sum(h * params["omega"][g], axis=-1)
    log_pi = log_policy(out, target, params["log_std"], actions)
    ll = jnp.logaddexp(
        jax.nn.log_sigmoid(logit) + log_pi,
        jax.nn.log_sigmoid(-logit) + log_uniform(p, actions),
    )
    return -jnp.mean(ll), jax.nn.sigmoid(logit)


@partial(jax.jit, static_argnames=STATIC + ("embed", "G", "p"))
def _ileed_fit(
    keys, z, theta, g, lr, *, hidden, embed, G, epochs, batch_size, dtype, schedule, actions, p
):
    opt = make_optimizer(lr, schedule, count_steps(z.shape[0], epochs, batch_size))
    loss_fn = partial(_ileed_nll, hidden=hidden, embed=embed, actions=actions, p=p)
    grad = jax.value_and_grad(lambda p, *b: loss_fn(p, *b)[0])

    def update(params, state, zb, tb, gb):
        loss, gr = grad(params, zb, tb, gb)
        upd, state = opt.update(gr, state, params)
        return optax.apply_updates(params, upd), state, loss

    def one(key):
        k1, k2, k3 = jax.random.split(key, 3)
        params = {
            "policy": init_mlp(k1, z.shape[1], policy_out(p, actions), hidden, dtype),
            "feat": init_mlp(k2, z.shape[1], embed, hidden, dtype),
            "omega": jnp.zeros((G, embed), dtype),
            "log_std": jnp.asarray(np.log(0.1), dtype),
        }
        carry = (params, opt.init(params), k3)
        (params, _, _), losses = scan_epochs(
            update, carry, (z, theta, g), epochs=epochs, batch_size=batch_size
        )
        sig = loss_fn(params, z, theta, g)[1]
        counts = jnp.maximum(jnp.bincount(g, length=G), 1)
        expertise = jnp.bincount(g, weights=sig, length=G) / counts
        return params, expertise, losses

    return jax.vmap(one)(keys)


def train_ileed(
    key: ArrayLike,
    x: ArrayLike,
    y: ArrayLike,
    groups: ArrayLike,
    *,
    num_groups: int | None = None,
    hidden: Sequence[int] = (256, 256),
    embed: int = 8,
    learning_rate: float = 1e-2,
    epochs: int = 1000,
    batch_size: int | None = None,
    schedule: str = "constant",
    dtype: DTypeLike = jnp.float32,
    actions: str = "heading",
) -> ILEEDResult:
    """Fit ILEED (module docs) to demonstrations with demonstrator ids and no labels.

    Args:
        key: a PRNG key, or a batch of ``S`` keys (``S`` models in one ``vmap``).
        x: ``(n, d)`` raw inputs (standardised internally).
        y: ``(n, 2)`` ``(cos θ, sin θ)`` of the demonstrated heading, or with
            ``actions="box"`` ``(n, p)`` actions in ``[-1, 1]``.
        groups: ``(n,)`` int demonstrator id in ``[0, num_groups)``.
        num_groups: ``G``; default ``max(groups) + 1`` (an integer).
        hidden: widths of the policy and of the state-feature network.
        embed: dimension of :math:`f_\\phi(s)` and of each :math:`\\omega_i`.
        learning_rate, epochs, batch_size, schedule: Adam and its data passes (as
            :func:`levjax.nn.train`).
        dtype: parameter dtype.
        actions: ``"heading"`` (a Gaussian on the angle, the random action uniform on
            ``[-π/2, π/2]``) or ``"box"`` (a diagonal Gaussian on ``y``, uniform on
            ``[-1, 1]^p``: Gymnasium's continuous control); the policy outputs
            ``(cos μ, sin μ)`` or ``μ``.

    Returns:
        :class:`ILEEDResult`.

    Raises:
        ValueError: a count (``epochs``, ``batch_size``, ``embed``, ``num_groups``, every
            width of ``hidden``) that is not an integer >= 1 (bools and floats refused),
            ``learning_rate`` not finite and > 0, ``dtype`` not float32 / float64, or a
            fit that diverged (NaN or inf parameters).

    Examples:
        Two demonstrators follow ``θ = 0.3 tanh(x)``, a third one steers at random:

        >>> import jax, numpy as np
        >>> from levjax import expertise
        >>> rng = np.random.default_rng(0)
        >>> x = rng.uniform(-2, 2, (300, 1)); g = np.repeat([0, 1, 2], 100)
        >>> th = np.where(g == 2, rng.uniform(-1.5, 1.5, 300), 0.3 * np.tanh(x[:, 0]))
        >>> y = np.stack([np.cos(th), np.sin(th)], 1)
        >>> res = expertise.train_ileed(jax.random.PRNGKey(0), x, y, g, hidden=(16,),
        ...                             epochs=300)
        >>> e = np.asarray(res.expertise); bool(min(e[0], e[1]) > e[2] + 0.3)
        True
    """
    keys, batched = key_batch(key)
    x, y, hidden, batch_size = check_common(
        x, y, epochs, learning_rate, batch_size, hidden, schedule, actions
    )
    gr = _checks.as_array("groups", groups, (1,))
    if gr.shape[0] != x.shape[0] or not jnp.issubdtype(gr.dtype, jnp.integer):
        raise ValueError(
            f"groups must be ({x.shape[0]},) integer ids, got {gr.dtype}{tuple(gr.shape)}"
        )
    gn = np.asarray(gr)
    G = int(gn.max()) + 1 if num_groups is None else _checks.check_count("num_groups", num_groups)
    if gn.min() < 0 or gn.max() >= G:
        raise ValueError(f"groups must lie in [0, {G}), got ids in [{gn.min()}, {gn.max()}]")
    embed = _checks.check_count("embed", embed)
    dtype = _checks.check_float_dtype("dtype", dtype)
    z, scaler = standardize(x, dtype)
    params, expertise, losses = _ileed_fit(
        keys,
        z,
        action_targets(jnp.asarray(y, dtype), actions),
        jnp.asarray(gn, jnp.int32),
        jnp.asarray(learning_rate, dtype),
        hidden=hidden,
        embed=embed,
        G=G,
        epochs=int(epochs),
        batch_size=batch_size,
        dtype=dtype,
        schedule=schedule,
        actions=actions,
        p=int(y.shape[1]),
    )
    check_fit("ILEED", params, losses, learning_rate)
    return finish_result(
        ILEEDResult,
        batched,
        keys,
        scaler,
        hidden,
        params["policy"],
        expertise=expertise,
        log_std=params["log_std"],
        loss=losses,
    )
