"""BCND (see :mod:`levjax.expertise`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from levjax import _checks
from levjax.nn import MLPPolicy, apply_mlp
from levjax.nn import train as train_mlp

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike, DTypeLike

__all__ = ["BCNDPolicy", "BCNDResult", "apply_bcnd", "train_bcnd"]


@flax.struct.dataclass
class BCNDPolicy:
    """BCND's ensemble: ``nets``, an :class:`levjax.nn.MLPPolicy` whose leaves carry a
    leading axis ``K`` (one network per member); the policy is the members' mean output
    (:func:`apply_bcnd`)."""

    nets: MLPPolicy


class BCNDResult(NamedTuple):
    """Result of :func:`train_bcnd`.

    Attributes:
        policy: the :class:`BCNDPolicy` of the last round.
        weights: ``(rounds, n)`` the weight of every point in each round (the first
            round's all 1: plain behaviour cloning), each round's scaled to a maximum of 1.
        sigma: ``(rounds,)`` the scale of the Gaussian each round's weights were computed
            with (the first round's NaN: it had none).
    """

    policy: BCNDPolicy
    weights: jax.Array
    sigma: jax.Array


def apply_bcnd(policy: BCNDPolicy, x: ArrayLike, key: Any = None, step: Any = None) -> Array:
    """The ensemble's action for raw inputs ``x`` ``(..., d)``: the mean of its members'
    outputs (for headings ``(cos θ, sin θ)`` the circular mean direction); jit/vmap-safe
    (``key`` and ``step`` accepted and ignored)."""
    return jnp.mean(jax.vmap(apply_mlp, (0, None))(policy.nets, x), axis=0)


def _likelihood_weights(nets: MLPPolicy, x, y, w):
    """The previous ensemble's likelihood of every demonstrated action: the members'
    mean of an isotropic Gaussian density ``exp(-‖y - f_k(x)‖² / 2σ²)``, with ``σ²`` the
    maximum-likelihood scale of the residuals under the weights ``w`` that trained
    them; scaled to a maximum of 1."""
    pred = jax.vmap(apply_mlp, (0, None))(nets, x)  # (K, n, p)
    r2 = jnp.sum((pred - y[None]) ** 2, axis=-1)  # (K, n)
    p = y.shape[-1]
    s2 = jnp.sum(w[None] * r2) / (p * r2.shape[0] * jnp.sum(w))
    log_lik = jax.nn.logsumexp(-0.5 * r2 / s2, axis=0)  # up to log K and the constant
    return jnp.exp(log_lik - jnp.max(log_lik)), jnp.sqrt(s2)


def train_bcnd(
    key: ArrayLike,
    x: ArrayLike,
    y: ArrayLike,
    *,
    members: int = 5,
    rounds: int = 3,
    hidden: Sequence[int] = (256, 256),
    learning_rate: float = 1e-2,
    epochs: int = 1000,
    batch_size: int | None = None,
    weight_decay: float = 0.0,
    schedule: str = "constant",
    dtype: DTypeLike = jnp.float32,
    progress: bool = False,
) -> BCNDResult:
    r"""Fit BCND (Sasaki & Yamashina, ICLR 2021): behaviour cloning from noisy
    demonstrations, **without demonstrator ids or labels**.

    An ensemble of ``members`` networks is trained ``rounds`` times. The first round is
    plain behaviour cloning; every later one weights each demonstrated action by the
    previous round's ensemble's likelihood of it,

    .. math::

        w_i \propto \frac1K \sum_k \exp\Big(-\frac{\lVert y_i - f_k(x_i)\rVert^2}
            {2\sigma^2}\Big),

    (an isotropic Gaussian around each member's action, ``σ²`` its maximum-likelihood
    value under the previous weights), so that the actions most demonstrators agree on
    gain weight and the outliers lose it — the paper's argument: where good
    demonstrators are the majority the ensemble's mode is theirs. Here every round
    trains fresh networks on the weighted cost (:func:`levjax.nn.weighted_bc_loss`)
    rather than continuing the previous ones, and the density is a Gaussian on the
    action vector (``(cos θ, sin θ)`` or a box action) rather than the paper's policy
    density.

    Args:
        key: a PRNG key (the members' keys are split from it).
        x: ``(n, d)`` raw inputs; y: ``(n, p)`` actions.
        members: ``K``, the ensemble's size (an integer >= 1).
        rounds: training rounds (an integer >= 1; 1 is an ensemble of plain behaviour
            cloning).
        hidden, learning_rate, epochs, batch_size, weight_decay, schedule, dtype,
            progress: as :func:`levjax.nn.train`, for every round.

    Returns:
        :class:`BCNDResult`.

    Raises:
        ValueError: ``members`` or ``rounds`` not an integer >= 1, a key that is not one
            PRNG key, and whatever :func:`levjax.nn.train` refuses.

    Examples:
        Three quarters of the points follow ``θ = 0.3``, a quarter ``θ = -0.6``:

        >>> import jax, numpy as np
        >>> from levjax import expertise
        >>> x = np.linspace(-1.0, 1.0, 200)[:, None]
        >>> th = np.where(np.arange(200) % 4 == 0, -0.6, 0.3)
        >>> y = np.stack([np.cos(th), np.sin(th)], 1)
        >>> res = expertise.train_bcnd(jax.random.PRNGKey(0), x, y, members=3, rounds=3,
        ...                            hidden=(16,), epochs=200)
        >>> w = np.asarray(res.weights[-1])
        >>> bool(w[th > 0].mean() > 2 * w[th < 0].mean())
        True
        >>> a = np.asarray(expertise.apply_bcnd(res.policy, x))
        >>> bool(np.all(np.abs(np.arctan2(a[:, 1], a[:, 0]) - 0.3) < 0.1))
        True
    """
    key = _checks.check_key("key", key)
    members = _checks.check_count("members", members, 1)
    rounds = _checks.check_count("rounds", rounds, 1)
    x, y, _, _ = _checks.training_data(x, y, None)
    w = jnp.ones((x.shape[0],), y.dtype)
    opts = dict(
        hidden=hidden,
        learning_rate=learning_rate,
        epochs=epochs,
        batch_size=batch_size,
        weight_decay=weight_decay,
        schedule=schedule,
        dtype=dtype,
        progress=progress,
        objective="weighted",
    )
    weights, sigmas = [], []
    sigma = jnp.asarray(jnp.nan, y.dtype)
    for r in range(rounds):  # a handful of whole trainings, each one vmapped over members
        weights.append(w)
        sigmas.append(sigma)
        keys = jax.random.split(jax.random.fold_in(key, r), members)
        nets, _ = train_mlp(keys, x, y, w, desc=f"bcnd round {r + 1}", **opts)
        if r + 1 < rounds:
            w, sigma = _likelihood_weights(nets, x, y.astype(nets.scaler.mean.dtype), w)
            w = w.astype(y.dtype)
            sigma = sigma.astype(y.dtype)
    return BCNDResult(BCNDPolicy(nets), jnp.stack(weights), jnp.stack(sigmas))
