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
from levjax.approx import RandomFeatures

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


def leverage_hyperparameters(
    z: ArrayLike,
    yc: ArrayLike,
    groups: ArrayLike,
    *,
    rule: str,
    max_points: int,
    steps: int,
    ard: bool = True,
) -> tuple[gp.GPParams, np.ndarray, tuple[int, int]]:
    """The leverage ascent's hyperparameters for centred outputs ``yc`` by ``rule``
    (``"cv"`` or ``"fit"``); returns ``(params, cv score grid, chosen (a, b))`` (the grid
    is empty for ``"fit"``)."""
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    # one subsample for both steps: every demonstrator keeps points (rows need not be
    # grouped by demonstrator), at most max_points in all
    idx = preprocessing.subsample(z.shape[0], max_points, groups)
    zs, ys, gs = np.asarray(z)[idx], np.asarray(yc)[idx], np.asarray(groups)[idx]
    base = gp.fit_hyperparameters(zs, ys, steps=steps, ard=ard).params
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
) -> LeverageEstimate:
    """Per-demonstrator leverages of demonstrations ``x``, ``y`` with no labels of quality.

    Args:
        x: ``(n, d)`` inputs, or ``(P, n, d)`` for ``P`` partitions of equal size.
        y: ``(n, p)`` outputs (``(P, n, p)``).
        groups: ``(n,)`` (``(P, n)``) int demonstrator id of every point, in
            ``[0, num_groups)``; in each partition every id needs at least one point.
        num_groups: ``G``; default ``max(groups) + 1``.
        rule: ``"cv"`` or ``"fit"`` (module docs).
        max_points: points of the first partition the hyperparameters are chosen on.
        steps: Adam steps of the likelihood fit.
        grid: leverage grid size of the line searches.
        approx: ``None`` (exact GP per partition) or a
            :class:`levjax.approx.RandomFeatures`: one model of every point; a
            demonstrator id is then ``(partition, id)`` (ids local to partitions stay
            distinct demonstrators), and ``lml`` / ``num_iters`` are the one model's,
            repeated for every partition.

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
    partitioned = np.ndim(x) == 3
    lead = 1 if partitioned else 0
    xs, ys, _, _ = _checks.training_data(x, y, lead=lead)
    g = np.asarray(groups)
    if g.shape != tuple(xs.shape[:-1]):
        raise ValueError(f"groups must have shape {tuple(xs.shape[:-1])}, got {g.shape}")
    if not np.issubdtype(g.dtype, np.integer):
        raise ValueError(f"groups must hold integer demonstrator ids, got dtype {g.dtype}")
    G = int(g.max()) + 1 if num_groups is None else int(num_groups)
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    xn = np.asarray(xs, np.float64)
    yn = np.asarray(ys, np.float64)
    if not partitioned:
        xn, yn, g = xn[None], yn[None], g[None]
    d = xn.shape[-1]
    mean, std = preprocessing.input_stats(xn.reshape(-1, d))
    z = (xn - mean) / std
    y_mean = yn.reshape(-1, yn.shape[-1]).mean(0)
    yc = yn - y_mean
    params, scores, best = leverage_hyperparameters(
        z[0], yc[0], g[0], rule=rule, max_points=max_points, steps=steps
    )
    if approx is None:
        res = leverage.optimize_partitions(params, z, yc, g, num_groups=G, grid=grid)
        gamma, lml, iters = res.gamma, res.lml, res.num_iters
    else:
        gamma, lml, iters = _one_model(params, z, yc, g, G, grid, approx)
    sup = leverage.support_partitions(params.lengthscale, z, g, num_groups=G)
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
        support=pick(sup),
    )


def _one_model(params, z, yc, g, G, grid, approx):
    """All partitions' demonstrators in one random-feature model: ``(P, G)`` leverages
    (``1`` for an id with no points in a partition) and the model's LML and iterations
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
    gamma = np.ones(P * G)
    gamma[present] = np.asarray(res.gamma)
    rep = np.ones(P)
    return gamma.reshape(P, G), rep * float(res.lml), (rep * int(res.num_iters)).astype(int)
