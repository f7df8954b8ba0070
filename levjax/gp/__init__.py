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

Building blocks. :func:`noisy_gram`, :func:`gram_lml`, :func:`lml_from_chol`,
:func:`masked_lml`, :func:`mean_core` and :func:`fit_core` are traceable and check nothing:
what the other packages (and users' own jitted code) compose. A ``*_core`` function is such
a traceable, unchecked core; its compiled form inside a package is ``*_jit``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np

from levjax import _checks
from levjax.gp._core import (
    gram_lml,
    lml_from_chol,
    lml_jit,
    masked_lml,
    mean_core,
    noisy_gram,
    posterior_jit,
    predict_jit,
)
from levjax.gp._fit import fit_core, fit_hyperparameters, median_heuristic
from levjax.gp._params import (
    FitResult,
    GPParams,
    GPPosterior,
    NotPositiveDefiniteError,
    check_params,
    default_jitter,
    noise_variance,
    prepare,
    raise_if_failed,
    resolve_jitter,
)

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__ = [
    "FitResult",
    "GPParams",
    "GPPosterior",
    "NotPositiveDefiniteError",
    "check_params",
    "default_jitter",
    "fit_core",
    "fit_hyperparameters",
    "gram_lml",
    "lml_from_chol",
    "log_marginal_likelihood",
    "masked_lml",
    "mean_core",
    "median_heuristic",
    "noise_variance",
    "noisy_gram",
    "posterior",
    "predict",
    "raise_if_failed",
    "resolve_jitter",
]


def log_marginal_likelihood(
    params: GPParams,
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike | None = None,
    *,
    jitter: float | None = None,
) -> Array:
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
        jitter: relative diagonal jitter, a finite number ``>= 0`` (default
            :func:`default_jitter`).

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
    lml, ok = lml_jit(params, x, y2, gamma, resolve_jitter(jitter, x.dtype))
    raise_if_failed(ok, "log_marginal_likelihood")
    return lml


def posterior(
    params: GPParams,
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike | None = None,
    *,
    jitter: float | None = None,
) -> GPPosterior:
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
    chol, alpha, ok = posterior_jit(params, x, y2, gamma, resolve_jitter(jitter, x.dtype))
    raise_if_failed(ok, "posterior")
    return GPPosterior(params, x, gamma, chol, alpha, ok, vector_output)


def predict(
    post: GPPosterior,
    x_star: ArrayLike,
    gamma_star: ArrayLike = 1.0,
    *,
    include_noise: bool = False,
) -> tuple[Array, Array]:
    r"""Posterior predictive mean and variance (eqs. 1-2 with the leveraged kernel).

    .. math::

        \mu_* = k_*^\top K^{-1} y, \qquad \sigma_*^2 = k_{**} - k_*^\top K^{-1} k_*,
        \qquad [k_*]_i = \cos\!\big(\tfrac{\pi}{2}(\gamma_* - \gamma_i)\big) k_{SE}(x_*, x_i)

    Args:
        post: from :func:`posterior`.
        x_star: ``(n*, d)`` test inputs (``(n*,)`` for 1-d inputs).
        gamma_star: test leverage in ``[-1, 1]``, scalar or ``(n*,)`` (another length is
            refused, not broadcast); default ``1`` (a positive query).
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
    if tuple(post.chol.shape) != (post.x.shape[0],) * 2:
        raise ValueError(
            f"post has no Cholesky factor of its {post.x.shape[0]} points (got shape "
            f"{tuple(post.chol.shape)}; a saved policy keeps the mean only): the variance "
            "needs gp.posterior's; gp.mean_core gives the mean"
        )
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
    gamma_star = _checks.as_array("gamma_star", gamma_star, (0, 1), post.x.dtype)
    if gamma_star.ndim == 1 and gamma_star.shape[0] != x_star.shape[0]:
        raise ValueError(
            f"gamma_star must be a scalar or have shape ({x_star.shape[0]},) (one per test "
            f"point), got {tuple(gamma_star.shape)}"
        )
    gamma_star = jnp.broadcast_to(gamma_star, (x_star.shape[0],))
    _checks.check_leverage("gamma_star", gamma_star)
    if not isinstance(include_noise, bool | np.bool_):
        raise ValueError(f"include_noise must be True or False, got {include_noise!r:.40}")
    return predict_jit(post, x_star, gamma_star, bool(include_noise), post.vector_output)
