"""Hyperparameters from the data: a median heuristic and an Adam fit of the LML."""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
import optax

from levjax import _checks
from levjax._groups import integer_ids
from levjax.gp._core import masked_lml
from levjax.gp._params import FitResult, GPParams, prepare, resolve_jitter
from levjax.kernels import Kernel, Stationary
from levjax.preprocessing import subsample

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__: list[str] = []


def median_heuristic(
    x: ArrayLike, y: ArrayLike, *, max_points: int = 512, kernel: Kernel | None = None
) -> GPParams:
    """Initial hyperparameters from the data.

    ``lengthscale`` = median pairwise distance (on at most ``max_points`` evenly strided
    points), ``amplitude`` = standard deviation of ``y``, ``noise`` = 0.1 x amplitude.
    ``x`` ``(n, d)`` or ``(n,)``, ``y`` ``(n,)`` or ``(n, p)``: finite, ``n >= 1``;
    ``max_points`` an integer ``>= 1``. ``kernel``: the kernel family (default the
    squared exponential); a stationary kernel gets the heuristic's amplitude and
    lengthscale (its other fields kept), any other kernel is kept as given.

    Examples:
        >>> import numpy as np
        >>> from levjax import gp, kernels
        >>> x = np.linspace(0.0, 1.0, 11)[:, None]
        >>> p = gp.median_heuristic(x, np.sin(x[:, 0]), kernel=kernels.Matern32())
        >>> type(p.kernel).__name__, round(float(p.lengthscale), 2)
        ('Matern32', 0.4)
    """
    max_points = _checks.check_count("max_points", max_points)
    x, y = _checks.training_xy(x, y)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    xs = x[:: max(1, x.shape[0] // max_points)][:max_points]
    d2 = np.sum((xs[:, None, :] - xs[None, :, :]) ** 2, axis=-1)
    iu = np.triu_indices(xs.shape[0], k=1)
    dist = np.sqrt(d2[iu]) if iu[0].size else np.ones(1)
    ls = float(np.median(dist[dist > 0])) if np.any(dist > 0) else 1.0
    amp = float(np.std(y))
    amp = amp if amp > 0 else 1.0
    params = GPParams.create(amp, ls, 0.1 * amp)
    if kernel is None:
        return params
    if not isinstance(kernel, Kernel):
        raise ValueError(f"kernel must be a levjax.kernels.Kernel, got {type(kernel).__name__}")
    if isinstance(kernel, Stationary):
        kernel = kernel.replace(amplitude=params.amplitude, lengthscale=params.lengthscale)
    return GPParams.create(noise=params.noise, kernel=kernel)


def fit_core(
    raw0: ArrayLike,
    x: ArrayLike,
    y2: ArrayLike,
    gamma: ArrayLike,
    jitter: float | None,
    steps: int,
    learning_rate: float,
    mask: ArrayLike | None = None,
) -> tuple[GPParams, Array]:
    """Traceable Adam maximisation of :func:`masked_lml` over log-hyperparameters.

    Returns ``(params, lml_history (steps + 1,))``; vmap it to fit many problems at once.
    """
    opt = optax.adam(learning_rate)
    n = x.shape[0] if mask is None else jnp.sum(mask)
    n = n * y2.shape[1]

    def lml_of(raw):
        return masked_lml(GPParams.from_unconstrained(raw), x, y2, gamma, jitter, mask)

    def step(carry, _):
        raw, state = carry
        lml, g = jax.value_and_grad(lml_of)(raw)
        g = jax.tree_util.tree_map(lambda v: -v / n, g)
        updates, new_state = opt.update(g, state, raw)
        # A step from a point whose LML or gradient is not finite (in float32 a Gram
        # matrix with a vanishing noise level can stop factorising) is skipped: the fit
        # keeps the last finite point instead of returning NaN hyperparameters.
        ok = jnp.isfinite(lml) & jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree_util.tree_leaves(g)])
        )
        keep = lambda new, old: jax.tree_util.tree_map(  # noqa: E731
            lambda a, b: jnp.where(ok, a, b), new, old
        )
        return (keep(optax.apply_updates(raw, updates), raw), keep(new_state, state)), lml

    (raw, _), hist = jax.lax.scan(step, (raw0, opt.init(raw0)), None, length=steps)
    final = lml_of(raw)
    return GPParams.from_unconstrained(raw), jnp.concatenate([hist, final[None]])


fit_jit = jax.jit(fit_core, static_argnames=("steps",))


def check_log_leaves(params: GPParams) -> None:
    """Refuse (``ValueError`` naming the leaf) a concrete kernel leaf that is not a
    positive finite number: the fit moves every leaf in log space."""
    leaves = jax.tree_util.tree_leaves_with_path(params.kernel)
    for path, leaf in leaves:
        if _checks.is_concrete(leaf):
            v = np.asarray(leaf)
            if v.dtype.kind not in "iuf" or not np.all(np.isfinite(v) & (v > 0)):
                raise ValueError(
                    f"init.kernel{jax.tree_util.keystr(path)} must be positive and finite: "
                    "the fit moves every hyperparameter of the kernel in log space"
                )


def fit_hyperparameters(
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike | None = None,
    *,
    init: GPParams | None = None,
    steps: int = 200,
    learning_rate: float = 0.05,
    jitter: float | None = None,
    max_points: int | None = None,
    strata: ArrayLike | None = None,
    ard: bool = False,
    kernel: Kernel | None = None,
) -> FitResult:
    """Maximise the LML over ``(amplitude, lengthscale, noise)`` with Adam in log space.

    The whole optimisation is one jitted ``lax.scan`` on at most ``max_points`` points
    (an ``O(m³)`` step, so a subset keeps it cheap for large ``n``).

    Args:
        x, y, gamma: the data (see :func:`log_marginal_likelihood`).
        init: starting :class:`GPParams`; default :func:`median_heuristic` of the points
            fitted. A ``(d,)`` lengthscale in ``init`` fits one lengthscale per input
            dimension.
        steps: Adam steps (an integer >= 1).
        learning_rate: Adam learning rate (on log-parameters), a finite number > 0.
        jitter: relative diagonal jitter.
        max_points: fit on at most this many points, evenly spread
            (:func:`levjax.preprocessing.subsample`); default all of them.
        strata: optional ``(n,)`` ids (e.g. demonstrators) the subset keeps points of
            every one of, in proportion to their sizes.
        ard: one lengthscale per input dimension (a scalar starting lengthscale is
            repeated ``d`` times).
        kernel: the kernel family to fit when ``init`` is ``None`` (default the squared
            exponential): its amplitude and lengthscale start at the median heuristic's
            (:func:`median_heuristic`), every other field where it is given. Every leaf
            of the kernel is fitted (in log space: each must be positive).

    Returns:
        :class:`FitResult` with the fitted params and the LML trace ``(steps + 1,)``.

    Examples:
        >>> import numpy as np
        >>> from levjax import gp
        >>> x = np.linspace(0.0, 6.0, 200)[:, None]
        >>> y = np.sin(x[:, 0]) + 0.1 * np.random.default_rng(0).normal(size=200)
        >>> fit = gp.fit_hyperparameters(x, y, max_points=50, steps=100)
        >>> bool(fit.lml_history[-1] > fit.lml_history[0]), 0.05 < float(fit.params.noise) < 0.3
        (True, True)
    """
    if not _checks.is_concrete(x, y, gamma):
        raise ValueError(
            "fit_hyperparameters runs its own compiled fit: call it on concrete arrays, "
            "not inside a jit (levjax.gp.fit_core is the traceable form)"
        )
    steps = _checks.check_count("steps", steps)
    learning_rate = _checks.check_real("learning_rate", learning_rate, 0.0, lo_open=True)
    if not isinstance(ard, bool | np.bool_):
        raise ValueError(f"ard must be True or False, got {ard!r:.40}")
    x, y, _, _ = _checks.training_data(x, y, gamma, vectors=True)
    if max_points is not None:
        max_points = _checks.check_count("max_points", max_points)
        if strata is not None:
            strata = integer_ids("strata", strata, (x.shape[0],))
        idx = subsample(np.shape(x)[0], max_points, strata)
        x, y = np.asarray(x)[idx], np.asarray(y)[idx]
        gamma = None if gamma is None else np.asarray(gamma)[idx]
    elif strata is not None:
        raise ValueError("strata needs max_points (it says which points a subset keeps)")
    if init is not None and not isinstance(init, GPParams):
        raise ValueError(f"init must be a GPParams or None, got {type(init).__name__}")
    if init is not None and kernel is not None:
        raise ValueError("pass init= or kernel= (init holds its own kernel), not both")
    if init is None:
        _checks.check_finite("x", np.asarray(x, dtype=np.float64))
        _checks.check_finite("y", np.asarray(y, dtype=np.float64))
        init = median_heuristic(x, y, kernel=kernel)
    if ard:
        d = 1 if np.ndim(x) == 1 else np.shape(x)[1]
        ls = np.broadcast_to(np.asarray(init.lengthscale, np.float64), (d,))
        init = init.replace(lengthscale=ls.copy())
    params, x, y2, gamma, _ = prepare(init, x, y, gamma)
    check_log_leaves(params)
    if y2 is None:
        raise ValueError("y must be an array, got None")
    fitted, hist = fit_jit(
        params.to_unconstrained(),
        x,
        y2,
        gamma,
        resolve_jitter(jitter, x.dtype),
        steps,
        jnp.asarray(learning_rate, x.dtype),
    )
    return FitResult(fitted, hist)
