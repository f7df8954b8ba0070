"""The traceable core: noisy Gram matrix, factorisation, LML, posterior, prediction."""

from __future__ import annotations

from functools import partial
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp

from levjax import linalg
from levjax._fusion import materialize
from levjax.gp._params import GPParams, GPPosterior, noise_variance
from levjax.kernels import leverage_factor

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__: list[str] = []


def noisy_gram(
    params: GPParams,
    x: ArrayLike,
    gamma: ArrayLike,
    jitter: float | None,
    mask: ArrayLike | None = None,
) -> Array:
    """``K_lev(x, x) + (σ² + ε v) I`` — the matrix every GP quantity factorises (``K`` the
    base kernel ``params.kernel``, ``v`` its variance).

    ``mask`` (``(n,)`` bool, optional) marks real points; a padding point (False) gets a
    unit diagonal and no covariance with anything, so it decouples exactly.
    """
    half = (0.5 * jnp.pi) * jnp.asarray(gamma, x.dtype)
    # computed once: fused into the n x n loop below, XLA would evaluate them n² times
    c, s = materialize(jnp.cos(half), jnp.sin(half))
    # u(γ)u(γ)ᵀ written out from two contiguous vectors (a matrix product with an inner
    # dimension of 2, or slices of an (n, 2) array, make XLA's CPU loop slow) and the
    # diagonal added in place: the Gram is one fused pass over n x n
    k = params.kernel.gram(x, x) * (c[:, None] * c[None, :] + s[:, None] * s[None, :])
    n = x.shape[0]
    diag = jnp.broadcast_to(noise_variance(params, jitter), (n,)).astype(x.dtype)
    if mask is not None:
        mf = mask.astype(x.dtype)
        k = k * mf[:, None] * mf[None, :]
        diag = jnp.where(mask, diag, 1.0)
    i = jnp.arange(n)
    return k.at[i, i].add(diag)


def _factor(params, x, gamma, jitter, mask=None):
    chol = linalg.cholesky(noisy_gram(params, x, gamma, jitter, mask))
    return chol, linalg.chol_ok(chol)


def lml_from_chol(
    chol: ArrayLike, ok: ArrayLike, y2: ArrayLike, num_points: int | None = None
) -> tuple[Array, Array]:
    """LML and weights ``α = K⁻¹ y`` from a Cholesky factor (``-inf`` when ``ok`` is False).

    ``num_points`` is the number of real points (padding excluded) for the constant term.
    """
    n, p = y2.shape
    n = n if num_points is None else num_points
    # yᵀK⁻¹y = |L⁻¹y|²: one triangular solve; the second (for α) is dead code, and
    # removed by XLA, wherever a caller only needs the LML
    z = linalg.solve_lower(chol, y2)
    alpha = linalg.solve_lower(chol, z, trans=True)
    lml = (
        -0.5 * jnp.sum(z * z)
        - 0.5 * p * linalg.chol_logdet(chol)
        - 0.5 * n * p * jnp.log(2.0 * jnp.pi).astype(y2.dtype)
    )
    return jnp.where(ok, lml, -jnp.inf), alpha


def masked_lml(
    params: Any,
    x: ArrayLike,
    y2: ArrayLike,
    gamma: ArrayLike,
    jitter: float | None,
    mask: ArrayLike | None = None,
) -> Array:
    """Traceable LML of the real points of a (possibly padded) problem; ``y2`` is ``(n, p)``.

    Differentiable in reverse mode through :func:`gram_lml`'s closed-form gradient (what
    the hyperparameter fit takes ``jax.grad`` of).
    """
    if mask is not None:
        y2 = jnp.where(mask[:, None], y2, 0.0)
    num = None if mask is None else jnp.sum(mask).astype(y2.dtype)
    return gram_lml(noisy_gram(params, x, gamma, jitter, mask), y2, num)


@jax.custom_jvp
def gram_lml(k, y2, num_points=None):
    r"""The LML of outputs ``y2`` ``(n, p)`` under the Gram matrix ``k`` (``-inf`` if ``k``
    does not factorise), with its closed-form derivative

    .. math::

        \frac{\partial \mathrm{LML}}{\partial K} = \tfrac12\big(\alpha\alpha^\top
        - p\,K^{-1}\big), \qquad \frac{\partial \mathrm{LML}}{\partial Y} = -\alpha,
        \qquad \alpha = K^{-1} Y

    (Rasmussen & Williams eq. 5.9) as a custom JVP rule, so forward mode (``jax.jvp``,
    ``jacfwd``) and reverse mode (``jax.grad``, by transposing it) both use it: one
    Cholesky and one inverse from it, where differentiating the factorisation itself
    costs several triangular solves against ``n x n`` right-hand sides. Any ``K(θ)``
    upstream is then differentiated by JAX as usual.

    Examples:
        >>> import jax, jax.numpy as jnp
        >>> from levjax import gp
        >>> k = jnp.array([[2.0, 0.5], [0.5, 1.0]])
        >>> y = jnp.array([[1.0], [-1.0]])
        >>> dk = jax.grad(gp.gram_lml)(k, y)  # ½(ααᵀ - K⁻¹)
        >>> a = jnp.linalg.solve(k, y)
        >>> bool(jnp.allclose(dk, 0.5 * (a @ a.T - jnp.linalg.inv(k)), atol=1e-6))
        True
    """
    chol = linalg.cholesky(k)
    return lml_from_chol(chol, linalg.chol_ok(chol), y2, num_points)[0]


@gram_lml.defjvp
def _gram_lml_jvp(primals, tangents):
    k, y2, num_points = primals
    dk, dy = tangents[0], tangents[1]  # num_points counts points: no derivative
    chol = linalg.cholesky(k)
    lml, alpha = lml_from_chol(chol, linalg.chol_ok(chol), y2, num_points)
    # K⁻¹ by two LAPACK triangular solves: in the same program as the factorisation
    # they run faster than linalg.cho_inverse's block recursion at these sizes
    kinv = linalg.cho_solve(chol, jnp.eye(chol.shape[0], dtype=chol.dtype))
    w = 0.5 * (alpha @ alpha.T - alpha.shape[1] * kinv)
    return lml, jnp.sum(w * dk) - jnp.sum(alpha * dy)


@jax.jit
def lml_jit(params, x, y2, gamma, jitter):
    lml = gram_lml(noisy_gram(params, x, gamma, jitter), y2)
    return lml, jnp.isfinite(lml)


@jax.jit
def posterior_jit(params, x, y2, gamma, jitter):
    chol, ok = _factor(params, x, gamma, jitter)
    alpha = linalg.cho_solve(chol, y2)
    return chol, alpha, ok


def _cross_kernel(post, x_star, gamma_star):
    """``k_*`` ``(n*, n)``: the leveraged kernel between test and training inputs."""
    p = post.params
    u_star = leverage_factor(gamma_star).astype(x_star.dtype)
    u = leverage_factor(post.gamma).astype(x_star.dtype)
    return p.kernel.gram(x_star, post.x) * (u_star @ u.T)


@partial(jax.jit, static_argnames=("include_noise", "vector_output"))
def predict_jit(post, x_star, gamma_star, include_noise, vector_output):
    p = post.params
    k_star = _cross_kernel(post, x_star, gamma_star)
    mean = k_star @ post.alpha
    v = linalg.solve_lower(post.chol, k_star.T)
    var = p.kernel.gram_diag(x_star) - jnp.sum(v * v, axis=0)
    if include_noise:
        var = var + p.noise**2
    var = jnp.maximum(var, 0.0)
    return (mean[:, 0] if vector_output else mean), var


def mean_core(post: GPPosterior, x_star: ArrayLike, gamma_star: ArrayLike = 1.0) -> Array:
    """Traceable posterior mean ``(n*, p)`` only (no checks, no variance): ``k_*ᵀ α``.

    What a GP *policy* evaluates at every simulator step: ``O(n* n (d + p))``, against
    :func:`predict`'s ``O(n* n²)`` for the variance.
    """
    x_star = jnp.asarray(x_star, post.x.dtype)
    gamma_star = jnp.broadcast_to(jnp.asarray(gamma_star, x_star.dtype), (x_star.shape[0],))
    return _cross_kernel(post, x_star, gamma_star) @ post.alpha
