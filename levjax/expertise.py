r"""Two later answers to "which demonstrations can I trust", as levjax learners.

* **ILEED** — *Imitation Learning by Estimating Expertise of Demonstrators* (Beliaev,
  Shih, Ermon, Sadigh, Pedarsani; ICML 2022). Like leverages it needs only demonstrator
  ids. Demonstrator ``i`` has an embedding :math:`\omega_i`; its expertise in state
  :math:`s` is :math:`\sigma_i(s) = \mathrm{sigmoid}(\langle\omega_i, f_\phi(s)\rangle)`,
  and its actions are a mixture of the learned policy and a "random" action
  distribution:

  .. math::

      p_i(a \mid s) = \sigma_i(s)\,\pi_\theta(a \mid s) + (1 - \sigma_i(s))\,u(a).

  :math:`\pi_\theta`, :math:`f_\phi` and :math:`\omega` are fitted jointly by maximum
  likelihood. The paper (and its public code) handle discrete actions; here the action
  is the heading angle :math:`a = \theta = \mathrm{atan2}(\sin, \cos)`, the policy a
  Gaussian :math:`\mathcal N(\theta; \mu_\theta(s), s^2)` with one learned standard
  deviation, and :math:`u` the uniform density :math:`1/\pi` over the steering range
  :math:`[-\pi/2, \pi/2]` (a broad density that any action of a driver falls in). The
  *expertise* of demonstrator ``i`` is the mean of :math:`\sigma_i(s)` over its own
  states — reported beside the leverages.
* **DWBC** — *Discriminator-Weighted Behavioral Cloning* (Xu, Zhan, Yin, Qin; ICML
  2022). It needs a small **labelled** expert set :math:`D_e` beside the pooled data
  :math:`D_o`: a discriminator :math:`d(s, a, \log\pi(a \mid s))` is trained by
  positive-unlabelled learning to tell :math:`D_e` from :math:`D_o`, and its output
  weights the behaviour-cloning loss. With the safe demonstrators as :math:`D_e` it is an
  **oracle**: it uses labels no other learner here sees. Losses as in the authors'
  implementation (class prior :math:`\eta = 0.5`, :math:`\alpha = 7.5`, :math:`d`
  clipped to ``[0.1, 0.9]``, :math:`\log\pi` normalised from ``[-20, 10]`` to
  ``[0, 1]``, pooled points with :math:`d < 0.5` dropped from the policy loss):

  .. math::

      L_d &= \eta\,E_e[-\log d] + E_o[-\log(1 - d)] - \eta\,E_e[-\log(1 - d)], \\
      L_\pi &= \alpha E_e[-\log\pi] - E_e\Big[-\log\pi\,\big(\tfrac{\eta}{d(1-d)} + 1\big)\Big]
              + E_o\Big[-\log\pi\,\big(\tfrac{1}{1-d} - 1\big)\Big].

  The discriminator is updated every step (the authors' code updates it every 100
  policy steps of a much longer run); the Gaussian policy is the same as ILEED's.

Both train with Adam (the same step size, epochs and minibatches as the leveraged DNN
they are compared with), ``tanh`` MLPs as :class:`levjax.nn.MLP`, and return an
:class:`levjax.nn.MLPPolicy` whose output ``(cos μ, sin μ)`` drives the simulator, so
they save, load and evaluate like every other network (:func:`levjax.nn.apply_mlp`).
A batch of keys trains one model per key in one ``vmap``.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import flax.linen as fnn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from levjax import _checks
from levjax.nn import MLP, MLPPolicy, _as_key_batch, _init, _optimizer, scan_epochs
from levjax.preprocessing import standardize

__all__ = [
    "DWBC_ALPHA",
    "DWBC_ETA",
    "DWBCResult",
    "ILEEDResult",
    "angle_log_density",
    "train_dwbc",
    "train_ileed",
]

#: The authors' defaults of DWBC's loss weights.
DWBC_ALPHA, DWBC_ETA = 7.5, 0.5

_HALF_PI = float(np.pi / 2)
_LOG_UNIFORM = float(-np.log(np.pi))  # u(θ) = 1/π on [-π/2, π/2]
_LOG_STD_RANGE = (-5.0, 2.0)


def angle_log_density(theta, mu, log_std):
    """``log N(θ; μ, s²)`` with the difference wrapped to ``(-π, π]`` and ``log s`` clipped
    to ``[-5, 2]`` (the Gaussian heading policy of both learners)."""
    ls = jnp.clip(log_std, *_LOG_STD_RANGE)
    d = jnp.arctan2(jnp.sin(theta - mu), jnp.cos(theta - mu))
    return -0.5 * (d / jnp.exp(ls)) ** 2 - ls - 0.5 * jnp.log(2 * jnp.pi)


def _heading(out):
    return jnp.arctan2(out[..., 1], out[..., 0])


def _masked_mean(v, w):
    return jnp.sum(v * w) / jnp.maximum(jnp.sum(w), 1.0)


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


def _check_common(x, y, epochs, learning_rate, batch_size, hidden, schedule):
    if schedule not in ("constant", "cosine"):
        raise ValueError(f"schedule must be 'constant' or 'cosine', got {schedule!r}")
    x, y, _, _ = _checks.training_data(x, y)
    if y.shape[1] != 2:
        raise ValueError(f"y must have 2 columns (cos θ, sin θ), got shape {tuple(y.shape)}")
    hidden = tuple(int(h) for h in hidden)
    if not hidden or min(hidden) < 1:
        raise ValueError(f"hidden must be a non-empty sequence of positive widths, got {hidden}")
    if int(epochs) < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")
    if not learning_rate > 0:
        raise ValueError(f"learning_rate must be positive, got {learning_rate}")
    n = x.shape[0]
    if batch_size is not None and not 1 <= int(batch_size) <= n:
        raise ValueError(f"batch_size must be in [1, {n}] (the number of points), got {batch_size}")
    return x, y, hidden, None if batch_size is None else int(batch_size)


# --------------------------------------------------------------------------------------
# ILEED
# --------------------------------------------------------------------------------------


def _ileed_nll(params, z, theta, g, *, hidden, embed):
    mu = _heading(MLP(hidden, 2).apply({"params": params["policy"]}, z))
    h = MLP(hidden, embed).apply({"params": params["feat"]}, z)
    logit = jnp.sum(h * params["omega"][g], axis=-1)
    log_pi = angle_log_density(theta, mu, params["log_std"])
    ll = jnp.logaddexp(
        jax.nn.log_sigmoid(logit) + log_pi, jax.nn.log_sigmoid(-logit) + _LOG_UNIFORM
    )
    return -jnp.mean(ll), jax.nn.sigmoid(logit)


def _total_steps(n, epochs, batch_size):
    return epochs * (1 if batch_size is None else n // batch_size)


_STATIC = ("hidden", "epochs", "batch_size", "dtype", "schedule")


@partial(jax.jit, static_argnames=_STATIC + ("embed", "G"))
def _ileed_fit(keys, z, theta, g, lr, *, hidden, embed, G, epochs, batch_size, dtype, schedule):
    opt = _optimizer(lr, schedule, _total_steps(z.shape[0], epochs, batch_size))
    loss_fn = partial(_ileed_nll, hidden=hidden, embed=embed)
    grad = jax.value_and_grad(lambda p, *b: loss_fn(p, *b)[0])

    def update(params, state, zb, tb, gb):
        loss, gr = grad(params, zb, tb, gb)
        upd, state = opt.update(gr, state, params)
        return optax.apply_updates(params, upd), state, loss

    def one(key):
        k1, k2, k3 = jax.random.split(key, 3)
        params = {
            "policy": _init(k1, z.shape[1], 2, hidden, dtype),
            "feat": _init(k2, z.shape[1], embed, hidden, dtype),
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
    key,
    x,
    y,
    groups,
    *,
    num_groups: int | None = None,
    hidden=(256, 256),
    embed: int = 8,
    learning_rate: float = 1e-2,
    epochs: int = 1000,
    batch_size: int | None = None,
    schedule: str = "constant",
    dtype=jnp.float32,
) -> ILEEDResult:
    """Fit ILEED (module docs) to demonstrations with demonstrator ids and no labels.

    Args:
        key: a PRNG key, or a batch of ``S`` keys (``S`` models in one ``vmap``).
        x: ``(n, d)`` raw inputs (standardised internally).
        y: ``(n, 2)`` ``(cos θ, sin θ)`` of the demonstrated heading.
        groups: ``(n,)`` int demonstrator id in ``[0, num_groups)``.
        num_groups: ``G``; default ``max(groups) + 1``.
        hidden: widths of the policy and of the state-feature network.
        embed: dimension of :math:`f_\\phi(s)` and of each :math:`\\omega_i`.
        learning_rate, epochs, batch_size, schedule: Adam and its data passes (as
            :func:`levjax.nn.train`).
        dtype: parameter dtype.

    Returns:
        :class:`ILEEDResult`.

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
    keys, batched = _as_key_batch(key)
    x, y, hidden, batch_size = _check_common(
        x, y, epochs, learning_rate, batch_size, hidden, schedule
    )
    gr = _checks.as_array("groups", groups, (1,))
    if gr.shape[0] != x.shape[0] or not jnp.issubdtype(gr.dtype, jnp.integer):
        raise ValueError(
            f"groups must be ({x.shape[0]},) integer ids, got {gr.dtype}{tuple(gr.shape)}"
        )
    gn = np.asarray(gr)
    G = int(gn.max()) + 1 if num_groups is None else int(num_groups)
    if gn.min() < 0 or gn.max() >= G:
        raise ValueError(f"groups must lie in [0, {G}), got ids in [{gn.min()}, {gn.max()}]")
    if int(embed) < 1:
        raise ValueError(f"embed must be >= 1, got {embed}")
    z, scaler = standardize(x, dtype)
    theta = _heading(jnp.asarray(y, dtype))
    params, expertise, losses = _ileed_fit(
        keys,
        z,
        theta,
        jnp.asarray(gn, jnp.int32),
        jnp.asarray(learning_rate, dtype),
        hidden=hidden,
        embed=int(embed),
        G=G,
        epochs=int(epochs),
        batch_size=batch_size,
        dtype=jnp.dtype(dtype),
        schedule=schedule,
    )
    return _finish(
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


def _finish(cls, batched, keys, scaler, hidden, policy_params, **fields):
    S = keys.shape[0]
    d = scaler.mean.shape[-1]
    sc = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (S, d)), scaler)
    out = cls(MLPPolicy(policy_params, sc, hidden), **fields)
    return out if batched else jax.tree_util.tree_map(lambda a: a[0], out)


# --------------------------------------------------------------------------------------
# DWBC
# --------------------------------------------------------------------------------------


class _Discriminator(fnn.Module):
    """``d(s, a, log π)``: ``tanh`` MLP, sigmoid output clipped to ``[0.1, 0.9]``."""

    hidden: tuple

    @fnn.compact
    def __call__(self, z, theta, log_pi_norm):
        h = jnp.concatenate([z, theta[..., None], log_pi_norm[..., None]], axis=-1)
        for w in self.hidden:
            h = jnp.tanh(fnn.Dense(w)(h))
        return jnp.clip(jax.nn.sigmoid(fnn.Dense(1)(h)[..., 0]), 0.1, 0.9)


def _dwbc_terms(params, disc, z, theta, expert, *, hidden, alpha, eta):
    mu = _heading(MLP(hidden, 2).apply({"params": params["policy"]}, z))
    log_pi = angle_log_density(theta, mu, params["log_std"])
    norm = (jnp.clip(log_pi, -20.0, 10.0) + 20.0) / 30.0
    d = _Discriminator(hidden).apply({"params": disc}, z, theta, jax.lax.stop_gradient(norm))
    e, o = expert, jnp.ones_like(expert)
    d_loss = (
        eta * _masked_mean(-jnp.log(d), e)
        + _masked_mean(-jnp.log(1 - d), o)
        - eta * _masked_mean(-jnp.log(1 - d), e)
    )
    ds = jax.lax.stop_gradient(d)
    w_e = eta / (ds * (1 - ds)) + 1.0
    w_o = jnp.where(ds < 0.5, 0.0, 1.0 / (1 - ds) - 1.0)
    nll = -log_pi
    p_loss = alpha * _masked_mean(nll, e) - _masked_mean(nll * w_e, e) + _masked_mean(nll * w_o, o)
    return p_loss, d_loss, d


@partial(jax.jit, static_argnames=_STATIC + ("alpha", "eta"))
def _dwbc_fit(
    keys, z, theta, expert, lr, *, hidden, epochs, batch_size, dtype, schedule, alpha, eta
):
    opt = _optimizer(lr, schedule, _total_steps(z.shape[0], epochs, batch_size))
    terms = partial(_dwbc_terms, hidden=hidden, alpha=alpha, eta=eta)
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
            "policy": _init(k1, z.shape[1], 2, hidden, dtype),
            "log_std": jnp.asarray(np.log(0.1), dtype),
        }
        dummy = jnp.zeros((1,), dtype)
        dp = _Discriminator(hidden).init(k2, z[:1], dummy, dummy)["params"]
        dp = jax.tree_util.tree_map(lambda a: a.astype(dtype), dp)
        carry = ((pp, dp), (opt.init(pp), opt.init(dp)), k3)
        ((pp, dp), _, _), losses = scan_epochs(
            update, carry, (z, theta, expert), epochs=epochs, batch_size=batch_size
        )
        return pp, terms(pp, dp, z, theta, expert)[2], losses

    return jax.vmap(one)(keys)


def train_dwbc(
    key,
    x,
    y,
    expert,
    *,
    hidden=(256, 256),
    alpha: float = DWBC_ALPHA,
    eta: float = DWBC_ETA,
    learning_rate: float = 1e-2,
    epochs: int = 1000,
    batch_size: int | None = None,
    schedule: str = "constant",
    dtype=jnp.float32,
) -> DWBCResult:
    """Fit DWBC (module docs) with a labelled expert subset of the data.

    Args:
        key: a PRNG key, or a batch of ``S`` keys.
        x: ``(n, d)`` raw inputs; y: ``(n, 2)`` ``(cos θ, sin θ)``.
        expert: ``(n,)`` bool, True for the labelled expert points :math:`D_e` (the
            pooled data :math:`D_o` is all ``n`` points). **Labels**: an oracle.
        hidden: widths of the policy and of the discriminator.
        alpha, eta: DWBC's weights (the authors' defaults 7.5 and 0.5).
        learning_rate, epochs, batch_size, schedule, dtype: as :func:`train_ileed`.

    Returns:
        :class:`DWBCResult`.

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
    keys, batched = _as_key_batch(key)
    x, y, hidden, batch_size = _check_common(
        x, y, epochs, learning_rate, batch_size, hidden, schedule
    )
    e = _checks.as_array("expert", expert, (1,))
    if e.shape[0] != x.shape[0] or e.dtype != jnp.bool_:
        raise ValueError(
            f"expert must be a ({x.shape[0]},) bool mask, got {e.dtype}{tuple(e.shape)}"
        )
    if not bool(jnp.any(e)):
        raise ValueError("expert must mark at least one point")
    if not (alpha > 0 and 0 < eta < 1):
        raise ValueError(f"need alpha > 0 and 0 < eta < 1, got alpha={alpha}, eta={eta}")
    z, scaler = standardize(x, dtype)
    theta = _heading(jnp.asarray(y, dtype))
    pp, score, losses = _dwbc_fit(
        keys,
        z,
        theta,
        e.astype(dtype),
        jnp.asarray(learning_rate, dtype),
        hidden=hidden,
        epochs=int(epochs),
        batch_size=batch_size,
        dtype=jnp.dtype(dtype),
        schedule=schedule,
        alpha=float(alpha),
        eta=float(eta),
    )
    return _finish(
        DWBCResult, batched, keys, scaler, hidden, pp["policy"], expert_score=score, loss=losses
    )
