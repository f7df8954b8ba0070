"""The traceable core: noisy Gram matrix, factorisation, LML, posterior, prediction."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from levjax import linalg
from levjax._fusion import materialize
from levjax.gp._params import GPParams, GPPosterior, noise_variance
from levjax.kernels import leverage_factor, se_kernel

__all__: list[str] = []


def noisy_gram(params: GPParams, x, gamma, jitter, mask=None):
    """``K_lev(x, x) + (σ² + ε g²) I`` — the matrix every GP quantity factorises.

    ``mask`` (``(n,)`` bool, optional) marks real points; a padding point (False) gets a
    unit diagonal and no covariance with anything, so it decouples exactly.
    """
    half = (0.5 * jnp.pi) * jnp.asarray(gamma, x.dtype)
    # computed once: fused into the n x n loop below, XLA would evaluate them n² times
    c, s = materialize(jnp.cos(half), jnp.sin(half))
    # u(γ)u(γ)ᵀ written out from two contiguous vectors (a matrix product with an inner
    # dimension of 2, or slices of an (n, 2) array, make XLA's CPU loop slow) and the
    # diagonal added in place: the Gram is one fused pass over n x n (3x faster at n=4,000)
    k = se_kernel(x, x, params.amplitude, params.lengthscale) * (
        c[:, None] * c[None, :] + s[:, None] * s[None, :]
    )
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


def lml_from_chol(chol, ok, y2, num_points=None):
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


def mean_core(post: GPPosterior, x_star, gamma_star=1.0):
    """Traceable posterior mean ``(n*, p)`` only (no checks, no variance): ``k_*ᵀ α``.

    What a GP *policy* evaluates at every simulator step: ``O(n* n (d + p))``, against
    :func:`predict`'s ``O(n* n²)`` for the variance.
    """
    x_star = jnp.asarray(x_star, post.x.dtype)
    gamma_star = jnp.broadcast_to(jnp.asarray(gamma_star, x_star.dtype), (x_star.shape[0],))
    return _cross_kernel(post, x_star, gamma_star) @ post.alpha
