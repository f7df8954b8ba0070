r"""Random Fourier features of a stationary kernel and the leveraged feature map.

With frequencies :math:`\omega_j \sim N(0, I_d)` (``j = 1 .. D/2``),

.. math::  \phi(x) = g \sqrt{2/D}\,[\cos(\Omega^\top x / l),\ \sin(\Omega^\top x / l)]
           \in \mathbb{R}^D,\qquad \mathbb{E}[\phi(x)^\top \phi(x')] = k_{SE}(x, x'),

and the leveraged kernel :math:`k_{SE}(x, x')\,u(\gamma)^\top u(\gamma')` has the feature map
:math:`\psi(x, \gamma) = u(\gamma) \otimes \phi(x) \in \mathbb{R}^{2D}`: the leveraged GP
becomes Bayesian linear regression with weights :math:`w \sim N(0, I_{2D})`.

``orthogonal=True`` (default) draws the frequencies in blocks of ``d`` orthogonal
directions with chi-distributed norms (orthogonal random features, Yu et al., NeurIPS
2016): the same kernel in expectation, lower variance at the same ``D``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks
from levjax.kernels import SquaredExponential, Stationary

if TYPE_CHECKING:
    from jax.typing import ArrayLike, DTypeLike

__all__ = [
    "MAX_NUM_FEATURES",
    "RandomFeatures",
    "feature_map",
    "frequencies",
    "stationary_kernel",
]

#: The most random features :meth:`RandomFeatures.checked` takes: the posterior holds
#: ``(2D, 2D)`` matrices, 137 GB each in float64 at this ``D``; larger is refused before
#: anything is allocated.
MAX_NUM_FEATURES = 65_536


@flax.struct.dataclass
class RandomFeatures:
    """The random-feature approximation of the leveraged GP: how to draw and use it.

    Attributes:
        key: PRNG key of the frequencies (``jax.random.key(seed)``).
        num_features: ``D``, the number of features of the SE kernel (even); the
            leveraged model has ``2D`` weights.
        orthogonal: draw orthogonal random features (lower variance) instead of i.i.d.
            Gaussian frequencies.
        chunk_points: points per chunk of the streamed passes over the data (memory
            ``O(chunk_points * D)`` instead of ``O(n D)``).

    Examples:
        >>> import jax
        >>> from levjax.approx import RandomFeatures
        >>> rf = RandomFeatures(jax.random.key(0), num_features=64)
        >>> rf.num_features, rf.orthogonal
        (64, True)
    """

    key: jax.Array
    num_features: int = flax.struct.field(pytree_node=False, default=1000)
    orthogonal: bool = flax.struct.field(pytree_node=False, default=True)
    chunk_points: int = flax.struct.field(pytree_node=False, default=8192)

    def checked(self) -> RandomFeatures:
        """Raise ``ValueError`` naming the field when an option is out of range:
        ``num_features`` an even integer from 2 to :data:`MAX_NUM_FEATURES`,
        ``chunk_points`` an integer >= 1 (bools and floats refused), ``orthogonal`` a bool,
        ``key`` one PRNG key (not a batch)."""
        D = _checks.check_count(
            "num_features", self.num_features, minimum=2, maximum=MAX_NUM_FEATURES
        )
        if D % 2:
            raise ValueError(f"num_features must be an even int >= 2, got {self.num_features}")
        _checks.check_count("chunk_points", self.chunk_points)
        if not isinstance(self.orthogonal, bool | np.bool_):
            raise ValueError(f"orthogonal must be True or False, got {self.orthogonal!r:.40}")
        if not isinstance(self.key, jax.Array):
            raise ValueError(
                f"key must be a jax PRNG key (jax.random.key(seed)), got {type(self.key)}"
            )
        _checks.check_key("key", self.key)
        return self


def frequencies(
    approx: RandomFeatures, d: int, dtype: DTypeLike | None = None, *, kernel: Any = None
) -> jax.Array:
    """The ``(d, D/2)`` unit-lengthscale frequencies of ``approx`` for ``d``-dim inputs,
    drawn from the spectral density of ``kernel`` (a :class:`levjax.kernels.Stationary`
    value; default the squared exponential's, :math:`N(0, I)`): each Gaussian frequency
    times the kernel's :meth:`~levjax.kernels.Stationary.spectral_scale`.

    Examples:
        >>> import jax
        >>> from levjax import kernels
        >>> from levjax.approx import RandomFeatures, frequencies
        >>> rf = RandomFeatures(jax.random.key(0), num_features=10)
        >>> frequencies(rf, 3).shape, frequencies(rf, 3, kernel=kernels.Matern32()).shape
        ((3, 5), (3, 5))
    """
    approx.checked()
    d = _checks.check_count("d", d)
    dtype = dtype or jnp.result_type(float)
    omega = _gaussian_frequencies(approx, d, dtype)
    if kernel is None:
        return omega
    kernel = stationary_kernel(kernel)
    if isinstance(kernel, SquaredExponential):
        return omega
    key = jax.random.fold_in(approx.key, 1)  # independent of the Gaussian draws
    return omega * kernel.spectral_scale(key, (omega.shape[1],), dtype)


def stationary_kernel(params: Any) -> Stationary:
    """The stationary kernel random features approximate: ``params.kernel`` of a
    :class:`levjax.gp.GPParams`, or ``params`` itself (``ValueError`` for any other)."""
    kernel = getattr(params, "kernel", params)
    if not isinstance(kernel, Stationary):
        raise ValueError(
            "random features need a stationary levjax.kernels kernel (they sample its "
            f"spectral density), got {type(kernel).__name__}"
        )
    return kernel


def _gaussian_frequencies(approx, d, dtype):
    half = int(approx.num_features) // 2
    if not approx.orthogonal:
        return jax.random.normal(approx.key, (d, half), dtype)
    blocks = -(-half // d)
    k_dir, k_norm = jax.random.split(approx.key)
    gauss = jax.random.normal(k_dir, (blocks, d, d), dtype)
    q, r = jnp.linalg.qr(gauss)
    q = q * jnp.sign(jnp.diagonal(r, axis1=1, axis2=2))[:, None, :]  # Haar-distributed
    norms = jnp.linalg.norm(jax.random.normal(k_norm, (blocks, d, d), dtype), axis=1)
    omega = q * norms[:, None, :]  # columns: orthogonal directions, chi_d lengths
    return jnp.moveaxis(omega, 0, 1).reshape(d, blocks * d)[:, :half]


def feature_map(params: Any, omega: ArrayLike, x: ArrayLike) -> jax.Array:
    r"""``(n, D)`` features :math:`\phi(x)` of a stationary kernel with ``params``'
    amplitude and lengthscale (scalar or per dimension; ``params`` a :class:`GPParams` or
    a :class:`levjax.kernels.Stationary` value); ``omega`` from :func:`frequencies`, drawn
    for that kernel.

    Examples:
        The feature inner product approximates the SE kernel:

        >>> import jax, jax.numpy as jnp
        >>> from levjax import gp, kernels
        >>> from levjax.approx import RandomFeatures, feature_map, frequencies
        >>> params = gp.GPParams.create(1.0, 1.0, 0.1)
        >>> x = jnp.array([[0.0, 0.0], [0.5, -0.3]])
        >>> om = frequencies(RandomFeatures(jax.random.key(1), num_features=4000), 2)
        >>> phi = feature_map(params, om, x)
        >>> k = kernels.se_kernel(x, x, 1.0, 1.0)
        >>> bool(jnp.abs(phi @ phi.T - k).max() < 0.05)
        True
    """
    x, omega = jnp.asarray(x), jnp.asarray(omega)
    if x.ndim != 2 or omega.ndim != 2 or x.shape[1] != omega.shape[0]:
        raise ValueError(
            f"x must be (n, d) and omega (d, D/2) with the same d, got shapes "
            f"{tuple(x.shape)} and {tuple(omega.shape)}"
        )
    kernel = stationary_kernel(params)
    dtype = x.dtype
    z = (x / jnp.asarray(kernel.lengthscale, dtype)) @ omega.astype(dtype)
    scale = jnp.asarray(kernel.amplitude, dtype) * jnp.sqrt(2.0 / (2 * omega.shape[1]))
    return scale.astype(dtype) * jnp.concatenate([jnp.cos(z), jnp.sin(z)], axis=-1)
