r"""Kernels as values: pytrees whose fields are their hyperparameters.

A kernel value ``k`` is called on two input arrays, ``k(x1, x2) -> (n1, n2)``; it is a
pytree (a ``flax.struct`` dataclass), so it passes through ``jit``, ``vmap`` and
``grad`` like any other argument, and its fields are what a fit optimises. Stationary
kernels (:class:`SquaredExponential`, :class:`Matern12`, :class:`Matern32`,
:class:`Matern52`, :class:`RationalQuadratic`) are

.. math::  k(x, x') = a^2\, \kappa(r^2), \qquad r^2 = \textstyle\sum_k (x_k - x'_k)^2 / l_k^2,

with a scalar lengthscale or one per input dimension (automatic relevance
determination). Kernels add and multiply (``k1 + k2``, ``k1 * k2``: :class:`Sum`,
:class:`Product`), and :class:`FeatureMap` puts a kernel on a map of the inputs
(``k(f(x), f(x'))``, e.g. a network's features). A kernel of a user's own is a
``flax.struct`` dataclass subclassing :class:`Kernel` with a ``gram(x1, x2)`` method.

Each stationary kernel's spectral density is a Gaussian scale mixture,
:math:`\omega = s\, z` with :math:`z \sim N(0, I)` and a scale :math:`s` per frequency
(:meth:`Stationary.spectral_scale`: 1 for the squared exponential, a Student-t's for the
Matérn kernels, a gamma-distributed precision's for the rational quadratic), which is
how random features of any of them are drawn (:func:`levjax.approx.frequencies`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks
from levjax.kernels._gram import check_kernel_params, gram_inputs, scaled, se_kernel, sq_dist

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike, DTypeLike

__all__ = [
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
]


class Kernel:
    """The base of every kernel value: ``kernel(x1, x2)`` checks the inputs and returns
    :meth:`gram`; ``+`` and ``*`` combine kernels. Subclasses are ``flax.struct``
    dataclasses that define :meth:`gram` (traceable, no checks) and, where they have
    hyperparameters to validate, :meth:`check`."""

    def gram(self, x1: Array, x2: Array) -> Array:
        """The ``(n1, n2)`` Gram matrix of ``(n1, d)`` and ``(n2, d)`` inputs."""
        raise NotImplementedError(f"{type(self).__name__} must define gram(x1, x2)")

    def check(self, d: int) -> None:
        """Raise a ``ValueError`` naming the field when a (concrete) hyperparameter does
        not fit ``d``-dimensional inputs; traced values pass unchecked."""

    def gram_diag(self, x: Array) -> Array:
        """``k(x_i, x_i)`` for every row of ``(n, d)`` inputs, ``(n,)`` (traceable, no
        checks): what a GP's predictive variance starts from. By default one ``1 x 1``
        Gram per row; stationary kernels return their amplitude squared."""
        return jax.vmap(lambda row: self.gram(row[None], row[None])[0, 0])(x)

    def variance(self) -> Array:
        """A scalar typical ``k(x, x)``: the scale a GP's relative diagonal jitter is
        multiplied by (``ε * variance()``). Exact for stationary kernels (``a²``), summed
        and multiplied through sums and products; 1 for a kernel that does not say
        (a kernel of one's own whose ``k(x, x)`` is far from 1 should define it)."""
        return jnp.asarray(1.0)

    def __call__(self, x1: ArrayLike, x2: ArrayLike) -> Array:
        x1, x2 = gram_inputs(x1, x2)
        self.check(x1.shape[1])
        return self.gram(x1, x2)

    def diag(self, x: ArrayLike) -> Array:
        """``k(x_i, x_i)`` for every row, ``(n,)``, without the ``n x n`` matrix."""
        x, _ = gram_inputs(x, x)
        self.check(x.shape[1])
        return self.gram_diag(x)

    def fields(self) -> dict[str, Any]:
        """The kernel's fields by name (its hyperparameters, and any static ones)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}  # type: ignore[arg-type]

    def replace(self, **updates: Any) -> Any:
        """A copy with the named fields replaced."""
        return dataclasses.replace(self, **updates)  # type: ignore[type-var]

    def __add__(self, other: Kernel) -> Sum:
        return Sum(self, _kernel("other", other))

    def __mul__(self, other: Kernel) -> Product:
        return Product(self, _kernel("other", other))


def _kernel(name: str, k: Any) -> Kernel:
    if not isinstance(k, Kernel):
        raise ValueError(f"{name} must be a levjax.kernels.Kernel, got {type(k).__name__}")
    return k


class Stationary(Kernel):
    r"""A stationary kernel :math:`a^2 \kappa(r^2)` of the scaled squared distance.

    Subclasses define :meth:`correlation` (``κ``) and :meth:`spectral_scale`; the fields
    ``amplitude`` (``a``, a scalar) and ``lengthscale`` (``l``, a scalar or ``(d,)``) are
    declared by each subclass (a ``flax.struct`` dataclass)."""

    amplitude: Any
    lengthscale: Any

    def correlation(self, r2: Array) -> Array:
        raise NotImplementedError

    def spectral_scale(self, key: Array, shape: tuple[int, ...], dtype: DTypeLike) -> Array:
        r"""Scales :math:`s` of ``shape`` frequencies: with :math:`z \sim N(0, I_d)`,
        :math:`s z` is distributed as the kernel's (unit-lengthscale) spectral density."""
        raise NotImplementedError

    def check(self, d: int) -> None:
        check_kernel_params(self.amplitude, self.lengthscale, d)

    def variance(self) -> Array:
        return jnp.asarray(self.amplitude) ** 2

    def gram_diag(self, x: Array) -> Array:
        return jnp.broadcast_to(jnp.asarray(self.amplitude, x.dtype) ** 2, x.shape[:1])

    def gram(self, x1: Array, x2: Array) -> Array:
        ls = self.lengthscale
        r2 = sq_dist(scaled(x1, ls), scaled(x2, ls))
        k = jnp.asarray(self.amplitude, x1.dtype) ** 2 * self.correlation(r2)
        # entries far below the matrix's round-off are exactly 0: a product of two of them
        # would be a subnormal number, which the CPU handles 10-100x slower
        return jnp.where(k < np.sqrt(np.finfo(k.dtype).tiny), 0.0, k)


def _distance(r2: Array) -> Array:
    """``sqrt(r2)`` with a finite gradient at 0 (where the Matérn kernels' is 0 too)."""
    pos = r2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, r2, 1.0)), 0.0)


def _student_scale(nu: float, key, shape, dtype):
    # multivariate Student-t with 2ν degrees of freedom: z * sqrt(2ν / u), u ~ χ²(2ν)
    u = 2.0 * jax.random.gamma(key, nu, shape, dtype)
    return jnp.sqrt(2.0 * nu / u)


@flax.struct.dataclass
class SquaredExponential(Stationary):
    r""":math:`a^2 \exp(-r^2 / 2)` — the paper's kernel and levjax's default
    (:func:`levjax.kernels.se_kernel`, exactly).

    Examples:
        >>> import jax.numpy as jnp, numpy as np
        >>> from levjax import kernels
        >>> k = kernels.SquaredExponential(amplitude=1.0, lengthscale=jnp.array([1.0, 2.0]))
        >>> x = jnp.array([[0.0, 0.0], [1.0, 2.0]])
        >>> np.round(np.asarray(k(x, x), np.float64), 4).tolist()  # r² = 1 + 1 between rows
        [[1.0, 0.3679], [0.3679, 1.0]]
    """

    amplitude: Any = 1.0
    lengthscale: Any = 1.0

    def gram(self, x1: Array, x2: Array) -> Array:
        return se_kernel(x1, x2, self.amplitude, self.lengthscale)

    def correlation(self, r2: Array) -> Array:
        return jnp.exp(-0.5 * r2)

    def spectral_scale(self, key, shape, dtype):
        return jnp.ones(shape, dtype)


@flax.struct.dataclass
class Matern12(Stationary):
    r"""Matérn ν = 1/2 (the exponential kernel): :math:`a^2 e^{-r}`."""

    amplitude: Any = 1.0
    lengthscale: Any = 1.0

    def correlation(self, r2):
        return jnp.exp(-_distance(r2))

    def spectral_scale(self, key, shape, dtype):
        return _student_scale(0.5, key, shape, dtype)


@flax.struct.dataclass
class Matern32(Stationary):
    r"""Matérn ν = 3/2: :math:`a^2 (1 + \sqrt3 r)\, e^{-\sqrt3 r}`.

    Examples:
        >>> import jax.numpy as jnp, numpy as np
        >>> from levjax import kernels
        >>> k = kernels.Matern32(amplitude=2.0, lengthscale=1.0)
        >>> x = jnp.array([[0.0], [1.0]])
        >>> round(float(k(x, x)[0, 1]), 4)  # 4 (1 + √3) exp(-√3)
        1.9334
    """

    amplitude: Any = 1.0
    lengthscale: Any = 1.0

    def correlation(self, r2):
        r = np.sqrt(3.0) * _distance(r2)
        return (1.0 + r) * jnp.exp(-r)

    def spectral_scale(self, key, shape, dtype):
        return _student_scale(1.5, key, shape, dtype)


@flax.struct.dataclass
class Matern52(Stationary):
    r"""Matérn ν = 5/2: :math:`a^2 (1 + \sqrt5 r + \tfrac53 r^2)\, e^{-\sqrt5 r}`."""

    amplitude: Any = 1.0
    lengthscale: Any = 1.0

    def correlation(self, r2):
        r = np.sqrt(5.0) * _distance(r2)
        return (1.0 + r + r * r / 3.0) * jnp.exp(-r)

    def spectral_scale(self, key, shape, dtype):
        return _student_scale(2.5, key, shape, dtype)


@flax.struct.dataclass
class RationalQuadratic(Stationary):
    r""":math:`a^2 (1 + r^2 / (2\alpha))^{-\alpha}`: a mixture of squared exponentials of
    every lengthscale (``alpha -> inf``: the squared exponential)."""

    amplitude: Any = 1.0
    lengthscale: Any = 1.0
    alpha: Any = 1.0

    def check(self, d):
        super().check(d)
        if jnp.ndim(self.alpha) != 0:
            raise ValueError(f"alpha must be a scalar, got shape {jnp.shape(self.alpha)}")
        _checks.check_values("alpha", self.alpha, 0.0, lo_open=True)

    def correlation(self, r2):
        alpha = jnp.asarray(self.alpha, r2.dtype)
        return (1.0 + r2 / (2.0 * alpha)) ** (-alpha)

    def spectral_scale(self, key, shape, dtype):
        # a precision τ ~ Gamma(α, rate α) per frequency, ω = sqrt(τ) z
        alpha = jnp.asarray(self.alpha, dtype)
        return jnp.sqrt(jax.random.gamma(key, alpha, shape, dtype) / alpha)


class _Pair(Kernel):
    """Two kernels combined entry by entry (``k1``, ``k2``: fields of the subclass)."""

    k1: Kernel
    k2: Kernel

    def check(self, d):
        self.k1.check(d)
        self.k2.check(d)


@flax.struct.dataclass
class Sum(_Pair):
    """``k1(x, x') + k2(x, x')``."""

    k1: Kernel
    k2: Kernel

    def gram(self, x1, x2):
        return self.k1.gram(x1, x2) + self.k2.gram(x1, x2)

    def gram_diag(self, x):
        return self.k1.gram_diag(x) + self.k2.gram_diag(x)

    def variance(self):
        return self.k1.variance() + self.k2.variance()


@flax.struct.dataclass
class Product(_Pair):
    """``k1(x, x') * k2(x, x')`` (PSD by the Schur product theorem)."""

    k1: Kernel
    k2: Kernel

    def gram(self, x1, x2):
        return self.k1.gram(x1, x2) * self.k2.gram(x1, x2)

    def gram_diag(self, x):
        return self.k1.gram_diag(x) * self.k2.gram_diag(x)

    def variance(self):
        return self.k1.variance() * self.k2.variance()


@flax.struct.dataclass
class FeatureMap(Kernel):
    """``kernel(fn(params, x), fn(params, x'))``: a kernel on a map of the inputs, e.g. the
    last hidden layer of a network (``params`` its weights, a pytree; ``fn`` static).

    Examples:
        >>> import jax.numpy as jnp
        >>> from levjax import kernels
        >>> k = kernels.FeatureMap(kernels.SquaredExponential(), lambda w, x: x @ w, jnp.eye(2))
        >>> x = jnp.array([[0.0, 0.0], [1.0, 0.0]])
        >>> bool(jnp.allclose(k(x, x), kernels.SquaredExponential()(x, x)))
        True
    """

    kernel: Kernel
    fn: Callable[..., Any] = flax.struct.field(pytree_node=False)
    params: Any = None

    def gram(self, x1, x2):
        return self.kernel.gram(self.fn(self.params, x1), self.fn(self.params, x2))

    def gram_diag(self, x):
        return self.kernel.gram_diag(self.fn(self.params, x))

    def variance(self):
        return self.kernel.variance()

    def __call__(self, x1, x2):
        x1, x2 = gram_inputs(x1, x2)
        z1, z2 = gram_inputs(self.fn(self.params, x1), self.fn(self.params, x2))
        self.kernel.check(z1.shape[1])
        return self.kernel.gram(z1, z2)


#: The stationary kernel families by name (what a JSON configuration, e.g. the
#: pipeline's ``Config.kernel``, names a kernel by).
STATIONARY_KERNELS: dict[str, type[Stationary]] = {
    "squared_exponential": SquaredExponential,
    "matern12": Matern12,
    "matern32": Matern32,
    "matern52": Matern52,
    "rational_quadratic": RationalQuadratic,
}
