r"""Bayesian linear regression in the leveraged feature space, streamed over chunks.

With :math:`\Psi` the ``n x 2D`` matrix of rows :math:`u(\gamma_i) \otimes \phi(x_i)` and
noise variance :math:`\sigma^2`, the precision of the weights is

.. math::  \Lambda = I_{2D} + \Psi^\top\Psi / \sigma^2 = I + \frac{1}{\sigma^2}
           \begin{pmatrix} \Phi^\top C^2 \Phi & \Phi^\top C S \Phi \\
                           \Phi^\top C S \Phi & \Phi^\top S^2 \Phi \end{pmatrix}

(``C``, ``S`` the diagonal matrices of the points' ``cos``/``sin`` leverage factors), and
with :math:`L L^\top = \Lambda`, :math:`\beta = L^{-1}\Psi^\top y`:

.. math::  \log p(y) = -\frac{y^\top y - \lVert\beta\rVert^2/\sigma^2}{2\sigma^2}
           - \frac{p}{2}\big(n \log\sigma^2 + \log|\Lambda|\big) - \frac{n p}{2}\log 2\pi,

the exact LML of the GP whose kernel is :math:`\Psi\Psi^\top` (matrix determinant lemma
and Woodbury identity). Only the three ``D x D`` blocks and ``Ψᵀy`` are needed: one pass
over the data in chunks (``lax.map``), ``O(n D²)`` time, ``O(chunk D)`` memory.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from levjax import linalg

__all__: list[str] = []


class Stats(NamedTuple):
    """Sufficient statistics of the leveraged BLR for one set of leverages."""

    scc: jax.Array  # (D, D) Φᵀ C² Φ
    scs: jax.Array  # (D, D) Φᵀ C S Φ
    sss: jax.Array  # (D, D) Φᵀ S² Φ
    psy: jax.Array  # (2D, p) Ψᵀ y
    yy: jax.Array  # () yᵀy summed over outputs
    num: jax.Array  # () number of real points


def chunked(a, size):
    """``a`` with its leading axis padded with zeros to a multiple of ``size`` and split
    into ``(num_chunks, size, ...)``."""
    n = a.shape[0]
    pad = (-n) % size
    if pad:
        a = jnp.concatenate([a, jnp.zeros((pad,) + a.shape[1:], a.dtype)])
    return a.reshape((-1, size) + a.shape[1:])


def feature_stats(featurize, x, y2, c, s, mask, chunk, total=None):
    """:class:`Stats` of points ``x (n, ...)``, ``y2 (n, p)`` with per-point leverage
    factors ``c``, ``s`` and a real-point ``mask``; streamed over chunks of ``chunk`` points
    and accumulated in a ``lax.scan`` carry. ``featurize`` maps a chunk of ``x`` to its
    ``(chunk, D)`` features (``x`` may already be the features: then the identity).
    ``total`` (``ΦᵀΦ``, independent of the leverages) may be passed to skip a third of
    the work."""
    dtype = y2.dtype
    D = featurize(x[:1]).shape[1]
    p = y2.shape[1]
    size = min(int(chunk), x.shape[0])
    w = jnp.where(mask, 1.0, 0.0).astype(dtype)
    want_total = total is None

    def one(acc, args):
        xc, yc, cc, sc, wc = args
        phi = featurize(xc) * wc[:, None]
        yw = yc * wc[:, None]
        both = jnp.concatenate([(cc * cc)[:, None] * phi, (cc * sc)[:, None] * phi], axis=1)
        psy = phi.T @ jnp.concatenate([cc[:, None] * yw, sc[:, None] * yw], axis=1)
        top, tot, py, yy = acc
        top = top + phi.T @ both  # (D, 2D): [Φᵀ C² Φ, Φᵀ C S Φ]
        if want_total:
            tot = tot + phi.T @ phi
        return (top, tot, py + psy, yy + jnp.sum(yw * yw)), None

    zeros = jnp.zeros((D, 2 * D), dtype), jnp.zeros((D, D) if want_total else (), dtype)
    acc0 = (*zeros, jnp.zeros((D, 2 * p), dtype), jnp.zeros((), dtype))
    parts = tuple(chunked(a, size) for a in (x, y2, c, s, w))
    (top, tot, psy, yy), _ = lax.scan(one, acc0, parts)
    tot = tot if want_total else total
    scc, scs = top[:, :D], top[:, D:]
    psy = jnp.concatenate([psy[:, :p], psy[:, p:]])  # (2D, p): [Φᵀ C y; Φᵀ S y]
    return Stats(scc, scs, tot - scc, psy, yy, jnp.sum(w))


def weight_precision(st: Stats, noise_var):
    top = jnp.concatenate([st.scc, st.scs], axis=1)
    bot = jnp.concatenate([st.scs.T, st.sss], axis=1)
    lam = jnp.concatenate([top, bot], axis=0) / noise_var
    return lam + jnp.eye(lam.shape[0], dtype=lam.dtype)


def lml_from_stats(st: Stats, noise_var):
    """``(lml, chol of Λ, ok)`` of the leveraged BLR from its statistics."""
    return lml_from_factor(st, linalg.cholesky(weight_precision(st, noise_var)), noise_var)


def qr_factor(featurize, x, c, s, mask, noise_var, chunk):
    """Lower ``L`` with ``L Lᵀ = Λ = I + ΨᵀΨ/σ²`` from a QR factorisation of the stacked
    ``[I; Ψ/σ]``, streamed over chunks (``R ← qr([R; Ψ_chunk/σ])``), never forming
    ``ΨᵀΨ``.

    Forming ``ΨᵀΨ/σ²`` squares the condition number: with a small noise level its
    entries reach ``n g²/σ² ~ 1e7`` and their float32 round-off alone exceeds the prior's
    unit diagonal, so the normal-equation Cholesky fails (or is wrong) in float32. The QR
    is backward stable in the stacked matrix, whose condition number is the square root
    of ``Λ``'s: float32 then suffices. About twice the work of the statistics pass.
    """
    D = featurize(x[:1]).shape[1]
    size = min(int(chunk), x.shape[0])
    w = jnp.where(mask, 1.0, 0.0).astype(noise_var.dtype)
    scale = 1.0 / jnp.sqrt(noise_var)

    def one(r, args):
        xc, cc, sc, wc = args
        phi = featurize(xc) * (wc * scale)[:, None]
        psi = jnp.concatenate([cc[:, None] * phi, sc[:, None] * phi], axis=1)
        return jnp.linalg.qr(jnp.concatenate([r, psi]), mode="r"), None

    parts = tuple(chunked(a, size) for a in (x, c, s, w))
    r, _ = lax.scan(one, jnp.eye(2 * D, dtype=noise_var.dtype), parts)
    sign = jnp.where(jnp.diagonal(r) < 0, -1.0, 1.0).astype(r.dtype)
    return (r * sign[:, None]).T


def lml_from_factor(st: Stats, chol, noise_var):
    """``(lml, chol, ok)`` of the leveraged BLR from its statistics and ``chol`` of Λ."""
    ok = linalg.chol_ok(chol)
    beta = jax.scipy.linalg.solve_triangular(chol, st.psy, lower=True)
    p = st.psy.shape[1]
    quad = (st.yy - jnp.sum(beta * beta) / noise_var) / noise_var
    logdet = st.num * jnp.log(noise_var) + linalg.chol_logdet(chol)
    lml = -0.5 * quad - 0.5 * p * logdet - 0.5 * st.num * p * jnp.log(2.0 * jnp.pi)
    return jnp.where(ok, lml, -jnp.inf).astype(st.yy.dtype), chol, ok


def posterior_weights(chol, psy, noise_var):
    """Posterior mean ``Λ⁻¹ Ψᵀy / σ²`` of the ``2D`` weights (``(2D, p)``)."""
    return linalg.cho_solve(chol, psy) / noise_var
