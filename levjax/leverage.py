r"""Leverage optimisation (paper §III-A): estimate each demonstrator's quality, unsupervised.

Every group (demonstrator) ``g`` has one leverage :math:`\gamma_g \in [-1, 1]`, shared by its
points. Starting from all :math:`\gamma = +1`, coordinate ascent on the GP log marginal
likelihood line-searches *every* group's leverage over a grid (the whole ``(G, K)`` table in
one vmapped call), moves the single group whose best candidate raises the LML most, and
stops when no candidate improves it.

Two exact ways to compute the table (DESIGN.md, identity 3):

``method="naive"``
    one ``n x n`` Cholesky per (group, candidate), mapped sequentially with ``lax.map``
    (bounded memory, LAPACK speed): the reference.
``method="block"`` (default)
    with :math:`M = K^{-1}`, :math:`T_u = W_u M`, :math:`T_v = W_v M` (``W_u``, ``W_v`` the
    cross-group SE kernel scaled by the other points' ``cos``/``sin`` factors), the Schur
    complement of the group's block gives every candidate from one ``m x m`` Cholesky.
    Inside :func:`optimize` a move changes only the moved group's rows and columns of
    ``K`` (rank ``2m``), so ``M``, ``T_u``, ``T_v`` and ``α = M y`` are updated by
    Woodbury in ``O(n² m)`` instead of being rebuilt in ``O(n³)``; they are rebuilt from
    scratch every ``refresh_every`` moves so that round-off cannot accumulate.

Partitions (divide and conquer) are independent problems: :func:`optimize_partitions`
vmaps the whole ascent over a leading partition axis and, when several JAX devices
exist, shards that axis across them with ``shard_map``.

Padding scheme (partitions of different sizes): a point whose group id is ``-1`` is
padding. It is decoupled exactly (unit diagonal, no covariance, zero target) and does not
count in the LML; group ids that have no points in a partition are empty groups there and
are never moved (their ``gamma`` stays ``+1``).
"""

from __future__ import annotations

import functools
from functools import partial
from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from levjax import _checks, gp, linalg
from levjax.kernels import leverage_factor, se_kernel

__all__ = [
    "LeverageResult",
    "line_search_table",
    "optimize",
    "optimize_partitions",
    "partition",
    "make_grid",
]


@flax.struct.dataclass
class LeverageResult:
    """Result of :func:`optimize` (leading partition axis ``P`` for :func:`optimize_partitions`).

    Attributes:
        gamma: ``(G,)`` optimised leverage of each group.
        gamma_per_point: ``(n,)`` each point's leverage (``+1`` for padding points).
        lml: final log marginal likelihood (recomputed from scratch).
        lml_history: ``(max_iters + 1,)`` LML at the start and after every move; entries
            after the last move repeat the final value.
        num_iters: number of moves made.
        converged: True when the ascent stopped because no candidate improved the LML
            (False when ``max_iters`` stopped it).
        params: the GP hyperparameters used (fitted or given).
    """

    gamma: jax.Array
    gamma_per_point: jax.Array
    lml: jax.Array
    lml_history: jax.Array
    num_iters: jax.Array
    converged: jax.Array
    params: gp.GPParams


class _Problem(NamedTuple):
    """A leverage problem in *slot layout*: group ``g`` owns slots ``g*m .. g*m + m - 1``.

    Points are permuted so that every group is contiguous and padded to the largest group
    size ``m`` with decoupled padding slots; every per-group block is then a reshape or a
    dynamic slice, never a gather.
    """

    x: jax.Array  # (G*m, d)
    y: jax.Array  # (G*m, p), zero at padding slots
    member_mask: jax.Array  # (G, m) bool: real slots
    kse: jax.Array  # (G*m, G*m) SE Gram, zero rows/cols at padding slots
    diag: jax.Array  # (G*m,) noise + jitter on real slots, 1 at padding slots

    @property
    def mask(self):
        return self.member_mask.reshape(-1)

    @property
    def slot_group(self):
        G, m = self.member_mask.shape
        return jnp.repeat(jnp.arange(G), m)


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


def make_grid(grid, dtype=jnp.float32):
    """The candidate leverages: an int ``K`` gives ``linspace(-1, 1, K)``; arrays pass through."""
    if isinstance(grid, int | np.integer):
        if grid < 3 or grid % 2 == 0:
            raise ValueError(f"grid must be an odd int >= 3 (to include -1, 0, +1), got {grid}")
        return jnp.linspace(-1.0, 1.0, int(grid), dtype=dtype)
    g = _checks.as_array("grid", grid, (1,), dtype)
    if g.shape[0] < 1:
        raise ValueError("grid must hold at least one value")
    _checks.check_leverage("grid", g)
    return g


# --------------------------------------------------------------------------------------
# Problem construction and validation
# --------------------------------------------------------------------------------------


def _slots(groups: np.ndarray, num_groups: int, m_max: int | None = None):
    """Slot layout of a concrete group-id vector (-1 = padding point, dropped).

    Returns ``index (G*m,)``: the input row in each slot (-1 for a padding slot), and
    ``member_mask (G, m)``.
    """
    counts = np.bincount(groups[groups >= 0], minlength=num_groups)
    m = max(int(counts.max()) if m_max is None else int(m_max), 1)
    order = np.argsort(np.where(groups >= 0, groups, num_groups), kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(m)[None, :]
    mmask = rank < counts[:, None]
    index = np.where(mmask, order[np.minimum(starts[:, None] + rank, len(order) - 1)], -1)
    return index.reshape(-1), mmask


def _to_slots(a, index):
    """Rows of ``a`` (leading axis) placed in slots; zero in padding slots (traceable)."""
    out = a[np.maximum(index, 0)]
    keep = (index >= 0).reshape((-1,) + (1,) * (a.ndim - 1))
    return jnp.where(keep, out, jnp.zeros((), a.dtype))


def _validate_groups(groups, n: int, num_groups: int | None, *, allow_padding: bool, where=""):
    g = np.asarray(groups)
    if g.ndim != 1 or g.shape[0] != n:
        raise ValueError(f"groups{where} must have shape ({n},), got {g.shape}")
    if not np.issubdtype(g.dtype, np.integer):
        if (
            np.issubdtype(g.dtype, np.floating)
            and np.all(np.isfinite(g))
            and np.all(g == np.round(g))
        ):
            g = g.astype(np.int64)
        else:
            raise ValueError(f"groups{where} must hold integer group ids, got dtype {g.dtype}")
    lo = -1 if allow_padding else 0
    if g.size and g.min() < lo:
        what = "-1 (padding) or a group id >= 0" if allow_padding else "group ids >= 0"
        raise ValueError(f"groups{where} must hold {what}, got {g.min()}")
    real = g[g >= 0]
    if real.size == 0:
        raise ValueError(f"groups{where} has no real points")
    G = int(real.max()) + 1 if num_groups is None else int(num_groups)
    if real.max() >= G:
        raise ValueError(
            f"groups{where} has id {real.max()} but num_groups is {G} (ids in [0, {G}))"
        )
    counts = np.bincount(real, minlength=G)
    if not allow_padding and np.any(counts == 0):
        empty = np.flatnonzero(counts == 0)[:5].tolist()
        raise ValueError(f"groups{where}: group ids {empty} are empty (no points)")
    if np.count_nonzero(counts) < 2:
        raise ValueError(
            f"groups{where} has a single group: leverages are only identifiable relative to "
            "other groups (need at least 2)"
        )
    return g.astype(np.int32), G


def _problem(params, x, y2, member_mask, jitter):
    mask = member_mask.reshape(-1)
    mf = mask.astype(x.dtype)
    kse = se_kernel(x, x, params.amplitude, params.lengthscale) * mf[:, None] * mf[None, :]
    nd = params.noise**2 + jitter * params.amplitude**2
    diag = jnp.where(mask, nd, 1.0).astype(x.dtype)
    y2 = jnp.where(mask[:, None], y2, 0.0)
    return _Problem(x, y2, member_mask, kse, diag)


def _point_factors(prob: _Problem, gamma_groups):
    """Per-slot leverage and its ``(cos, sin)`` factors."""
    gpt = jnp.repeat(gamma_groups, prob.member_mask.shape[1])
    u = leverage_factor(gpt).astype(prob.x.dtype)
    return gpt, u[:, 0], u[:, 1]


def _gram(prob: _Problem, c, s):
    return prob.kse * (c[:, None] * c[None, :] + s[:, None] * s[None, :]) + jnp.diag(prob.diag)


def _num_points(prob):
    return jnp.sum(prob.mask).astype(prob.x.dtype)


def _lml_const(prob):
    return -0.5 * _num_points(prob) * prob.y.shape[1] * jnp.log(2.0 * jnp.pi).astype(prob.x.dtype)


def _full_lml(prob: _Problem, gamma_groups):
    _, c, s = _point_factors(prob, gamma_groups)
    chol = linalg.cholesky(_gram(prob, c, s))
    ok = jnp.all(jnp.isfinite(jnp.diagonal(chol)))
    return gp.lml_from_chol(chol, ok, prob.y, _num_points(prob))[0]


# --------------------------------------------------------------------------------------
# Naive table: one n x n Cholesky per (group, candidate)
# --------------------------------------------------------------------------------------


def _naive_table(prob: _Problem, gamma_groups, cand, first_group=0):
    """``(R, K)`` LML with group ``first_group + r`` set to ``cand[r, k]``, one full
    factorisation each, mapped sequentially (``R = G`` and ``first_group = 0`` for the
    whole table)."""
    R, K = cand.shape
    gi = first_group + jnp.repeat(jnp.arange(R), K)

    def one(args):
        g, v = args
        return _full_lml(prob, gamma_groups.at[g].set(v))

    table = lax.map(one, (gi, cand.reshape(-1))).reshape(R, K)
    valid = lax.dynamic_slice_in_dim(jnp.any(prob.member_mask, axis=1), first_group, R)
    return jnp.where(valid[:, None], table, -jnp.inf)


# --------------------------------------------------------------------------------------
# Block table (identity 3)
# --------------------------------------------------------------------------------------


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
    ok = jnp.all(jnp.isfinite(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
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


# --------------------------------------------------------------------------------------
# Tables and the ascent
# --------------------------------------------------------------------------------------


def _table_fn(prob, gamma_groups, method, state=None):
    """Line-search functions for the current leverages.

    Returns ``(table, single)``: ``table(cand (G, K))`` and ``single(b, values (K,))`` (one
    group only), each giving ``(lml, log|K| after the move or None)``. The block
    precomputation is done once and shared by both.
    """
    if method == "naive":

        def single_naive(b, values):
            lml = lax.map(lambda v: _full_lml(prob, gamma_groups.at[b].set(v)), values)
            return lml, None

        return (lambda cand: (_naive_table(prob, gamma_groups, cand), None)), single_naive
    if state is None:
        state = _block_init(prob, gamma_groups)
    pre = _block_pre(prob, state, gamma_groups)

    def table(cand):
        lml, logdet_s = _block_candidates(prob, pre, cand)
        return lml, pre.logdet_rr[:, None] + logdet_s

    def single(b, values):
        pre_b = jax.tree_util.tree_map(lambda a: lax.dynamic_slice_in_dim(a, b, 1), pre)
        mm_b = lax.dynamic_slice_in_dim(prob.member_mask, b, 1)
        lml, logdet_s = _block_candidates(prob, pre_b, values[None], mm_b)
        return lml[0], pre_b.logdet_rr[0] + logdet_s[0]

    return table, single


@partial(jax.jit, static_argnames=("method",))
def _table_impl(params, x, y2, member_mask, gamma_groups, grid, jitter, method):
    prob = _problem(params, x, y2, member_mask, jitter)
    cand = jnp.broadcast_to(grid, (member_mask.shape[0], grid.shape[0]))
    return _table_fn(prob, gamma_groups, method)[0](cand)[0]


def _refine_grid(best, grid, num):
    """``num`` fine candidates spanning ± one coarse step around ``best`` (clipped)."""
    h = 2.0 / max(grid.shape[0] - 1, 1) if grid.shape[0] > 1 else 0.1
    offs = jnp.linspace(-1.0, 1.0, num, dtype=grid.dtype) * h
    return jnp.clip(best + offs, -1.0, 1.0)


def _ascent(prob, grid, *, max_iters, refine, method, refresh_every, tol, init_gamma):
    """Coordinate ascent as one ``lax.while_loop``; traceable and vmappable.

    Each iteration: the ``(G, K)`` table on the coarse grid picks the group ``b`` whose best
    candidate raises the LML most. If that raises the LML by more than the tolerance the
    move is made — with ``refine``, to the best of a fine grid around that candidate for
    group ``b`` alone (the coarse value is on the fine grid, so this never does worse);
    otherwise the loop stops (converged: no coarse candidate improves the LML).
    """
    G = prob.member_mask.shape[0]
    dtype = prob.x.dtype
    gamma0 = init_gamma.astype(dtype)
    num_fine = 11
    coarse = jnp.broadcast_to(grid, (G, grid.shape[0]))

    def propose(gamma, state):
        table_fn, single_fn = _table_fn(prob, gamma, method, state)
        lml, logdet = table_fn(coarse)
        flat = jnp.argmax(lml)
        b, k = flat // lml.shape[1], flat % lml.shape[1]
        best, new = lml[b, k], coarse[b, k]
        logdet_new = None if logdet is None else logdet[b, k]
        coarse_best = best
        if refine:
            values = _refine_grid(new, grid, num_fine)
            lml_f, logdet_f = single_fn(b, values)
            j = jnp.argmax(lml_f)
            better = lml_f[j] > best
            best = jnp.where(better, lml_f[j], best)
            new = jnp.where(better, values[j], new)
            if logdet_new is not None:
                logdet_new = jnp.where(better, logdet_f[j], logdet_new)
        return b, new, best, coarse_best, logdet_new

    lml0 = _full_lml(prob, gamma0)
    state0 = _block_init(prob, gamma0) if method == "block" else None
    hist0 = jnp.full((max_iters + 1,), lml0, dtype)

    def cond(carry):
        it, _, _, _, _, done, _ = carry
        return (it < max_iters) & ~done

    def body(carry):
        it, gamma, lml, hist, state, _, step = carry
        b, new, best_lml, coarse_best, logdet_new = propose(gamma, state)
        threshold = tol * jnp.maximum(1.0, jnp.abs(lml))
        # Converged when no *coarse* candidate improves; refining only polishes a real move.
        improve = (coarse_best > lml + threshold) & (new != gamma[b])
        if method == "block":
            # ``step`` counts loop trips and never depends on the data, so under vmap (many
            # partitions) it stays unbatched and this remains a real branch, not a select
            # that would rebuild every partition at every trip.
            rebuild = ((step + 1) % refresh_every) == 0
            moved = lax.cond(
                rebuild,
                lambda: _block_init(prob, gamma.at[b].set(new)),
                lambda: _block_move(prob, state, gamma, b, new, logdet_new),
            )
            state = jax.tree_util.tree_map(lambda a, o: jnp.where(improve, a, o), moved, state)
        gamma = jnp.where(improve, gamma.at[b].set(new), gamma)
        lml = jnp.where(improve, best_lml, lml)
        it = it + improve.astype(it.dtype)
        hist = jnp.where(improve, hist.at[it].set(lml), hist)
        return it, gamma, lml, hist, state, ~improve, step + 1

    zero = jnp.zeros((), jnp.int32)
    carry0 = (zero, gamma0, lml0, hist0, state0, jnp.zeros((), bool), zero)
    it, gamma, _, hist, _, done, _ = lax.while_loop(cond, body, carry0)
    final = _full_lml(prob, gamma)
    # Pad the history after the last move with the final value (monotone, plot-friendly).
    hist = jnp.where(jnp.arange(max_iters + 1) > it, hist[it], hist)
    return gamma, final, hist, it, done


def _default_tol(dtype):
    return 1e-9 if jnp.dtype(dtype) == jnp.float64 else 1e-5


def _optimize_core(
    params,
    x,
    y2,
    member_mask,
    groups,
    grid,
    jitter,
    tol,
    init_gamma,
    *,
    max_iters,
    refine,
    method,
    refresh_every,
    fit_steps,
):
    if fit_steps:
        ones = jnp.ones((x.shape[0],), x.dtype)
        mask = member_mask.reshape(-1)
        params, _ = gp.fit_core(
            params.to_unconstrained(), x, y2, ones, jitter, fit_steps, 0.05, mask
        )
    prob = _problem(params, x, y2, member_mask, jitter)
    out = _ascent(
        prob,
        grid,
        max_iters=max_iters,
        refine=refine,
        method=method,
        refresh_every=refresh_every,
        tol=tol,
        init_gamma=init_gamma,
    )
    gamma, final, hist, it, done = out
    # Each original point's leverage (``groups`` in the caller's order; -1 = padding -> 1).
    gpt = jnp.where(groups >= 0, gamma[jnp.maximum(groups, 0)], 1.0)
    return gamma, gpt, final, hist, it, done, params


_STATIC = ("max_iters", "refine", "method", "refresh_every", "fit_steps")
_optimize_impl = jax.jit(_optimize_core, static_argnames=_STATIC)


# --------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------


def _prepare_xy(x, y, lead: tuple[int, ...] = ()):
    nd = len(lead)
    x = _checks.as_array("x", x, (nd + 1, nd + 2))
    if x.ndim == nd + 1:
        x = x[..., None]
    y = _checks.as_array("y", y, (nd + 1, nd + 2))
    if y.ndim == nd + 1:
        y = y[..., None]
    if x.shape[: nd + 1] != y.shape[: nd + 1]:
        raise ValueError(
            "x and y must agree in their leading axes, "
            f"got x {tuple(x.shape)} and y {tuple(y.shape)}"
        )
    dtype = _checks.float_dtype(x, y)
    x, y = x.astype(dtype), y.astype(dtype)
    _checks.check_finite("x", x)
    _checks.check_finite("y", y)
    return x, y


def _resolve_params(params, x, y, d):
    dtype = jnp.result_type(x)
    if params is None:
        x, y = np.asarray(x).reshape(-1, d), np.asarray(y)
        return gp.median_heuristic(x, y).astype(dtype), True
    gp.check_params(params, d)
    return params.astype(dtype), False


def line_search_table(
    params: gp.GPParams,
    x,
    y,
    groups,
    gamma_groups,
    grid=21,
    *,
    method: str = "block",
    num_groups: int | None = None,
    jitter=None,
):
    """The line-search table: LML if group ``g`` alone were set to ``grid[k]``.

    Args:
        params: GP hyperparameters.
        x: ``(n, d)`` inputs; y: ``(n,)`` or ``(n, p)`` outputs.
        groups: ``(n,)`` int group ids in ``[0, G)``, every group non-empty.
        gamma_groups: ``(G,)`` current leverages.
        grid: odd int ``K`` (``linspace(-1, 1, K)``) or a ``(K,)`` array of candidates.
        method: ``"block"`` (identity 3, default) or ``"naive"`` (one ``n x n`` Cholesky
            per entry, mapped sequentially).
        num_groups: ``G``; default ``max(groups) + 1``.
        jitter: relative diagonal jitter (:func:`levjax.gp.default_jitter`).

    Returns:
        ``(G, K)`` array of log marginal likelihoods.
    """
    if method not in ("block", "naive"):
        raise ValueError(f"method must be 'block' or 'naive', got {method!r}")
    x, y = _prepare_xy(x, y)
    n, d = x.shape
    g, G = _validate_groups(groups, n, num_groups, allow_padding=False)
    gp.check_params(params, d)
    gamma_groups = _checks.as_array("gamma_groups", gamma_groups, (1,), x.dtype)
    if gamma_groups.shape[0] != G:
        raise ValueError(f"gamma_groups must have shape ({G},), got {tuple(gamma_groups.shape)}")
    _checks.check_leverage("gamma_groups", gamma_groups)
    grid = make_grid(grid, x.dtype)
    index, mmask = _slots(g, G)
    jit = gp.default_jitter(x.dtype) if jitter is None else float(jitter)
    xs, ys = _to_slots(x, index), _to_slots(y, index)
    return _table_impl(params.astype(x.dtype), xs, ys, mmask, gamma_groups, grid, jit, method)


def _settings(G, dtype, max_iters, jitter, tol, refine, method, refresh_every, fit_steps):
    """Resolve the defaults shared by :func:`optimize` and :func:`optimize_partitions`:
    ``(jitter, tol, static keyword arguments of the compiled ascent)``."""
    jit = gp.default_jitter(dtype) if jitter is None else float(jitter)
    tol = _default_tol(dtype) if tol is None else float(tol)
    static = dict(
        max_iters=5 * G if max_iters is None else int(max_iters),
        refine=bool(refine),
        method=method,
        refresh_every=int(refresh_every),
        fit_steps=int(fit_steps),
    )
    return jit, tol, static


def _check_options(method, max_iters, refresh_every):
    if method not in ("block", "naive"):
        raise ValueError(f"method must be 'block' or 'naive', got {method!r}")
    if max_iters is not None and int(max_iters) < 0:
        raise ValueError(f"max_iters must be >= 0, got {max_iters}")
    if int(refresh_every) < 1:
        raise ValueError(f"refresh_every must be >= 1, got {refresh_every}")


def optimize(
    params: gp.GPParams | None,
    x,
    y,
    groups,
    *,
    num_groups: int | None = None,
    grid=21,
    refine: bool = True,
    max_iters: int | None = None,
    method: str = "block",
    fit_params: bool = False,
    fit_steps: int = 200,
    refresh_every: int = 10,
    tol: float | None = None,
    jitter=None,
    init_gamma=None,
) -> LeverageResult:
    """Optimise one leverage per group by coordinate ascent on the LML (one jitted loop).

    Args:
        params: GP hyperparameters, or ``None`` to fit them (see ``fit_params``).
        x: ``(n, d)`` inputs; y: ``(n,)`` or ``(n, p)`` outputs.
        groups: ``(n,)`` int group ids in ``[0, G)``; every group non-empty, ``G >= 2``.
            ``groups = arange(n)`` gives per-datum leverages.
        num_groups: ``G``; default ``max(groups) + 1``.
        grid: odd int ``K`` (evenly spaced on ``[-1, 1]``, including -1, 0, +1) or an
            explicit ``(K,)`` candidate array.
        refine: after the coarse table has chosen the group to move and its value, also
            line-search that group on a finer grid (11 points spanning ± one coarse step)
            around the chosen value.
        max_iters: cap on the number of moves; default ``5 * G``.
        method: ``"block"`` (default) or ``"naive"`` (reference; slow).
        fit_params: fit the hyperparameters by maximising the LML at ``γ = 1`` (all points
            treated as good) *once, before the ascent* — the default when ``params`` is
            ``None`` (starting from :func:`levjax.gp.median_heuristic`). They are then
            held fixed during the ascent, so the leverages explain the disagreement
            between groups instead of an inflated noise level.
        fit_steps: Adam steps of that fit.
        refresh_every: rebuild the block state from scratch after this many moves.
        tol: a move must raise the LML by more than ``tol * max(1, |LML|)``; default
            ``1e-9`` (float64) / ``1e-5`` (float32).
        jitter: relative diagonal jitter.
        init_gamma: ``(G,)`` leverages to start the ascent from; default all ``+1`` (the
            paper's start).

    Returns:
        :class:`LeverageResult`.
    """
    _check_options(method, max_iters, refresh_every)
    x, y = _prepare_xy(x, y)
    n, d = x.shape
    g, G = _validate_groups(groups, n, num_groups, allow_padding=False)
    params, fit_default = _resolve_params(params, x, y, d)
    index, mmask = _slots(g, G)
    if init_gamma is None:
        init = jnp.ones((G,), x.dtype)
    else:
        init = np.asarray(init_gamma, np.float64)
        if init.shape != (G,):
            raise ValueError(f"init_gamma must have shape ({G},), got {init.shape}")
        _checks.check_leverage("init_gamma", init)
        init = jnp.asarray(init, x.dtype)
    jit, tol, static = _settings(
        G,
        x.dtype,
        max_iters,
        jitter,
        tol,
        refine,
        method,
        refresh_every,
        fit_steps if (fit_params or fit_default) else 0,
    )
    out = _optimize_impl(
        params,
        _to_slots(x, index),
        _to_slots(y, index),
        jnp.asarray(mmask),
        jnp.asarray(g),
        make_grid(grid, x.dtype),
        jit,
        tol,
        init,
        **static,
    )
    return LeverageResult(*out)


def _batched_core(shared, xb, yb, mmb, gb, *, vectorize, **static):
    """``_optimize_core`` over a leading partition axis (``shared`` is broadcast):
    ``vmap`` (one batched ascent) or ``lax.map`` (the partitions one after another)."""
    params, grid, jitter, tol, ones = shared

    def one(xi, yi, mi, gi):
        return _optimize_core(params, xi, yi, mi, gi, grid, jitter, tol, ones, **static)

    if vectorize == "vmap":
        return jax.vmap(one)(xb, yb, mmb, gb)
    return lax.map(lambda a: one(*a), (xb, yb, mmb, gb))


_batched_impl = jax.jit(_batched_core, static_argnames=(*_STATIC, "vectorize"))


@functools.lru_cache(maxsize=16)
def _sharded_fn(devices: tuple, static: tuple):
    """A jitted, ``shard_map``-ped ``_batched_core`` over ``devices`` (cached, so repeated
    calls with the same configuration do not recompile)."""
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as Spec

    mesh = Mesh(np.array(devices), ("partitions",))
    run = partial(_batched_core, **dict(static))
    spec = Spec("partitions")

    def fn(shared, *arrays):
        return _shard_map(partial(run, shared), mesh, spec)(*arrays)

    return jax.jit(fn)


def _shard_map(fn, mesh, spec):
    """``shard_map`` without the replication check (the per-shard work is a plain vmap;
    the ascent's while-loop carries start unvarying, which that check rejects)."""
    sm = getattr(jax, "shard_map", None)
    if sm is not None:
        return sm(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    from jax.experimental.shard_map import shard_map as sm_old  # older JAX

    return sm_old(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_rep=False)


def optimize_partitions(
    params: gp.GPParams | None,
    x,
    y,
    groups,
    *,
    num_groups: int | None = None,
    grid=21,
    refine: bool = True,
    max_iters: int | None = None,
    method: str = "block",
    fit_params: bool = False,
    fit_steps: int = 200,
    refresh_every: int = 10,
    tol: float | None = None,
    jitter=None,
    devices=None,
    vectorize: str = "auto",
) -> LeverageResult:
    """:func:`optimize` on many independent partitions in one vmapped (and sharded) call.

    Args:
        params: shared GP hyperparameters, or ``None`` to fit them on each partition
            (vmapped) at ``γ = 1`` before its ascent.
        x: ``(P, n, d)``; y: ``(P, n)`` or ``(P, n, p)``; groups: ``(P, n)`` int.
            Partitions of different sizes are padded to a common ``n``: a point whose
            group id is ``-1`` is padding (see the module docs). Group ids are local to
            each partition, in ``[0, G)``; an id with no points in a partition is an empty
            group there (never moved, ``gamma = 1``).
        devices: the devices to shard the partition axis over (``shard_map``); default
            all of ``jax.devices()``. ``P`` need not be a multiple of the device count
            (padded with copies, then dropped).
        vectorize: how each device runs its partitions inside the one compiled call:
            ``"vmap"`` (one batched ascent: fills an accelerator, but every partition
            runs as many iterations as the slowest) or ``"map"`` (``lax.map``, one after
            another, each stopping on its own: faster on CPU, where one partition already
            keeps the cores busy). ``"auto"`` (default) picks ``"map"`` on CPU and
            ``"vmap"`` elsewhere. Results are identical.
        others: as :func:`optimize`.

    Returns:
        :class:`LeverageResult` with a leading partition axis ``P`` on every field.
    """
    _check_options(method, max_iters, refresh_every)
    x, y = _prepare_xy(x, y, lead=(0,))
    P, n, d = x.shape
    garr = np.asarray(groups)
    if garr.shape != (P, n):
        raise ValueError(f"groups must have shape ({P}, {n}), got {garr.shape}")
    checked = [
        _validate_groups(garr[i], n, num_groups, allow_padding=True, where=f"[{i}]")
        for i in range(P)
    ]
    G = max(Gi for _, Gi in checked) if num_groups is None else int(num_groups)
    m_max = max(int(np.bincount(gi[gi >= 0], minlength=G).max()) for gi, _ in checked)
    slots = [_slots(gi, G, m_max) for gi, _ in checked]
    mmask = np.stack([sl[1] for sl in slots])
    garr = np.stack([gi for gi, _ in checked])
    xs = jnp.stack([_to_slots(x[i], sl[0]) for i, sl in enumerate(slots)])
    ys = jnp.stack([_to_slots(y[i], sl[0]) for i, sl in enumerate(slots)])
    real = garr >= 0
    params, fit_default = _resolve_params(params, np.asarray(x)[real], np.asarray(y)[real], d)
    if vectorize == "auto":
        vectorize = "map" if jax.default_backend() == "cpu" else "vmap"
    if vectorize not in ("vmap", "map"):
        raise ValueError(f"vectorize must be 'auto', 'vmap' or 'map', got {vectorize!r}")
    jit, tol, static = _settings(
        G,
        x.dtype,
        max_iters,
        jitter,
        tol,
        refine,
        method,
        refresh_every,
        fit_steps if (fit_params or fit_default) else 0,
    )
    static["vectorize"] = vectorize
    grid = make_grid(grid, x.dtype)
    ones = jnp.ones((G,), x.dtype)

    devices = tuple(jax.devices() if devices is None else devices)
    arrays = [xs, ys, jnp.asarray(mmask), jnp.asarray(garr)]
    shared = (params, grid, jit, tol, ones)
    if len(devices) > 1:
        pad = (-P) % len(devices)
        if pad:
            arrays = [jnp.concatenate([a, jnp.repeat(a[:1], pad, axis=0)]) for a in arrays]
        out = _sharded_fn(devices, tuple(sorted(static.items())))(shared, *arrays)
        out = jax.tree_util.tree_map(lambda a: a[:P], out)
    else:
        out = _batched_impl(shared, *arrays, **static)
    return LeverageResult(*out)


def partition(x, y, groups, size: int, *, key=None):
    """Split a data set by group into partitions of about ``size`` points, groups kept whole.

    Groups are dealt (in a random order when ``key`` is given) into
    ``P = max(1, round(n / size))`` partitions, each new group to the currently smallest
    partition. The result is padded to a common length with group id ``-1`` (the padding
    scheme of :func:`optimize_partitions`), and group ids are renumbered ``0..G_p-1``
    inside each partition.

    Args:
        x: ``(n, d)``; y: ``(n,)`` or ``(n, p)``; groups: ``(n,)`` int ids.
        size: target partition size (points).
        key: optional PRNG key for the order in which groups are dealt.

    Returns:
        ``(x_parts (P, L, d), y_parts (P, L[, p]), group_parts (P, L), index (P, L))`` where
        ``index`` maps each slot back to its row in the input (``-1`` for padding).
    """
    x = np.asarray(x)
    y = np.asarray(y)
    g = np.asarray(groups)
    if x.shape[0] != y.shape[0] or g.shape != (x.shape[0],):
        raise ValueError(
            f"x, y and groups must share their first axis, got {x.shape}, {y.shape}, {g.shape}"
        )
    if int(size) < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    ids, counts = np.unique(g, return_counts=True)
    order = np.arange(ids.size)
    if key is not None:
        order = np.asarray(jax.random.permutation(key, ids.size))
    P = max(1, int(round(x.shape[0] / int(size))))
    P = min(P, ids.size)
    loads = np.zeros(P, np.int64)
    assign = np.empty(ids.size, np.int64)
    for i in order:  # setup over groups (tens), not data points
        p = int(np.argmin(loads))
        assign[i] = p
        loads[p] += counts[i]
    L = int(loads.max())
    index = np.full((P, L), -1, np.int64)
    gparts = np.full((P, L), -1, np.int32)
    for p in range(P):
        mine = np.flatnonzero(assign == p)
        rows = np.flatnonzero(np.isin(g, ids[mine]))
        index[p, : rows.size] = rows
        gparts[p, : rows.size] = np.searchsorted(ids[mine], g[rows])
    safe = np.maximum(index, 0)
    xp = np.where((index >= 0)[..., None], x[safe], 0)
    yp = np.where((index >= 0).reshape(index.shape + (1,) * (y.ndim - 1)), y[safe], 0)
    return xp, yp, gparts, index
