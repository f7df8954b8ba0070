"""The leverage recipe of the pipeline as one public function, for anyone's data.

:func:`estimate_leverages` is exactly what ``levjax reproduce`` does in its leverage
stage, and what ``levjax leverages DATA`` runs on a user's file:

1. standardise the inputs (statistics of all points, all partitions);
2. centre the outputs (their mean removed: a leverage scales and flips the GP's
   function, so with a zero-mean prior a non-zero output mean would pay for any γ < 1);
3. choose the hyperparameters on (a subsample of) the first partition by ``rule``:
   ``"cv"`` (default) — the leave-one-demonstrator-out rule of
   :func:`levjax.selection.select_hyperparameters`, no hand-set factor — or ``"fit"``,
   the log-marginal-likelihood fit at γ = 1;
4. optimise every partition's demonstrator leverages by coordinate ascent
   (:func:`levjax.leverage.optimize_partitions`) — or, with ``approx=RandomFeatures(...)``,
   all demonstrators of all partitions in *one* random-feature model
   (:func:`levjax.leverage.optimize` with ``approx``), so that every demonstrator is
   judged against all the others, not only the ones in its partition.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from levjax import _checks, gp, leverage, preprocessing, selection
from levjax._groups import integer_ids
from levjax.approx import RandomFeatures
from levjax.kernels import Kernel, Stationary

if TYPE_CHECKING:
    from jax.typing import ArrayLike

__all__ = ["RULES", "LeverageEstimate", "estimate_leverages", "leverage_hyperparameters"]

#: The hyperparameter rules of :func:`estimate_leverages`.
RULES = ("cv", "fit")


class LeverageEstimate(NamedTuple):
    """Result of :func:`estimate_leverages` (``P`` = partitions, ``G`` = demonstrators).

    Attributes:
        gamma: ``(P, G)`` (or ``(G,)`` for unpartitioned input) leverage per demonstrator.
        lml: ``(P,)`` (or scalar) log marginal likelihood at the optimum.
        num_iters: ``(P,)`` (or scalar) coordinate-ascent sweeps.
        params: the hyperparameters of the ascent (standardised inputs, centred outputs).
        scaler: the input :class:`levjax.preprocessing.Standardizer`.
        y_mean: ``(p,)`` the output mean removed.
        cv_scores: the ``"cv"`` rule's score grid (empty for ``"fit"``).
        cv_best: the chosen grid cell ``(a, b)``.
        seconds: wall time.
        support: ``(P, G)`` (or ``(G,)``) :func:`levjax.leverage.support` of every
            demonstrator in its partition: near 0, nobody else visits its states and its
            leverage is not identified by the data (it stays near its start, +1).
            Measured with the fitted lengthscale for any stationary kernel; ``None``
            for a kernel without one.
        ids: ``(G,)`` the demonstrator id of each column of ``gamma`` and ``support``
            (the distinct ids of ``groups``, ascending).
    """

    gamma: np.ndarray
    lml: np.ndarray
    num_iters: np.ndarray
    params: gp.GPParams
    scaler: preprocessing.Standardizer
    y_mean: np.ndarray
    cv_scores: np.ndarray
    cv_best: tuple
    seconds: float
    support: np.ndarray | None = None
    ids: np.ndarray | None = None


def leverage_hyperparameters(
    z: ArrayLike,
    yc: ArrayLike,
    groups: ArrayLike,
    *,
    rule: str,
    max_points: int,
    steps: int,
    ard: bool = True,
    kernel: Kernel | None = None,
) -> tuple[gp.GPParams, np.ndarray, tuple[int, int]]:
    """The leverage ascent's hyperparameters for centred outputs ``yc`` by ``rule``
    (``"cv"`` or ``"fit"``) for the kernel family ``kernel`` (default the squared
    exponential); returns ``(params, cv score grid, chosen (a, b))`` (the grid is empty
    for ``"fit"``)."""
    if not isinstance(rule, str) or rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    max_points = _checks.check_count("max_points", max_points)
    steps = _checks.check_count("steps", steps)
    z, yc = _checks.training_xy(z, yc)
    groups = integer_ids("groups", groups, (z.shape[0],))
    # one subsample for both steps: every demonstrator keeps points (rows need not be
    # grouped by demonstrator), at most max_points in all
    idx = preprocessing.subsample(z.shape[0], max_points, groups)
    zs, ys, gs = np.asarray(z)[idx], np.asarray(yc)[idx], groups[idx]
    base = gp.fit_hyperparameters(zs, ys, steps=steps, ard=ard, kernel=kernel).params
    if rule == "fit":
        return base, np.zeros((0, 0)), (0, 0)
    _, dense = np.unique(gs, return_inverse=True)
    sel = selection.select_hyperparameters(zs, ys, dense.reshape(-1), base=base)
    return sel.params, sel.scores, sel.best


def estimate_leverages(
    x: ArrayLike,
    y: ArrayLike,
    groups: ArrayLike,
    *,
    num_groups: int | None = None,
    rule: str = "cv",
    max_points: int = 1000,
    steps: int = 200,
    grid: int = 21,
    approx: RandomFeatures | None = None,
    kernel: Kernel | None = None,
    ard: bool | None = None,
) -> LeverageEstimate:
    """Per-demonstrator leverages of demonstrations ``x``, ``y`` with no labels of quality.

    Args:
        x: ``(n, d)`` inputs, or ``(P, n, d)`` for ``P`` partitions of equal size.
        y: ``(n, p)`` outputs (``(P, n, p)``).
        groups: ``(n,)`` (``(P, n)``) demonstrator id of every point: any integers
            (negative ones too; integral floats such as ``2.0`` count as those integers).
            The result has one column per distinct id, in ascending order (``ids``), so
            neither the spelling nor the order of the ids changes it. Every partition
            needs at least two demonstrators; an id without points in a partition gets
            a NaN leverage there.
        num_groups: optional ``G``: then the ids must be exactly ``0 .. G-1``, each with
            points (refused otherwise), and column ``i`` is id ``i``.
        rule: ``"cv"`` or ``"fit"`` (module docs).
        max_points: points of the first partition the hyperparameters are chosen on
            (an integer >= 1).
        steps: Adam steps of the likelihood fit (an integer >= 1).
        grid: leverage grid size of the line searches (an odd int >= 3).
        approx: ``None`` (exact GP per partition) or a
            :class:`levjax.approx.RandomFeatures`: one model of every point; a
            demonstrator id is then ``(partition, id)`` (ids local to partitions stay
            distinct demonstrators), and ``lml`` / ``num_iters`` are the one model's,
            repeated for every partition.
        kernel: the base kernel family (a :class:`levjax.kernels.Kernel` value; default
            the squared exponential): its hyperparameters are fitted as ``rule`` says,
            starting from the median heuristic's amplitude and lengthscale for a
            stationary kernel. Random features (``approx``) need a stationary one.
        ard: one lengthscale per input dimension (True) or one for all (False), for
            a stationary ``kernel``; default True for a stationary kernel and False
            for any other (whose fields are fitted as they are given).

    Returns:
        :class:`LeverageEstimate`; ``gamma`` near 1 marks a demonstrator that agrees with
        the consensus, near 0 one that is ignored, below 0 one that is anti-correlated.

    Examples:
        Three demonstrators agree on ``y = sin(x)``, a fourth one reports ``-sin(x)``:

        >>> import numpy as np
        >>> from levjax.recipes import estimate_leverages
        >>> rng = np.random.default_rng(0)
        >>> x = rng.uniform(-3, 3, (160, 1))
        >>> groups = np.repeat(np.arange(4), 40)
        >>> y = np.sin(x) * np.where(groups == 3, -1.0, 1.0)[:, None]
        >>> y = y + 0.05 * rng.normal(size=y.shape)
        >>> est = estimate_leverages(x, y, groups, rule="fit", steps=50)
        >>> bool((est.gamma[:3] > 0.9).all()), bool(est.gamma[3] < -0.5)
        (True, True)
    """
    t0 = time.perf_counter()
    if not isinstance(rule, str) or rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    max_points = _checks.check_count("max_points", max_points)
    steps = _checks.check_count("steps", steps)
    leverage.make_grid(leverage.AscentOptions(grid=grid).checked().grid)
    if approx is not None and not isinstance(approx, RandomFeatures):
        raise ValueError(f"approx must be a levjax.approx.RandomFeatures, got {type(approx)}")
    if approx is not None:
        approx.checked()
    partitioned = np.ndim(x) == 3
    lead = 1 if partitioned else 0
    xs, ys, _, _ = _checks.training_data(x, y, lead=lead)
    g = integer_ids("groups", groups, tuple(xs.shape[:-1]))
    ids, dense = np.unique(g, return_inverse=True)
    dense = dense.reshape(g.shape).astype(np.int32)
    if num_groups is not None:
        G = _checks.check_count("num_groups", num_groups)
        if ids[0] < 0 or ids[-1] >= G:
            raise ValueError(
                f"groups must lie in [0, num_groups={G}) when num_groups is given, got ids "
                f"in [{ids[0]}, {ids[-1]}]"
            )
        if ids.size != G:
            missing = np.setdiff1d(np.arange(G), ids)[:5].tolist()
            raise ValueError(f"groups: ids {missing} in [0, num_groups={G}) have no points")
    G = int(ids.size)
    if not partitioned:
        dense = dense[None]
    for i, row in enumerate(dense):
        if np.unique(row).size < 2:
            where = f" (partition {i})" if partitioned else ""
            raise ValueError(
                f"groups{where} holds a single demonstrator: leverages are only identifiable "
                "relative to other demonstrators (need at least 2)"
            )
    xn = np.asarray(xs, np.float64)
    yn = np.asarray(ys, np.float64)
    if not partitioned:
        xn, yn = xn[None], yn[None]
    d = xn.shape[-1]
    mean, std = preprocessing.input_stats(xn.reshape(-1, d))
    z = (xn - mean) / std
    y_mean = yn.reshape(-1, yn.shape[-1]).mean(0)
    yc = yn - y_mean
    if ard is None:
        ard = kernel is None or isinstance(kernel, Stationary)
    params, scores, best = leverage_hyperparameters(
        z[0],
        yc[0],
        dense[0],
        rule=rule,
        max_points=max_points,
        steps=steps,
        ard=ard,
        kernel=kernel,
    )
    if approx is None:
        res = leverage.optimize_partitions(params, z, yc, dense, num_groups=G, grid=grid)
        gamma, lml, iters = np.array(res.gamma, np.float64), res.lml, res.num_iters
    else:
        gamma, lml, iters = _one_model(params, z, yc, dense, G, grid, approx)
    present = (dense[..., None] == np.arange(G)).any(axis=1)  # (P, G)
    gamma = np.where(present, gamma, np.nan)  # an id without points here: no leverage
    sup = None
    if isinstance(params.kernel, Stationary):
        sup = leverage.support_partitions(params.lengthscale, z, dense, num_groups=G)
    pick = (lambda a: np.asarray(a)) if partitioned else (lambda a: np.asarray(a)[0])
    return LeverageEstimate(
        gamma=pick(gamma),
        lml=pick(lml),
        num_iters=pick(iters),
        params=params,
        scaler=preprocessing.Standardizer(mean, std),
        y_mean=y_mean,
        cv_scores=np.asarray(scores),
        cv_best=tuple(int(b) for b in np.asarray(best).tolist()),
        seconds=time.perf_counter() - t0,
        support=None if sup is None else pick(sup),
        ids=ids,
    )


def _one_model(params, z, yc, g, G, grid, approx):
    """All partitions' demonstrators in one random-feature model: ``(P, G)`` leverages
    (NaN for an id with no points in a partition) and the model's LML and iterations
    repeated per partition."""
    P, n, d = z.shape
    ids = (np.arange(P)[:, None] * G + g).reshape(-1)
    present, dense = np.unique(ids, return_inverse=True)
    res = leverage.optimize(
        params,
        z.reshape(P * n, d),
        yc.reshape(P * n, -1),
        dense,
        num_groups=present.size,
        approx=approx,
        grid=grid,
    )
    gamma = np.full(P * G, np.nan)
    gamma[present] = np.asarray(res.gamma)
    rep = np.ones(P)
    return gamma.reshape(P, G), rep * float(res.lml), (rep * int(res.num_iters)).astype(int)
