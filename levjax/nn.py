r"""Leveraged deep neural networks (paper §III-B): the leveraged cost, an MLP, training.

The leveraged cost function (eq. 10) lets a network learn from demonstrations of mixed
quality once their leverages :math:`\gamma_i \in [-1, 1]` are known (from
:mod:`levjax.leverage`):

.. math::

    L(\theta) = \frac{1}{n} \sum_{i=1}^{n} |\gamma_i| \,
        \lVert f_\theta(x_i) - \gamma_i y_i \rVert^2 + \lambda \lVert W \rVert^2

A good demonstration (``γ = 1``) is fitted as it is, a bad one (``γ = -1``) is fitted
with its output reversed, and a demonstration of unknown quality (``γ = 0``) is ignored.
The regulariser is an l2 penalty on the weight matrices only (every flax ``kernel``),
not on the biases: penalising biases would pull the outputs towards zero rather than
towards smooth functions, which is the usual convention (weight decay on weights).

A trained network is an :class:`MLPPolicy` pytree (parameters plus the input
standardisation), so ``apply_mlp(policy, features)`` takes *raw* features and plugs
into :func:`levjax.sim.rollout` as ``policy_fn``. Training is pure: several seeds are a
``vmap`` over keys (:func:`train` accepts a batch of keys), and the epochs run inside
jitted ``lax.scan`` chunks.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import NamedTuple

import flax.linen as fnn
import flax.serialization
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from levjax import _checks, _io
from levjax._io import atomic_write
from levjax._train import scan_epochs as scan_epochs
from levjax.kernels import leverage_factor
from levjax.preprocessing import Standardizer, standardize

__all__ = [
    "FORMAT",
    "MLP",
    "MLPPolicy",
    "TrainHistory",
    "apply_mlp",
    "apply_policy",
    "OBJECTIVES",
    "leveraged_heads_loss",
    "leveraged_loss",
    "weighted_bc_loss",
    "load",
    "save",
    "scan_epochs",
    "train",
    "weight_norm",
]

FORMAT = "levjax.nn.MLPPolicy/1"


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


def apply_mlp(policy: MLPPolicy, x, key=None, step=None):
    """The policy's action for raw inputs ``x`` ``(..., d)`` -> ``(..., p)`` (the
    network's output, or its ``γ = 1`` head when ``policy.heads == 2``); jit/vmap-safe
    (``key`` and ``step`` are accepted and ignored)."""
    z = policy.scaler(x)
    out = MLP(tuple(policy.hidden), _out_dim(policy.params)).apply(
        {"params": policy.params}, z.astype(policy.scaler.mean.dtype)
    )
    # the policy is the last head (the only one, or the γ = +1 head of objective="heads")
    return out[..., -(out.shape[-1] // policy.heads) :]


#: The earlier name of :func:`apply_mlp`.
apply_policy = apply_mlp


def _out_dim(params) -> int:
    last = params[f"Dense_{len(params) - 1}"]["bias"]
    return int(last.shape[-1])


def weight_norm(params) -> jax.Array:
    """``‖W‖²``: the sum of squares of every ``kernel`` leaf (biases excluded); a bare
    array (e.g. the weights of a user's own linear model) counts as one kernel."""
    leaves = jax.tree_util.tree_flatten_with_path(params)[0]

    def name(path):
        return getattr(path[-1], "key", getattr(path[-1], "name", None)) if path else "kernel"

    sq = [jnp.sum(leaf**2) for path, leaf in leaves if name(path) == "kernel"]
    return sum(sq) if sq else jnp.zeros(())


def leveraged_loss(
    apply_fn: Callable, params, x, y, gamma, *, weight_decay: float = 0.0, weights=None
):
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
    """
    pred = apply_fn(params, x)
    gamma = jnp.asarray(gamma, pred.dtype)
    err = jnp.sum((pred - gamma[:, None] * y) ** 2, axis=-1)
    w = jnp.abs(gamma)
    if weights is None:
        data = jnp.mean(w * err)
    else:
        data = jnp.sum(weights * w * err) / jnp.maximum(jnp.sum(weights), 1.0)
    return data + weight_decay * weight_norm(params)


def leveraged_heads_loss(
    apply_fn: Callable, params, x, y, gamma, *, weight_decay: float = 0.0, weights=None
):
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
    p = y.shape[-1]
    u = leverage_factor(jnp.asarray(gamma, out.dtype))
    pred = u[:, :1] * out[:, :p] + u[:, 1:] * out[:, p:]
    err = jnp.sum((pred - y) ** 2, axis=-1)
    if weights is None:
        data = jnp.mean(err)
    else:
        data = jnp.sum(weights * err) / jnp.maximum(jnp.sum(weights), 1.0)
    return data + weight_decay * weight_norm(params)


def weighted_bc_loss(
    apply_fn: Callable, params, x, y, gamma, *, weight_decay: float = 0.0, weights=None
):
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
    w = jnp.maximum(jnp.asarray(gamma, pred.dtype), 0.0)
    err = jnp.sum((pred - y) ** 2, axis=-1)
    if weights is None:
        data = jnp.mean(w * err)
    else:
        data = jnp.sum(weights * w * err) / jnp.maximum(jnp.sum(weights), 1.0)
    return data + weight_decay * weight_norm(params)


#: ``objective`` of :func:`train` -> (its cost, network outputs per action dimension)
OBJECTIVES = {
    "eq10": (leveraged_loss, 1),
    "heads": (leveraged_heads_loss, 2),
    "weighted": (weighted_bc_loss, 1),
}


# --------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------


def _init(key, d, p, hidden, dtype):
    model = MLP(tuple(hidden), p)
    params = model.init(key, jnp.zeros((1, d), dtype))["params"]
    return jax.tree_util.tree_map(lambda a: a.astype(dtype), params)


def _optimizer(lr, schedule, total_steps):
    if schedule == "cosine":
        return optax.adam(optax.cosine_decay_schedule(lr, total_steps))
    return optax.adam(lr)


def _train_chunk(
    carry,
    z,
    y,
    gamma,
    val,
    *,
    hidden,
    lr,
    weight_decay,
    batch_size,
    epochs,
    schedule,
    total_steps,
    objective,
):
    """``epochs`` epochs of Adam from ``carry``; traceable.

    Without validation data (``val=None``) ``carry = (params, opt_state, key)`` and the
    output is the loss per epoch. With ``val = (z_val, y_val, gamma_val)`` the carry also
    holds the best parameters so far, their validation loss, the epoch they came from and
    an epoch counter, and the output is ``(loss, validation loss)`` per epoch.
    """
    cost, heads = OBJECTIVES[objective]
    model = MLP(tuple(hidden), y.shape[1] * heads)
    opt = _optimizer(lr, schedule, total_steps)

    def apply_fn(params, xb):
        return model.apply({"params": params}, xb)

    def loss_fn(params, xb, yb, gb):
        return cost(apply_fn, params, xb, yb, gb, weight_decay=weight_decay)

    grad_fn = jax.value_and_grad(loss_fn)

    def update(params, state, xb, yb, gb):
        loss, g = grad_fn(params, xb, yb, gb)
        upd, state = opt.update(g, state, params)
        return optax.apply_updates(params, upd), state, loss

    data = (z, y, gamma)
    if val is None:
        return scan_epochs(update, carry, data, epochs=epochs, batch_size=batch_size)

    def epoch(c, _):
        inner, best, best_loss, best_epoch, count = c
        inner, loss = scan_epochs(update, inner, data, epochs=1, batch_size=batch_size)
        v = cost(apply_fn, inner[0], *val)  # the data term only
        better = v < best_loss
        best = jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), inner[0], best)
        best_loss = jnp.where(better, v, best_loss)
        best_epoch = jnp.where(better, count, best_epoch)
        return (inner, best, best_loss, best_epoch, count + 1), (loss[0], v)

    return jax.lax.scan(epoch, carry, None, length=epochs)


_STATIC = (
    "hidden",
    "weight_decay",
    "batch_size",
    "epochs",
    "schedule",
    "total_steps",
    "objective",
)


@partial(jax.jit, static_argnames=("hidden", "dtype", "schedule", "total_steps", "heads"))
def _start(keys, z, y, *, hidden, dtype, lr, schedule, total_steps, heads=1):
    opt = _optimizer(lr, schedule, total_steps)

    def one(key):
        k_init, k_data = jax.random.split(key)
        params = _init(k_init, z.shape[1], y.shape[1] * heads, hidden, dtype)
        return params, opt.init(params), k_data

    return jax.vmap(one)(keys)


@partial(jax.jit, static_argnames=_STATIC, donate_argnums=(0,))
def _run_chunk(carry, z, y, gamma, val, lr, **static):
    return jax.vmap(
        lambda c: _train_chunk(c, z, y, gamma, val, lr=lr, **static),
    )(carry)


def _with_best(carry):
    """Extend a ``(params, opt_state, key)`` carry for early stopping."""
    params = carry[0]
    leaf = jax.tree_util.tree_leaves(params)[0]
    S = leaf.shape[0]
    inf = jnp.full((S,), jnp.inf, leaf.dtype)
    zeros = jnp.zeros((S,), jnp.int32)
    return (carry, jax.tree_util.tree_map(jnp.copy, params), inf, zeros - 1, zeros)


class TrainHistory(NamedTuple):
    """What :func:`train` returns beside the policy when it holds demonstrators out.

    Attributes:
        loss: ``(epochs_run,)`` training loss per epoch (leading axis ``S`` for a batch
            of seeds).
        val_loss: ``(epochs_run,)`` leveraged loss (data term) on the held-out
            demonstrators after each epoch.
        best_epoch: index of the epoch whose parameters the policy holds (lowest
            validation loss).
    """

    loss: jax.Array
    val_loss: jax.Array
    best_epoch: jax.Array


def _holdout_split(key, groups, holdout: float):
    """Boolean ``(n,)`` mask of the points of ``round(holdout * G)`` demonstrators drawn
    with ``key`` (at least one, and at least one left for training)."""
    groups = np.asarray(groups)
    ids = np.unique(groups)
    if ids.size < 2:
        raise ValueError(f"holdout needs at least 2 demonstrators in groups, got {ids.size}")
    k = min(max(1, round(holdout * ids.size)), ids.size - 1)
    order = np.asarray(jax.random.permutation(key, ids.size))
    return np.isin(groups, ids[order[:k]])


def _as_key_batch(key):
    """``(keys (S, ...), batched)``: accepts one PRNG key or a batch of them."""
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    typed = jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
    single = key.ndim == (0 if typed else 1)
    if not typed and (key.ndim not in (1, 2) or key.shape[-1] != 2):
        raise ValueError(f"key must be a PRNG key or a batch of keys, got shape {key.shape}")
    return (key[None] if single else key), not single


def train(
    key,
    x,
    y,
    gamma=None,
    *,
    hidden: Sequence[int] = (256, 256),
    learning_rate: float = 1e-2,
    epochs: int = 1000,
    batch_size: int | None = None,
    weight_decay: float = 0.0,
    schedule: str = "constant",
    dtype=jnp.float32,
    chunk: int | None = None,
    groups=None,
    holdout: float = 0.0,
    validation=None,
    patience: int | None = None,
    progress: bool = False,
    desc: str = "train",
    objective: str = "eq10",
):
    """Train an :class:`MLP` on the leveraged cost with Adam.

    Args:
        key: a PRNG key, or a batch of ``S`` keys to train ``S`` networks at once (one
            ``vmap``; every seed gets its own init and minibatch order).
        x: ``(n, d)`` raw inputs (standardised internally; statistics kept in the policy).
        y: ``(n, p)`` outputs.
        gamma: ``(n,)`` leverages in ``[-1, 1]``; ``None`` means all ``+1`` (plain
            behaviour cloning, i.e. mean squared error).
        hidden: hidden layer widths (the paper: ``(256, 256)`` for 4-d, ``(512, 512)``
            for 7-d features).
        learning_rate: Adam's step size (the paper: 0.01).
        epochs: passes over the data (the paper: 1,000).
        batch_size: ``None`` for full-batch steps (one per epoch), or a minibatch size:
            each epoch shuffles and takes ``n // batch_size`` full minibatches (the
            ``n mod batch_size`` left over change every epoch).
        weight_decay: ``λ`` of the l2 penalty on weights (not biases).
        schedule: ``"constant"`` (the paper: Adam at ``learning_rate`` throughout) or
            ``"cosine"`` (decays to 0 over the run: the last epochs settle the weights,
            which matters for a driving policy, where a heading bias of 0.01 rad already
            shifts the car by about 0.1 m in its lane).
        dtype: parameter and compute dtype (default float32, also under x64).
        chunk: epochs per compiled ``lax.scan`` chunk (default: about 20 chunks); the
            progress bar advances between chunks, and early stopping is decided there.
        groups: ``(n,)`` demonstrator id of every point (needed for ``holdout``).
        holdout: fraction of the *demonstrators* (not points) held out of training to
            measure a validation loss after every epoch (their points are correlated in
            time, so a split by points would measure memorisation). The policy then holds
            the parameters of the epoch with the lowest validation loss.
        validation: ``(x_val, y_val, gamma_val)``: explicit held-out data instead of
            ``holdout`` (raw inputs; ``gamma_val`` may be None for all ``+1``).
        patience: with held-out data, stop once the validation loss has not improved for
            this many epochs (checked between chunks; every seed must have stalled).
        progress: show a tqdm bar (if tqdm is installed).
        objective: ``"eq10"``, the paper's leveraged cost (:func:`leveraged_loss`: the
            network is the policy), or ``"heads"``, the leveraged kernel's two-head
            structure (:func:`leveraged_heads_loss`: the policy is the ``γ = 1`` head and
            a demonstrator at ``0 < γ < 1`` no longer teaches a shrunken action), or
            ``"weighted"`` (:func:`weighted_bc_loss`: each demonstrator's own action,
            weighted by ``max(γ, 0)``). All three are behaviour cloning when every
            leverage is ``+1``.

    Returns:
        ``(policy, loss_history)``: an :class:`MLPPolicy` and the ``(epochs,)`` training
        loss (the mean minibatch loss of each epoch); with a batch of keys both have a
        leading axis ``S``. With ``holdout > 0`` the second element is a
        :class:`TrainHistory` (training and validation loss of the epochs run, and the
        best epoch); the same with ``validation``.

    Examples:
        >>> import jax, jax.numpy as jnp
        >>> from levjax import nn
        >>> x = jnp.linspace(-1.0, 1.0, 64)[:, None]
        >>> y = jnp.concatenate([jnp.cos(x), jnp.sin(x)], axis=1)
        >>> policy, loss = nn.train(jax.random.PRNGKey(0), x, y, hidden=(16,), epochs=300)
        >>> loss.shape, bool(loss[-1] < 0.01 * loss[0])
        ((300,), True)
        >>> nn.apply_mlp(policy, x[:3]).shape
        (3, 2)
    """
    keys, batched = _as_key_batch(key)
    x, y, gamma, _ = _checks.training_data(x, y, gamma)
    n = x.shape[0]
    gamma = jnp.ones((n,)) if gamma is None else gamma
    hidden = tuple(int(h) for h in hidden)
    if not hidden or min(hidden) < 1:
        raise ValueError(f"hidden must be a non-empty sequence of positive widths, got {hidden}")
    if int(epochs) < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")
    if batch_size is not None and not 1 <= int(batch_size) <= n:
        raise ValueError(f"batch_size must be in [1, {n}] (the number of points), got {batch_size}")
    if not learning_rate > 0:
        raise ValueError(f"learning_rate must be positive, got {learning_rate}")
    if weight_decay < 0:
        raise ValueError(f"weight_decay must be >= 0, got {weight_decay}")
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {sorted(OBJECTIVES)}, got {objective!r}")
    if schedule not in ("constant", "cosine"):
        raise ValueError(f"schedule must be 'constant' or 'cosine', got {schedule!r}")
    epochs = int(epochs)
    chunk = max(1, math.ceil(epochs / 20)) if chunk is None else int(chunk)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    if not 0.0 <= float(holdout) < 1.0:
        raise ValueError(f"holdout must be in [0, 1), got {holdout}")
    if holdout and validation is not None:
        raise ValueError("pass either holdout (with groups) or validation, not both")
    held_out = bool(holdout) or validation is not None
    if patience is not None and (not held_out or int(patience) < 1):
        raise ValueError(
            f"patience needs held-out data (holdout or validation) and must be >= 1, got {patience}"
        )
    val = None
    if validation is not None:
        if len(validation) != 3:
            raise ValueError("validation must be (x_val, y_val, gamma_val)")
        xv, yv, gv, _ = _checks.training_data(*validation)
        gv = jnp.ones((xv.shape[0],)) if gv is None else gv
        if xv.shape[1] != x.shape[1] or yv.shape[1] != y.shape[1]:
            raise ValueError(
                f"validation has {xv.shape[1]} inputs / {yv.shape[1]} outputs, the training "
                f"data {x.shape[1]} / {y.shape[1]}"
            )
    if holdout:
        if groups is None:
            raise ValueError("holdout needs groups (the demonstrator id of every point)")
        groups = np.asarray(groups)
        if groups.shape != (n,):
            raise ValueError(f"groups must have shape ({n},), got {groups.shape}")
        held = _holdout_split(jax.random.fold_in(keys[0], 7), groups, float(holdout))
        xv, yv, gv = x[held], y[held], gamma[held]
        x, y, gamma = x[~held], y[~held], gamma[~held]
        n = x.shape[0]
        if batch_size is not None and int(batch_size) > n:
            raise ValueError(f"batch_size {batch_size} exceeds the {n} training points left")

    z, scaler = standardize(x, dtype)
    if held_out:
        val = (scaler(xv).astype(dtype), yv.astype(dtype), gv.astype(dtype))
    y = y.astype(dtype)
    gamma = gamma.astype(dtype)
    lr = jnp.asarray(learning_rate, dtype)
    steps_per_epoch = 1 if batch_size is None else n // int(batch_size)
    sched = dict(schedule=schedule, total_steps=epochs * steps_per_epoch)
    static = dict(
        hidden=hidden,
        weight_decay=float(weight_decay),
        batch_size=None if batch_size is None else int(batch_size),
        objective=objective,
        **sched,
    )
    heads = OBJECTIVES[objective][1]
    carry = _start(keys, z, y, hidden=hidden, dtype=jnp.dtype(dtype), lr=lr, heads=heads, **sched)
    if val is not None:
        carry = _with_best(carry)
    history = []
    bar = _io.progress(total=epochs, desc=desc, enabled=progress, unit="epoch")
    done = 0
    while done < epochs:
        e = min(chunk, epochs - done)
        carry, out = _run_chunk(carry, z, y, gamma, val, lr, epochs=e, **static)
        history.append(out)
        done += e
        last = out[0] if val is not None else out
        if bar is not None:
            bar.update(e)
            bar.set_postfix(loss=f"{float(jnp.mean(last[:, -1])):.4g}")
        if patience is not None and bool(jnp.all(done - 1 - carry[3] >= int(patience))):
            break
    if bar is not None:
        bar.close()
    S = keys.shape[0]
    batch = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (S, x.shape[1])), scaler)
    if val is None:
        policy = MLPPolicy(carry[0], batch, hidden, heads)
        hist = jnp.concatenate(history, axis=1)
    else:
        policy = MLPPolicy(carry[1], batch, hidden, heads)
        hist = TrainHistory(
            jnp.concatenate([h[0] for h in history], axis=1),
            jnp.concatenate([h[1] for h in history], axis=1),
            carry[3],
        )
    if not batched:
        policy = jax.tree_util.tree_map(lambda a: a[0], policy)
        hist = jax.tree_util.tree_map(lambda a: a[0], hist)
    return policy, hist


# --------------------------------------------------------------------------------------
# Saving and loading (msgpack via flax.serialization; no pickle)
# --------------------------------------------------------------------------------------


def save(path, policy: MLPPolicy) -> Path:
    """Write ``policy`` to ``path`` (msgpack) atomically; an existing file is replaced only
    once the new one is complete."""
    if not isinstance(policy, MLPPolicy):
        raise ValueError(f"policy must be an MLPPolicy, got {type(policy).__name__}")
    path = Path(path)
    state = {
        "format": FORMAT,
        "hidden": list(policy.hidden),
        "heads": int(policy.heads),
        "x_mean": np.asarray(policy.scaler.mean),
        "x_std": np.asarray(policy.scaler.std),
        "params": jax.tree_util.tree_map(
            np.asarray, flax.serialization.to_state_dict(policy.params)
        ),
    }
    payload = flax.serialization.msgpack_serialize(state)
    return atomic_write(path, lambda f: f.write(payload))


def load(path) -> MLPPolicy:
    """Read a policy written by :func:`save` (raises ``ValueError`` on a bad file)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no policy file at {path}")
    try:
        state = flax.serialization.msgpack_restore(path.read_bytes())
    except Exception as err:  # msgpack raises several types for corrupt data
        raise ValueError(f"{path} is not a levjax policy file ({type(err).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ValueError(f"{path} is not a levjax policy file (format {FORMAT} expected)")
    try:
        hidden = tuple(int(h) for h in state["hidden"])
        heads = int(state.get("heads", 1))  # files written before 0.2 hold one head
        if heads not in (1, 2):
            raise ValueError(f"heads must be 1 or 2, got {heads}")
        params = jax.tree_util.tree_map(jnp.asarray, dict(state["params"]))
        mean, std = jnp.asarray(state["x_mean"]), jnp.asarray(state["x_std"])
        expected = len(hidden) + 1
        if len(params) != expected or mean.shape != std.shape:
            raise ValueError("inconsistent layers")
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path} is a damaged levjax policy file: {err}") from None
    return MLPPolicy(params, Standardizer(mean, std), hidden, heads)
