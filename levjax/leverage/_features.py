r"""Leverage ascent of the random-feature leveraged GP (:mod:`levjax.approx`).

One group's line search. With :math:`\Sigma = \Lambda^{-1}` the posterior covariance of the
``2D`` weights given *all* points and :math:`\bar w` its mean, the LML with group ``B`` set
to a candidate :math:`u' = (c', s')` is the LML of the other points plus the log density
of :math:`y_B` under their posterior predictive,
:math:`N(\Psi'_B w_R,\ \sigma^2 I + \Psi'_B \Sigma_R \Psi_B'^\top)`, with
:math:`\Psi'_B = [c'\Phi_B,\ s'\Phi_B]`. Removing ``B``'s own rows from the posterior
(Woodbury, :math:`E = (\sigma^2 I - \Psi_B\Sigma\Psi_B^\top)^{-1}`, ``m x m``):

.. math::
    \Psi'_B\Sigma_R\Psi_B'^\top = \sum_{a, b \in \{c, s\}} a' b' P_{ab},\quad
    P_{ab} = G_{ab} + J_a E J_b^\top,\qquad
    \Psi'_B w_R = c' q_c + s' q_s,\quad q_a = \mu_a + J_a E (\Psi_B\bar w - y_B),

with :math:`G_{ab} = \Phi_B \Sigma_{ab} \Phi_B^\top`, :math:`J_a = c_B G_{ac} + s_B G_{as}`
(the group's current factors) and :math:`\mu_a = \Phi_B \bar w_a`: exactly the structure of
the exact block line search (:func:`levjax.leverage._blocks.block_candidates` evaluates
both). Every group and every candidate comes from one pass over the data costing
``O(n D²)`` (the projections :math:`\Phi_B [\Sigma_{cc}, \Sigma_{cs}, \Sigma_{ss}, \bar w]`),
streamed in chunks of groups, then one ``m x m`` Cholesky per candidate.

Many groups per iteration. A table gives each group's best candidate and its exact
gain if it alone moved. The iteration moves every group with a positive gain to its best
value at once and recomputes the joint LML from scratch (one more pass); if it did not
rise, it retries with the top half of those groups by gain, then the top quarter, ... down
to the single best group (whose gain is exact). A move is kept only when the joint LML
rises, so the LML never falls; the ascent stops when no group can gain.

Gauge. The LML depends on leverage differences only (``u(γ_i)ᵀu(γ_j) = cos(π/2 (γ_i −
γ_j))``); every accepted configuration is shifted so that its best group sits at ``+1``
(the paper's convention: start at 1, predict at ``γ* = 1``), which leaves the LML unchanged
and keeps the many-group moves from drifting along that flat direction.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from levjax import _checks, gp, linalg
from levjax._blr import chunked, feature_stats, lml_from_stats
from levjax.approx import RandomFeatures, feature_map, frequencies
from levjax.kernels import leverage_factor
from levjax.leverage._ascent import AscentOptions, default_tol, guard, refine_grid, usable
from levjax.leverage._blocks import Precomputed, block_candidates, swap_last
from levjax.leverage._result import (
    LeverageResult,
    canonical_args,
    canonical_result,
    to_canonical,
)

__all__ = ["feature_ascent", "optimize_features", "optimize_features_jit"]

NUM_FINE = 11


def chunk_pre(phi, proj, nv, lml, yc, mmc, gc) -> Precomputed:
    """The line-search pieces of every group of one chunk (``C`` groups of ``m`` slots,
    features ``phi (C m, D)``, zero at padding slots);
    ``proj = [Σ_cc, Σ_cs, Σ_ss, w̄_c, w̄_s]`` (``(D, 3D + 2p)``), ``lml`` the current LML."""
    C, m = mmc.shape
    dtype = phi.dtype
    p = yc.shape[1]
    D = phi.shape[1]
    f = (phi @ proj).reshape(C, m, -1)
    phib = phi.reshape(C, m, D)
    gcc, gcs, gss = (f[..., k * D : (k + 1) * D] @ swap_last(phib) for k in range(3))
    mu_c, mu_s = f[..., 3 * D : 3 * D + p], f[..., 3 * D + p :]
    u = leverage_factor(gc).astype(dtype)
    c, s = u[:, 0, None, None], u[:, 1, None, None]
    h = c * c * gcc + c * s * (gcs + swap_last(gcs)) + s * s * gss  # Ψ_B Σ Ψ_Bᵀ
    jc, js = c * gcc + s * gcs, c * swap_last(gcs) + s * gss
    mm2 = mmc[:, :, None] & mmc[:, None, :]
    eye = jnp.eye(m, dtype=dtype)
    chol_e = jnp.linalg.cholesky(jnp.where(mm2, nv * eye - h, eye))

    yb = yc.reshape(C, m, p)
    # E [J_cᵀ, J_sᵀ, Ψ_B w̄ - y_B], batched over groups: one pair of triangular solves.
    rhs = jnp.concatenate([swap_last(jc), swap_last(js), c * mu_c + s * mu_s - yb], axis=-1)
    sol = jax.vmap(linalg.cho_solve)(chol_e, rhs)
    ejc, ejs, res = sol[..., :m], sol[..., m : 2 * m], sol[..., 2 * m :]
    kbb = jnp.broadcast_to(nv * eye, (C, m, m))
    pcc, pcs, pss = gcc + jc @ ejc, gcs + jc @ ejs, gss + js @ ejs
    zero = jnp.zeros((C,), dtype)
    pre = Precomputed(kbb, -pcc, -pcs, -pss, mu_c + jc @ res, mu_s + js @ res, yb, zero)
    here = block_candidates(pre, gc[:, None], mmc)[:, 0]  # log p(y_B | rest) now
    return pre._replace(base=lml - here)


def projections(chol, psy, nv):
    """``[Σ_cc, Σ_cs, Σ_ss, w̄_c, w̄_s]`` from the Cholesky factor of the precision."""
    n2 = chol.shape[0]
    D = n2 // 2
    sig = linalg.cho_inverse(chol)
    wbar = linalg.cho_solve(chol, psy) / nv
    return jnp.concatenate([sig[:D, :D], sig[:D, D:], sig[D:, D:], wbar[:D], wbar[D:]], axis=1)


def chunk_best(pre: Precomputed, grid, refine, mmc):
    """Best candidate of every group of a chunk: ``(value (C,), LML if moved alone (C,))``:
    the coarse grid, then (``refine``) 11 values spanning ± one coarse step around it."""
    C = mmc.shape[0]
    coarse = jnp.broadcast_to(grid, (C, grid.shape[0]))
    table = block_candidates(pre, coarse, mmc)
    k = jnp.argmax(table, axis=1)
    best = jnp.take_along_axis(table, k[:, None], 1)[:, 0]
    value = grid[k]
    if refine:
        fine = refine_grid(value[:, None], grid, NUM_FINE)  # (C, 11)
        tf = block_candidates(pre, fine, mmc)
        j = jnp.argmax(tf, axis=1)
        bf = jnp.take_along_axis(tf, j[:, None], 1)[:, 0]
        better = bf > best
        value = jnp.where(better, fine[jnp.arange(C), j], value)
        best = jnp.where(better, bf, best)
    return value, best


def feature_ascent(
    params, omega, x, y2, member_mask, grid, nv, init_gamma, *, chunk, max_iters, refine, tol
):
    """The many-groups-per-iteration ascent on one problem in slot layout (``G`` a multiple
    of the chunk's group count ``chunk``); traceable.

    Long for the reason :func:`levjax.leverage._ascent.coordinate_ascent` is: one
    ``lax.while_loop`` whose body closes over the problem, with its state threaded
    through the loop."""
    G, m = member_mask.shape
    dtype = x.dtype
    mask = member_mask.reshape(-1)
    pts = chunk * m

    def point_factors(gamma):
        u = leverage_factor(jnp.repeat(gamma, m)).astype(dtype)
        return u[:, 0], u[:, 1]

    # The features of every slot, computed once (O(n D) memory; zero at padding slots).
    phi = feature_map(params, omega, x) * mask[:, None].astype(dtype)

    def evaluate(gamma, total):
        c, s = point_factors(gamma)
        st = feature_stats(lambda f: f, phi, y2, c, s, mask, pts, total)
        lml, chol, _ = lml_from_stats(st, nv)
        return lml, chol, st

    phis, ys = chunked(phi, pts), chunked(y2, pts)
    real = jnp.any(member_mask, axis=1)

    def gauge(gamma):
        # The LML depends on leverage *differences* only (u(γ_i)ᵀu(γ_j) = cos(π/2 (γ_i −
        # γ_j))), so shifting every leverage by one constant changes nothing but the
        # posterior at γ* = 1. Moving many groups at once drifts along that flat
        # direction; the shift that puts the best group at +1 (the paper's convention:
        # start at 1, predict at γ* = 1) removes it, leaving the LML unchanged.
        top = jnp.max(jnp.where(real, gamma, -jnp.inf))
        return jnp.where(real, jnp.clip(gamma + (1.0 - top), -1.0, 1.0), 1.0)

    ms = member_mask.reshape(-1, chunk, m)

    def table(gamma, lml, chol, psy):
        proj = projections(chol, psy, nv)

        def one(args):
            fc, yc, mmc, gc = args
            pre = chunk_pre(fc, proj, nv, lml, yc, mmc, gc)
            return chunk_best(pre, grid, refine, mmc)

        value, best = lax.map(one, (phis, ys, ms, gamma.reshape(-1, chunk)))
        return value.reshape(G), best.reshape(G)

    lml0, chol0, st0 = evaluate(init_gamma, None)
    total = st0.scc + st0.sss  # ΦᵀΦ, the same for every leverage
    hist0 = jnp.full((max_iters + 1,), lml0, dtype)

    def cond(carry):
        it, _, _, _, _, _, _, done = carry
        return (it < max_iters) & ~done

    def body(carry):
        it, moves, gamma, lml, chol, psy, hist, _ = carry
        value, best = table(gamma, lml, chol, psy)
        threshold = tol * jnp.maximum(1.0, jnp.abs(lml))
        gain = best - lml
        wants = (gain > threshold) & (value != gamma)
        order = jnp.argsort(jnp.where(wants, -gain, jnp.inf))
        rank = jnp.zeros((G,), jnp.int32).at[order].set(jnp.arange(G, dtype=jnp.int32))
        k0 = jnp.sum(wants).astype(jnp.int32)

        def try_cond(state):
            k, accepted = state[0], state[1]
            return (k >= 1) & ~accepted

        def try_body(state):
            k, _, _, _, _, _ = state
            moved = wants & (rank < k)
            trial = gauge(jnp.where(moved, value, gamma))
            lml_t, chol_t, st_t = evaluate(trial, total)
            ok = lml_t > lml
            return jnp.where(ok, k, k // 2), ok, trial, lml_t, chol_t, st_t.psy

        start = (k0, jnp.zeros((), bool), gamma, lml, chol, psy)
        k, accepted, trial, lml_t, chol_t, psy_t = lax.while_loop(try_cond, try_body, start)
        gamma = jnp.where(accepted, trial, gamma)
        lml = jnp.where(accepted, lml_t, lml)
        chol = jnp.where(accepted, chol_t, chol)
        psy = jnp.where(accepted, psy_t, psy)
        moves = moves + jnp.where(accepted, k, 0)
        it = it + accepted.astype(it.dtype)
        hist = jnp.where(accepted, hist.at[it].set(lml), hist)
        return it, moves, gamma, lml, chol, psy, hist, ~accepted

    zero = jnp.zeros((), jnp.int32)
    gamma0 = init_gamma.astype(dtype)
    carry0 = (zero, zero, gamma0, lml0, chol0, st0.psy, hist0, jnp.zeros((), bool))
    it, moves, gamma, lml, _, _, hist, done = lax.while_loop(cond, body, carry0)
    hist = jnp.where(jnp.arange(max_iters + 1) > it, hist[it], hist)
    return gamma, lml, hist, it, done, moves


def optimize_features_core(
    params, x, y2, member_mask, groups, grid, jitter, init_gamma, approx, *, options, chunk, tol
):
    """Random-feature ascent of one problem in slot layout; returns the fields of
    :class:`levjax.leverage.LeverageResult` (plus the number of group moves)."""
    omega = frequencies(approx, x.shape[1], x.dtype, kernel=params.kernel)
    nv = gp.noise_variance(params, jitter)
    max_iters = options.max_iters if options.max_iters is not None else 100
    gamma, lml, hist, it, done, moves = feature_ascent(
        params,
        omega,
        x,
        y2,
        member_mask,
        grid,
        nv,
        init_gamma,
        chunk=chunk,
        max_iters=max_iters,
        refine=options.refine,
        tol=tol,
    )
    gamma, done = guard(gamma, done, usable(params, x, y2, member_mask, init_gamma, lml))
    gpt = jnp.where(groups >= 0, gamma[jnp.maximum(groups, 0)], 1.0)
    return gamma, gpt, lml, hist, it, done, params, moves


optimize_features_jit = jax.jit(optimize_features_core, static_argnames=("options", "chunk", "tol"))


def optimize_features(params, x, y, g, G, init, options, approx, fit_steps, fit_points, jitter):
    """:func:`optimize` with ``approx``: slot layout padded to whole chunks of groups."""
    if not isinstance(approx, RandomFeatures):
        raise ValueError(f"approx must be a levjax.approx.RandomFeatures, got {type(approx)}")
    approx.checked()
    unusable = {
        k: getattr(options, k)
        for k in ("method", "refresh_every")
        if getattr(options, k) != getattr(AscentOptions(), k)
    }
    if unusable:
        raise ValueError(
            f"ascent options {unusable} do not apply with approx= (the random-feature "
            "ascent has no block state: it recomputes its statistics every iteration and "
            "moves many groups at once; max_iters counts those iterations)"
        )
    fit_points = _checks.check_count("fit_points", fit_points, minimum=2)
    if fit_steps:
        params = gp.fit_hyperparameters(
            x, y, init=params, steps=fit_steps, max_points=fit_points, jitter=jitter
        ).params
    counts = np.bincount(g, minlength=G)
    m = int(counts.max())
    chunk = max(1, min(G, int(approx.chunk_points) // m))
    G_pad = -(-G // chunk) * chunk
    # groups G .. G_pad - 1 have no points: the canonical layout puts them last
    args, label = canonical_args(x, y, g, G_pad, m, options.grid)
    init = jnp.concatenate([init, jnp.ones((G_pad - G,), x.dtype)])
    tol = default_tol(x.dtype) if options.tol is None else float(options.tol)
    gamma, gpt, lml, hist, it, done, params, moves = optimize_features_jit(
        params,
        *args,
        jitter,
        to_canonical(init, label),
        approx,
        options=options,
        chunk=chunk,
        tol=tol,
    )
    res = LeverageResult(gamma[:G], gpt, lml, hist, it, done, params, moves)
    return canonical_result(res, args[3], label[:G])
