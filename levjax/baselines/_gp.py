"""The GP policies: original, leveraged (exact and random features) and robust GP."""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import TYPE_CHECKING, Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks, approx, gp, linalg
from levjax.baselines._common import prepare, rows
from levjax.preprocessing import Standardizer

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__ = [
    "FIT_DEFAULTS",
    "FeatureGPPolicy",
    "GPPolicy",
    "apply_feature_gp",
    "apply_gp",
    "gp_policy",
    "leveraged_gp_policy",
    "leveraged_gp_rf_policy",
    "robust_gp_policy",
]


@flax.struct.dataclass
class GPPolicy:
    """A GP posterior over standardised inputs (original, leveraged or robust GP).

    Attributes:
        posterior: :class:`levjax.gp.GPPosterior` (inputs standardised).
        scaler: the :class:`levjax.preprocessing.Standardizer` of the training inputs.
        weights: ``(n,)`` per-point noise precision weights (the robust GP's EM
            weights; ones for the others): point ``i`` has noise variance
            ``σ² / weights[i]``.
    """

    posterior: gp.GPPosterior
    scaler: Standardizer
    weights: jax.Array

    def without_factor(self) -> GPPolicy:
        """The same policy without the ``(n, n)`` Cholesky factor (an empty ``(0, 0)``
        array instead): the posterior mean, all :func:`apply_gp` evaluates, is unchanged
        to the bit; only the predictive variance needs the factor. What the pipeline
        saves (a 4,000-point GP policy: 128 MB with the factor, 0.3 MB without)."""
        post = self.posterior
        light = dataclasses.replace(post, chol=jnp.zeros((0, 0), post.chol.dtype))
        return dataclasses.replace(self, posterior=light)


def apply_gp(
    policy: GPPolicy,
    features: ArrayLike,
    key: ArrayLike | None = None,
    step: ArrayLike | None = None,
) -> Array:
    """Posterior mean at ``γ* = 1`` for raw features ``(F,)`` or ``(B, F)`` (``key`` and
    ``step`` are accepted and ignored)."""
    x, single = rows(features, policy.posterior.x.shape[-1])
    out = gp.mean_core(policy.posterior, policy.scaler(x))
    return out[0] if single else out


@flax.struct.dataclass
class FeatureGPPolicy:
    """The random-feature leveraged GP's posterior over standardised inputs
    (:mod:`levjax.approx`), without the precision's Cholesky factor: the mean, all
    :func:`apply_feature_gp` evaluates, needs only the ``2D`` weights (``O(D)`` memory
    and time per action, whatever the number of demonstrations).

    Attributes:
        posterior: :class:`levjax.approx.FeaturePosterior` (``chol`` empty).
        scaler: the :class:`levjax.preprocessing.Standardizer` of the training inputs.
    """

    posterior: approx.FeaturePosterior
    scaler: Standardizer


def apply_feature_gp(
    policy: FeatureGPPolicy,
    features: ArrayLike,
    key: ArrayLike | None = None,
    step: ArrayLike | None = None,
) -> Array:
    """Posterior mean at ``γ* = 1`` for raw features ``(F,)`` or ``(B, F)``."""
    x, single = rows(features, policy.posterior.omega.shape[0])
    out = approx.mean_core(policy.posterior, policy.scaler(x))
    return out[0] if single else out


def leveraged_gp_rf_policy(
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike,
    *,
    key: ArrayLike | None = None,
    num_features: int = 1000,
    params: gp.GPParams | None = None,
    jitter: float | None = None,
    **fit_options: Any,
) -> FeatureGPPolicy:
    """The random-feature leveraged GP policy (``num_features`` = ``D``; frequencies
    drawn from ``key``, default ``PRNGKey(0)``): the leveraged GP's policy for any
    number of demonstrations, trained in ``O(n D²)``.

    Examples:
        >>> import jax.numpy as jnp
        >>> from levjax import baselines
        >>> x = jnp.linspace(-1.0, 1.0, 60)[:, None]
        >>> y = jnp.concatenate([jnp.cos(x), jnp.sin(x)], axis=1)
        >>> gamma = jnp.where(jnp.arange(60) < 45, 1.0, -1.0)  # the last 15 reversed
        >>> pol = baselines.leveraged_gp_rf_policy(x, gamma[:, None] * y, gamma, num_features=200)
        >>> bool(jnp.allclose(baselines.apply_feature_gp(pol, x[:5]), y[:5], atol=0.05))
        True
    """
    if gamma is None:
        raise ValueError("gamma is required for a leveraged GP policy")
    z, y, gamma, scaler = prepare(x, y, gamma)
    if params is None:
        params = _fit(z, y, gamma, fit_options)
    key = jax.random.PRNGKey(0) if key is None else _checks.check_key("key", key)
    rf = approx.RandomFeatures(key, num_features=num_features).checked()
    post = approx.posterior(params, z, y, gamma, approx=rf, jitter=jitter)
    return FeatureGPPolicy(dataclasses.replace(post, chol=jnp.zeros((0, 0), z.dtype)), scaler)


#: The policies' hyperparameter fit when none is given (``fit_options`` override these):
#: the ARD LML fit of :func:`levjax.gp.fit_hyperparameters` on 1,000 evenly spread points.
FIT_DEFAULTS = {"max_points": 1000, "steps": 200, "ard": True}


#: The options of :func:`levjax.gp.fit_hyperparameters` a policy's fit passes on.
FIT_OPTIONS = ("init", "steps", "learning_rate", "max_points", "strata", "ard", "kernel")


def _fit(z, y, gamma, fit_options) -> gp.GPParams:
    unknown = sorted(set(fit_options) - set(FIT_OPTIONS))
    if unknown:
        raise ValueError(f"unknown fit options {unknown}; use {list(FIT_OPTIONS)}")
    return gp.fit_hyperparameters(z, y, gamma, **{**FIT_DEFAULTS, **fit_options}).params


def _gp_policy(x, y, gamma, params, jitter, fit_options):
    z, y, gamma, scaler = prepare(x, y, gamma)
    if params is None:
        params = _fit(z, y, gamma, fit_options)
    post = gp.posterior(params, z, y, gamma, jitter=jitter)
    return GPPolicy(post, scaler, jnp.ones((z.shape[0],), z.dtype))


def gp_policy(
    x: ArrayLike,
    y: ArrayLike,
    *,
    params: gp.GPParams | None = None,
    jitter: float | None = None,
    **fit_options: Any,
) -> GPPolicy:
    """The original GP policy: every demonstration counts as good (``γ = 1``).

    Args:
        x: ``(n, d)`` raw features; y: ``(n, p)`` outputs.
        params: hyperparameters for the *standardised* inputs; default
            :func:`levjax.gp.fit_hyperparameters` with :data:`FIT_DEFAULTS`
            (``fit_options`` override them).
    """
    return _gp_policy(x, y, None, params, jitter, fit_options)


def leveraged_gp_policy(
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike,
    *,
    params: gp.GPParams | None = None,
    jitter: float | None = None,
    **fit_options: Any,
) -> GPPolicy:
    """The leveraged GP policy: posterior mean at ``γ* = 1`` given per-point leverages."""
    if gamma is None:
        raise ValueError("gamma is required for a leveraged GP policy")
    return _gp_policy(x, y, gamma, params, jitter, fit_options)


@partial(jax.jit, static_argnames=("iters",))
def _robust_core(params, z, y2, dof, iters, jitter):
    n, p = y2.shape
    dtype = z.dtype
    kse = params.kernel.gram(z, z)
    eps = jitter * params.kernel.variance()
    eye = jnp.eye(n, dtype=dtype)

    def factor(w, s2):
        noise = s2 / w
        chol = linalg.cholesky(kse + jnp.diag(noise + eps))
        return chol, noise

    def em(carry, _):
        w, s2 = carry
        chol, noise = factor(w, s2)
        alpha = linalg.cho_solve(chol, y2)
        f = y2 - noise[:, None] * alpha  # K_b α = y - D α
        linv = linalg.solve_lower(chol, eye)
        kinv_diag = jnp.sum(linv * linv, axis=0)
        var_f = jnp.maximum(noise - noise**2 * kinv_diag, 0.0)  # posterior variance of f_i
        r2 = jnp.sum((y2 - f) ** 2, axis=1) + p * var_f  # E‖y_i - f_i‖²
        w = (dof + p) / (dof + r2 / s2)  # E-step: precision weights
        s2 = jnp.sum(w * r2) / (n * p)  # M-step: the scale
        return (w, s2), s2

    (w, s2), _ = jax.lax.scan(
        em, (jnp.ones((n,), dtype), params.noise.astype(dtype) ** 2), None, length=iters
    )
    chol, _ = factor(w, s2)
    alpha = linalg.cho_solve(chol, y2)
    return chol, alpha, linalg.chol_ok(chol), w, jnp.sqrt(s2)


def robust_gp_policy(
    x: ArrayLike,
    y: ArrayLike,
    *,
    params: gp.GPParams | None = None,
    dof: float = 4.0,
    iters: int = 20,
    jitter: float | None = None,
    **fit_options: Any,
) -> GPPolicy:
    r"""A GP with a multivariate Student-t likelihood, fitted by EM.

    The Student-t noise is a scale mixture of Gaussians,
    :math:`y_i \mid f_i, w_i \sim \mathcal N(f_i, \sigma^2 / w_i)`,
    :math:`w_i \sim \mathrm{Gamma}(\nu/2, \nu/2)`. EM alternates (Liu & Rubin, 1995,
    "ML estimation of the t distribution using EM and its extensions, ECM and ECME",
    *Statistica Sinica* 5) the E-step
    :math:`w_i = (\nu + p) / (\nu + \mathbb E\lVert y_i - f_i\rVert^2 / \sigma^2)`,
    with the expectation under the current Gaussian posterior of :math:`f` (posterior
    mean residual plus :math:`p` times the posterior variance), and the M-step
    :math:`\sigma^2 = \sum_i w_i \mathbb E\lVert y_i - f_i\rVert^2 / (np)`; the policy is
    the GP posterior under the final heteroscedastic noise :math:`\sigma^2 / w_i`.
    Points far from the fit get small weights, i.e. large noise, and stop pulling the
    mean. (A Laplace or EP treatment of the same likelihood is Jylänki, Vanhatalo &
    Vehtari, 2011, "Robust Gaussian process regression with a Student-t likelihood",
    *JMLR* 12; EM is the simpler choice with the same fixed points for the weights.)

    The kernel hyperparameters are fitted once with a Gaussian likelihood
    (:func:`levjax.gp.fit_hyperparameters`, :data:`FIT_DEFAULTS`) unless ``params`` is
    given, and then held fixed; EM starts from their noise level.

    Args:
        x: ``(n, d)`` raw features; y: ``(n, p)`` outputs.
        params: hyperparameters for the standardised inputs (default: fitted).
        dof: degrees of freedom ``ν > 0``, finite (small = heavier tails = more robust).
        iters: EM iterations (each one ``O(n³)``), an integer >= 1.
    """
    if isinstance(dof, bool | np.bool_):
        raise ValueError(f"dof must be a finite number > 0, got {dof!r}")
    dof = _checks.check_real("dof", dof, 0.0, lo_open=True)
    iters = _checks.check_count("iters", iters)
    z, y2, _, scaler = prepare(x, y)
    if params is None:
        params = _fit(z, y2, None, fit_options)
    gp.check_params(params, z.shape[1])
    params = params.astype(z.dtype)
    jit = gp.resolve_jitter(jitter, z.dtype)
    chol, alpha, ok, w, noise = _robust_core(
        params, z, y2, jnp.asarray(dof, z.dtype), int(iters), jit
    )
    if not bool(ok):
        raise gp.NotPositiveDefiniteError("robust_gp_policy: EM produced a singular Gram matrix")
    params = dataclasses.replace(params, noise=noise)
    post = gp.GPPosterior(params, z, jnp.ones((z.shape[0],), z.dtype), chol, alpha, ok)
    return GPPolicy(post, scaler, w)
