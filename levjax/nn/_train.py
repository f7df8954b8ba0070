"""Training an :class:`MLP` on a leveraged cost: jitted ``lax.scan`` chunks of Adam epochs,
a batch of seeds as one ``vmap``, demonstrators held out for early stopping."""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import partial
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from levjax import _checks, _io, _trees
from levjax._groups import canonical_slots
from levjax._train import key_batch, make_optimizer, scan_epochs
from levjax.nn._model import MLP, OBJECTIVES, MLPPolicy, init_mlp
from levjax.preprocessing import standardize

if TYPE_CHECKING:
    from jax.typing import ArrayLike, DTypeLike

__all__ = ["TrainHistory", "train"]


def train_chunk(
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
    opt = make_optimizer(lr, schedule, total_steps)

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


STATIC = (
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
    opt = make_optimizer(lr, schedule, total_steps)

    def one(key):
        k_init, k_data = jax.random.split(key)
        params = init_mlp(k_init, z.shape[1], y.shape[1] * heads, hidden, dtype)
        return params, opt.init(params), k_data

    return jax.vmap(one)(keys)


@partial(jax.jit, static_argnames=STATIC, donate_argnums=(0,))
def _run_chunk(carry, z, y, gamma, val, lr, **static):
    return jax.vmap(
        lambda c: train_chunk(c, z, y, gamma, val, lr=lr, **static),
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
    """What :func:`train` returns beside the policy (always this type).

    Attributes:
        loss: ``(epochs_run,)`` training loss per epoch: the mean minibatch loss of each
            epoch (leading axis ``S`` for a batch of seeds).
        val_loss: ``(epochs_run,)`` leveraged loss (data term) on the held-out data after
            each epoch; ``None`` when nothing was held out.
        best_epoch: index of the epoch whose parameters the policy holds (lowest
            validation loss); ``None`` when nothing was held out (the policy holds the
            last epoch's parameters).
    """

    loss: jax.Array
    val_loss: jax.Array | None = None
    best_epoch: jax.Array | None = None


def _holdout_split(key, groups, holdout: float, x, y, gamma):
    """Boolean ``(n,)`` mask of the points of ``round(holdout * G)`` demonstrators drawn
    with ``key`` (at least one, and at least one left for training).

    The draw is a permutation of the demonstrators in their canonical order (by content,
    :func:`_content_order`), so it depends on the data alone, never on how the ids are
    spelled or the rows ordered."""
    groups = np.asarray(groups)
    ids, inv = np.unique(groups, return_inverse=True)
    if ids.size < 2:
        raise ValueError(f"holdout needs at least 2 demonstrators in groups, got {ids.size}")
    k = min(max(1, round(holdout * ids.size)), ids.size - 1)
    canon = _content_order(x, y, gamma, inv.reshape(-1), ids.size)
    order = np.asarray(jax.random.permutation(key, ids.size))
    return np.isin(inv.reshape(-1), canon[order[:k]])


def _content_order(x, y, gamma, g, G: int) -> np.ndarray:
    """The groups ``0..G-1`` of ``g`` in canonical order, by content: ordered by their
    lexicographically smallest row ``(x, y, gamma)`` (:func:`levjax._groups.canonical_slots`),
    groups whose smallest rows coincide by their whole sorted content. Groups equal in
    content are interchangeable (their order is then the caller's)."""
    counts = np.bincount(g, minlength=G)
    m = int(counts.max())
    y = jnp.asarray(y)
    yg = jnp.concatenate([y, jnp.asarray(gamma).astype(y.dtype)[:, None]], axis=1)
    index, _, label = canonical_slots(
        jnp.asarray(x), yg, jnp.asarray(g, jnp.int32), num_groups=G, m=m
    )
    index = np.asarray(index).reshape(G, m)
    canon = np.argsort(np.asarray(label), kind="stable")  # caller's group at each position
    rows = np.column_stack([np.asarray(x), np.asarray(yg)])
    first = rows[index[:, 0]]
    if np.any(np.all(first[1:] == first[:-1], axis=1)):
        # runs of equal smallest rows: order each run by the groups' whole sorted rows
        content = [tuple(map(tuple, rows[index[c, : counts[canon[c]]]].tolist())) for c in range(G)]
        pos = np.arange(G)
        start = 0
        for c in range(1, G + 1):
            if c == G or not np.array_equal(first[c], first[c - 1]):
                pos[start:c] = sorted(range(start, c), key=lambda j: content[j])
                start = c
        canon = canon[pos]
    return canon


def train(
    key: ArrayLike,
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike | None = None,
    *,
    hidden: Sequence[int] = (256, 256),
    learning_rate: float = 1e-2,
    epochs: int = 1000,
    batch_size: int | None = None,
    weight_decay: float = 0.0,
    schedule: str = "constant",
    dtype: DTypeLike = jnp.float32,
    chunk: int | None = None,
    groups: ArrayLike | None = None,
    holdout: float = 0.0,
    validation: tuple | None = None,
    patience: int | None = None,
    progress: bool = False,
    desc: str = "train",
    objective: str = "eq10",
) -> tuple[MLPPolicy, TrainHistory]:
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
        dtype: parameter and compute dtype: float32 (default, also under x64) or
            float64.
        chunk: epochs per compiled ``lax.scan`` chunk (default: about 20 chunks); the
            progress bar advances between chunks, and early stopping is decided there.
        groups: ``(n,)`` demonstrator id of every point (needed for ``holdout``).
        holdout: fraction of the *demonstrators* (not points) held out of training to
            measure a validation loss after every epoch (their points are correlated in
            time, so a split by points would measure memorisation). The policy then holds
            the parameters of the epoch with the lowest validation loss. Which
            demonstrators are held out depends on ``key`` and the data alone (the
            demonstrators are drawn from their order by content), not on how the ids in
            ``groups`` are spelled or the rows ordered.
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

    Raises:
        ValueError: a count (``epochs``, ``chunk``, ``batch_size``, ``patience``, every
            width of ``hidden``) that is not an integer >= 1 (bools and floats refused),
            ``learning_rate`` not finite and > 0, ``weight_decay`` not finite and >= 0,
            a ``dtype`` other than float32 / float64; leverages with nothing to learn
            from (every ``γ = 0``, or for ``"weighted"`` every ``γ <= 0``, in the
            training or the held-out part); and a training that diverged (NaN or inf
            parameters: lower ``learning_rate``).

    Returns:
        ``(policy, history)``: an :class:`MLPPolicy` and a :class:`TrainHistory` (the
        training loss per epoch; with ``holdout`` or ``validation`` also the validation
        loss and the best epoch); with a batch of keys both have a leading axis ``S``.

    Examples:
        >>> import jax, jax.numpy as jnp
        >>> from levjax import nn
        >>> x = jnp.linspace(-1.0, 1.0, 64)[:, None]
        >>> y = jnp.concatenate([jnp.cos(x), jnp.sin(x)], axis=1)
        >>> policy, hist = nn.train(jax.random.PRNGKey(0), x, y, hidden=(16,), epochs=300)
        >>> hist.loss.shape, bool(hist.loss[-1] < 0.01 * hist.loss[0])
        ((300,), True)
        >>> nn.apply_mlp(policy, x[:3]).shape
        (3, 2)
    """
    keys, batched = key_batch(key)
    x, y, gamma, _ = _checks.training_data(x, y, gamma)
    gamma = jnp.ones((x.shape[0],)) if gamma is None else gamma
    opts = _check_options(
        x.shape[0],
        hidden,
        epochs,
        chunk,
        batch_size,
        learning_rate,
        weight_decay,
        objective,
        schedule,
        holdout,
        validation,
        patience,
        dtype,
    )
    hidden, epochs, chunk, batch_size, learning_rate, weight_decay, patience, dtype = opts
    (x, y, gamma), held = _held_out(keys[0], x, y, gamma, groups, holdout, validation)
    if batch_size is not None and int(batch_size) > x.shape[0]:
        raise ValueError(f"batch_size {batch_size} exceeds the {x.shape[0]} training points left")
    _check_something_to_learn("gamma", gamma, objective)
    if held is not None:
        _check_something_to_learn("the held-out leverages", held[2], objective)
    z, scaler = standardize(x, dtype)
    val = None
    if held is not None:
        xv, yv, gv = held
        val = (scaler(xv).astype(dtype), yv.astype(dtype), gv.astype(dtype))
    y, gamma = y.astype(dtype), gamma.astype(dtype)
    steps_per_epoch = 1 if batch_size is None else x.shape[0] // int(batch_size)
    sched = dict(schedule=schedule, total_steps=epochs * steps_per_epoch)
    static = dict(
        hidden=hidden,
        weight_decay=float(weight_decay),
        batch_size=None if batch_size is None else int(batch_size),
        objective=objective,
        **sched,
    )
    heads = OBJECTIVES[objective][1]
    lr = jnp.asarray(learning_rate, dtype)
    carry = _start(keys, z, y, hidden=hidden, dtype=jnp.dtype(dtype), lr=lr, heads=heads, **sched)

    def run(carry, epochs):
        return _run_chunk(carry, z, y, gamma, val, lr, epochs=epochs, **static)

    carry, hist = _epochs(run, carry, val is not None, epochs, chunk, patience, progress, desc)
    S = keys.shape[0]
    batch = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (S, x.shape[1])), scaler)
    policy = MLPPolicy(carry[0] if val is None else carry[1], batch, tuple(hidden), heads)
    check_converged(policy.params, hist.loss, learning_rate, hist.best_epoch)
    if not batched:
        policy, hist = _trees.index((policy, hist), 0)
    return policy, hist


def _check_options(
    n,
    hidden,
    epochs,
    chunk,
    batch_size,
    learning_rate,
    weight_decay,
    objective,
    schedule,
    holdout,
    validation,
    patience,
    dtype,
):
    """:func:`train`'s option checks (each error names the option): the checked
    ``(hidden, epochs, chunk, batch_size, learning_rate, weight_decay, patience, dtype)``."""
    hidden = _checks.check_widths("hidden", hidden)
    epochs = _checks.check_count("epochs", epochs)
    chunk = max(1, math.ceil(epochs / 20)) if chunk is None else _checks.check_count("chunk", chunk)
    if batch_size is not None:
        batch_size = _checks.check_count("batch_size", batch_size)
        if batch_size > n:
            raise ValueError(
                f"batch_size must be in [1, {n}] (the number of points), got {batch_size}"
            )
    learning_rate = _checks.check_real("learning_rate", learning_rate, 0.0, lo_open=True)
    weight_decay = _checks.check_real("weight_decay", weight_decay, 0.0)
    if patience is not None:
        patience = _checks.check_count("patience", patience)
    dtype = _checks.check_float_dtype("dtype", dtype)
    if not isinstance(objective, str) or objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {sorted(OBJECTIVES)}, got {objective!r}")
    if schedule not in ("constant", "cosine"):
        raise ValueError(f"schedule must be 'constant' or 'cosine', got {schedule!r}")
    _checks.check_real("holdout", holdout, 0.0, 1.0, hi_open=True)
    if holdout and validation is not None:
        raise ValueError("pass either holdout (with groups) or validation, not both")
    held_out = bool(holdout) or validation is not None
    if patience is not None and not held_out:
        raise ValueError(
            f"patience needs held-out data (holdout or validation) and must be >= 1, got {patience}"
        )
    return hidden, epochs, chunk, batch_size, learning_rate, weight_decay, patience, dtype


def _check_something_to_learn(name: str, gamma, objective: str) -> None:
    """Refuse leverages under which the cost has no data term (every ``|γ| = 0``, or
    every ``γ <= 0`` for ``"weighted"``): the loss would be 0 from the start and the
    random initialisation come back as "trained" (or, held out, the validation loss be
    0 at every epoch and the first epoch's parameters kept)."""
    g = np.asarray(gamma)
    if objective == "weighted" and not np.any(g > 0):
        raise ValueError(
            f"{name} must hold a positive leverage for objective='weighted' (it weights "
            f"each point by max(gamma, 0)): all {g.size} are <= 0, nothing to learn from"
        )
    if not np.any(g != 0):
        raise ValueError(
            f"{name} must hold a non-zero leverage: all {g.size} are 0, and a point of "
            "leverage 0 is ignored (eq. 10), so there is nothing to learn from"
        )


def check_converged(params, loss, learning_rate, best_epoch=None) -> None:
    """Refuse a training that diverged or never had a finite loss, per seed: parameters
    holding NaN or inf, a non-finite loss at the last epoch run, or (with held-out data)
    no epoch with a finite validation loss (the initialisation would come back)."""
    leaves = [np.asarray(a) for a in jax.tree_util.tree_leaves(params)]
    loss = np.asarray(loss).reshape(leaves[0].shape[0], -1)
    bad = ~np.isfinite(loss[:, -1]) if best_epoch is None else np.zeros(loss.shape[0], bool)
    for a in leaves:
        bad |= ~np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1)
    if best_epoch is not None:
        bad |= np.asarray(best_epoch).reshape(-1) < 0
    if bad.any():
        where = []
        for i in np.flatnonzero(bad).tolist():
            row = np.isfinite(loss[i])
            where.append(
                f"seed {i}"
                + ("" if row.all() else f" (loss NaN or inf from epoch {int(np.argmin(row))})")
            )
        raise ValueError(
            f"training diverged (NaN or inf parameters or loss) for {', '.join(where)}: lower "
            f"learning_rate (got {learning_rate:g}), or rescale the data (or use "
            "dtype=float64) if their squares overflow"
        )


def _held_out(key, x, y, gamma, groups, holdout, validation):
    """``((x, y, gamma) to train on, (x_val, y_val, gamma_val) or None)``: ``validation``
    checked, or the points of the ``holdout`` share of demonstrators split off."""
    if validation is not None:
        if not isinstance(validation, (tuple, list)) or len(validation) != 3:
            raise ValueError("validation must be (x_val, y_val, gamma_val)")
        xv, yv, gv, _ = _checks.training_data(*validation)
        gv = jnp.ones((xv.shape[0],)) if gv is None else gv
        if xv.shape[1] != x.shape[1] or yv.shape[1] != y.shape[1]:
            raise ValueError(
                f"validation has {xv.shape[1]} inputs / {yv.shape[1]} outputs, the training "
                f"data {x.shape[1]} / {y.shape[1]}"
            )
        return (x, y, gamma), (xv, yv, gv)
    if not holdout:
        return (x, y, gamma), None
    if groups is None:
        raise ValueError("holdout needs groups (the demonstrator id of every point)")
    groups = np.asarray(groups)
    if groups.shape != (x.shape[0],):
        raise ValueError(f"groups must have shape ({x.shape[0]},), got {groups.shape}")
    if groups.dtype.kind not in "iufUS" or (
        groups.dtype.kind == "f" and not np.all(np.isfinite(groups) & (groups == np.round(groups)))
    ):
        raise ValueError(
            f"groups must be integer or string demonstrator ids, got {groups.dtype} values "
            "(NaN, inf, fractions and other types are refused)"
        )
    held = _holdout_split(jax.random.fold_in(key, 7), groups, float(holdout), x, y, gamma)
    data = (x, y, gamma)
    return _trees.rows(data, np.flatnonzero(~held)), _trees.rows(data, np.flatnonzero(held))


def _epochs(run, carry, validate: bool, epochs, chunk, patience, progress, desc):
    """Run ``epochs`` epochs in chunks of ``chunk`` (a progress bar between chunks; early
    stopping decided there): ``(carry, TrainHistory)``."""
    if validate:
        carry = _with_best(carry)
    history = []
    bar = _io.progress(total=epochs, desc=desc, enabled=progress, unit="epoch")
    done = 0
    while done < epochs:
        e = min(chunk, epochs - done)
        carry, out = run(carry, epochs=e)
        history.append(out)
        done += e
        last = out[0] if validate else out
        if bar is not None:
            bar.update(e)
            bar.set_postfix(loss=f"{float(jnp.mean(last[:, -1])):.4g}")
        if patience is not None and bool(jnp.all(done - 1 - carry[3] >= int(patience))):
            break
    if bar is not None:
        bar.close()
    if not validate:
        return carry, TrainHistory(jnp.concatenate(history, axis=1))
    return carry, TrainHistory(
        jnp.concatenate([h[0] for h in history], axis=1),
        jnp.concatenate([h[1] for h in history], axis=1),
        carry[3],
    )
