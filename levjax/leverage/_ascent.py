"""The coordinate ascent: line-search tables and one ``lax.while_loop`` of moves."""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from levjax import _checks, gp
from levjax.leverage._blocks import (
    block_candidates,
    block_init,
    block_move,
    block_pre,
    projection_state,
)
from levjax.leverage._naive import naive_table
from levjax.leverage._problem import full_lml, lml_const, make_problem

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import DTypeLike

__all__ = ["MAX_GRID", "AscentOptions", "make_grid"]


#: The most leverage candidates a grid may hold: every candidate of every group is one
#: entry of each step's line-search table (and one small Cholesky); spaced 2e-4 apart at
#: this size, far finer than the LML resolves, so more is an error, not a request.
MAX_GRID = 10_001


def make_grid(grid: int | Sequence[float], dtype: DTypeLike = jnp.float32) -> Array:
    """The candidate leverages: an int ``K`` gives ``linspace(-1, 1, K)``; arrays pass through.

    Refused: a bool, a float or string in place of ``K``, an even or smaller ``K``, more
    than :data:`MAX_GRID` candidates, and a candidate array that is not 1-d, is empty or
    leaves ``[-1, 1]``."""
    if isinstance(grid, bool | np.bool_):
        raise ValueError(f"grid must be an odd int >= 3 or a 1-d array of candidates, got {grid!r}")
    if isinstance(grid, int | np.integer):
        if grid < 3 or grid % 2 == 0:
            raise ValueError(f"grid must be an odd int >= 3 (to include -1, 0, +1), got {grid}")
        if grid > MAX_GRID:
            raise ValueError(f"grid must be at most {MAX_GRID:,} candidates, got {grid:,}")
        return jnp.linspace(-1.0, 1.0, int(grid), dtype=dtype)
    if np.ndim(grid) == 0:
        raise ValueError(
            f"grid must be an odd int >= 3 or a 1-d array of candidates, got {grid!r:.40}"
        )
    g = _checks.as_array("grid", grid, (1,), dtype)
    if g.shape[0] < 1:
        raise ValueError("grid must hold at least one value")
    if g.shape[0] > MAX_GRID:
        raise ValueError(f"grid must be at most {MAX_GRID:,} candidates, got {g.shape[0]:,}")
    _checks.check_leverage("grid", g)
    return g


def variant(method, dtype):
    """How a method runs in ``dtype``: ``"naive"``; ``"block"`` (float64: the maintained
    inverse, :func:`levjax.leverage._blocks.block_init`); ``"projection"`` (the block
    method in any other dtype: :func:`levjax.leverage._blocks.projection_state`, rebuilt
    at every move, because the maintained inverse is too inaccurate there)."""
    if method == "naive":
        return "naive"
    return "block" if jnp.dtype(dtype) == jnp.float64 else "projection"


def select_table(prob, gamma_groups, method, state=None):
    """Line-search functions for the current leverages.

    Returns ``(table, single)``: ``table(cand (G, K))`` and ``single(b, values (K,))`` (one
    group only), each giving the LML after the move. The block precomputation is done
    once and shared by both. In the projection variant every entry is the group's *gain*
    (its entry minus its entry at its current leverage, which differ by round-off
    that is the same for both) added to the exact current LML.
    """
    how = variant(method, prob.x.dtype)
    if how == "naive":

        def single_naive(b, values):
            return lax.map(lambda v: full_lml(prob, gamma_groups.at[b].set(v)), values)

        return (lambda cand: naive_table(prob, gamma_groups, cand)), single_naive
    mm = prob.member_mask
    if how == "projection":
        state = projection_state(prob, gamma_groups) if state is None else state
        pre = state.pre

        def gains(pre_g, mm_g, current, cand):
            # each group's current value rides along as candidate 0 (one batched
            # Cholesky per call: jaxlib 0.10 can deadlock on two concurrent ones)
            both = block_candidates(pre_g, jnp.concatenate([current, cand], axis=1), mm_g)
            ok = jnp.any(mm_g, axis=1)[:, None]
            return jnp.where(ok, both[:, 1:] - both[:, :1] + state.lml, -jnp.inf)

        def table(cand):
            return gains(pre, mm, gamma_groups[:, None], cand)

        def single(b, values):
            pre_b = jax.tree_util.tree_map(lambda a: lax.dynamic_slice_in_dim(a, b, 1), pre)
            mm_b = lax.dynamic_slice_in_dim(mm, b, 1)
            current = lax.dynamic_slice_in_dim(gamma_groups, b, 1)[:, None]
            return gains(pre_b, mm_b, current, values[None])[0]

        return table, single
    if state is None:
        state = block_init(prob, gamma_groups)
    pre = block_pre(prob, state)

    def table(cand):
        return block_candidates(pre, cand, mm)

    def single(b, values):
        pre_b = jax.tree_util.tree_map(lambda a: lax.dynamic_slice_in_dim(a, b, 1), pre)
        mm_b = lax.dynamic_slice_in_dim(mm, b, 1)
        return block_candidates(pre_b, values[None], mm_b)[0]

    return table, single


@partial(jax.jit, static_argnames=("method",))
def table_jit(params, x, y2, member_mask, gamma_groups, grid, jitter, method):
    prob = make_problem(params, x, y2, member_mask, jitter)
    cand = jnp.broadcast_to(grid, (member_mask.shape[0], grid.shape[0]))
    return select_table(prob, gamma_groups, method)[0](cand)


def state_lml(prob, state):
    """The LML from a fresh block state's ``α`` and ``log|K|`` (no second factorisation)."""
    p = prob.y.shape[1]
    return -0.5 * jnp.sum(prob.y * state.alpha) - 0.5 * p * state.logdet + lml_const(prob)


def refine_grid(best, grid, num):
    """``num`` fine candidates spanning ± one coarse step around ``best`` (clipped)."""
    h = 2.0 / max(grid.shape[0] - 1, 1) if grid.shape[0] > 1 else 0.1
    offs = jnp.linspace(-1.0, 1.0, num, dtype=grid.dtype) * h
    return jnp.clip(best + offs, -1.0, 1.0)


def coordinate_ascent(prob, grid, *, max_iters, refine, method, refresh_every, tol, init_gamma):
    """Coordinate ascent as nested ``lax.while_loop``s (runs of moves between rebuilds of
    the block state); traceable and vmappable.

    Each iteration: the ``(G, K)`` table on the coarse grid picks the group ``b`` whose best
    candidate raises the LML most. If that raises the LML by more than the tolerance the
    move is made — with ``refine``, to the best of a fine grid around that candidate for
    group ``b`` alone (the coarse value is on the fine grid, so this never does worse);
    otherwise the loop stops (converged: no coarse candidate improves the LML).

    Long on purpose: the loop bodies are closures over ``prob`` and the grids, and the
    carried state (block state, leverages, history, counters) is threaded through
    ``lax.while_loop``; split into module functions, every piece would take and return
    that whole state, which reads worse than the nested bodies here.
    """
    G = prob.member_mask.shape[0]
    dtype = prob.x.dtype
    gamma0 = init_gamma.astype(dtype)
    num_fine = 11
    coarse = jnp.broadcast_to(grid, (G, grid.shape[0]))

    def propose(gamma, state):
        table_fn, single_fn = select_table(prob, gamma, method, state)
        lml = table_fn(coarse)
        flat = jnp.argmax(lml)
        b, k = flat // lml.shape[1], flat % lml.shape[1]
        best, new = lml[b, k], coarse[b, k]
        coarse_best = best
        if refine:
            values = refine_grid(new, grid, num_fine)
            lml_f = single_fn(b, values)
            j = jnp.argmax(lml_f)
            better = lml_f[j] > best
            best = jnp.where(better, lml_f[j], best)
            new = jnp.where(better, values[j], new)
        return b, new, best, coarse_best

    how = variant(method, dtype)
    block = how == "block"
    projection = how == "projection"
    if block:
        init = lambda gamma: block_init(prob, gamma)  # noqa: E731
    elif projection:
        init = lambda gamma: projection_state(prob, gamma)  # noqa: E731
        refresh_every = 1  # no incremental update: a fresh state for every move
    else:
        init = lambda gamma: None  # noqa: E731
    hist0 = jnp.zeros((max_iters + 1,), dtype)

    def improves(gamma, lml, prop):
        # Converged when no *coarse* candidate improves; refining only polishes a real move.
        b, new, _, coarse_best = prop
        threshold = tol * jnp.maximum(1.0, jnp.abs(lml))
        return (coarse_best > lml + threshold) & (new != gamma[b])

    def accept(it, gamma, hist, prop):
        b, new, best, _ = prop
        it = it + 1
        return it, gamma.at[b].set(new), best, hist.at[it].set(best)

    # Moves in runs of ``refresh_every``: each run starts from a state built from scratch,
    # makes up to ``refresh_every - 1`` incremental moves, and its last move is applied to
    # the leverages only (the next run's fresh state includes it). No branch carries the
    # n x n state, so XLA keeps it in one layout (a ``lax.cond`` between the rebuild and
    # the move copied it between layouts at every move).
    false = jnp.zeros((), bool)

    def run_cond(carry):
        it, _, _, _, more, _, _ = carry
        return more & (it < max_iters)

    def run_body(carry):
        it, gamma, lml, hist, _, _, before = carry
        state = init(gamma)
        # The first run takes the starting LML from its fresh state (no second factor);
        # the naive reference factorises only in the first run (a scalar ``cond``).
        if block:
            lml0 = state_lml(prob, state)
        elif projection:
            lml0 = state.lml
        else:
            lml0 = lax.cond(it == 0, lambda: full_lml(prob, gamma), lambda: lml)
        if projection:
            # Every run starts from the exact LML of its leverages (the history records
            # it, not the table's estimate). A move whose exact LML did not rise (the
            # table's gain was round-off) is taken back, and the ascent stops there.
            prev_gamma, prev_lml = before
            worse = (it > 0) & ~(lml0 > prev_lml)
            it = it - worse.astype(it.dtype)
            gamma = jnp.where(worse, prev_gamma, gamma)
            lml = jnp.where(worse, prev_lml, lml0)
            hist = jnp.where(it == 0, jnp.full_like(hist, lml0), hist.at[it].set(lml))
        else:
            worse = false
            lml = jnp.where(it == 0, lml0, lml)
            hist = jnp.where(it == 0, jnp.full_like(hist, lml0), hist)

        # Each pass proposes from the current state and makes the move while it improves
        # (one traced copy of the line search, not one before the loop and one inside):
        # the pass that does not move leaves its proposal for the end of the run. Its
        # state update is computed but never used (the run's state ends with it).
        def move_cond(c):
            return c[-1]

        def move_body(c):
            j, it, gamma, lml, hist, state, _, _ = c
            prop = propose(gamma, state)
            go = (j < refresh_every - 1) & (it < max_iters) & improves(gamma, lml, prop)
            if block:
                state = block_move(prob, state, gamma, prop[0], prop[1])
            moved = accept(it, gamma, hist, prop)
            it, gamma, lml, hist = (
                jnp.where(go, a, b) for a, b in zip(moved, (it, gamma, lml, hist), strict=True)
            )
            return j + go, it, gamma, lml, hist, state, prop, go

        prop0 = jax.tree_util.tree_map(jnp.zeros_like, jax.eval_shape(propose, gamma, state))
        moves0 = (jnp.zeros((), jnp.int32), it, gamma, lml, hist, state, prop0, ~false)
        _, it, gamma, lml, hist, _, prop, _ = lax.while_loop(move_cond, move_body, moves0)
        gains = improves(gamma, lml, prop) & ~worse
        more = gains & (it < max_iters)
        it2, gamma2, lml2, hist2 = accept(it, gamma, hist, prop)
        pick = lambda a, b: jnp.where(more, a, b)  # noqa: E731
        out = pick(it2, it), pick(gamma2, gamma), pick(lml2, lml), pick(hist2, hist)
        return (*out, more, ~gains, (gamma, lml))

    carry0 = (
        jnp.zeros((), jnp.int32),
        gamma0,
        jnp.zeros((), dtype),
        hist0,
        ~false,
        false,
        (gamma0, jnp.zeros((), dtype)),
    )
    it, gamma, _, hist, _, done, _ = lax.while_loop(run_cond, run_body, carry0)
    final = full_lml(prob, gamma)
    if projection:
        # the last move's entry is the table's estimate: the exact value instead; a line
        # search that could not be built at the start (NaN) leaves no usable result
        hist = hist.at[it].set(jnp.where(it > 0, final, hist[it]))
        final = jnp.where((it > 0) | jnp.isfinite(hist[0]), final, jnp.nan)
    # Pad the history after the last move with the final value (monotone, plot-friendly);
    # with no move at all (``max_iters = 0`` never starts a run) it is the final LML.
    hist = jnp.where(jnp.arange(max_iters + 1) > it, hist[it], hist)
    hist = jnp.where(it == 0, final, hist)
    return gamma, final, hist, it, done


def default_tol(dtype):
    return 1e-9 if jnp.dtype(dtype) == jnp.float64 else 1e-5


def default_refresh(dtype):
    return 50


class AscentOptions(NamedTuple):
    """How the coordinate ascent runs: one hashable value, a static argument of the
    compiled ascent (two equal options share one compilation).

    Attributes:
        grid: odd int ``K`` (evenly spaced on ``[-1, 1]``, including -1, 0, +1) or a
            tuple of explicit candidates in ``[-1, 1]``.
        refine: after the coarse table has chosen the group to move and its value, also
            line-search that group on a finer grid (11 points spanning ± one coarse step).
        max_iters: cap on the number of moves; ``None`` means ``5 * G``.
        method: ``"block"`` (identity 3, default) or ``"naive"`` (reference; slow).
        refresh_every: rebuild the block state from scratch after this many moves;
            ``None`` means 50. In float64 the incremental state drifts by about 1e-10 of
            the LML over 60 moves (n = 2,000, measured), an order of magnitude below the
            default move tolerance (``1e-9 |LML|``). In other dtypes the block method
            keeps no state between moves: the maintained inverse cannot resolve the
            noise level there (:func:`levjax.leverage._blocks.projection_state`), so
            its line search is rebuilt from a fresh factorisation at every move,
            whatever ``refresh_every`` says.
        tol: a move must raise the LML by more than ``tol * max(1, |LML|)``; ``None``
            means ``1e-9`` (float64) / ``1e-5`` (float32).

    Examples:
        >>> from levjax.leverage import AscentOptions
        >>> AscentOptions(grid=11, max_iters=40).replace(method="naive").method
        'naive'
        >>> AscentOptions(grid=[-1, 0, 1]).checked().grid
        (-1.0, 0.0, 1.0)
    """

    grid: int | tuple = 21
    refine: bool = True
    max_iters: int | None = None
    method: str = "block"
    refresh_every: int | None = None
    tol: float | None = None

    def replace(self, **changes) -> AscentOptions:
        """A copy with ``changes`` (unknown names raise ``ValueError`` naming them)."""
        unknown = sorted(set(changes) - set(self._fields))
        if unknown:
            raise ValueError(f"unknown ascent options {unknown}; use {list(self._fields)}")
        return self._replace(**changes)

    def checked(self) -> AscentOptions:
        """Options checked, with ``grid`` as an int or a tuple of floats (hashable).

        Refused: an unknown ``method``; a non-bool ``refine``; ``max_iters`` or
        ``refresh_every`` that is not an integer (bools and floats included) or is below
        0 / 1; a ``tol`` that is not a finite number >= 0; a ``grid`` that is neither an
        int nor a 1-d sequence of numbers in ``[-1, 1]``."""
        if not isinstance(self.method, str) or self.method not in ("block", "naive"):
            raise ValueError(f"method must be 'block' or 'naive', got {self.method!r}")
        if not isinstance(self.refine, bool | np.bool_):
            raise ValueError(f"refine must be True or False, got {self.refine!r:.40}")
        max_iters, refresh = self.max_iters, self.refresh_every
        if max_iters is not None:
            max_iters = _count("max_iters", max_iters, 0)
        if refresh is not None:
            refresh = _count("refresh_every", refresh, 1)
        tol = self.tol
        if tol is not None:
            if isinstance(tol, bool | np.bool_):
                raise ValueError(f"tol must be a finite number >= 0, got {tol!r}")
            tol = _checks.check_real("tol", tol, 0.0)
        # canonical and hashable; the values are validated by make_grid when the
        # ascent builds the grid (one check, not two)
        grid = self.grid
        if isinstance(grid, int | np.integer) and not isinstance(grid, bool | np.bool_):
            grid = int(grid)
        elif isinstance(grid, bool | np.bool_ | str | bytes) or np.ndim(grid) != 1:
            raise ValueError(
                f"grid must be an odd int >= 3 or a 1-d sequence of candidates, got {grid!r:.40}"
            )
        else:
            try:
                arr = np.asarray(grid)
            except (TypeError, ValueError) as err:
                raise ValueError(f"grid must be a 1-d sequence of numbers: {err}") from None
            if arr.dtype.kind not in "iuf":
                raise ValueError(f"grid must be a 1-d sequence of numbers, got dtype {arr.dtype}")
            grid = tuple(float(v) for v in arr.astype(np.float64))
        return AscentOptions(
            grid=grid,
            refine=bool(self.refine),
            max_iters=max_iters,
            method=self.method,
            refresh_every=refresh,
            tol=tol,
        )


def _count(name, value, minimum):
    """:func:`levjax._checks.check_count`, with the message ``"{name} must be >= ..."``
    for an integer below ``minimum``."""
    n = _checks.check_count(name, value, minimum=-(2**63))
    if n < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {n}")
    return n


def resolve_options(options: AscentOptions | None, overrides: dict) -> AscentOptions:
    """``options`` (default :class:`AscentOptions`) with keyword ``overrides``, checked."""
    if options is not None and not isinstance(options, AscentOptions):
        raise ValueError(f"options must be an AscentOptions, got {type(options).__name__}")
    return (options or AscentOptions()).replace(**overrides).checked()


def optimize_core(
    params,
    x,
    y2,
    member_mask,
    groups,
    grid,
    jitter,
    init_gamma,
    *,
    options: AscentOptions,
    fit_steps: int,
):
    """Fit (optionally), then ascend, one problem in slot layout; traceable."""
    if fit_steps:
        ones = jnp.ones((x.shape[0],), x.dtype)
        mask = member_mask.reshape(-1)
        params, _ = gp.fit_core(
            params.to_unconstrained(), x, y2, ones, jitter, fit_steps, 0.05, mask
        )
    prob = make_problem(params, x, y2, member_mask, jitter)
    dtype = x.dtype
    tol = default_tol(dtype) if options.tol is None else options.tol
    max_iters = 5 * member_mask.shape[0] if options.max_iters is None else options.max_iters
    out = coordinate_ascent(
        prob,
        grid,
        max_iters=max_iters,
        refine=options.refine,
        method=options.method,
        refresh_every=(
            default_refresh(dtype) if options.refresh_every is None else options.refresh_every
        ),
        tol=tol,
        init_gamma=init_gamma,
    )
    gamma, final, hist, it, done = out
    gamma, done = guard(gamma, done, usable(params, x, y2, member_mask, init_gamma, final))
    # Each original point's leverage (``groups`` in the caller's order; -1 = padding -> 1).
    gpt = jnp.where(groups >= 0, gamma[jnp.maximum(groups, 0)], 1.0)
    return gamma, gpt, final, hist, it, done, params


def usable(params, x, y2, member_mask, init_gamma, final):
    """Whether an ascent's inputs and result can be trusted (traceable): finite inputs at
    the real slots, positive finite hyperparameters, starting leverages in ``[-1, 1]``
    and a finite final LML (the Gram matrix factorised). What the checks of an eager
    call refuse, seen from inside a user's ``jit``."""
    mask = member_mask.reshape(-1)
    leaves = jax.tree_util.tree_leaves(params)
    ok = jnp.all(jnp.isfinite(jnp.where(mask[:, None], x, 0.0)))
    ok &= jnp.all(jnp.isfinite(jnp.where(mask[:, None], y2, 0.0)))
    ok &= jnp.all(jnp.stack([jnp.all(jnp.isfinite(v) & (v > 0)) for v in leaves]))
    ok &= jnp.all(jnp.abs(init_gamma) <= 1.0)
    return ok & jnp.isfinite(final)


def guard(gamma, done, ok):
    """NaN leverages and ``converged = False`` where ``ok`` is False: a result that cannot
    be mistaken for "every group agrees" (all ``+1``, no move)."""
    return jnp.where(ok, gamma, jnp.nan), done & ok


STATIC = ("options", "fit_steps")
optimize_jit = jax.jit(optimize_core, static_argnames=STATIC)
