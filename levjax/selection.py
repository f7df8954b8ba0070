r"""Data-driven GP hyperparameters for leverage estimation (replacing a hand-set factor).

Hyperparameters fitted by the LML at ``γ = 1`` on data that hold bad demonstrators are
chosen to *explain* those demonstrators — shorter lengthscales and a larger noise level
turn their disagreement into wiggles or noise, and the leverage ascent then has nothing
left to discount. The rule here asks a question the bad minority cannot dominate:

**Robust leave-one-demonstrator-out predictive likelihood.** For hyperparameters ``θ``,
hold out each group ``g`` (demonstrator) in turn and predict its points from every other
group's data. The block form of the closed-form leave-one-out identities (Sundararajan &
Keerthi 2001) gives all groups from the diagonal blocks of one ``n x n`` inverse
:math:`M = K_\theta^{-1}` and
:math:`\alpha = M y`: the held-out residuals of group ``g`` are
:math:`r_g = (M_{gg})^{-1} \alpha_g` and their covariance is :math:`(M_{gg})^{-1}`, so

.. math::

    \ell_i(\theta) = \sum_{c=1}^{p} \log \mathcal N\big(r_{ic};\, 0,\, [(M_{gg})^{-1}]_{ii}\big)

is point ``i``'s held-out log density with its whole demonstrator held out. The rule
maximises the **median over points** of :math:`\ell_i`: the hyperparameters under which a
typical demonstration is best predicted by the *other* demonstrators. The median is
robust twice over: to the bad minority of demonstrators (whose points an LML fit, a *sum*
over all points, accommodates with short lengthscales and a large noise level), and to
the rare large disagreements among good demonstrators (lane-change timing), which set a
Gaussian fit's noise level although most actions agree far more closely. The search is
over multiples of a base fit (lengthscales x ``a``, noise x ``b``), a grid the
sensitivity figures reuse. ``aggregate="group"`` scores the median over *groups* of
their joint held-out density per point instead (measured: it chose the base fit itself
on the driving data, and the inexperienced drivers kept γ ≈ 1).

:func:`alternate` is the other candidate measured (docs/results.md, "what we tried"): leverage
ascent and an LML refit of ``θ`` at the current leverages in turn, each step accepted
only if the joint LML rises (so it never falls).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks, gp, leverage, linalg
from levjax._groups import slot_layout, to_slots, validate_groups

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__ = [
    "DEFAULT_LENGTHSCALE_SCALES",
    "DEFAULT_NOISE_SCALES",
    "Selection",
    "AlternationResult",
    "group_cv_scores",
    "select_hyperparameters",
    "alternate",
]

#: Lengthscale and noise multipliers the rule searches (log-spaced around the base fit).
DEFAULT_LENGTHSCALE_SCALES = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
DEFAULT_NOISE_SCALES = (0.125, 0.25, 0.5, 1.0, 2.0)


class Selection(NamedTuple):
    """Result of :func:`select_hyperparameters`.

    Attributes:
        params: the chosen :class:`levjax.gp.GPParams`.
        base: the base fit the multipliers apply to.
        lengthscale_scales: ``(A,)``; noise_scales: ``(B,)`` the grid.
        scores: ``(A, B)`` the rule's criterion (see ``aggregate``) at every multiplier.
        best: ``(a, b)`` indices of the choice in the grid.
    """

    params: gp.GPParams
    base: gp.GPParams
    lengthscale_scales: np.ndarray
    noise_scales: np.ndarray
    scores: np.ndarray
    best: tuple[int, int]


@partial(jax.jit, static_argnames=("G", "m"))
def _cv_core(params, xs, ys, mmask, gamma_groups, jitter, G, m):
    """Per-group held-out log density (summed over the group's points) in slot layout."""
    mask = mmask.reshape(-1)
    k = gp.noisy_gram(params, xs, jnp.repeat(gamma_groups, m), jitter, mask)
    y2 = jnp.where(mask[:, None], ys, 0.0)
    chol = linalg.cholesky(k)
    ok = linalg.chol_ok(chol)
    # Only M's diagonal blocks are needed: with M = L⁻ᵀ L⁻¹, M_gg = (L⁻¹[:, B_g])ᵀ L⁻¹[:, B_g],
    # so L⁻¹ (a block inverse in XLA products) and an n² m product replace M itself.
    linv = linalg.inv_lower(chol).reshape(-1, G, m)
    blocks = jnp.einsum("igk,igl->gkl", linv, linv)
    alpha = linalg.cho_solve(chol, y2)
    p = y2.shape[1]
    mm2 = mmask[:, :, None] & mmask[:, None, :]
    blocks = jnp.where(mm2, blocks, jnp.eye(m, dtype=k.dtype))
    lc = jnp.linalg.cholesky(blocks)
    ab = alpha.reshape(G, m, p)
    sol = jax.vmap(linalg.cho_solve)(lc, ab)
    quad = jnp.sum(ab * sol, axis=(1, 2))
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(lc, axis1=1, axis2=2)), axis=1)
    count = jnp.sum(mmask, axis=1).astype(k.dtype)
    out = -0.5 * quad + 0.5 * p * logdet - 0.5 * count * p * jnp.log(2.0 * jnp.pi)
    # per point: its marginal held-out density (its whole group held out); sol = r_g
    eye = jnp.broadcast_to(jnp.eye(m, dtype=k.dtype), (G, m, m))
    var = jnp.diagonal(jax.vmap(linalg.cho_solve)(lc, eye), axis1=1, axis2=2)[..., None]
    pt = jnp.sum(-0.5 * sol**2 / var - 0.5 * jnp.log(2.0 * jnp.pi * var), axis=2)
    pt = jnp.where(ok, pt, -jnp.inf)
    return jnp.where(ok, out, -jnp.inf), count, jnp.where(mmask, pt, jnp.nan)


@partial(jax.jit, static_argnames=("G", "m", "aggregate"))
def _grid_scores(base, a, b, xs, ys, mmask, jitter, *, G, m, aggregate):
    """The rule's criterion at every ``(a_k, b_k)``: one compiled ``lax.map`` over the grid
    (sequential, so memory stays one ``n x n`` problem)."""
    ones = jnp.ones((G,), xs.dtype)

    def one(ab):
        p = base.replace(lengthscale=base.lengthscale * ab[0], noise=base.noise * ab[1])
        tot, cnt, pt = _cv_core(p, xs, ys, mmask, ones, jitter, G, m)
        return jnp.nanmedian(pt) if aggregate == "point" else jnp.median(tot / cnt)

    return jax.lax.map(one, jnp.stack([a, b], axis=1))


def _prepared(x, y, groups, num_groups):
    x, y = _checks.training_xy(x, y)
    g, G = validate_groups(groups, x.shape[0], num_groups, allow_padding=False)
    index, mmask = slot_layout(g, G)
    return x, y, g, G, index, mmask


def group_cv_scores(
    params: gp.GPParams,
    x: ArrayLike,
    y: ArrayLike,
    groups: ArrayLike,
    gamma: ArrayLike | None = None,
    *,
    num_groups: int | None = None,
    jitter: float | None = None,
) -> Array:
    """Leave-one-group-out log predictive density of every group, per point.

    Args:
        params: GP hyperparameters (``(d,)`` or scalar lengthscale).
        x: ``(n, d)``; y: ``(n,)`` or ``(n, p)``; groups: ``(n,)`` int ids in ``[0, G)``.
        gamma: optional ``(G,)`` leverages of the groups (default all ``+1``).
        num_groups: ``G``; default ``max(groups) + 1``.
        jitter: relative diagonal jitter (default :func:`levjax.gp.default_jitter`).

    Returns:
        ``(G,)`` :math:`\\ell_g / m_g` (``-inf`` everywhere if the Gram matrix cannot be
        factorised).

    Example:
        >>> import jax.numpy as jnp
        >>> from levjax import gp, selection
        >>> x = jnp.linspace(0.0, 3.0, 16)[:, None]
        >>> groups = jnp.arange(16) % 4  # four interleaved demonstrators
        >>> y = jnp.where(groups == 2, -1.0, 1.0) * jnp.sin(x[:, 0])  # group 2 reversed
        >>> s = selection.group_cv_scores(gp.GPParams.create(1.0, 1.0, 0.1), x, y, groups)
        >>> int(jnp.argmin(s))
        2
    """
    x, y, g, G, index, mmask = _prepared(x, y, groups, num_groups)
    gp.check_params(params, x.shape[1])
    gam = jnp.ones((G,), x.dtype) if gamma is None else jnp.asarray(gamma, x.dtype)
    if gam.shape != (G,):
        raise ValueError(f"gamma must have shape ({G},), got {tuple(gam.shape)}")
    _checks.check_leverage("gamma", np.asarray(gam))
    jit = gp.resolve_jitter(jitter, x.dtype)
    total, count, _ = _cv_core(
        params.astype(x.dtype),
        to_slots(x, index),
        to_slots(y, index),
        jnp.asarray(mmask),
        gam,
        jit,
        G,
        mmask.shape[1],
    )
    return total / count


def select_hyperparameters(
    x: ArrayLike,
    y: ArrayLike,
    groups: ArrayLike,
    *,
    base: gp.GPParams | None = None,
    lengthscale_scales: Sequence[float] = DEFAULT_LENGTHSCALE_SCALES,
    noise_scales: Sequence[float] = DEFAULT_NOISE_SCALES,
    num_groups: int | None = None,
    fit_points: int = 1000,
    fit_steps: int = 200,
    jitter: float | None = None,
    aggregate: str = "point",
) -> Selection:
    """Hyperparameters for leverage estimation by the robust leave-one-group-out rule.

    Args:
        x, y, groups: regression data with group ids (see :func:`group_cv_scores`).
        base: the hyperparameters the multipliers scale; default the ARD LML fit at
            ``γ = 1`` on at most ``fit_points`` points (:func:`levjax.gp.fit_hyperparameters`
            semantics: an evenly spread subset, ``fit_steps`` Adam steps).
        lengthscale_scales: ``(A,)`` multipliers of every lengthscale.
        noise_scales: ``(B,)`` multipliers of the noise standard deviation (both: a number
            or a 1-d sequence of finite numbers > 0; bools, strings, 2-d arrays refused).
        num_groups, jitter: as :func:`group_cv_scores`.
        fit_points, fit_steps: integers >= 1 (bools and floats are refused).
        aggregate: ``"point"`` (default): the median over points of their held-out log
            density (module docs); ``"group"``: the median over groups of
            :func:`group_cv_scores`.

    Returns:
        :class:`Selection`: the ``(a, b)`` maximising the aggregate (ties: the first,
        i.e. the smallest multipliers).

    Example:
        >>> import jax, jax.numpy as jnp
        >>> from levjax import selection
        >>> x = jax.random.uniform(jax.random.PRNGKey(0), (60, 1), minval=-2, maxval=2)
        >>> groups = jnp.arange(60) // 10
        >>> y = jnp.sin(2 * x[:, 0]) + 0.05 * jax.random.normal(jax.random.PRNGKey(1), (60,))
        >>> sel = selection.select_hyperparameters(x, y, groups, fit_steps=50)
        >>> sel.scores.shape, bool(jnp.isfinite(sel.scores).all())
        ((6, 5), True)
    """
    if aggregate not in ("point", "group"):
        raise ValueError(f"aggregate must be 'point' or 'group', got {aggregate!r}")
    fit_points = _checks.check_count("fit_points", fit_points)
    fit_steps = _checks.check_count("fit_steps", fit_steps)
    x, y, g, G, index, mmask = _prepared(x, y, groups, num_groups)
    scales = {}
    for name, raw in (("lengthscale_scales", lengthscale_scales), ("noise_scales", noise_scales)):
        arr = np.asarray(_checks.as_array(name, raw, (0, 1)))
        v = arr.astype(np.float64).reshape(-1)
        scales[name] = v
        if arr.dtype == bool or v.size == 0 or not np.all(np.isfinite(v) & (v > 0)):
            raise ValueError(f"{name} must be a non-empty list of positive numbers, got {v}")
    if base is None:
        base = gp.fit_hyperparameters(x, y, max_points=fit_points, steps=fit_steps, ard=True).params
    gp.check_params(base, x.shape[1])
    base = base.astype(x.dtype)
    jit = gp.resolve_jitter(jitter, x.dtype)
    xs, ys, mm = to_slots(x, index), to_slots(y, index), jnp.asarray(mmask)
    a_s, b_s = scales["lengthscale_scales"], scales["noise_scales"]
    aa, bb = np.meshgrid(a_s, b_s, indexing="ij")
    scores = np.asarray(
        _grid_scores(
            base,
            jnp.asarray(aa.ravel(), x.dtype),
            jnp.asarray(bb.ravel(), x.dtype),
            xs,
            ys,
            mm,
            jit,
            G=G,
            m=mmask.shape[1],
            aggregate=aggregate,
        )
    ).reshape(aa.shape)
    flat = int(np.argmax(np.where(np.isfinite(scores), scores, -np.inf)))
    best = (flat // b_s.size, flat % b_s.size)
    chosen = base.replace(
        lengthscale=base.lengthscale * a_s[best[0]], noise=base.noise * b_s[best[1]]
    )
    return Selection(chosen, base, a_s, b_s, scores, best)


class AlternationResult(NamedTuple):
    """Result of :func:`alternate`.

    Attributes:
        params: final hyperparameters; gamma: ``(G,)`` final leverages.
        lml_history: joint LML after every half-step (ascent, refit, ascent, ...),
            non-decreasing.
        rounds: number of (ascent, refit) rounds run.
    """

    params: gp.GPParams
    gamma: jax.Array
    lml_history: np.ndarray
    rounds: int


def alternate(
    params: gp.GPParams,
    x: ArrayLike,
    y: ArrayLike,
    groups: ArrayLike,
    *,
    num_groups: int | None = None,
    max_rounds: int = 5,
    fit_points: int = 1000,
    fit_steps: int = 100,
    tol: float = 1e-6,
    **ascent_options: Any,
) -> AlternationResult:
    """Joint ascent of the LML over leverages and hyperparameters, in turn.

    Each round: leverage coordinate ascent from the current leverages
    (:func:`levjax.leverage.optimize`, never lowers the LML), then an LML refit of the
    hyperparameters at the current leverages (Adam on at most ``fit_points`` points),
    accepted only if the full joint LML rises. Stops when a round raises the LML by less
    than ``tol * max(1, |LML|)`` or after ``max_rounds``. ``max_rounds``, ``fit_points``
    and ``fit_steps`` must be integers >= 1 and ``tol`` finite and >= 0 (``ValueError``).

    Example:
        >>> import jax, jax.numpy as jnp
        >>> from levjax import gp, selection
        >>> x = jnp.linspace(-2, 2, 40)[:, None]
        >>> y = jnp.sin(2 * x[:, 0]).at[30:].multiply(-1.0)
        >>> r = selection.alternate(gp.GPParams.create(1.0, 1.0, 0.1), x, y,
        ...                         jnp.arange(40) // 10, max_rounds=2, fit_steps=20)
        >>> bool(jnp.all(jnp.diff(jnp.asarray(r.lml_history)) >= -1e-6)), float(r.gamma[3]) < 0
        (True, True)
    """
    max_rounds = _checks.check_count("max_rounds", max_rounds)
    fit_points = _checks.check_count("fit_points", fit_points)
    fit_steps = _checks.check_count("fit_steps", fit_steps)
    tol = _checks.check_real("tol", tol, 0.0)
    x, y, g, G, index, mmask = _prepared(x, y, groups, num_groups)
    gp.check_params(params, x.shape[1])
    params = params.astype(x.dtype)
    gamma = jnp.ones((G,), x.dtype)

    def joint(p, gam):
        return float(gp.log_marginal_likelihood(p, x, y, gam[g]))

    hist = [joint(params, gamma)]
    rounds = 0
    while rounds < max_rounds:
        rounds += 1
        start = hist[-1]
        res = leverage.optimize(params, x, y, g, num_groups=G, init_gamma=gamma, **ascent_options)
        gamma = res.gamma
        hist.append(joint(params, gamma))
        fit = gp.fit_hyperparameters(
            x, y, gamma[g], init=params, steps=fit_steps, max_points=fit_points, strata=g
        )
        cand = joint(fit.params, gamma)
        if cand > hist[-1]:
            params = fit.params
            hist.append(cand)
        else:
            hist.append(hist[-1])
        if hist[-1] - start <= tol * max(1.0, abs(start)):
            break
    return AlternationResult(params, gamma, np.asarray(hist), rounds)
