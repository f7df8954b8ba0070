"""Gram matrices of the squared-exponential and the leveraged kernel as functions of
arrays (the kernel values of :mod:`levjax.kernels._values` build on them)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np

from levjax import _checks

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__ = [
    "DIRECT_DIMS",
    "check_kernel_params",
    "checked_leverages",
    "far_sq_dist",
    "gram_inputs",
    "leverage_factor",
    "leverage_gram",
    "leveraged_gram",
    "scaled",
    "se_kernel",
    "sq_dist",
]


def scaled(x, lengthscale):
    return x / jnp.asarray(lengthscale, x.dtype)


def gram_inputs(x1, x2):
    """``x1`` ``(n1, d)`` and ``x2`` ``(n2, d)`` as arrays of one floating dtype: shapes
    checked always, values (NaN/inf) when concrete."""
    x1 = _checks.as_array("x1", x1, (2,))
    x2 = _checks.as_array("x2", x2, (2,))
    if x1.shape[1] != x2.shape[1]:
        raise ValueError(
            f"x1 and x2 must have the same number of features, got shapes "
            f"{tuple(x1.shape)} and {tuple(x2.shape)}"
        )
    dtype = _checks.float_dtype(x1, x2)
    x1, x2 = x1.astype(dtype), x2.astype(dtype)
    _checks.check_finite("x1", x1)
    _checks.check_finite("x2", x2)
    return x1, x2


def check_kernel_params(amplitude, lengthscale, d):
    if jnp.ndim(amplitude) != 0:
        raise ValueError(f"amplitude must be a scalar, got shape {jnp.shape(amplitude)}")
    ls_shape = jnp.shape(lengthscale)
    if len(ls_shape) > 1 or (len(ls_shape) == 1 and ls_shape[0] != d):
        raise ValueError(f"lengthscale must be a scalar or have shape ({d},), got {ls_shape}")
    _checks.check_values("amplitude", amplitude, 0.0, lo_open=True)
    _checks.check_values("lengthscale", lengthscale, 0.0, lo_open=True)


#: Up to this many input dimensions :func:`sq_dist` sums squared differences directly
#: (one fused pass, exact, no cancellation); beyond it uses the matrix-product form.
DIRECT_DIMS = 16


def sq_dist(x1: ArrayLike, x2: ArrayLike) -> Array:
    """Pairwise squared Euclidean distances ``(n1, n2)``.

    For ``d <= DIRECT_DIMS`` inputs the sum of squared coordinate differences, which XLA
    fuses with whatever follows (the kernel's ``exp``) into one pass over the ``n1 x n2``
    output: on CPU, a matrix product with an inner dimension of 4 is slower than that
    whole pass. Wider inputs use ``|x|² + |x'|² - 2 x·x'`` (one GEMM), clipped at zero.
    ``x1`` ``(n1, d)`` and ``x2`` ``(n2, d)``: other shapes, or NaN/inf in concrete
    inputs, are refused.
    """
    x1, x2 = gram_inputs(x1, x2)
    if x1.shape[-1] <= DIRECT_DIMS:
        return jnp.sum(jnp.square(x1[:, None, :] - x2[None, :, :]), axis=-1)
    n1 = jnp.sum(x1 * x1, axis=-1)
    n2 = jnp.sum(x2 * x2, axis=-1)
    return jnp.maximum(n1[:, None] + n2[None, :] - 2.0 * (x1 @ x2.T), 0.0)


def se_kernel(x1: ArrayLike, x2: ArrayLike, amplitude: ArrayLike, lengthscale: ArrayLike) -> Array:
    r"""Squared-exponential Gram matrix.

    .. math::

        k(x, x') = g^2 \exp\!\big(-\lVert x - x'\rVert^2 / (2 l^2)\big)

    Args:
        x1: ``(n1, d)`` inputs.
        x2: ``(n2, d)`` inputs.
        amplitude: ``g`` (a scalar; the kernel's variance is ``g**2``).
        lengthscale: ``l``, a scalar or a ``(d,)`` vector (automatic relevance
            determination: one lengthscale per input dimension).

    Returns:
        ``(n1, n2)`` Gram matrix.

    Raises:
        ValueError: inputs of other shapes, a non-positive ``amplitude`` or
            ``lengthscale``, NaN/inf (values are checked when concrete).
    """
    x1, x2 = gram_inputs(x1, x2)
    check_kernel_params(amplitude, lengthscale, x1.shape[1])
    d2 = sq_dist(scaled(x1, lengthscale), scaled(x2, lengthscale))
    return jnp.asarray(amplitude, x1.dtype) ** 2 * jnp.where(
        d2 > far_sq_dist(d2.dtype), 0.0, jnp.exp(-0.5 * d2)
    )


def far_sq_dist(dtype) -> float:
    """The scaled squared distance beyond which :func:`se_kernel` is exactly 0:
    ``exp(-d²/2) < sqrt(tiny)`` (1.5e-154 in float64, 1.1e-19 in float32).

    Such an entry is far below the round-off of the matrix it sits in (``eps g²``), but
    the products of two of them are subnormal numbers, which the CPU handles 10-100x
    slower: on well-separated points (short lengthscales) a Cholesky, a triangular
    inverse and the selection rule's grid ran 10-20x slower with them (measured: the
    leave-one-demonstrator-out grid of 500 points, 7.0-12.4 s -> 0.6 s, scores
    identical). Zeroed, every product of two kernel entries stays a normal number.
    """
    return -float(np.log(np.finfo(dtype).tiny))


def leverage_factor(gamma: ArrayLike) -> Array:
    r"""The rank-2 leverage feature :math:`u(\gamma) = (\cos(\pi\gamma/2), \sin(\pi\gamma/2))`.

    Args:
        gamma: leverages of any shape ``(...)``.

    Returns:
        ``(..., 2)`` array.
    """
    half = 0.5 * jnp.pi * jnp.asarray(gamma)
    return jnp.stack([jnp.cos(half), jnp.sin(half)], axis=-1)


def leverage_gram(gamma1: ArrayLike, gamma2: ArrayLike) -> Array:
    r"""The leverage factor matrix :math:`\cos(\tfrac{\pi}{2}(\gamma_i-\gamma_j))` ``(n1, n2)``,
    computed as :math:`U_1 U_2^\top` (identity 1); ``gamma1`` ``(n1,)`` and ``gamma2``
    ``(n2,)`` in ``[-1, 1]``."""
    gamma1, gamma2 = checked_leverages(gamma1, gamma2)
    return leverage_factor(gamma1) @ leverage_factor(gamma2).T


def checked_leverages(gamma1, gamma2, n1=None, n2=None):
    out = []
    for name, g, n in (("gamma1", gamma1, n1), ("gamma2", gamma2, n2)):
        g = _checks.as_array(name, g, (1,))
        if n is not None and g.shape[0] != n:
            raise ValueError(f"{name} must have shape ({n},) (one per row of x), got {g.shape}")
        _checks.check_leverage(name, g)
        out.append(g)
    return out


def leveraged_gram(
    x1: ArrayLike,
    gamma1: ArrayLike,
    x2: ArrayLike,
    gamma2: ArrayLike,
    amplitude: ArrayLike,
    lengthscale: ArrayLike,
) -> Array:
    r"""Leveraged squared-exponential Gram matrix (eq. 3).

    .. math::

        k_{lev}\big((x_i,\gamma_i),(x_j,\gamma_j)\big)
            = \cos\!\big(\tfrac{\pi}{2}(\gamma_i - \gamma_j)\big)\, k_{SE}(x_i, x_j)
            = u(\gamma_i)^\top u(\gamma_j)\, k_{SE}(x_i, x_j)

    Args:
        x1: ``(n1, d)`` inputs.
        gamma1: ``(n1,)`` leverages in ``[-1, 1]``.
        x2: ``(n2, d)`` inputs.
        gamma2: ``(n2,)`` leverages in ``[-1, 1]``.
        amplitude: ``g``.
        lengthscale: ``l``, scalar or ``(d,)``.

    Returns:
        ``(n1, n2)`` Gram matrix.

    Examples:
        Equal leverages correlate as in an ordinary GP, opposite ones anti-correlate,
        ``0`` against ``±1`` not at all:

        >>> import jax.numpy as jnp, numpy as np
        >>> from levjax import kernels
        >>> x = jnp.zeros((3, 1))
        >>> gamma = jnp.array([1.0, -1.0, 0.0])
        >>> K = kernels.leveraged_gram(x, gamma, x, gamma, 1.0, 1.0)
        >>> (np.round(np.asarray(K), 3) + 0.0).tolist()
        [[1.0, -1.0, 0.0], [-1.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    x1, x2 = gram_inputs(x1, x2)
    gamma1, gamma2 = checked_leverages(gamma1, gamma2, x1.shape[0], x2.shape[0])
    return leverage_gram(gamma1, gamma2).astype(x1.dtype) * se_kernel(
        x1, x2, amplitude, lengthscale
    )
