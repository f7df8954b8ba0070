r"""Kernels: the leveraged kernel of the paper (eq. 3-4), and kernels as values.

Two ways in. As functions of arrays: :func:`se_kernel` (the squared exponential, the
paper's and levjax's default) and :func:`leveraged_gram`. As values: pytrees whose fields
are their hyperparameters (:class:`SquaredExponential`, :class:`Matern12`,
:class:`Matern32`, :class:`Matern52`, :class:`RationalQuadratic`, sums and products of
kernels, and :class:`FeatureMap`, a kernel on a map of the inputs), each called as
``kernel(x1, x2)``; a kernel of one's own subclasses :class:`Kernel`.

The leveraged kernel multiplies any PSD kernel by :math:`\cos(\tfrac{\pi}{2}(\gamma_i-\gamma_j))`.
Identity 1 (docs/design.md) writes that factor as an inner product of two-vectors,

.. math::

    \cos\!\big(\tfrac{\pi}{2}(\gamma_i - \gamma_j)\big) = u(\gamma_i)^\top u(\gamma_j),
    \qquad u(\gamma) = \big(\cos\tfrac{\pi\gamma}{2}, \sin\tfrac{\pi\gamma}{2}\big),

so the leveraged Gram matrix is :math:`K_{SE} \circ (U_1 U_2^\top)`: PSD for every
:math:`\gamma` by construction (a Schur product of PSD matrices), and it needs ``n``
cosines instead of ``n1 * n2``.
"""

from levjax.kernels._gram import (
    DIRECT_DIMS,
    leverage_factor,
    leverage_gram,
    leveraged_gram,
    se_kernel,
    sq_dist,
)
from levjax.kernels._values import (
    STATIONARY_KERNELS,
    FeatureMap,
    Kernel,
    Matern12,
    Matern32,
    Matern52,
    Product,
    RationalQuadratic,
    SquaredExponential,
    Stationary,
    Sum,
)

__all__ = [
    "DIRECT_DIMS",
    "STATIONARY_KERNELS",
    "FeatureMap",
    "Kernel",
    "Matern12",
    "Matern32",
    "Matern52",
    "Product",
    "RationalQuadratic",
    "SquaredExponential",
    "Stationary",
    "Sum",
    "leverage_factor",
    "leverage_gram",
    "leveraged_gram",
    "se_kernel",
    "sq_dist",
]
