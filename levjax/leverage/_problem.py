"""The slot layout of a leverage problem, group-id checks, and the full (naive) LML.

A problem in *slot layout* permutes the points so that every group is contiguous and
padded to the largest group size ``m`` with decoupled padding slots (unit diagonal, no
covariance, zero target): every per-group block is then a reshape or a dynamic slice.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks, gp, linalg
from levjax.kernels import leverage_factor, se_kernel

__all__: list[str] = []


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
    nd = gp.noise_variance(params, jitter)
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
    return gp.lml_from_chol(chol, linalg.chol_ok(chol), prob.y, _num_points(prob))[0]


def _prepare_xy(x, y, lead: tuple[int, ...] = ()):
    """``x``, ``y`` validated and converted (:func:`levjax._checks.training_data`)."""
    x, y, _, _ = _checks.training_data(x, y, lead=len(lead), vectors=True)
    return x, y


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
