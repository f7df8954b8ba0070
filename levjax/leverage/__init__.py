r"""Leverage optimisation (paper §III-A): estimate each demonstrator's quality, unsupervised.

Every group (demonstrator) ``g`` has one leverage :math:`\gamma_g \in [-1, 1]`, shared by its
points. Starting from all :math:`\gamma = +1`, coordinate ascent on the GP log marginal
likelihood line-searches *every* group's leverage over a grid (the whole ``(G, K)`` table in
one vmapped call), moves the single group whose best candidate raises the LML most, and
stops when no candidate improves it.

Two exact ways to compute the table (identity 3, derived in ``docs/design.md``):

``method="naive"``
    one ``n x n`` Cholesky per (group, candidate), mapped sequentially with ``lax.map``
    (bounded memory, LAPACK speed): the reference.
``method="block"`` (default)
    with :math:`M = K^{-1}`, :math:`T_u = W_u M`, :math:`T_v = W_v M` (``W_u``, ``W_v`` the
    cross-group base kernel scaled by the other points' ``cos``/``sin`` factors), the Schur
    complement of the group's block gives every candidate from one ``m x m`` Cholesky.
    Inside :func:`optimize` a move changes only the moved group's rows and columns of
    ``K`` (rank ``2m``), so ``M``, ``T_u``, ``T_v`` and ``α = M y`` are updated exactly
    (remove the group's couplings, add them back with the new leverage) in ``O(n² m)``
    instead of being rebuilt in ``O(n³)``; they are rebuilt from scratch every
    ``refresh_every`` moves (50) so that round-off cannot accumulate. That is the float64
    form. In float32 the explicit inverse cannot resolve the noise level (its table was
    off by tens of nats where the naive one is within 0.05): there the same Schur
    complements come from orthogonal projections of triangular solves, rebuilt at every
    move (``_blocks.projection_state``), each table entry taken as its group's gain
    over its current value on top of the exact current LML, and a move whose exact
    LML does not rise is taken back (the ascent stops there).

Canonical order. Inside every entry point the problem is put in one order that depends
on the data only: rows sorted by their values, groups numbered by their first row in
that order (:func:`levjax._groups.canonical_slots`, traceable), results mapped back to
the caller's ids. Relabelling the groups or shuffling the rows therefore runs the same
computation and gives the same leverages, to the bit (one exception: rows equal in
every value that belong to different groups keep their original order between them).

Under ``jit``. Group ids must be concrete (they fix the static layout; close over them).
Values that an eager call refuses (NaN/inf in ``x`` or ``y``, non-positive
hyperparameters, a Gram matrix that does not factorise) cannot raise inside a ``jit``:
the result then has NaN leverages (``gamma`` and ``gamma_per_point``) and
``converged = False``, never a plausible "every group agrees".

Partitions (divide and conquer) are independent problems: :func:`optimize_partitions`
vmaps the whole ascent over a leading partition axis and, when several JAX devices
exist, shards that axis across them with ``shard_map``.

Padding scheme (partitions of different sizes): a point whose group id is ``-1`` is
padding. It is decoupled exactly (unit diagonal, no covariance, zero target) and does not
count in the LML; group ids that have no points in a partition are empty groups there and
are never moved (their ``gamma`` stays ``+1``).

Inside the package: ``_problem`` (slot layout, group checks, full LML), ``_naive`` (the
reference table), ``_blocks`` (identity 3 and the move update), ``_ascent``
(:class:`AscentOptions`, the ``lax.while_loop``), ``_shard`` (many partitions per call),
``_support`` (:func:`support`: how much of a demonstrator's states the others visit —
what a leverage can see).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks, gp
from levjax._groups import integer_ids, validate_groups
from levjax.approx import RandomFeatures
from levjax.leverage._ascent import (
    MAX_GRID,
    AscentOptions,
    make_grid,
    optimize_jit,
    resolve_options,
    table_jit,
)
from levjax.leverage._features import optimize_features
from levjax.leverage._result import (
    LeverageResult,
    canonical_args,
    canonical_leverages,
    canonical_result,
    exact_result,
    resolve_params,
    to_canonical,
)
from levjax.leverage._shard import batched_jit, global_call, sharded_fn
from levjax.leverage._support import support, support_partitions

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__ = [
    "MAX_GRID",
    "AscentOptions",
    "LeverageResult",
    "canonical_leverages",
    "line_search_table",
    "make_grid",
    "optimize",
    "optimize_partitions",
    "support",
    "support_partitions",
]


def line_search_table(
    params: gp.GPParams,
    x: ArrayLike,
    y: ArrayLike,
    groups: ArrayLike,
    gamma_groups: ArrayLike,
    grid: int | Sequence[float] = 21,
    *,
    method: str = "block",
    num_groups: int | None = None,
    jitter: float | None = None,
) -> Array:
    """The line-search table: LML if group ``g`` alone were set to ``grid[k]``.

    Args:
        params: GP hyperparameters.
        x: ``(n, d)`` inputs; y: ``(n,)`` or ``(n, p)`` outputs.
        groups: ``(n,)`` int group ids in ``[0, G)``, every group non-empty.
        gamma_groups: ``(G,)`` current leverages.
        grid: odd int ``K`` (``linspace(-1, 1, K)``) or a ``(K,)`` array of candidates.
        method: ``"block"`` (identity 3, default) or ``"naive"`` (one ``n x n`` Cholesky
            per entry, mapped sequentially).
        num_groups: ``G``; default ``max(groups) + 1``.
        jitter: relative diagonal jitter (:func:`levjax.gp.default_jitter`).

    Returns:
        ``(G, K)`` array of log marginal likelihoods.
    """
    if not isinstance(method, str) or method not in ("block", "naive"):
        raise ValueError(f"method must be 'block' or 'naive', got {method!r}")
    x, y = _checks.training_xy(x, y)
    n, d = x.shape
    g, G = validate_groups(groups, n, num_groups, allow_padding=False)
    gp.check_params(params, d)
    gamma_groups = _checks.as_array("gamma_groups", gamma_groups, (1,), x.dtype)
    if gamma_groups.shape[0] != G:
        raise ValueError(f"gamma_groups must have shape ({G},), got {tuple(gamma_groups.shape)}")
    _checks.check_leverage("gamma_groups", gamma_groups)
    m = int(np.bincount(g, minlength=G).max())
    (xs, ys, mmask, _, grid), label = canonical_args(x, y, g, G, m, grid)
    table = table_jit(
        params.astype(x.dtype),
        xs,
        ys,
        mmask,
        to_canonical(gamma_groups, label),
        grid,
        gp.resolve_jitter(jitter, x.dtype),
        method,
    )
    return table[label]


def optimize(
    params: gp.GPParams | None,
    x: ArrayLike,
    y: ArrayLike,
    groups: ArrayLike,
    *,
    options: AscentOptions | None = None,
    num_groups: int | None = None,
    fit_params: bool = False,
    fit_steps: int = 200,
    jitter: float | None = None,
    init_gamma: ArrayLike | None = None,
    approx: RandomFeatures | None = None,
    fit_points: int = 2000,
    **ascent: Any,
) -> LeverageResult:
    """Optimise one leverage per group by coordinate ascent on the LML (one jitted loop).

    Args:
        params: GP hyperparameters, or ``None`` to fit them (see ``fit_params``).
        x: ``(n, d)`` inputs; y: ``(n,)`` or ``(n, p)`` outputs.
        groups: ``(n,)`` int group ids in ``[0, G)`` (integral floats such as ``2.0``
            count as those integers); every group non-empty, ``G >= 2``. ``-1`` is no
            id here (it is padding in :func:`optimize_partitions`) and is refused, as
            are ids beyond ``G``. ``groups = arange(n)`` gives per-datum leverages. The
            result does not depend on the numbering or on the order of the rows.
        options: how the ascent runs (:class:`AscentOptions`: grid, refine, max_iters,
            method, refresh_every, tol); default ``AscentOptions()``.
        num_groups: ``G``; default ``max(groups) + 1``.
        fit_params: fit the hyperparameters by maximising the LML at ``γ = 1`` (all points
            treated as good) *once, before the ascent* — the default when ``params`` is
            ``None`` (starting from :func:`levjax.gp.median_heuristic`). They are then
            held fixed during the ascent, so the leverages explain the disagreement
            between groups instead of an inflated noise level.
        fit_steps: Adam steps of that fit (an integer >= 1, checked also when unused).
        jitter: relative diagonal jitter, a finite number >= 0
            (:func:`levjax.gp.default_jitter`).
        init_gamma: ``(G,)`` leverages in ``[-1, 1]`` to start the ascent from; default
            all ``+1`` (the paper's start).
        approx: ``None`` (default): the exact leveraged GP. A
            :class:`levjax.approx.RandomFeatures`: the random-feature leveraged GP (one
            model for any number of points, ``O(n D²)`` per iteration, data streamed in
            chunks), whose ascent moves many groups per iteration (module
            :mod:`levjax.leverage._features`); ``max_iters`` then counts iterations
            (default 100); ``method`` and ``refresh_every`` do not apply and are refused.
        fit_points: with ``approx``, hyperparameters are fitted (exact GP, ``γ = 1``) on
            at most this many points, evenly spread (:func:`levjax.preprocessing.subsample`).
        **ascent: fields of :class:`AscentOptions` given as keywords (they replace those
            of ``options``), e.g. ``grid=11, max_iters=40``.

    Returns:
        :class:`LeverageResult`. Inside a ``jit`` (``x``, ``y`` traced, ``groups``
        closed over), inputs that cannot be used give NaN leverages and
        ``converged = False`` (module docs).

    Raises:
        ValueError: bad shapes, values or options (named in the message).
        levjax.gp.NotPositiveDefiniteError: an eager call whose Gram matrix cannot be
            factorised.

    Examples:
        Two groups agree with ``sin x``; the third is reversed and gets a negative
        leverage:

        >>> import jax.numpy as jnp
        >>> from levjax import gp, leverage
        >>> x = jnp.tile(jnp.linspace(0.0, 3.0, 20), 3)
        >>> groups = jnp.repeat(jnp.arange(3), 20)
        >>> y = jnp.where(groups == 2, -1.0, 1.0) * jnp.sin(x)
        >>> params = gp.GPParams(amplitude=1.0, lengthscale=1.0, noise=0.1)
        >>> res = leverage.optimize(params, x, y, groups, grid=11)
        >>> [round(float(g), 1) for g in res.gamma]
        [1.0, 1.0, -1.0]
        >>> bool(res.lml > res.lml_history[0])
        True
    """
    options = resolve_options(options, ascent)
    x, y = _checks.training_xy(x, y)
    n, d = x.shape
    g, G = validate_groups(groups, n, num_groups, allow_padding=False)
    fit_steps = _checks.check_count("fit_steps", fit_steps)
    if not isinstance(fit_params, bool | np.bool_):
        raise ValueError(f"fit_params must be True or False, got {fit_params!r:.40}")
    jitter = gp.resolve_jitter(jitter, x.dtype)
    params, fit_default = resolve_params(params, x, y, d)
    if init_gamma is None:
        init = jnp.ones((G,), x.dtype)
    else:
        init = _checks.as_array("init_gamma", init_gamma, (1,), x.dtype)
        if init.shape != (G,):
            raise ValueError(f"init_gamma must have shape ({G},), got {tuple(init.shape)}")
        _checks.check_leverage("init_gamma", init)
    fit = fit_steps if (fit_params or fit_default) else 0
    if approx is not None:
        res = optimize_features(params, x, y, g, G, init, options, approx, fit, fit_points, jitter)
        return raise_if_unusable(res, "leverage.optimize")
    m = int(np.bincount(g, minlength=G).max())
    args, label = canonical_args(x, y, g, G, m, options.grid)
    out = optimize_jit(
        params,
        *args,
        jitter,
        to_canonical(init, label),
        options=options,
        fit_steps=fit,
    )
    return raise_if_unusable(
        canonical_result(exact_result(out), args[3], label), "leverage.optimize"
    )


def raise_if_unusable(res: LeverageResult, what: str, where: str = "") -> LeverageResult:
    """``res``, or (a concrete result the ascent's guard marked: NaN leverages) a
    ``ValueError``; under ``jit`` the NaN leverages are the signal."""
    if _checks.is_concrete(res.gamma):
        bad = np.isnan(np.asarray(res.gamma)).reshape(-1, res.gamma.shape[-1]).any(axis=1)
        if bad.any():
            parts = f" (partitions {np.flatnonzero(bad)[:5].tolist()})" if where else ""
            raise gp.NotPositiveDefiniteError(
                f"{what}: the noisy Gram matrix is not numerically positive definite even "
                f"with jitter{parts}; increase params.noise or pass a larger jitter="
            )
    return res


def optimize_partitions(
    params: gp.GPParams | None,
    x: ArrayLike,
    y: ArrayLike,
    groups: ArrayLike,
    *,
    options: AscentOptions | None = None,
    num_groups: int | None = None,
    fit_params: bool = False,
    fit_steps: int = 200,
    jitter: float | None = None,
    devices: Sequence[Any] | None = None,
    vectorize: str = "auto",
    **ascent: Any,
) -> LeverageResult:
    """:func:`optimize` on many independent partitions in one vmapped (and sharded) call.

    Args:
        params: shared GP hyperparameters, or ``None`` to fit them on each partition
            (vmapped) at ``γ = 1`` before its ascent.
        x: ``(P, n, d)``; y: ``(P, n)`` or ``(P, n, p)``; groups: ``(P, n)`` int.
            Partitions of different sizes are padded to a common ``n``: a point whose
            group id is ``-1`` is padding (see the module docs). Group ids are local to
            each partition, in ``[0, G)``; an id with no points in a partition is an empty
            group there (never moved, ``gamma = 1``). Every partition needs two groups
            with points.
        devices: the devices to shard the partition axis over (``shard_map``); default
            all of ``jax.devices()`` — after ``jax.distributed.initialize`` that is every
            process's devices: every process then calls this function with the same
            arguments, computes its own share of the partitions and receives the whole
            result (``docs/scaling.md``). ``P`` need not be a multiple of the device
            count (padded with copies, then dropped).
        vectorize: how each device runs its partitions inside the one compiled call:
            ``"vmap"`` (one batched ascent: fills an accelerator, but every partition
            runs as many iterations as the slowest) or ``"map"`` (``lax.map``, one after
            another, each stopping on its own: faster on CPU, where one partition already
            keeps the cores busy). ``"auto"`` (default) picks ``"map"`` on CPU and
            ``"vmap"`` elsewhere. Results are identical.
        options, num_groups, fit_params, fit_steps, jitter, **ascent: as :func:`optimize`.

    Returns:
        :class:`LeverageResult` with a leading partition axis ``P`` on every field.

    Examples:
        Two partitions of three groups each; partition 1 has its reversed group first
        and one group padded away (id ``-1``):

        >>> import jax.numpy as jnp
        >>> from levjax import gp, leverage
        >>> x = jnp.tile(jnp.linspace(0.0, 3.0, 20), 3)
        >>> sign = jnp.array([[1.0, 1.0, -1.0], [-1.0, 1.0, 1.0]])
        >>> groups = jnp.repeat(jnp.arange(3), 20)
        >>> y = jnp.stack([sign[p][groups] * jnp.sin(x) for p in range(2)])
        >>> groups = jnp.stack([groups, groups])
        >>> params = gp.GPParams(amplitude=1.0, lengthscale=1.0, noise=0.1)
        >>> res = leverage.optimize_partitions(params, jnp.stack([x, x]), y, groups, grid=11)
        >>> res.gamma.shape
        (2, 3)
        >>> [[round(float(g), 1) for g in row] for row in res.gamma]
        [[1.0, 1.0, -1.0], [-1.0, 1.0, 1.0]]
    """
    options = resolve_options(options, ascent)
    x, y = _checks.training_xy(x, y, lead=1)
    P, n, d = x.shape
    garr = integer_ids("groups", groups, (P, n))
    if num_groups is not None:
        num_groups = _checks.check_count("num_groups", num_groups)
    checked = [
        validate_groups(garr[i], n, num_groups, allow_padding=True, where=f"[{i}]")
        for i in range(P)
    ]
    G = max(Gi for _, Gi in checked) if num_groups is None else num_groups
    m_max = max(int(np.bincount(gi[gi >= 0], minlength=G).max()) for gi, _ in checked)
    garr = np.stack([gi for gi, _ in checked])
    fit_steps = _checks.check_count("fit_steps", fit_steps)
    if not isinstance(fit_params, bool | np.bool_):
        raise ValueError(f"fit_params must be True or False, got {fit_params!r:.40}")
    jitter = gp.resolve_jitter(jitter, x.dtype)
    real = garr >= 0
    if _checks.is_concrete(x, y):
        params, fit_default = resolve_params(params, np.asarray(x)[real], np.asarray(y)[real], d)
    else:
        params, fit_default = resolve_params(params, x, y, d)
    if vectorize == "auto":
        vectorize = "map" if jax.default_backend() == "cpu" else "vmap"
    if not isinstance(vectorize, str) or vectorize not in ("vmap", "map"):
        raise ValueError(f"vectorize must be 'auto', 'vmap' or 'map', got {vectorize!r}")
    static = dict(
        options=options,
        fit_steps=fit_steps if (fit_params or fit_default) else 0,
        vectorize=vectorize,
    )
    (xs, ys, mmask, gc, grid), label = canonical_args(x, y, garr, G, m_max, options.grid)
    ones = jnp.ones((G,), x.dtype)

    if devices is not None and (
        isinstance(devices, str | bytes)
        or not hasattr(devices, "__iter__")
        or not all(isinstance(dv, jax.Device) for dv in devices)
        or not len(tuple(devices))
    ):
        raise ValueError(
            f"devices must be a non-empty sequence of JAX devices, got {devices!r:.80}"
        )
    devices = tuple(jax.devices() if devices is None else devices)
    arrays = [xs, ys, mmask, gc]
    shared = (params, grid, jitter, ones)
    if len(devices) > 1:
        pad = (-P) % len(devices)
        if pad:
            arrays = [jnp.concatenate([a, jnp.repeat(a[:1], pad, axis=0)]) for a in arrays]
        run = sharded_fn(devices, tuple(sorted(static.items())))
        if all(dv.process_index == jax.process_index() for dv in devices):
            out = run(shared, *arrays)
        else:  # devices of several processes (jax.distributed): global arrays in and out
            out = global_call(run, devices, shared, arrays)
        out = jax.tree_util.tree_map(lambda a: a[:P], out)
    else:
        out = batched_jit(shared, *arrays, **static)
    res = canonical_result(exact_result(out), gc, label)
    return raise_if_unusable(res, "leverage.optimize_partitions", where="partitions")
