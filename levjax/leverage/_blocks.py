r"""The block line search (identity 3) and the ``O(n² m)`` state update after a move.

With :math:`M = K^{-1}`, :math:`T_u = W_u M`, :math:`T_v = W_v M` (``W_u``, ``W_v`` the
cross-group SE kernel scaled by the other points' ``cos``/``sin`` factors), the Schur
complement of a group's block gives every candidate leverage of that group from one
``m x m`` Cholesky (derivation: ``docs/design.md``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from levjax import linalg
from levjax.kernels import leverage_factor
from levjax.leverage._problem import _gram, _lml_const, _point_factors, _Problem

__all__: list[str] = []


class _BlockState(NamedTuple):
    """What the block line search maintains across moves (all exact up to round-off).

    ``stack`` holds ``[M, T_u, T_v]`` with ``M = K⁻¹``, ``T_u = W_u M``, ``T_v = W_v M`` as one
    ``(3, n, n)`` array, so that a move updates all three with two large matrix products.
    """

    stack: jax.Array  # (3, n, n)
    w: jax.Array  # (2, n, n) [W_u, W_v] (only the moved group's columns change)
    alpha: jax.Array  # (n, p) M y
    logdet: jax.Array  # log|K|

    @property
    def minv(self):
        return self.stack[0]

    @property
    def tu(self):
        return self.stack[1]

    @property
    def tv(self):
        return self.stack[2]


def _cross(prob: _Problem, c, s):
    """W_u, W_v: the SE kernel between points of *different* groups, times c_j / s_j."""
    sg = prob.slot_group
    k = jnp.where(sg[:, None] != sg[None, :], prob.kse, 0.0)
    return k * c[None, :], k * s[None, :]


def _block_init(prob: _Problem, gamma_groups) -> _BlockState:
    _, c, s = _point_factors(prob, gamma_groups)
    n = prob.x.shape[0]
    chol = linalg.cholesky(_gram(prob, c, s))
    minv = linalg.cho_solve(chol, jnp.eye(n, dtype=prob.x.dtype))
    minv = 0.5 * (minv + minv.T)
    wu, wv = _cross(prob, c, s)
    stack = jnp.stack([minv, wu @ minv, wv @ minv])
    return _BlockState(stack, jnp.stack([wu, wv]), minv @ prob.y, linalg.chol_logdet(chol))


class _Pre(NamedTuple):
    """Per-group quantities of identity 3, each with a leading group axis ``G``."""

    kbb: jax.Array  # (G, m, m) K_BB + noise (identity on padded slots)
    puu: jax.Array  # (G, m, m)
    puv: jax.Array
    pvv: jax.Array
    qu: jax.Array  # (G, m, p)
    qv: jax.Array
    yb: jax.Array  # (G, m, p)
    yay: jax.Array  # (G,) y_Rᵀ A y_R (summed over outputs)
    logdet_rr: jax.Array  # (G,) log|K_RR + noise|


def _diag_blocks(a, G, m):
    """The ``G`` diagonal ``m x m`` blocks of a ``(G*m, G*m)`` matrix, as ``(G, m, m)``."""
    return jnp.moveaxis(jnp.diagonal(a.reshape(G, m, G, m), axis1=0, axis2=2), -1, 0)


def _block_pre(prob: _Problem, st: _BlockState, gamma_groups) -> _Pre:
    mm = prob.member_mask
    G, m = mm.shape
    n = G * m
    dtype = prob.x.dtype
    mm2 = mm[:, :, None] & mm[:, None, :]
    eye = jnp.eye(m, dtype=dtype)
    # (T_u W_uᵀ)_BB etc. from rows B of the maintained T and W (reshapes, no copies).
    tu_b, tv_b = st.tu.reshape(G, m, n), st.tv.reshape(G, m, n)
    wu_b, wv_b = st.w[0].reshape(G, m, n), st.w[1].reshape(G, m, n)

    def outer(a, b):
        return jnp.where(mm2, a @ jnp.swapaxes(b, 1, 2), 0.0)

    tu_bb = jnp.where(mm2, _diag_blocks(st.tu, G, m), 0.0)
    tv_bb = jnp.where(mm2, _diag_blocks(st.tv, G, m), 0.0)
    m_bb = jnp.where(mm2, _diag_blocks(st.minv, G, m), eye)
    chol_m = jnp.linalg.cholesky(m_bb)

    def minv_bb(rhs):  # M_BB⁻¹ rhs, batched over groups
        return jax.vmap(lambda lc, r: linalg.cho_solve(lc, r))(chol_m, rhs)

    mmf = mm[:, :, None].astype(dtype)
    p = st.alpha.shape[1]
    alpha_b = st.alpha.reshape(G, m, p)
    mi_tut = minv_bb(jnp.swapaxes(tu_bb, 1, 2))
    mi_tvt = minv_bb(jnp.swapaxes(tv_bb, 1, 2))
    mi_alpha = minv_bb(alpha_b)
    puu = outer(tu_b, wu_b) - tu_bb @ mi_tut
    puv = outer(tu_b, wv_b) - tu_bb @ mi_tvt
    pvv = outer(tv_b, wv_b) - tv_bb @ mi_tvt
    wa = (st.w.reshape(2 * n, n) @ st.alpha).reshape(2, G, m, p)  # [W_u α, W_v α]
    qu = wa[0] * mmf - tu_bb @ mi_alpha
    qv = wa[1] * mmf - tv_bb @ mi_alpha
    yay = jnp.sum(prob.y * st.alpha) - jnp.sum(alpha_b * mi_alpha, axis=(1, 2))
    logdet_rr = st.logdet + linalg.chol_logdet(chol_m)
    kbb = jnp.where(mm2, _diag_blocks(prob.kse, G, m), 0.0)
    kbb = kbb + jax.vmap(jnp.diag)(prob.diag.reshape(G, m))
    yb = prob.y.reshape(G, m, p)
    return _Pre(kbb, puu, puv, pvv, qu, qv, yb, yay, logdet_rr)


def _block_candidates(prob: _Problem, pre: _Pre, cand, member_mask=None):
    """``(G, K)`` LML and ``(G, K)`` log|S| for per-group candidates ``cand (G, K)``.

    ``pre`` and ``member_mask`` may be sliced to a subset of the groups.
    """
    mm = prob.member_mask if member_mask is None else member_mask
    u = leverage_factor(cand).astype(prob.x.dtype)
    c, s = u[..., 0][..., None, None], u[..., 1][..., None, None]  # (G, K, 1, 1)
    sym = (pre.puv + jnp.swapaxes(pre.puv, 1, 2))[:, None]
    smat = pre.kbb[:, None] - (c * c * pre.puu[:, None] + c * s * sym + s * s * pre.pvv[:, None])
    mm2 = (mm[:, :, None] & mm[:, None, :])[:, None]
    eye = jnp.eye(smat.shape[-1], dtype=smat.dtype)
    smat = jnp.where(mm2, smat, eye)
    r = pre.yb[:, None] - c * pre.qu[:, None] - s * pre.qv[:, None]  # (G, K, m, p)
    chol = jnp.linalg.cholesky(smat)
    z = jax.scipy.linalg.solve_triangular(chol, r, lower=True)
    quad = jnp.sum(z * z, axis=(-2, -1))
    logdet_s = linalg.chol_logdet(chol)
    p = prob.y.shape[1]
    lml = -0.5 * (pre.yay[:, None] + quad) - 0.5 * p * (pre.logdet_rr[:, None] + logdet_s)
    lml = lml + _lml_const(prob)
    ok = linalg.chol_ok(chol)
    valid = jnp.any(mm, axis=1)[:, None]
    return jnp.where(valid & ok, lml, -jnp.inf), logdet_s


def _block_move(prob: _Problem, st: _BlockState, gamma_groups, b, new, logdet_new):
    """Update the state after setting group ``b`` to leverage ``new``, in ``O(n² m)``.

    Block replacement rather than a Woodbury update (which amplifies round-off through an
    indefinite capacitance matrix): first *remove* group ``B``'s couplings exactly,
    ``A = M - M[:, B] M_BB⁻¹ M[B, :]`` (``= (K_RR)⁻¹`` padded with zeros; ``M_BB`` is PD),
    then *add* them back with the new leverage. With ``k = K_new[:, B]`` off-block,
    ``S = K_BB + σ²I - kᵀ A k`` (the Schur complement, PD) and ``V = A k - E_B``,

    .. math::  M_{new} = A + V S^{-1} V^\top .

    For ``T = W M`` (``W`` = ``I``, ``W_u`` or ``W_v``), with ``T_A = T - T[:, B] M_BB⁻¹ M[B, :]``
    (``W A = T_A`` because ``A``'s rows ``B`` vanish):
    ``T_new = T_A + (T_A k - W_new[:, B]) S⁻¹ Vᵀ``.
    All three share their right factors, so the update is three large matrix products.
    """
    dtype = prob.x.dtype
    G, m = prob.member_mask.shape
    n = G * m
    _, c, s = _point_factors(prob, gamma_groups)
    u_new = leverage_factor(new).astype(dtype)
    start = b * m

    def cols(a):  # a[..., :, B]
        return lax.dynamic_slice_in_dim(a, start, m, axis=a.ndim - 1)

    def rows(a):  # a[B, :]
        return lax.dynamic_slice_in_dim(a, start, m, axis=0)

    outside = (prob.slot_group != b).astype(dtype)[:, None]
    kcols = cols(prob.kse) * outside  # K_SE[R, B] with zero rows at B (and at padding)
    k = (u_new[0] * c + u_new[1] * s)[:, None] * kcols  # K_new[:, B] off-block
    e = lax.dynamic_update_slice_in_dim(jnp.zeros((n, m), dtype), jnp.eye(m, dtype=dtype), start, 0)
    minv = st.stack[0]
    chol_mbb = jnp.linalg.cholesky(rows(cols(minv)))
    right_a = linalg.cho_solve(chol_mbb, rows(minv))  # M_BB⁻¹ M[B, :]  (m, n)
    flat = st.stack.reshape(3 * n, n)
    xa = flat - cols(flat) @ right_a  # [A, T_u,A, T_v,A]  (3n, n)
    xak = (xa @ k).reshape(3, n, m)  # [A k, T_u,A k, T_v,A k]
    h = xak[0]
    kbb = rows(cols(prob.kse)) + jnp.diag(rows(prob.diag))
    smat = kbb - k.T @ h
    smat = 0.5 * (smat + smat.T)
    chol_s = jnp.linalg.cholesky(smat)
    v = h - e
    w_new_b = jnp.stack([e, u_new[0] * kcols, u_new[1] * kcols])  # W_new[:, B] for I, W_u, W_v
    left = linalg.cho_solve(chol_s, (xak - w_new_b).reshape(3 * n, m).T).T  # (3n, m) · S⁻¹
    stack = (xa + left @ v.T).reshape(3, n, n)
    alpha_a = st.alpha - cols(minv) @ linalg.cho_solve(chol_mbb, rows(st.alpha))
    alpha = alpha_a + v @ linalg.cho_solve(chol_s, v.T @ prob.y)
    w = lax.dynamic_update_slice_in_dim(st.w, w_new_b[1:], start, axis=2)
    return _BlockState(stack, w, alpha, logdet_new)
