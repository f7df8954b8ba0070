"""The DWBC oracle (see :mod:`levjax.expertise`)."""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from typing import TYPE_CHECKING, NamedTuple

import flax.linen as fnn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from levjax import _checks
from levjax._train import key_batch, make_optimizer, scan_epochs
from levjax.expertise._common import (
    DWBC_ALPHA,
    DWBC_ETA,
    STATIC,
    action_targets,
    check_common,
    check_fit,
    count_steps,
    finish_result,
    log_policy,
    masked_mean,
    policy_out,
)
from levjax.nn import MLP, MLPPolicy, init_mlp
from levjax.preprocessing import standardize

if TYPE_CHECKING:
    from jax.typing import ArrayLike, DTypeLike

__all__ = ["DWBCResult", "train_dwbc"]


class DWBCResult(NamedTuple):
    """Result of :func:`train_dwbc`.

    Attributes:
        policy: the :class:`levjax.nn.MLPPolicy`.
        expert_score: ``(n,)`` the discriminator's output on every training point.
        loss: ``(epochs,)`` policy loss per epoch.
    """

    policy: MLPPolicy
    expert_score: jax.Array
    loss: jax.Array


class _Discriminator(fnn.Module):
    """``d(s, a, log π)``: ``tanh`` MLP, sigmoid output clipped to ``[0.1, 0.9]``."""

    hidden: tuple

    @fnn.compact
    def __call__(self, z, action, log_pi_norm):
        a = action[..., None] if action.ndim == z.ndim - 1 else action
        h = jnp.concatenate([z, a, log_pi_norm[..., None]], axis=-1)
        for w in self.hidden:
            h = jnp.tanh(fnn.Dense(w)(h))
        return jnp.clip(jax.nn.sigmoid(fnn.Dense(1)(h)[..., 0]), 0.1, 0.9)


def _dwbc_terms(params, disc, z, theta, expert, *, hidden, alpha, eta, actions, p):
    out = MLP(hidden, policy_out(p, actions)).apply({"params": params["policy"]}, z)
    log_pi = log_policy(out, theta, params["log_std"], actions)
    norm = (jnp.clip(log_pi, -20.0, 10.0) + 20.0) / 30.0
    d = _Discriminator(hidden).apply({"params": disc}, z, theta, jax.lax.stop_gradient(norm))
    e, o = expert, jnp.ones_like(expert)
    d_loss = (
        eta * masked_mean(-jnp.log(d), e)
        + masked_mean(-jnp.log(1 - d), o)
        - eta * masked_mean(-jnp.log(1 - d), e)
    )
    ds = jax.lax.stop_gradient(d)
    w_e = eta / (ds * (1 - ds)) + 1.0
    w_o = jnp.where(ds < 0.5, 0.0, 1.0 / (1 - ds) - 1.0)
    nll = -log_pi
    p_loss = alpha * masked_mean(nll, e) - masked_mean(nll * w_e, e) + masked_mean(nll * w_o, o)
    return p_loss, d_loss, d


@partial(jax.jit, static_argnames=STATIC + ("alpha", "eta", "p"))
def _dwbc_fit(
    keys,
    z,
    theta,
    expert,
    lr,
    *,
    hidden,
    epochs,
    batch_size,
    dtype,
    schedule,
    alpha,
    eta,
    actions,
    p,
):
    opt = make_optimizer(lr, schedule, count_steps(z.shape[0], epochs, batch_size))
    terms = partial(_dwbc_terms, hidden=hidden, alpha=alpha, eta=eta, actions=actions, p=p)
    p_grad = jax.value_and_grad(lambda p, dc, *b: terms(p, dc, *b)[0])
    d_grad = jax.grad(lambda dc, p, *b: terms(p, dc, *b)[1])

    def update(params, state, zb, tb, eb):
        (pp, dp), (ps, ds) = params, state
        loss, gp = p_grad(pp, dp, zb, tb, eb)
        gd = d_grad(dp, pp, zb, tb, eb)
        up, ps = opt.update(gp, ps, pp)
        ud, ds = opt.update(gd, ds, dp)
        return (optax.apply_updates(pp, up), optax.apply_updates(dp, ud)), (ps, ds), loss

    def one(key):
        k1, k2, k3 = jax.random.split(key, 3)
        pp = {
            "policy": init_mlp(k1, z.shape[1], policy_out(p, actions), hidden, dtype),
            "log_std": jnp.asarray(np.log(0.1), dtype),
        }
        dummy = jnp.zeros((1,), dtype)
        dp = _Discriminator(hidden).init(k2, z[:1], theta[:1], dummy)["params"]
        dp = jax.tree_util.tree_map(lambda a: a.astype(dtype), dp)
        carry = ((pp, dp), (opt.init(pp), opt.init(dp)), k3)
        ((pp, dp), _, _), losses = scan_epochs(
            update, carry, (z, theta, expert), epochs=epochs, batch_size=batch_size
        )
        return pp, terms(pp, dp, z, theta, expert)[2], losses

    return jax.vmap(one)(keys)


def train_dwbc(
    key: ArrayLike,
    x: ArrayLike,
    y: ArrayLike,
    expert: ArrayLike,
    *,
    hidden: Sequence[int] = (256, 256),
    alpha: float = DWBC_ALPHA,
    eta: float = DWBC_ETA,
    learning_rate: float = 1e-2,
    epochs: int = 1000,
    batch_size: int | None = None,
    schedule: str = "constant",
    dtype: DTypeLike = jnp.float32,
    actions: str = "heading",
) -> DWBCResult:
    """Fit DWBC (module docs) with a labelled expert subset of the data.

    Args:
        key: a PRNG key, or a batch of ``S`` keys.
        x: ``(n, d)`` raw inputs; y: ``(n, 2)`` ``(cos θ, sin θ)``.
        expert: ``(n,)`` bool, True for the labelled expert points :math:`D_e` (the
            pooled data :math:`D_o` is all ``n`` points). **Labels**: an oracle.
        hidden: widths of the policy and of the discriminator.
        alpha, eta: DWBC's weights (the authors' defaults 7.5 and 0.5).
        learning_rate, epochs, batch_size, schedule, dtype, actions: as
            :func:`train_ileed` (``actions="box"``: ``y`` ``(n, p)`` in ``[-1, 1]``).

    Returns:
        :class:`DWBCResult`.

    Raises:
        ValueError: as :func:`train_ileed` for the shared options; ``alpha`` not finite
            and > 0, ``eta`` not in ``(0, 1)``.

    Examples:
        >>> import jax, numpy as np
        >>> from levjax import expertise
        >>> rng = np.random.default_rng(0)
        >>> x = rng.uniform(-2, 2, (300, 1)); expert = np.arange(300) < 100
        >>> good = np.arange(300) < 200
        >>> th = np.where(good, 0.3 * np.tanh(x[:, 0]), rng.uniform(-1.5, 1.5, 300))
        >>> y = np.stack([np.cos(th), np.sin(th)], 1)
        >>> res = expertise.train_dwbc(jax.random.PRNGKey(0), x, y, expert, hidden=(16,),
        ...                            epochs=300)
        >>> d = np.asarray(res.expert_score); bool(d[100:200].mean() > d[200:].mean())
        True
    """
    keys, batched = key_batch(key)
    x, y, hidden, batch_size = check_common(
        x, y, epochs, learning_rate, batch_size, hidden, schedule, actions
    )
    e = _checks.as_array("expert", expert, (1,))
    if e.shape[0] != x.shape[0] or e.dtype != jnp.bool_:
        raise ValueError(
            f"expert must be a ({x.shape[0]},) bool mask, got {e.dtype}{tuple(e.shape)}"
        )
    if not bool(jnp.any(e)):
        raise ValueError("expert must mark at least one point")
    alpha = _checks.check_real("alpha", alpha, 0.0, lo_open=True)
    eta = _checks.check_real("eta", eta, 0.0, 1.0, lo_open=True, hi_open=True)
    dtype = _checks.check_float_dtype("dtype", dtype)
    z, scaler = standardize(x, dtype)
    pp, score, losses = _dwbc_fit(
        keys,
        z,
        action_targets(jnp.asarray(y, dtype), actions),
        e.astype(dtype),
        jnp.asarray(learning_rate, dtype),
        hidden=hidden,
        epochs=int(epochs),
        batch_size=batch_size,
        dtype=dtype,
        schedule=schedule,
        alpha=alpha,
        eta=eta,
        actions=actions,
        p=int(y.shape[1]),
    )
    check_fit("DWBC", pp, losses, learning_rate)
    return finish_result(
        DWBCResult, batched, keys, scaler, hidden, pp["policy"], expert_score=score, loss=losses
    )
