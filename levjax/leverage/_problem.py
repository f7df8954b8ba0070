"""The slot layout of a leverage problem, group-id checks, and the full (naive) LML.

A problem in *slot layout* permutes the points so that every group is contiguous and
padded to the largest group size ``m`` with decoupled padding slots (unit diagonal, no
covariance, zero target): every per-group block is then a reshape or a dynamic slice.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from levjax import gp, linalg
from levjax.kernels import leverage_factor

__all__: list[str] = []


class Problem(NamedTuple):
    """A leverage problem in *slot layout*: group ``g`` owns slots ``g*m .. g*m + m - 1``.

    Points are permuted so that every group is contiguous and padded to the largest group
    size ``m`` with decoupled padding slots; every per-group block is then a reshape or a
    dynamic slice, never a gather.
    """

    x: jax.Array  # (G*m, d)
    y: jax.Array  # (G*m, p), zero at padding slots
    member_mask: jax.Array  # (G, m) bool: real slots
    kse: jax.Array  # (G*m, G*m) base-kernel Gram, zero rows/cols at padding slots
    diag: jax.Array  # (G*m,) noise + jitter on real slots, 1 at padding slots

    @property
    def mask(self):
        return self.member_mask.reshape(-1)

    @property
    def slot_group(self):
        G, m = self.member_mask.shape
        return jnp.repeat(jnp.arange(G), m)


def make_problem(params, x, y2, member_mask, jitter):
    mask = member_mask.reshape(-1)
    mf = mask.astype(x.dtype)
    kse = params.kernel.gram(x, x) * mf[:, None] * mf[None, :]
    nd = gp.noise_variance(params, jitter)
    diag = jnp.where(mask, nd, 1.0).astype(x.dtype)
    y2 = jnp.where(mask[:, None], y2, 0.0)
    return Problem(x, y2, member_mask, kse, diag)


def point_factors(prob: Problem, gamma_groups):
    """Per-slot leverage and its ``(cos, sin)`` factors."""
    gpt = jnp.repeat(gamma_groups, prob.member_mask.shape[1])
    u = leverage_factor(gpt).astype(prob.x.dtype)
    return gpt, u[:, 0], u[:, 1]


def slot_gram(prob: Problem, c, s):
    return prob.kse * (c[:, None] * c[None, :] + s[:, None] * s[None, :]) + jnp.diag(prob.diag)


def count_points(prob):
    return jnp.sum(prob.mask).astype(prob.x.dtype)


def lml_const(prob):
    return -0.5 * count_points(prob) * prob.y.shape[1] * jnp.log(2.0 * jnp.pi).astype(prob.x.dtype)


def full_lml(prob: Problem, gamma_groups):
    _, c, s = point_factors(prob, gamma_groups)
    chol = linalg.cholesky(slot_gram(prob, c, s))
    return gp.lml_from_chol(chol, linalg.chol_ok(chol), prob.y, count_points(prob))[0]


def canonical(gamma, counts, tol=1e-6):
    """The representative of ``gamma`` ``(G,)`` that the convention picks (traceable;
    :func:`levjax.leverage.canonical_leverages` documents it)."""
    gamma = jnp.asarray(gamma)
    counts = jnp.asarray(counts).astype(gamma.dtype)
    real = counts > 0
    big = real & (counts == jnp.max(counts))

    def shifted(sign):
        g = sign * gamma
        top = jnp.max(jnp.where(real, g, -jnp.inf))
        return jnp.where(real, jnp.clip(g + (1.0 - top), -1.0, 1.0), 1.0)

    def score(g):
        consensus = jnp.sum(jnp.where(big, g, 0.0)) / jnp.sum(big)
        return consensus, jnp.sum(counts * g) / jnp.sum(counts)

    plus, minus = shifted(1.0), shifted(-1.0)
    (cp, wp), (cm, wm) = score(plus), score(minus)
    flip = (cm > cp + tol) | ((jnp.abs(cm - cp) <= tol) & (wm > wp + tol))
    return jnp.where(flip, minus, plus)
