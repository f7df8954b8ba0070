r"""The random-feature leveraged GP: Bayesian linear regression in ``2D`` dimensions.

The leveraged kernel :math:`k_{SE}(x, x')\,u(\gamma)^\top u(\gamma')` is a product kernel on
:math:`(x, u(\gamma))`; with ``D`` random Fourier features :math:`\phi(x)` of the SE kernel its
feature map is :math:`u(\gamma) \otimes \phi(x) \in \mathbb{R}^{2D}`, and the GP becomes
Bayesian linear regression: LML and posterior in ``O(n D²)`` time and ``O(chunk · D)``
memory (the data are streamed in chunks), instead of ``O(n³)`` and ``O(n²)``.

* :class:`RandomFeatures` — the approximation (key, ``D``, orthogonal or i.i.d.
  frequencies, chunk size); :func:`frequencies`, :func:`feature_map`.
* :func:`log_marginal_likelihood` — exact LML of the random-feature model.
* :func:`posterior` / :func:`predict` — the posterior over the ``2D`` weights and the
  predictive mean and variance at any ``(x, γ)``.

Leverages of this model: ``levjax.leverage.optimize(..., approx=RandomFeatures(...))``
(one model for all demonstrators, many groups moved per iteration).
"""

from __future__ import annotations

from functools import partial
from typing import TYPE_CHECKING, Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks, gp, linalg
from levjax._blr import (
    feature_stats,
    lml_from_factor,
    posterior_weights,
    qr_factor,
    weight_precision,
)
from levjax.approx._features import (
    MAX_NUM_FEATURES,
    RandomFeatures,
    feature_map,
    frequencies,
    stationary_kernel,
)
from levjax.kernels import leverage_factor

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__ = [
    "MAX_NUM_FEATURES",
    "FeaturePosterior",
    "RandomFeatures",
    "feature_map",
    "frequencies",
    "log_marginal_likelihood",
    "mean_core",
    "posterior",
    "predict",
]


@flax.struct.dataclass
class FeaturePosterior:
    """The posterior of the random-feature leveraged GP's weights.

    Attributes:
        params: the GP hyperparameters.
        omega: ``(d, D/2)`` frequencies (:func:`frequencies`).
        weights: ``(2D, p)`` posterior mean of the weights.
        chol: ``(2D, 2D)`` Cholesky factor of the posterior precision.
        noise_var: the noise variance (jitter included).
        ok: the precision was factorised.
    """

    params: gp.GPParams
    omega: jax.Array
    weights: jax.Array
    chol: jax.Array
    noise_var: jax.Array
    ok: jax.Array


def _prepare(params, x, y, gamma, approx):
    x, y2, g, vector = _checks.training_data(x, y, gamma, vectors=True)
    if g is None:
        g = jnp.ones(x.shape[:1], x.dtype)
    gp.check_params(params, x.shape[1])
    stationary_kernel(params)
    if not isinstance(approx, RandomFeatures):
        raise ValueError(f"approx must be a RandomFeatures, got {type(approx).__name__}")
    approx.checked()
    return x, y2, g, vector, params.astype(x.dtype)


def _core_stats(params, x, y2, gamma, approx, jitter):
    """Frequencies, statistics, noise variance and the factor of the weight precision:
    a Cholesky of the normal equations in float64, a streamed QR otherwise (float32:
    :func:`levjax._blr.qr_factor` says why)."""
    omega = frequencies(approx, x.shape[1], x.dtype, kernel=params.kernel)
    u = leverage_factor(gamma).astype(x.dtype)
    mask = jnp.ones(x.shape[:1], bool)
    featurize = partial(feature_map, params, omega)
    st = feature_stats(featurize, x, y2, u[:, 0], u[:, 1], mask, approx.chunk_points)
    nv = gp.noise_variance(params, jitter)
    if jnp.dtype(x.dtype) == jnp.float64:
        chol = linalg.cholesky(weight_precision(st, nv))
    else:
        chol = qr_factor(featurize, x, u[:, 0], u[:, 1], mask, nv, approx.chunk_points)
    return omega, st, nv, chol


def log_marginal_likelihood(
    params: Any,
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike | None = None,
    *,
    approx: RandomFeatures,
    jitter: float | None = None,
) -> Array:
    """Exact LML of the random-feature leveraged GP (``-inf`` if the precision cannot be
    factorised).

    Args:
        params: GP hyperparameters.
        x: ``(n, d)``; y: ``(n,)`` or ``(n, p)``; gamma: ``(n,)`` leverages (default 1).
        approx: the :class:`RandomFeatures`.
        jitter: relative jitter of the noise (:func:`levjax.gp.default_jitter`).

    Examples:
        With many features it approaches the exact leveraged GP's LML:

        >>> import jax, jax.numpy as jnp
        >>> from levjax import approx, gp
        >>> x = jnp.linspace(-2.0, 2.0, 40)[:, None]
        >>> y, gamma = jnp.sin(2 * x[:, 0]), jnp.where(jnp.arange(40) < 30, 1.0, 0.2)
        >>> params = gp.GPParams.create(1.0, 0.7, 0.1)
        >>> rf = approx.RandomFeatures(jax.random.key(0), num_features=2000)
        >>> a = approx.log_marginal_likelihood(params, x, y, gamma, approx=rf)
        >>> b = gp.log_marginal_likelihood(params, x, y, gamma)
        >>> bool(abs(a - b) < 0.02 * abs(b))
        True
    """
    x, y2, g, _, params = _prepare(params, x, y, gamma, approx)
    jitter = gp.resolve_jitter(jitter, x.dtype)
    return _lml_jit(params, x, y2, g, approx, jitter)


@jax.jit
def _lml_jit(params, x, y2, g, approx, jitter):
    _, st, nv, chol = _core_stats(params, x, y2, g, approx, jitter)
    return lml_from_factor(st, chol, nv)[0]


def posterior(
    params: Any,
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike | None = None,
    *,
    approx: RandomFeatures,
    jitter: float | None = None,
) -> FeaturePosterior:
    """The weight posterior of the random-feature leveraged GP (:class:`FeaturePosterior`).

    Arguments as :func:`log_marginal_likelihood`.

    Examples:
        >>> import jax, jax.numpy as jnp
        >>> from levjax import approx, gp
        >>> x = jnp.linspace(-2.0, 2.0, 40)[:, None]
        >>> params = gp.GPParams.create(1.0, 0.7, 0.05)
        >>> rf = approx.RandomFeatures(jax.random.key(0), num_features=400)
        >>> post = approx.posterior(params, x, jnp.sin(2 * x[:, 0]), approx=rf)
        >>> mean, var = approx.predict(post, jnp.array([[0.3]]))
        >>> bool(abs(mean[0] - jnp.sin(0.6)) < 0.05), bool(var[0] < 0.01)
        (True, True)
    """
    x, y2, g, vector, params = _prepare(params, x, y, gamma, approx)
    jitter = gp.resolve_jitter(jitter, x.dtype)
    post = _posterior_jit(params, x, y2, g, approx, jitter)
    gp.raise_if_failed(post.ok, "the random-feature posterior precision")
    return post


@jax.jit
def _posterior_jit(params, x, y2, g, approx, jitter):
    omega, st, nv, chol = _core_stats(params, x, y2, g, approx, jitter)
    _, chol, ok = lml_from_factor(st, chol, nv)
    return FeaturePosterior(params, omega, posterior_weights(chol, st.psy, nv), chol, nv, ok)


def mean_core(post: FeaturePosterior, x_star: ArrayLike, gamma_star: ArrayLike = 1.0) -> Array:
    """Traceable predictive mean ``(m, p)`` at ``x_star`` (needs no Cholesky factor)."""
    phi = feature_map(post.params, post.omega, x_star)
    u = leverage_factor(jnp.broadcast_to(gamma_star, x_star.shape[:1])).astype(phi.dtype)
    D = phi.shape[1]
    return u[:, :1] * (phi @ post.weights[:D]) + u[:, 1:] * (phi @ post.weights[D:])


def predict_core(post: FeaturePosterior, x_star, gamma_star=1.0, include_noise=False):
    """Traceable :func:`predict` (``(m, p)`` mean, ``(m,)`` variance)."""
    phi = feature_map(post.params, post.omega, x_star)
    u = leverage_factor(jnp.broadcast_to(gamma_star, x_star.shape[:1])).astype(phi.dtype)
    psi = jnp.concatenate([u[:, :1] * phi, u[:, 1:] * phi], axis=1)  # (m, 2D)
    mean = mean_core(post, x_star, gamma_star)
    v = jax.scipy.linalg.solve_triangular(post.chol, psi.T, lower=True)
    var = jnp.sum(v * v, axis=0)
    return mean, var + (post.noise_var if include_noise else 0.0)


def predict(
    post: FeaturePosterior,
    x_star: ArrayLike,
    gamma_star: ArrayLike = 1.0,
    *,
    include_noise: bool = False,
) -> tuple[Array, Array]:
    """Predictive mean ``(m,)`` (or ``(m, p)``) and variance ``(m,)`` at ``x_star (m, d)``
    with leverage ``gamma_star`` in ``[-1, 1]``, a scalar or ``(m,)`` (default 1: a good
    demonstrator); other shapes, NaN/inf in ``x_star`` are refused.

    Examples: see :func:`posterior`.
    """
    if not isinstance(post, FeaturePosterior):
        raise ValueError(f"post must be a FeaturePosterior, got {type(post).__name__}")
    d = post.omega.shape[0]
    x_star = _checks.as_array("x_star", x_star, (2,), post.weights.dtype)
    if x_star.shape[1] != d:
        raise ValueError(f"x_star must have shape (m, {d}), got {tuple(x_star.shape)}")
    _checks.check_finite("x_star", x_star)
    gamma_star = _checks.as_array("gamma_star", gamma_star, (0, 1), x_star.dtype)
    if gamma_star.ndim == 1 and gamma_star.shape[0] != x_star.shape[0]:
        raise ValueError(
            f"gamma_star must be a scalar or have shape ({x_star.shape[0]},) (one per test "
            f"point), got {tuple(gamma_star.shape)}"
        )
    _checks.check_leverage("gamma_star", gamma_star)
    if not isinstance(include_noise, bool | np.bool_):
        raise ValueError(f"include_noise must be True or False, got {include_noise!r:.40}")
    if post.chol.shape[0] == 0:
        raise ValueError(
            "post has no Cholesky factor (a policy's posterior keeps the weights only): "
            "the variance needs approx.posterior's"
        )
    mean, var = _predict_jit(post, x_star, gamma_star, bool(include_noise))
    return (mean[:, 0] if mean.shape[1] == 1 else mean), var


_predict_jit = jax.jit(predict_core, static_argnames=("include_noise",))
