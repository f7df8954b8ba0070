"""Dense linear algebra that stays robust at the sizes a leveraged GP reaches.

Up to ``DIRECT_MAX`` rows the factorisation is the backend's own Cholesky (LAPACK
``potrf`` on CPU): fastest, and exactly what scipy runs. Beyond it, the multi-threaded
OpenBLAS ``potrf`` that ships with numpy/scipy/jaxlib was found to segfault (n >= 16,000
on a 2-core machine), so large matrices use a *blocked left-looking Cholesky*: the
diagonal blocks (``block_size`` x ``block_size``) are small LAPACK calls, the update of
each block column and its panel solve are XLA matrix products, and only the lower
block-triangle is computed (n^3/3 flops, as ``potrf``). Triangular solves of large
systems are blocked the same way.

Explicit inverses (:func:`inv_lower`, :func:`cho_inverse`) are recursive 2 x 2 block
inverses: the base blocks (``INV_BASE`` rows) are small LAPACK solves, everything else is
XLA matrix products on every core, faster than one LAPACK ``trsm`` against the identity
followed by the product ``L⁻ᵀ L⁻¹`` (``docs/performance.md``).

All functions are pure and jit-able; the block loop is unrolled at trace time over
``ceil(n / block_size)`` blocks (a handful), never over rows.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.linalg import solve_triangular

from levjax import _checks

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__ = [
    "BLOCK_SIZE",
    "DIRECT_MAX",
    "INV_BASE",
    "blas_threads",
    "cho_inverse",
    "cho_solve",
    "chol_logdet",
    "chol_ok",
    "cholesky",
    "inv_lower",
    "solve_lower",
]

#: Largest matrix factorised by one backend Cholesky call; larger ones are blocked.
DIRECT_MAX = 8192
#: Default block size of the blocked algorithms.
BLOCK_SIZE = 2048
#: Rows of the base blocks of :func:`inv_lower` and :func:`cho_inverse` (one LAPACK
#: triangular solve each). Smaller blocks run a little faster and compile slower; 512
#: keeps the compile time near the plain LAPACK route's and the speed well above it.
INV_BASE = 512


@contextlib.contextmanager
def blas_threads(limit: int | None = 1) -> Iterator[None]:
    """Limit the threads of the BLAS/LAPACK libraries loaded in this process, for a block.

    On CPU, jaxlib runs its LAPACK calls (``potrf``, ``trsm``: the Choleskys and triangular
    solves of every GP function here) through the OpenBLAS that ships with scipy, while
    XLA already spreads its own work over every core. OpenBLAS starts a pool of its own
    on top, and its threads keep spinning between calls: on a 2-core machine they took the
    cores from XLA's matrix products and made a 100 x 100 triangular solve take 2.5 ms
    instead of tens of microseconds. With one BLAS thread a leverage ascent ran 25-30 %
    faster (``docs/changelog.md``). The ``levjax`` command line, the test command and
    the benchmarks run under this limit; library functions never change it.

    Uses :mod:`threadpoolctl` (the limit applies to every BLAS library it finds and is
    restored on exit). Work dispatched inside the block must also *finish* inside it
    (JAX dispatches asynchronously): block on the results (``jax.block_until_ready``)
    before leaving.

    Args:
        limit: threads per BLAS library inside the block; ``None`` leaves them as they are.

    Example:
        >>> import jax, jax.numpy as jnp
        >>> from levjax import linalg
        >>> with linalg.blas_threads(1):
        ...     l = jax.block_until_ready(linalg.cholesky(2.0 * jnp.eye(3)))
        >>> round(float(l[0, 0]) ** 2, 6)
        2.0
    """
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise ValueError(f"limit must be a positive int or None, got {limit!r}")
    if limit is None:
        yield
        return
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=limit, user_api="blas"):
        yield


def _use_blocked(n: int, block_size: int | None) -> bool:
    return block_size is not None or n > DIRECT_MAX


def _matrix(name, a, *, batch: bool = False):
    """``a`` as a JAX array holding a square matrix (a batch of them where ``batch``):
    a shape check, static under ``jit``."""
    a = a if isinstance(a, jax.Array) else jnp.asarray(a)
    ok = a.ndim >= 2 if batch else a.ndim == 2
    if not ok or a.shape[-1] != a.shape[-2]:
        want = "(..., n, n)" if batch else "(n, n)"
        raise ValueError(f"{name} must be a square {want} matrix, got shape {tuple(a.shape)}")
    return a


def _block(block_size, name="block_size"):
    return None if block_size is None else _checks.check_count(name, block_size)


def _rhs(rhs, n):
    rhs = rhs if isinstance(rhs, jax.Array) else jnp.asarray(rhs)
    if rhs.ndim not in (1, 2) or rhs.shape[0] != n:
        raise ValueError(f"rhs must have shape ({n},) or ({n}, k), got {tuple(rhs.shape)}")
    return rhs


def cholesky(a: ArrayLike, *, block_size: int | None = None) -> Array:
    """Lower Cholesky factor ``L`` of a symmetric positive-definite matrix, ``a = L Lᵀ``.

    Args:
        a: ``(n, n)`` symmetric positive-definite matrix. Symmetry is assumed, not
            enforced (no symmetrising pass): only the lower triangle is read.
        block_size: force the blocked algorithm with this block size. By default matrices
            up to :data:`DIRECT_MAX` rows use one backend call, larger ones blocks of
            :data:`BLOCK_SIZE`.

    Returns:
        ``(n, n)`` lower-triangular ``L``. Like the backend, a matrix that is not
        numerically positive definite yields NaNs in ``L``: callers test
        ``jnp.isfinite(L).all()`` (the GP functions turn this into a flag or an error).
    """
    block_size = _block(block_size)
    a = _matrix("a", a, batch=block_size is None)
    n = a.shape[-1]
    if not _use_blocked(n, block_size):
        return lax.linalg.cholesky(a, symmetrize_input=False)
    if a.ndim != 2:
        raise ValueError(f"a must be one (n, n) matrix for the blocked algorithm, got {a.shape}")
    b = min(block_size or BLOCK_SIZE, n)
    nb = math.ceil(n / b)
    eye_b = jnp.eye(b, dtype=a.dtype)
    cols: list = []  # cols[j]: rows j*b: of block column j of L, shape (n - j*b, w_j)
    for j in range(nb):
        s, e = j * b, min((j + 1) * b, n)
        w = e - s
        c = a[s:, s:e]
        if j > 0:  # left-looking update: c -= L[s:, :s] L[s:e, :s]ᵀ (one GEMM)
            left = jnp.concatenate([cols[k][s - k * b :] for k in range(j)], axis=1)
            c = c - left @ left[:w].T
        ljj = lax.linalg.cholesky(c[:w], symmetrize_input=False)
        if e < n:  # panel: X ljjᵀ = c[w:]  ->  X = c[w:] ljj⁻ᵀ (a small inverse, then a GEMM)
            inv = solve_triangular(ljj, eye_b[:w, :w], lower=True)
            cols.append(jnp.concatenate([ljj, c[w:] @ inv.T], axis=0))
        else:
            cols.append(ljj)
    # Each block column padded with zeros above it; the diagonal blocks are already lower.
    return jnp.concatenate([jnp.pad(col, ((k * b, 0), (0, 0))) for k, col in enumerate(cols)], 1)


def solve_lower(
    l: ArrayLike, rhs: ArrayLike, *, block_size: int | None = None, trans: bool = False
) -> Array:
    """Solve ``L X = rhs`` (or ``Lᵀ X = rhs`` with ``trans=True``) for lower-triangular ``L``.

    Args:
        l: ``(n, n)`` lower-triangular matrix.
        rhs: ``(n,)`` or ``(n, k)`` right-hand side.
        block_size: as in :func:`cholesky`.
        trans: solve with ``Lᵀ`` instead of ``L``.

    Returns:
        ``X`` with the shape of ``rhs``.
    """
    block_size = _block(block_size)
    l = _matrix("l", l)
    n = l.shape[-1]
    rhs = _rhs(rhs, n)
    if not _use_blocked(n, block_size):
        return solve_triangular(l, rhs, lower=True, trans=1 if trans else 0)
    vec = rhs.ndim == 1
    r = rhs[:, None] if vec else rhs
    b = min(block_size or BLOCK_SIZE, n)
    starts = list(range(0, n, b))
    out = [None] * len(starts)
    order = range(len(starts) - 1, -1, -1) if trans else range(len(starts))
    for i in order:
        s, e = starts[i], min(starts[i] + b, n)
        acc = r[s:e]
        if trans:  # Lᵀ is upper triangular: X_i = L_iiᵀ⁻¹ (r_i - L[later, i]ᵀ X_later)
            if e < n:
                acc = acc - l[e:, s:e].T @ jnp.concatenate(out[i + 1 :], axis=0)
            out[i] = solve_triangular(l[s:e, s:e], acc, lower=True, trans=1)
        else:
            if s > 0:
                acc = acc - l[s:e, :s] @ jnp.concatenate(out[:i], axis=0)
            out[i] = solve_triangular(l[s:e, s:e], acc, lower=True)
    x = jnp.concatenate(out, axis=0)
    return x[:, 0] if vec else x


def cho_solve(l: ArrayLike, rhs: ArrayLike, *, block_size: int | None = None) -> Array:
    """Solve ``(L Lᵀ) X = rhs`` given the lower Cholesky factor ``L`` (``(n, n)``; ``rhs``
    ``(n,)`` or ``(n, k)``)."""
    z = solve_lower(l, rhs, block_size=block_size)
    return solve_lower(l, z, block_size=block_size, trans=True)


def _inverse_parts(l, base: int, *, inv: bool, gram: bool):
    """``(L⁻¹, L⁻ᵀ L⁻¹)`` by halves (each ``None`` unless asked for): with
    ``L = [[A, 0], [C, D]]``, ``L⁻¹ = [[A⁻¹, 0], [X, D⁻¹]]`` with ``X = -D⁻¹ C A⁻¹``, and
    ``L⁻ᵀL⁻¹ = [[A⁻ᵀA⁻¹ + XᵀX, XᵀD⁻¹], [D⁻ᵀX, D⁻ᵀD⁻¹]]``."""
    n = l.shape[0]
    if n <= base:
        li = solve_triangular(l, jnp.eye(n, dtype=l.dtype), lower=True)
        return li, (li.T @ li if gram else None)
    h = n // 2
    ai, ma = _inverse_parts(l[:h, :h], base, inv=True, gram=gram)
    di, md = _inverse_parts(l[h:, h:], base, inv=True, gram=gram)
    x = -(di @ (l[h:, :h] @ ai))
    li = jnp.block([[ai, jnp.zeros((h, n - h), l.dtype)], [x, di]]) if inv else None
    if not gram:
        return li, None
    m12 = x.T @ di
    return li, jnp.block([[ma + x.T @ x, m12], [m12.T, md]])


def inv_lower(l: ArrayLike, *, base_size: int | None = None) -> Array:
    """``L⁻¹`` of a lower-triangular ``(n, n)`` matrix (lower triangular, zeros above).

    A recursive 2 x 2 block inverse: base blocks of ``base_size`` rows (default
    :data:`INV_BASE`) are LAPACK triangular solves, the rest XLA matrix products, so
    large inverses use every core (``solve_lower(l, eye)`` runs on one LAPACK thread).
    Only ``L``'s lower triangle is read. A factor with NaNs (a failed Cholesky) gives NaNs.

    Examples:
        >>> import jax.numpy as jnp
        >>> from levjax import linalg
        >>> l = linalg.cholesky(jnp.array([[4.0, 2.0], [2.0, 5.0]]))
        >>> (linalg.inv_lower(l) @ l).round(6).tolist()
        [[1.0, 0.0], [0.0, 1.0]]
    """
    l = _matrix("l", l)
    base = INV_BASE if base_size is None else _checks.check_count("base_size", base_size)
    return _inverse_parts(l, base, inv=True, gram=False)[0]


def cho_inverse(l: ArrayLike, *, base_size: int | None = None) -> Array:
    """``(L Lᵀ)⁻¹`` from the lower Cholesky factor ``L``: the inverse of the factorised
    matrix, exactly symmetric.

    Computed with :func:`inv_lower`'s recursion (``L⁻ᵀ L⁻¹`` block by block, about
    ``2 n³ / 3`` multiply-adds in matrix products instead of a triangular solve against
    the identity and a dense ``n x n`` product); same accuracy as ``cho_solve(l, eye)``.

    Examples:
        >>> import jax.numpy as jnp
        >>> from levjax import linalg
        >>> a = jnp.array([[4.0, 2.0], [2.0, 5.0]])
        >>> (linalg.cho_inverse(linalg.cholesky(a)) @ a).round(6).tolist()
        [[1.0, 0.0], [0.0, 1.0]]
    """
    l = _matrix("l", l)
    base = INV_BASE if base_size is None else _checks.check_count("base_size", base_size)
    m = _inverse_parts(l, base, inv=False, gram=True)[1]
    return 0.5 * (m + m.T)


def chol_ok(l: ArrayLike) -> Array:
    """Whether a (batch of) Cholesky factor(s) succeeded: every diagonal entry is finite
    (a failed factorisation leaves NaN there). Shape ``l.shape[:-2]``."""
    l = _matrix("l", l, batch=True)
    return jnp.all(jnp.isfinite(jnp.diagonal(l, axis1=-2, axis2=-1)), axis=-1)


def chol_logdet(l: ArrayLike) -> Array:
    """``log|L Lᵀ|`` from the lower Cholesky factor (or a batch ``(..., n, n)`` of them)."""
    l = _matrix("l", l, batch=True)
    return 2.0 * jnp.sum(jnp.log(jnp.diagonal(l, axis1=-2, axis2=-1)), axis=-1)
