r"""The block line search (identity 3) and the ``O(n² m)`` state update after a move.

Notation (slot layout, group ``g`` owns the slots ``B_g``): ``K_c`` is the base kernel's
Gram with its within-group blocks zeroed, ``c``/``s`` the per-slot leverage factors, and
:math:`A_{u,g} = \operatorname{diag}(c) K_c[:, B_g]`, :math:`A_{v,g} = \operatorname{diag}(s)
K_c[:, B_g]` (``n x m``): a candidate leverage ``(c_g, s_g)`` of group ``g`` makes the
off-block columns ``K[:, B_g] = c_g A_{u,g} + s_g A_{v,g}``. With :math:`M = K^{-1}`, the
Schur complement of a group's block gives every candidate of that group from one
``m x m`` Cholesky once these per-group blocks are known (derivation: ``docs/design.md``):

* :math:`Q_g = [A_u^\top M A_u,\ A_u^\top M A_v,\ A_v^\top M A_v]` (``m x m`` each),
* :math:`T_g = [A_u^\top M_{:, B_g},\ A_v^\top M_{:, B_g}]` and
  :math:`a_g = [A_u^\top \alpha,\ A_v^\top \alpha]` with :math:`\alpha = M y`.

The state is ``M`` (one ``n x n`` matrix) plus these ``O(n m)`` blocks. A move of one group
is a rank-``2m`` update of ``M`` and changes every :math:`A_{\cdot,g}` only in the moved
group's rows, so all blocks are updated from one ``n x n`` by ``n x 4m`` product: seven
``n² m`` multiply-adds per move, three passes over ``n x n`` memory.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from levjax import linalg
from levjax.kernels import leverage_factor
from levjax.leverage._problem import Problem, lml_const, point_factors, slot_gram

__all__: list[str] = []


class BlockState(NamedTuple):
    """What the block line search maintains across moves (all exact up to round-off)."""

    minv: jax.Array  # (n, n) M = K⁻¹
    q: jax.Array  # (3, G, m, m) [A_uᵀ M A_u, A_uᵀ M A_v, A_vᵀ M A_v]
    t: jax.Array  # (2, G, m, m) [A_uᵀ M[:, B_g], A_vᵀ M[:, B_g]]
    a: jax.Array  # (2, G, m, p) [A_uᵀ α, A_vᵀ α]
    alpha: jax.Array  # (n, p) M y
    logdet: jax.Array  # log|K|


def diag_blocks(a, G, m):
    """The ``G`` diagonal ``m x m`` blocks of a ``(G*m, G*m)`` matrix, as ``(G, m, m)``."""
    return jnp.moveaxis(jnp.diagonal(a.reshape(G, m, G, m), axis1=0, axis2=2), -1, 0)


def swap_last(a):
    return jnp.swapaxes(a, -1, -2)


def own_blocks(prob: Problem):
    """Each group's own block ``K_b[B_g, B_g] + σ²I`` (identity on padding slots),
    ``(G, m, m)``: the block-diagonal part of every Gram matrix, whatever the leverages."""
    G, m = prob.member_mask.shape
    mm2 = prob.member_mask[:, :, None] & prob.member_mask[:, None, :]
    kbb = jnp.where(mm2, diag_blocks(prob.kse, G, m), 0.0)
    return kbb + jax.vmap(jnp.diag)(prob.diag.reshape(G, m))


def block_init(prob: Problem, gamma_groups, *, shortcut: bool = True) -> BlockState:
    """The state from scratch: one ``n x n`` factorisation and inverse, then the blocks.

    With every group at the same leverage (the ascent's usual start, all ``+1``) the
    blocks follow from ``M``'s diagonal blocks alone (:func:`uniform_blocks`) instead of
    the ``2n x n`` by ``n x n`` product ``W M``; ``shortcut=False`` always takes the
    product (tests compare the two).
    """
    G, m = prob.member_mask.shape
    n = G * m
    _, c, s = point_factors(prob, gamma_groups)
    # Both n x n matrices are symmetric: handing LAPACK (column-major) their transposes
    # lets XLA keep the Gram, K_b and M row-major, as every product of the moves reads
    # them, instead of copying them between layouts at every move.
    chol = linalg.cholesky(slot_gram(prob, c, s).T)
    # M = L⁻ᵀ L⁻¹ by 2 x 2 blocks in XLA products on every core: 9-11 % of a whole
    # ``optimize`` less than a LAPACK solve against the identity and a dense product.
    minv = linalg.cho_inverse(chol)
    sg = prob.slot_group
    kc = jnp.where(sg[:, None] != sg[None, :], prob.kse, 0.0)
    w = jnp.concatenate([kc * c[None, :], kc * s[None, :]])  # [W_u; W_v], rows B_g = A_gᵀ

    def by_product():
        tw = (w @ minv).reshape(2, G, m, n)  # rows B_g of [A_uᵀ M; A_v ᵀ M]
        wb = w.reshape(2, G, m, n)
        q = jnp.stack(
            [tw[0] @ swap_last(wb[0]), tw[0] @ swap_last(wb[1]), tw[1] @ swap_last(wb[1])]
        )
        t = jnp.stack([diag_blocks(tw[k].reshape(n, n), G, m) for k in range(2)])
        return q, t

    if shortcut:
        uniform = jnp.all(gamma_groups == gamma_groups[0])
        q, t = lax.cond(uniform, lambda: uniform_blocks(prob, minv, c[0], s[0]), by_product)
    else:
        q, t = by_product()
    alpha = minv @ prob.y
    a = (w @ alpha).reshape(2, G, m, -1)
    return BlockState(minv, q, t, a, alpha, linalg.chol_logdet(chol))


def uniform_blocks(prob: Problem, minv, c, s):
    r"""``q`` and ``t`` of the state when every slot has the same factors ``(c, s)``.

    Then ``K = κ K_c + B`` with ``κ = c² + s²`` and ``B`` block diagonal (each group's own
    block ``K_b[B_g, B_g] + σ²I``), so ``κ K_c M = I - B M`` and
    ``κ² K_c M K_c = K_c κ - B + B M B`` restricted to the diagonal blocks, where
    ``K_c`` is zero:

    .. math::  T_{u,g} = \tfrac{c}{κ} (I - B_g M_{gg}),\quad
               Q_{xy,g} = \tfrac{x y}{κ²} (B_g M_{gg} B_g - B_g),\quad x, y \in \{c, s\},

    ``O(G m³)`` in all instead of ``O(n³)`` (padding slots give zeros, as in the product).
    """
    G, m = prob.member_mask.shape
    bmat = own_blocks(prob)
    bm = bmat @ diag_blocks(minv, G, m)  # B_g M_gg
    kappa = c * c + s * s
    r = (jnp.eye(m, dtype=bm.dtype) - bm) / kappa
    h = (bm @ bmat - bmat) / (kappa * kappa)
    return jnp.stack([c * c * h, c * s * h, s * s * h]), jnp.stack([c * r, s * r])


class Precomputed(NamedTuple):
    """Per-group quantities of identity 3, each with a leading group axis ``G``."""

    kbb: jax.Array  # (G, m, m) K_BB + noise (identity on padded slots)
    puu: jax.Array  # (G, m, m)
    puv: jax.Array
    pvv: jax.Array
    qu: jax.Array  # (G, m, p)
    qv: jax.Array
    yb: jax.Array  # (G, m, p)
    base: jax.Array  # (G,) LML of the other groups' points alone (constant included)


def block_pre(prob: Problem, st: BlockState) -> Precomputed:
    """The Schur-complement pieces of every group from the maintained blocks, ``O(n m²)``."""
    mm = prob.member_mask
    G, m = mm.shape
    dtype = prob.x.dtype
    mm2 = mm[:, :, None] & mm[:, None, :]
    eye = jnp.eye(m, dtype=dtype)
    tu_bb, tv_bb = (jnp.where(mm2, t, 0.0) for t in st.t)
    m_bb = jnp.where(mm2, diag_blocks(st.minv, G, m), eye)
    chol_m = jnp.linalg.cholesky(m_bb)

    mmf = mm[:, :, None].astype(dtype)
    p = st.alpha.shape[1]
    alpha_b = st.alpha.reshape(G, m, p)
    # M_BB⁻¹ [T_uᵀ, T_vᵀ, α_B], batched over groups: one pair of triangular solves.
    rhs = jnp.concatenate([swap_last(tu_bb), swap_last(tv_bb), alpha_b], axis=-1)
    sol = jax.vmap(linalg.cho_solve)(chol_m, rhs)
    mi_tut, mi_tvt, mi_alpha = sol[..., :m], sol[..., m : 2 * m], sol[..., 2 * m :]
    quu, quv, qvv = (jnp.where(mm2, q, 0.0) for q in st.q)
    puu = quu - tu_bb @ mi_tut
    puv = quv - tu_bb @ mi_tvt
    pvv = qvv - tv_bb @ mi_tvt
    qu = st.a[0] * mmf - tu_bb @ mi_alpha
    qv = st.a[1] * mmf - tv_bb @ mi_alpha
    yay = jnp.sum(prob.y * st.alpha) - jnp.sum(alpha_b * mi_alpha, axis=(1, 2))
    logdet_rr = st.logdet + linalg.chol_logdet(chol_m)
    base = -0.5 * yay - 0.5 * p * logdet_rr + lml_const(prob)
    yb = prob.y.reshape(G, m, p)
    return Precomputed(own_blocks(prob), puu, puv, pvv, qu, qv, yb, base)


def block_candidates(pre: Precomputed, cand, member_mask):
    """``(G, K)`` LML for per-group candidates ``cand (G, K)``: ``pre.base`` plus the log
    density of the group's outputs given the others' (an ``m x m`` Cholesky each).

    ``pre`` and ``member_mask`` may be sliced to a subset of the groups. This is shared
    by the exact GP and the random-feature model (:mod:`levjax.leverage._features`),
    which differ only in how ``pre`` is computed.
    """
    mm = member_mask
    u = leverage_factor(cand).astype(pre.kbb.dtype)
    cu, su = u[..., 0], u[..., 1]  # (G, K)
    G, m = mm.shape
    mm2 = mm[:, :, None] & mm[:, None, :]
    eye = jnp.eye(m, dtype=pre.kbb.dtype)
    # S = K_BB - c² P_uu - c s (P_uv + P_uvᵀ) - s² P_vv for every candidate, one elementwise
    # pass over the group's four (masked) matrices. The barrier keeps the P's producers out
    # of that pass (fused into it, they were re-evaluated for every candidate: the slowest
    # step of the random-feature table); without it a batched product with K = 4 did the
    # job at ~1 GFLOP/s and XLA copied its result into LAPACK's layout, where this pass
    # writes that layout directly (candidates 14 % faster at n = 1,000, the random-feature
    # ascent 18 %, same LML).
    mats = jnp.stack(
        [
            jnp.where(mm2, pre.kbb, eye),
            jnp.where(mm2, pre.puu, 0.0),
            jnp.where(mm2, pre.puv + swap_last(pre.puv), 0.0),
            jnp.where(mm2, pre.pvv, 0.0),
        ],
        axis=1,
    )
    mats = lax.optimization_barrier(mats)
    c, s = cu[..., None, None], su[..., None, None]  # (G, K, 1, 1)
    smat = (
        mats[:, None, 0]
        - (c * c) * mats[:, None, 1]
        - (c * s) * mats[:, None, 2]
        - (s * s) * mats[:, None, 3]
    )
    r = pre.yb[:, None] - c * pre.qu[:, None] - s * pre.qv[:, None]  # (G, K, m, p)
    # ``smat`` is symmetric: LAPACK (column-major) gets its transpose, which the pass above
    # writes directly, instead of a strided copy of every candidate; only its lower
    # triangle is read (no symmetrising pass over every candidate).
    chol = lax.linalg.cholesky(swap_last(smat), symmetrize_input=False)
    z = jax.scipy.linalg.solve_triangular(chol, r, lower=True)
    quad = jnp.sum(z * z, axis=(-2, -1))
    logdet_s = linalg.chol_logdet(chol)
    p = pre.yb.shape[-1]
    lml = pre.base[:, None] - 0.5 * quad - 0.5 * p * logdet_s
    ok = linalg.chol_ok(chol)
    valid = jnp.any(mm, axis=1)[:, None]
    return jnp.where(valid & ok, lml, -jnp.inf)


def block_move(prob: Problem, st: BlockState, gamma_groups, b, new) -> BlockState:
    r"""The state after setting group ``b`` to leverage ``new``, in ``7 n² m`` multiply-adds.

    Block replacement rather than a Woodbury update (which amplifies round-off through an
    indefinite capacitance matrix): *remove* group ``B``'s couplings exactly,
    ``A = M - P M_BB⁻¹ Pᵀ`` with ``P = M[:, B]`` (``= (K_RR)⁻¹`` padded with zeros), then *add*
    them back with the new leverage: with ``k = K_new[:, B]`` off-block, the Schur
    complement ``S = K_BB + σ²I - kᵀ A k`` (PD) and ``V = A k - E_B``,

    .. math::  M' = A + V S^{-1} V^\top = M + U C U^\top,\quad
               U = [P, V],\ C = \operatorname{diag}(-M_{BB}^{-1}, S^{-1}).

    Every group's :math:`A_g` changes only in rows ``B`` (by :math:`E_B \Delta_g`,
    :math:`\Delta_g = \delta K_c[B, B_g]`, ``δ`` the change of the moved group's ``c`` or
    ``s``), so with :math:`Y = [A_u^\top U, A_v^\top U]` (rows of ``K_c [c ⊙ U, s ⊙ U]``) and
    :math:`N_g = A_g^\top M' E_B = Y_{g, :m} + Y_g C U_B^\top`:

    .. math::
        A_g'^\top M' A_h' = A_g^\top M A_h + Y_g C Y_h^\top + N_g \Delta_h
            + \Delta_g^\top N_h^\top + \Delta_g^\top M'_{BB} \Delta_h,

    and likewise for :math:`T_g` and :math:`a_g` (see the code).
    """
    dtype = prob.x.dtype
    G, m = prob.member_mask.shape
    _, c, s = point_factors(prob, gamma_groups)
    u_new = leverage_factor(new).astype(dtype)
    u_old = leverage_factor(gamma_groups[b]).astype(dtype)
    d_c, d_s = u_new[0] - u_old[0], u_new[1] - u_old[1]
    start = b * m
    eye = jnp.eye(m, dtype=dtype)

    def rows(a):  # a[B, ...]
        return lax.dynamic_slice_in_dim(a, start, m, axis=0)

    outside = (prob.slot_group != b).astype(dtype)[:, None]
    # Columns ``B`` of the symmetric ``K_b`` and ``M`` are read as transposed rows: a row
    # slice is contiguous, and slicing columns made XLA keep both n x n matrices
    # column-major and copy them to row-major at every move (three n x n copies).
    kse_b = swap_last(rows(prob.kse))  # K_b[:, B]
    kcols = kse_b * outside  # K_c[:, B] (zero rows at B and at padding)
    k = (u_new[0] * c + u_new[1] * s)[:, None] * kcols  # K_new[:, B] off-block
    minv = st.minv
    pm = swap_last(rows(minv))  # P = M[:, B]
    chol_mbb = jnp.linalg.cholesky(rows(pm))
    h = minv @ k  # M k, then A k
    h = h - pm @ linalg.cho_solve(chol_mbb, pm.T @ k)
    kbb = rows(kse_b) + jnp.diag(rows(prob.diag))
    smat = kbb - k.T @ h
    chol_s = jnp.linalg.cholesky(0.5 * (smat + smat.T))
    v = lax.dynamic_update_slice_in_dim(h, rows(h) - eye, start, 0)  # V = A k - E_B
    um = jnp.concatenate([pm, v], axis=1)  # U (n, 2m)
    neg_mi_bb, s_inv = -linalg.cho_solve(chol_mbb, eye), linalg.cho_solve(chol_s, eye)
    cmat = jax.scipy.linalg.block_diag(neg_mi_bb, s_inv)  # C
    cut = cmat @ um.T  # C Uᵀ (2m, n)
    minv_new = minv + um @ cut
    cuy = cut @ prob.y  # C Uᵀ y (2m, p)
    alpha = st.alpha + um @ cuy
    logdet = st.logdet + linalg.chol_logdet(chol_mbb) + linalg.chol_logdet(chol_s)

    # Y = [A_uᵀ U, A_vᵀ U] for every group: rows of K_c [c ⊙ U, s ⊙ U] (old factors).
    cu = jnp.concatenate([c[:, None] * um, s[:, None] * um], axis=1)  # (n, 4m)
    kbb_g = diag_blocks(prob.kse, G, m)  # K_c = K_b minus these blocks
    y_all = (prob.kse @ cu).reshape(G, m, 4 * m) - kbb_g @ cu.reshape(G, m, 4 * m)
    yu, yv = y_all[..., : 2 * m], y_all[..., 2 * m :]  # (G, m, 2m)
    ub = rows(um)  # U_B (m, 2m)
    ug = um.reshape(G, m, 2 * m)
    mbb_new = rows(pm) + ub @ cmat @ ub.T  # M'_BB
    d = kcols.reshape(G, m, m)  # K_c[B_g, B]; Δ_g = δ dᵀ
    # C is block diagonal: each half of Y's columns meets one of its blocks (half the
    # multiply-adds of Y @ C; 1-3 % of a whole ascent)
    yuc = jnp.concatenate([yu[..., :m] @ neg_mi_bb, yu[..., m:] @ s_inv], axis=-1)
    yvc = jnp.concatenate([yv[..., :m] @ neg_mi_bb, yv[..., m:] @ s_inv], axis=-1)
    nu = yu[..., :m] + yuc @ ub.T  # A_uᵀ M' E_B
    nv = yv[..., :m] + yvc @ ub.T
    dmd = d @ mbb_new @ swap_last(d)
    xu, xv = d @ swap_last(nu), d @ swap_last(nv)  # nu dᵀ and nv dᵀ are their transposes
    quu = st.q[0] + yuc @ swap_last(yu) + d_c * (xu + swap_last(xu)) + d_c * d_c * dmd
    quv = st.q[1] + yuc @ swap_last(yv) + d_c * xv + d_s * swap_last(xu) + d_c * d_s * dmd
    qvv = st.q[2] + yvc @ swap_last(yv) + d_s * (xv + swap_last(xv)) + d_s * d_s * dmd
    m_bg = swap_last(pm.reshape(G, m, m)) + ub @ cmat @ swap_last(ug)  # M'[B, B_g]
    tu = st.t[0] + yuc @ swap_last(ug) + d_c * d @ m_bg
    tv = st.t[1] + yvc @ swap_last(ug) + d_s * d @ m_bg
    alpha_b = rows(alpha)
    au = st.a[0] + yu @ cuy + d_c * d @ alpha_b
    av = st.a[1] + yv @ cuy + d_s * d @ alpha_b
    return BlockState(
        minv_new,
        jnp.stack([quu, quv, qvv]),
        jnp.stack([tu, tv]),
        jnp.stack([au, av]),
        alpha,
        logdet,
    )


class ProjectionState(NamedTuple):
    """The line-search pieces of every group from a fresh factorisation (the projection
    form below), and the exact LML of the current leverages."""

    pre: Precomputed
    lml: jax.Array


def cholesky_qr(a):
    """``(q, r)`` with ``a = q rᵀ`` for a batch of tall ``a`` (``r`` lower triangular) by
    CholeskyQR2: the Cholesky factor of ``aᵀa`` and a triangular solve, twice (the second
    pass restores orthogonality to round-off). Matrix products only, on every core; as
    accurate as a Householder QR while ``cond(a)² < 1/ε``."""

    def once(b):
        r = jnp.linalg.cholesky(swap_last(b) @ b)
        return swap_last(jax.scipy.linalg.solve_triangular(r, swap_last(b), lower=True)), r

    q1, r1 = once(a)
    q, r2 = once(q1)
    return q, r2 @ r1


def projection_state(prob: Problem, gamma_groups) -> ProjectionState:
    r"""Every group's Schur-complement pieces without removing the group from ``M = K⁻¹``.

    :func:`block_pre` removes group ``B`` from ``M`` (:math:`K_{RR}^{-1} = M_{RR} - M_{RB}
    M_{BB}^{-1} M_{BR}`): when the other groups predict ``B`` well, ``P = A^	op K_{RR}^{-1}
    A`` is then ``K_BB`` up to the noise level, obtained as a difference of terms as large
    as ``A^	op M A``, each carrying ``M``'s relative error ``κ(K) ε``. In float32
    (``κ ε ≈ 1e-3`` at ``κ = 10⁴``) that error exceeds the noise level itself: the table
    was off by up to 77 nats on a 100-point problem whose naive table is within 0.05.

    Here, with ``K = L Lᵀ`` and :math:`\Lambda = L^{-1}`, :math:`K_{RR}^{-1} =
    \Lambda_{:,R}^	op \Pi_B^\perp \Lambda_{:,R}` where :math:`\Pi_B^\perp` projects out
    :math:`\operatorname{span}(\Lambda_{:,B})` (an orthonormal basis ``Q_B R_Bᵀ =
    Λ[:, B]`` by :func:`cholesky_qr`, ``n x m``). So with ``W = Λ A`` and ``z = L⁻¹ y``:
    ``P = (Π⊥W)ᵀ(Π⊥W)``, ``q = (Π⊥W)ᵀ(Π⊥z)``, ``y_Rᵀ K_RR⁻¹ y_R = |Π⊥z|²`` and
    ``log|K_RR| = log|K| + log|R_B R_Bᵀ|``: the projection is applied to the vectors
    before their Gram matrices are formed, so the error is ``ε |W| |Π⊥W|``, not
    ``ε |W|²`` (measured on that problem: within 0.15 nats everywhere, 0.05 near the
    best entries, like the naive table). About ``2.5 n³`` multiply-adds in matrix
    products (one Cholesky, :func:`levjax.linalg.inv_lower`, ``Λ`` times ``2n``
    columns) plus ``O(n² m)``, rebuilt at every move: what the ascent uses outside
    float64. ``lml`` is NaN when a factorisation failed.
    """
    G, m = prob.member_mask.shape
    n = G * m
    p = prob.y.shape[1]
    _, c, s = point_factors(prob, gamma_groups)
    chol = linalg.cholesky(slot_gram(prob, c, s))
    lam = linalg.inv_lower(chol)
    sg = prob.slot_group
    kc = jnp.where(sg[:, None] != sg[None, :], prob.kse, 0.0)
    w = lam @ jnp.concatenate([c[:, None] * kc, s[:, None] * kc], axis=1)  # [W_u, W_v]
    z = linalg.solve_lower(chol, prob.y)

    def by_group(a):  # (n, G*m) -> (G, n, m): the columns of each group
        return jnp.moveaxis(a.reshape(n, G, m), 1, 0)

    q, r = cholesky_qr(by_group(lam))

    def perp(a):  # Π⊥_B a for every group
        return a - q @ (swap_last(q) @ a)

    pu, pv = perp(by_group(w[:, :n])), perp(by_group(w[:, n:]))
    pz = perp(jnp.broadcast_to(z, (G, n, p)))
    logdet = linalg.chol_logdet(chol)
    logdet_rr = logdet + linalg.chol_logdet(r)
    yay = jnp.sum(pz * pz, axis=(1, 2))
    const = lml_const(prob)
    pre = Precomputed(
        own_blocks(prob),
        swap_last(pu) @ pu,
        swap_last(pu) @ pv,
        swap_last(pv) @ pv,
        swap_last(pu) @ pz,
        swap_last(pv) @ pz,
        prob.y.reshape(G, m, p),
        -0.5 * yay - 0.5 * p * logdet_rr + const,
    )
    lml = -0.5 * jnp.sum(z * z) - 0.5 * p * logdet + const
    ok = linalg.chol_ok(chol) & jnp.all(jnp.isfinite(pre.base))
    return ProjectionState(pre, jnp.where(ok, lml, jnp.nan))
