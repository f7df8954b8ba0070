r"""Leveraged Gaussian process regression (paper eqs. 1-4).

A leveraged GP is an ordinary GP whose kernel is the leveraged SE kernel
(:func:`levjax.kernels.leveraged_gram`). Training points carry leverages
:math:`\gamma_i \in [-1, 1]`; a test point has :math:`\gamma_* = 1` unless asked otherwise.
Outputs may be vectors ``y (n, p)``: the ``p`` outputs are independent GPs sharing one
kernel, so the log marginal likelihood sums over them and one Cholesky serves all.

Numerics. The noisy Gram matrix is :math:`K + (\sigma^2 + \epsilon g^2) I` with a relative
jitter :math:`\epsilon` (:func:`default_jitter`: ``1e-10`` in float64, ``1e-6`` in float32;
override with ``jitter=``). If it is still not numerically positive definite, an eager
call raises :class:`NotPositiveDefiniteError`; under ``jit``/``vmap``/``grad`` no error
can be raised, so :func:`log_marginal_likelihood` returns ``-inf`` and
:class:`GPPosterior` carries ``ok = False`` instead. Never a silent NaN.

Validation. Shapes are checked always; values (NaN/inf, leverages outside ``[-1, 1]``,
non-positive hyperparameters) are checked when the inputs are concrete, i.e. on every
eager call (see :mod:`levjax._checks`).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from levjax import _checks, linalg
from levjax.kernels import leverage_factor, se_kernel

__all__ = [
    "FitResult",
    "GPParams",
    "GPPosterior",
    "NotPositiveDefiniteError",
    "check_params",
    "default_jitter",
    "fit_hyperparameters",
    "log_marginal_likelihood",
    "median_heuristic",
    "noise_variance",
    "noisy_gram",
    "posterior",
    "predict",
    "resolve_jitter",
]


class NotPositiveDefiniteError(ValueError):
    """The noisy Gram matrix could not be Cholesky-factorised even with jitter."""


@flax.struct.dataclass
class GPParams:
    """Hyperparameters of the (leveraged) SE-kernel GP.

    Attributes:
        amplitude: ``g`` — the kernel's standard deviation, ``k(x, x) = g**2``; scalar.
        lengthscale: ``l`` — scalar, or ``(d,)`` for one lengthscale per input dimension.
        noise: ``σ_w`` — the observation noise *standard deviation*; scalar.
    """

    amplitude: jax.Array
    lengthscale: jax.Array
    noise: jax.Array

    @classmethod
    def create(cls, amplitude=1.0, lengthscale=1.0, noise=0.1, dtype=None) -> GPParams:
        """Build params from Python numbers or arrays (``dtype`` defaults to JAX's float)."""
        dtype = dtype or jnp.result_type(float)
        return cls(
            amplitude=jnp.asarray(amplitude, dtype),
            lengthscale=jnp.asarray(lengthscale, dtype),
            noise=jnp.asarray(noise, dtype),
        )

    def to_unconstrained(self) -> GPParams:
        """Log-space copy: every field unconstrained on the real line (for optimisers)."""
        return jax.tree_util.tree_map(jnp.log, self)

    @classmethod
    def from_unconstrained(cls, raw: GPParams) -> GPParams:
        """Inverse of :meth:`to_unconstrained`."""
        return jax.tree_util.tree_map(jnp.exp, raw)

    def astype(self, dtype) -> GPParams:
        return jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype), self)


@flax.struct.dataclass
class GPPosterior:
    """What prediction needs: the training data, the Cholesky factor and the weights.

    Attributes:
        params: the hyperparameters.
        x: ``(n, d)`` training inputs.
        gamma: ``(n,)`` training leverages.
        chol: ``(n, n)`` lower Cholesky factor of the noisy leveraged Gram matrix.
        alpha: ``(n, p)`` weights ``(K + σ²I)⁻¹ y``.
        ok: scalar bool, False when the factorisation failed (see the module docs).
        vector_output: static; True when ``y`` was given as ``(n,)`` (predictions then
            have shape ``(n*,)``).
    """

    params: GPParams
    x: jax.Array
    gamma: jax.Array
    chol: jax.Array
    alpha: jax.Array
    ok: jax.Array
    vector_output: bool = flax.struct.field(pytree_node=False, default=False)


class FitResult(NamedTuple):
    """Result of :func:`fit_hyperparameters`.

    Attributes:
        params: the fitted :class:`GPParams`.
        lml_history: ``(steps + 1,)`` LML at the init and after every step.
    """

    params: GPParams
    lml_history: jax.Array


def default_jitter(dtype) -> float:
    """Relative diagonal jitter ``ε`` (added as ``ε g²``): 1e-10 for float64, 1e-6 otherwise."""
    return 1e-10 if jnp.dtype(dtype) == jnp.float64 else 1e-6


# --------------------------------------------------------------------------------------
# Validation and preparation
# --------------------------------------------------------------------------------------


def check_params(params: GPParams, d: int | None = None) -> None:
    """Validate hyperparameter shapes (always) and positivity (when concrete)."""
    if not isinstance(params, GPParams):
        raise ValueError(f"params must be a GPParams, got {type(params).__name__}")
    for name in ("amplitude", "noise"):
        if jnp.ndim(getattr(params, name)) != 0:
            raise ValueError(
                f"params.{name} must be a scalar, got shape {jnp.shape(getattr(params, name))}"
            )
    ls_shape = jnp.shape(params.lengthscale)
    if len(ls_shape) > 1 or (len(ls_shape) == 1 and d is not None and ls_shape[0] != d):
        raise ValueError(
            f"params.lengthscale must be a scalar or have shape ({d},), got shape {ls_shape}"
        )
    for name in ("amplitude", "lengthscale", "noise"):
        _checks.check_positive(f"params.{name}", getattr(params, name))


def prepare(params, x, y=None, gamma=None):
    """Validate and convert the GP inputs to one floating dtype.

    Returns ``(params, x (n, d), y2 (n, p) or None, gamma (n,), vector_output)``.
    """
    x = _checks.as_array("x", x, (1, 2))
    if x.ndim == 1:
        x = x[:, None]
    if y is not None:
        y = _checks.as_array("y", y, (1, 2))
    if gamma is not None:
        gamma = _checks.as_array("gamma", gamma, (1,))
    _checks.check_same_length(x=x, y=y, gamma=gamma)
    if x.shape[0] == 0:
        raise ValueError("x must hold at least one point, got 0")
    check_params(params, x.shape[1])
    dtype = _checks.float_dtype(x, y)
    x = x.astype(dtype)
    _checks.check_finite("x", x)
    vector_output = False
    if y is not None:
        vector_output = y.ndim == 1
        y = (y[:, None] if vector_output else y).astype(dtype)
        _checks.check_finite("y", y)
    if gamma is None:
        gamma = jnp.ones((x.shape[0],), dtype)
    else:
        gamma = gamma.astype(dtype)
        _checks.check_leverage("gamma", gamma)
    return params.astype(dtype), x, y, gamma, vector_output


def resolve_jitter(jitter, dtype) -> float:
    """``jitter`` as a float, or :func:`default_jitter` of ``dtype`` when it is ``None``."""
    return default_jitter(dtype) if jitter is None else float(jitter)


def noise_variance(params: GPParams, jitter):
    """The diagonal every noisy Gram matrix adds: ``σ² + ε g²`` (``ε`` the relative jitter)."""
    return params.noise**2 + jitter * params.amplitude**2


def _raise_if_failed(ok, what: str) -> None:
    if _checks.is_concrete(ok) and not bool(np.all(np.asarray(ok))):
        raise NotPositiveDefiniteError(
            f"{what}: the noisy Gram matrix is not numerically positive definite even with "
            "jitter; increase params.noise or pass a larger jitter="
        )


# --------------------------------------------------------------------------------------
# Core (pure, traceable)
# --------------------------------------------------------------------------------------


def noisy_gram(params: GPParams, x, gamma, jitter, mask=None):
    """``K_lev(x, x) + (σ² + ε g²) I`` — the matrix every GP quantity factorises.

    ``mask`` (``(n,)`` bool, optional) marks real points; a padding point (False) gets a
    unit diagonal and no covariance with anything, so it decouples exactly.
    """
    u = leverage_factor(gamma).astype(x.dtype)
    k = se_kernel(x, x, params.amplitude, params.lengthscale) * (u @ u.T)
    diag = jnp.broadcast_to(noise_variance(params, jitter), (x.shape[0],))
    if mask is not None:
        mf = mask.astype(x.dtype)
        k = k * mf[:, None] * mf[None, :]
        diag = jnp.where(mask, diag, 1.0)
    return k + jnp.diag(diag)


def _factor(params, x, gamma, jitter, mask=None):
    chol = linalg.cholesky(noisy_gram(params, x, gamma, jitter, mask))
    return chol, linalg.chol_ok(chol)


def lml_from_chol(chol, ok, y2, num_points=None):
    """LML and weights ``α = K⁻¹ y`` from a Cholesky factor (``-inf`` when ``ok`` is False).

    ``num_points`` is the number of real points (padding excluded) for the constant term.
    """
    n, p = y2.shape
    n = n if num_points is None else num_points
    alpha = linalg.cho_solve(chol, y2)
    lml = (
        -0.5 * jnp.sum(alpha * y2)
        - 0.5 * p * linalg.chol_logdet(chol)
        - 0.5 * n * p * jnp.log(2.0 * jnp.pi).astype(y2.dtype)
    )
    return jnp.where(ok, lml, -jnp.inf), alpha


def masked_lml(params, x, y2, gamma, jitter, mask=None):
    """Traceable LML of the real points of a (possibly padded) problem; ``y2`` is ``(n, p)``."""
    if mask is not None:
        y2 = jnp.where(mask[:, None], y2, 0.0)
    chol, ok = _factor(params, x, gamma, jitter, mask)
    num = None if mask is None else jnp.sum(mask).astype(y2.dtype)
    return lml_from_chol(chol, ok, y2, num)[0]


@jax.jit
def _lml_impl(params, x, y2, gamma, jitter):
    chol, ok = _factor(params, x, gamma, jitter)
    return lml_from_chol(chol, ok, y2)[0], ok


@jax.jit
def _posterior_impl(params, x, y2, gamma, jitter):
    chol, ok = _factor(params, x, gamma, jitter)
    alpha = linalg.cho_solve(chol, y2)
    return chol, alpha, ok


def _cross_kernel(post, x_star, gamma_star):
    """``k_*`` ``(n*, n)``: the leveraged kernel between test and training inputs."""
    p = post.params
    u_star = leverage_factor(gamma_star).astype(x_star.dtype)
    u = leverage_factor(post.gamma).astype(x_star.dtype)
    return se_kernel(x_star, post.x, p.amplitude, p.lengthscale) * (u_star @ u.T)


@partial(jax.jit, static_argnames=("include_noise", "vector_output"))
def _predict_impl(post, x_star, gamma_star, include_noise, vector_output):
    p = post.params
    k_star = _cross_kernel(post, x_star, gamma_star)
    mean = k_star @ post.alpha
    v = linalg.solve_lower(post.chol, k_star.T)
    var = p.amplitude**2 - jnp.sum(v * v, axis=0)
    if include_noise:
        var = var + p.noise**2
    var = jnp.maximum(var, 0.0)
    return (mean[:, 0] if vector_output else mean), var


# --------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------


def log_marginal_likelihood(params: GPParams, x, y, gamma=None, *, jitter=None):
    r"""Log marginal likelihood of a leveraged GP.

    .. math::

        \log p(Y \mid X, \gamma) = -\tfrac12 \operatorname{tr}(Y^\top K^{-1} Y)
            - \tfrac{p}{2}\log|K| - \tfrac{np}{2}\log 2\pi,
        \qquad K = K_{lev} + (\sigma^2 + \epsilon g^2) I

    Args:
        params: :class:`GPParams`.
        x: ``(n, d)`` (or ``(n,)``) inputs.
        y: ``(n,)`` or ``(n, p)`` outputs (``p`` independent outputs, one shared kernel).
        gamma: ``(n,)`` leverages in ``[-1, 1]``; ``None`` means all ``+1`` (ordinary GP).
        jitter: relative diagonal jitter, default :func:`default_jitter`.

    Returns:
        Scalar LML. Differentiable w.r.t. ``params``, ``x``, ``y`` and ``gamma``; jit- and
        vmap-compatible. ``-inf`` under tracing if the factorisation fails.

    Raises:
        ValueError: bad shapes or values (named in the message).
        NotPositiveDefiniteError: eager call whose matrix cannot be factorised.

    Examples:
        Flipping some targets lowers the LML of an ordinary GP; giving those points
        leverage ``-1`` restores it exactly (identity 2):

        >>> import jax.numpy as jnp
        >>> from levjax import gp
        >>> x = jnp.linspace(0.0, 3.0, 8)
        >>> params = gp.GPParams(amplitude=1.0, lengthscale=1.0, noise=0.05)
        >>> gamma = jnp.where(jnp.arange(8) % 2 == 0, 1.0, -1.0)
        >>> lml = gp.log_marginal_likelihood(params, x, jnp.sin(x))
        >>> bool(gp.log_marginal_likelihood(params, x, gamma * jnp.sin(x)) < lml)
        True
        >>> restored = gp.log_marginal_likelihood(params, x, gamma * jnp.sin(x), gamma)
        >>> bool(jnp.allclose(restored, lml, rtol=1e-4))
        True
    """
    params, x, y2, gamma, _ = prepare(params, x, y, gamma)
    if y2 is None:
        raise ValueError("y must be an array, got None")
    lml, ok = _lml_impl(params, x, y2, gamma, resolve_jitter(jitter, x.dtype))
    _raise_if_failed(ok, "log_marginal_likelihood")
    return lml


def posterior(params: GPParams, x, y, gamma=None, *, jitter=None) -> GPPosterior:
    """Condition a leveraged GP on data; returns the :class:`GPPosterior` for :func:`predict`.

    Args: as :func:`log_marginal_likelihood`.

    Raises:
        ValueError: bad shapes or values.
        NotPositiveDefiniteError: eager call whose matrix cannot be factorised (under
            tracing, check ``post.ok`` instead).

    Examples:
        >>> import jax.numpy as jnp
        >>> from levjax import gp
        >>> x = jnp.linspace(0.0, 3.0, 8)
        >>> params = gp.GPParams(amplitude=1.0, lengthscale=1.0, noise=0.05)
        >>> post = gp.posterior(params, x, jnp.sin(x))
        >>> mean, var = gp.predict(post, jnp.array([1.5]))
        >>> round(float(mean[0]), 2), bool(var[0] < 0.01)
        (1.0, True)
    """
    params, x, y2, gamma, vector_output = prepare(params, x, y, gamma)
    if y2 is None:
        raise ValueError("y must be an array, got None")
    chol, alpha, ok = _posterior_impl(params, x, y2, gamma, resolve_jitter(jitter, x.dtype))
    _raise_if_failed(ok, "posterior")
    return GPPosterior(params, x, gamma, chol, alpha, ok, vector_output)


def predict(post: GPPosterior, x_star, gamma_star=1.0, *, include_noise: bool = False):
    r"""Posterior predictive mean and variance (eqs. 1-2 with the leveraged kernel).

    .. math::

        \mu_* = k_*^\top K^{-1} y, \qquad \sigma_*^2 = k_{**} - k_*^\top K^{-1} k_*,
        \qquad [k_*]_i = \cos\!\big(\tfrac{\pi}{2}(\gamma_* - \gamma_i)\big) k_{SE}(x_*, x_i)

    Args:
        post: from :func:`posterior`.
        x_star: ``(n*, d)`` test inputs (``(n*,)`` for 1-d inputs).
        gamma_star: test leverage, scalar or ``(n*,)``; default ``1`` (a positive query).
        include_noise: add ``σ²`` to the variance (predictive variance of ``y*``
            rather than of the latent ``f*``).

    Returns:
        ``mean`` ``(n*, p)`` (``(n*,)`` if ``y`` was a vector) and ``variance`` ``(n*,)``
        (shared by the outputs).

    Examples:
        A point with leverage ``0`` does not inform a positive query:

        >>> import jax.numpy as jnp
        >>> from levjax import gp
        >>> params = gp.GPParams(amplitude=1.0, lengthscale=1.0, noise=0.1)
        >>> post = gp.posterior(params, jnp.array([0.0]), jnp.array([2.0]), jnp.array([0.0]))
        >>> mean, var = gp.predict(post, jnp.array([0.0]))
        >>> round(float(mean[0]), 4) + 0.0, round(float(var[0]), 4)
        (0.0, 1.0)
    """
    if not isinstance(post, GPPosterior):
        raise ValueError(f"post must be a GPPosterior, got {type(post).__name__}")
    x_star = _checks.as_array("x_star", x_star, (1, 2))
    d = post.x.shape[1]
    if x_star.ndim == 1:
        if d != 1:
            raise ValueError(f"x_star must have shape (n*, {d}), got {tuple(x_star.shape)}")
        x_star = x_star[:, None]
    if x_star.shape[1] != d:
        raise ValueError(f"x_star must have {d} features (as x), got shape {x_star.shape}")
    x_star = x_star.astype(post.x.dtype)
    _checks.check_finite("x_star", x_star)
    gamma_star = jnp.broadcast_to(jnp.asarray(gamma_star, post.x.dtype), (x_star.shape[0],))
    _checks.check_leverage("gamma_star", gamma_star)
    return _predict_impl(post, x_star, gamma_star, include_noise, post.vector_output)


def mean_core(post: GPPosterior, x_star, gamma_star=1.0):
    """Traceable posterior mean ``(n*, p)`` only (no checks, no variance): ``k_*ᵀ α``.

    What a GP *policy* evaluates at every simulator step: ``O(n* n (d + p))``, against
    :func:`predict`'s ``O(n* n²)`` for the variance.
    """
    x_star = jnp.asarray(x_star, post.x.dtype)
    gamma_star = jnp.broadcast_to(jnp.asarray(gamma_star, x_star.dtype), (x_star.shape[0],))
    return _cross_kernel(post, x_star, gamma_star) @ post.alpha


def median_heuristic(x, y, *, max_points: int = 512) -> GPParams:
    """Initial hyperparameters from the data.

    ``lengthscale`` = median pairwise distance (on at most ``max_points`` evenly strided
    points), ``amplitude`` = standard deviation of ``y``, ``noise`` = 0.1 x amplitude.
    """
    x = np.asarray(x, dtype=np.float64)
    x = x[:, None] if x.ndim == 1 else x
    y = np.asarray(y, dtype=np.float64)
    xs = x[:: max(1, x.shape[0] // max_points)][:max_points]
    d2 = np.sum((xs[:, None, :] - xs[None, :, :]) ** 2, axis=-1)
    iu = np.triu_indices(xs.shape[0], k=1)
    dist = np.sqrt(d2[iu]) if iu[0].size else np.ones(1)
    ls = float(np.median(dist[dist > 0])) if np.any(dist > 0) else 1.0
    amp = float(np.std(y))
    amp = amp if amp > 0 else 1.0
    return GPParams.create(amp, ls, 0.1 * amp)


def fit_core(raw0, x, y2, gamma, jitter, steps: int, learning_rate, mask=None):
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
        updates, state = opt.update(g, state, raw)
        return (optax.apply_updates(raw, updates), state), lml

    (raw, _), hist = jax.lax.scan(step, (raw0, opt.init(raw0)), None, length=steps)
    final = lml_of(raw)
    return GPParams.from_unconstrained(raw), jnp.concatenate([hist, final[None]])


_fit_impl = jax.jit(fit_core, static_argnames=("steps",))


def fit_hyperparameters(
    x,
    y,
    gamma=None,
    *,
    init: GPParams | None = None,
    steps: int = 200,
    learning_rate: float = 0.05,
    jitter=None,
) -> FitResult:
    """Maximise the LML over ``(amplitude, lengthscale, noise)`` with Adam in log space.

    The whole optimisation is one jitted ``lax.scan``.

    Args:
        x, y, gamma: the data (see :func:`log_marginal_likelihood`).
        init: starting :class:`GPParams`; default :func:`median_heuristic`. A ``(d,)``
            lengthscale in ``init`` fits one lengthscale per input dimension.
        steps: Adam steps.
        learning_rate: Adam learning rate (on log-parameters).
        jitter: relative diagonal jitter.

    Returns:
        :class:`FitResult` with the fitted params and the LML trace ``(steps + 1,)``.
    """
    if init is None:
        _checks.check_finite("x", np.asarray(x, dtype=np.float64))
        _checks.check_finite("y", np.asarray(y, dtype=np.float64))
        init = median_heuristic(x, y)
    params, x, y2, gamma, _ = prepare(init, x, y, gamma)
    if y2 is None:
        raise ValueError("y must be an array, got None")
    if int(steps) < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    fitted, hist = _fit_impl(
        params.to_unconstrained(),
        x,
        y2,
        gamma,
        resolve_jitter(jitter, x.dtype),
        int(steps),
        jnp.asarray(learning_rate, x.dtype),
    )
    return FitResult(fitted, hist)
