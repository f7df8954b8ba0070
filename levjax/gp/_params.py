"""Hyperparameters, results, jitter and input checks of the leveraged GP."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, ClassVar, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks
from levjax.kernels import Kernel, SquaredExponential, Stationary

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike, DTypeLike

__all__: list[str] = []


class NotPositiveDefiniteError(ValueError):
    """The noisy Gram matrix could not be Cholesky-factorised even with jitter."""


def _stationary(kernel: Kernel, name: str) -> Stationary:
    """``kernel``, which must be stationary to have the field ``name``."""
    if not isinstance(kernel, Stationary):
        raise ValueError(
            f"params.{name} is a stationary kernel's; params.kernel is a "
            f"{type(kernel).__name__} (read its own fields)"
        )
    return kernel


@dataclasses.dataclass(frozen=True, init=False)
class GPParams:
    """Hyperparameters of the (leveraged) GP: a base kernel value and the noise level.

    ``GPParams(amplitude, lengthscale, noise)`` is the paper's squared-exponential GP
    (``kernel=SquaredExponential(amplitude, lengthscale)``); ``GPParams(kernel=k,
    noise=s)`` takes any :class:`levjax.kernels.Kernel` value (a Matérn kernel, one
    lengthscale per dimension, a sum or product, a kernel over a feature map, a kernel
    of one's own). The leveraged kernel multiplies it by the leverage factor.

    Attributes:
        kernel: the base kernel value (a pytree: its fields are hyperparameters).
        noise: ``σ_w`` — the observation noise *standard deviation*; scalar.
        amplitude, lengthscale: the kernel's, for a stationary kernel (read-only
            properties; ``replace(amplitude=..., lengthscale=...)`` replaces them in
            the kernel).

    Examples:
        >>> from levjax import gp, kernels
        >>> p = gp.GPParams(amplitude=1.0, lengthscale=2.0, noise=0.1)
        >>> type(p.kernel).__name__, float(p.lengthscale)
        ('SquaredExponential', 2.0)
        >>> m = gp.GPParams(kernel=kernels.Matern32(amplitude=1.0, lengthscale=2.0), noise=0.1)
        >>> type(m.replace(lengthscale=3.0).kernel).__name__
        'Matern32'
    """

    kernel: Kernel
    noise: jax.Array
    #: the fields of policy files written before GPParams held a kernel value
    legacy_fields: ClassVar[tuple[tuple[str, ...], ...]] = (("amplitude", "lengthscale", "noise"),)

    def __init__(self, amplitude=None, lengthscale=None, noise=None, *, kernel=None):
        # the pytree machinery rebuilds a GPParams as GPParams(kernel=..., noise=...)
        # with whatever leaves a transformation carries: nothing is converted here
        if kernel is None:
            missing = [
                k
                for k, v in (
                    ("amplitude", amplitude),
                    ("lengthscale", lengthscale),
                    ("noise", noise),
                )
                if v is None
            ]
            if missing:
                raise TypeError(f"GPParams() is missing {missing} (or pass kernel= and noise=)")
            kernel = SquaredExponential(amplitude, lengthscale)
        elif amplitude is not None or lengthscale is not None:
            raise ValueError(
                "GPParams takes a kernel= or an amplitude and lengthscale (the squared "
                "exponential's), not both: put them in the kernel"
            )
        object.__setattr__(self, "kernel", kernel)
        object.__setattr__(self, "noise", noise)

    @property
    def amplitude(self):
        return _stationary(self.kernel, "amplitude").amplitude

    @property
    def lengthscale(self):
        return _stationary(self.kernel, "lengthscale").lengthscale

    def replace(self, **updates) -> GPParams:
        """A copy with fields replaced; ``amplitude=`` and ``lengthscale=`` replace the
        (stationary) kernel's."""
        inner = {k: updates.pop(k) for k in ("amplitude", "lengthscale") if k in updates}
        kernel = updates.pop("kernel", self.kernel)
        if inner:
            kernel = _stationary(kernel, next(iter(inner))).replace(**inner)
        unknown = set(updates) - {"noise"}
        if unknown:
            raise ValueError(f"GPParams has no field {sorted(unknown)[0]!r}")
        return GPParams(kernel=kernel, noise=updates.get("noise", self.noise))

    @classmethod
    def create(
        cls, amplitude=1.0, lengthscale=1.0, noise=0.1, dtype=None, *, kernel=None
    ) -> GPParams:
        """Build params from Python numbers or arrays (``dtype`` defaults to JAX's float):
        a squared exponential of ``amplitude`` and ``lengthscale``, or ``kernel`` (a
        kernel value, its leaves converted to ``dtype``) with ``noise``."""
        dtype = dtype or jnp.result_type(float)
        fields = {"noise": noise}
        if kernel is None:
            fields.update(amplitude=amplitude, lengthscale=lengthscale)
        elif not isinstance(kernel, Kernel):
            raise ValueError(f"kernel must be a levjax.kernels.Kernel, got {type(kernel).__name__}")
        for name, value in fields.items():
            if _checks.is_concrete(value) and np.asarray(value).dtype.kind not in "iuf":
                raise ValueError(f"{name} must be a positive number, got {value!r:.60}")
        arrays = {k: jnp.asarray(v, dtype) for k, v in fields.items()}
        if kernel is None:
            return cls(**arrays)
        return cls(kernel=kernel, noise=arrays["noise"]).astype(dtype)

    def to_unconstrained(self) -> GPParams:
        """Log-space copy: every leaf unconstrained on the real line (for optimisers;
        every leaf of the kernel must be a positive hyperparameter)."""
        return jax.tree_util.tree_map(jnp.log, self)

    @classmethod
    def from_unconstrained(cls, raw: GPParams) -> GPParams:
        """Inverse of :meth:`to_unconstrained`."""
        return jax.tree_util.tree_map(jnp.exp, raw)

    def astype(self, dtype: DTypeLike) -> GPParams:
        return jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype), self)


jax.tree_util.register_dataclass(GPParams, data_fields=["kernel", "noise"], meta_fields=[])


@flax.struct.dataclass
class GPPosterior:
    """What prediction needs: the training data, the Cholesky factor and the weights.

    Attributes:
        params: the hyperparameters.
        x: ``(n, d)`` training inputs.
        gamma: ``(n,)`` training leverages.
        chol: ``(n, n)`` lower Cholesky factor of the noisy leveraged Gram matrix.
        alpha: ``(n, p)`` weights ``(K + σ²I)⁻¹ y``.
        ok: scalar bool, False when the factorisation failed (see the module docs).
        vector_output: static; True when ``y`` was given as ``(n,)`` (predictions then
            have shape ``(n*,)``).
    """

    params: GPParams
    x: jax.Array
    gamma: jax.Array
    chol: jax.Array
    alpha: jax.Array
    ok: jax.Array
    vector_output: bool = flax.struct.field(pytree_node=False, default=False)


class FitResult(NamedTuple):
    """Result of :func:`fit_hyperparameters`.

    Attributes:
        params: the fitted :class:`GPParams`.
        lml_history: ``(steps + 1,)`` LML at the init and after every step.
    """

    params: GPParams
    lml_history: jax.Array


def default_jitter(dtype: DTypeLike) -> float:
    """Relative diagonal jitter ``ε`` (added as ``ε g²``): 1e-10 for float64, 1e-6 otherwise."""
    return 1e-10 if jnp.dtype(dtype) == jnp.float64 else 1e-6


# --------------------------------------------------------------------------------------
# Validation and preparation
# --------------------------------------------------------------------------------------


def check_params(params: GPParams, d: int | None = None) -> None:
    """Validate hyperparameter shapes (always) and values (when concrete): the noise, and
    the kernel's own fields (a stationary kernel's amplitude and lengthscale by the names
    ``params.amplitude`` and ``params.lengthscale``): real, finite, positive numbers."""
    if not isinstance(params, GPParams):
        raise ValueError(f"params must be a GPParams, got {type(params).__name__}")
    if not isinstance(params.kernel, Kernel):
        raise ValueError(
            f"params.kernel must be a levjax.kernels.Kernel, got {type(params.kernel).__name__}"
        )
    named = {"noise": params.noise}
    if isinstance(params.kernel, Stationary):
        named = {"amplitude": params.amplitude, **named, "lengthscale": params.lengthscale}
    for name in ("amplitude", "noise"):
        if name in named and jnp.ndim(named[name]) != 0:
            raise ValueError(f"params.{name} must be a scalar, got shape {jnp.shape(named[name])}")
    if "lengthscale" in named:
        ls_shape = jnp.shape(params.lengthscale)
        if len(ls_shape) > 1 or (len(ls_shape) == 1 and d is not None and ls_shape[0] != d):
            raise ValueError(
                f"params.lengthscale must be a scalar or have shape ({d},), got shape {ls_shape}"
            )
    for name, value in named.items():
        if _checks.is_concrete(value) and np.asarray(value).dtype.kind not in "iuf":
            raise ValueError(f"params.{name} must be positive and finite, got {value!r:.60}")
        _checks.check_positive(f"params.{name}", value)
    if d is not None:
        params.kernel.check(d)


def prepare(params, x, y=None, gamma=None):
    """Validate and convert the GP inputs to one floating dtype
    (:func:`levjax._checks.training_data`, plus the hyperparameters' shapes).

    Returns ``(params, x (n, d), y2 (n, p) or None, gamma (n,), vector_output)``;
    ``gamma`` defaults to ones.
    """
    x, y, gamma, vector_output = _checks.training_data(x, y, gamma, vectors=True)
    check_params(params, x.shape[1])
    if gamma is None:
        gamma = jnp.ones((x.shape[0],), x.dtype)
    return params.astype(x.dtype), x, y, gamma, vector_output


def resolve_jitter(jitter: float | None, dtype: DTypeLike) -> float:
    """``jitter`` as a float, or :func:`default_jitter` of ``dtype`` when it is ``None``.

    Refused (``ValueError``): anything but a finite number ``>= 0`` (a bool, a string,
    NaN, inf or a negative jitter, which would otherwise surface as a matrix that is
    "not positive definite"), and a traced one (it is a compile-time constant)."""
    if jitter is None:
        return default_jitter(dtype)
    if isinstance(jitter, bool | np.bool_) or not _checks.is_concrete(jitter):
        raise ValueError(
            f"jitter must be a finite number >= 0 (a Python float), got {jitter!r:.60}"
        )
    return _checks.check_real("jitter", jitter, 0.0)


def noise_variance(params: GPParams, jitter: float | None) -> Array:
    """The diagonal every noisy Gram matrix adds: ``σ² + ε v`` (``ε`` the relative jitter,
    ``v`` the kernel's :meth:`~levjax.kernels.Kernel.variance`, ``g²`` for a stationary
    kernel)."""
    return params.noise**2 + jitter * params.kernel.variance()


def raise_if_failed(ok: ArrayLike, what: str) -> None:
    """Raise :class:`NotPositiveDefiniteError` naming ``what`` if a concrete ``ok`` flag
    (a factorisation's success, e.g. ``GPPosterior.ok`` of a jitted posterior) is False;
    a traced flag passes (no error can be raised under ``jit``).

    Examples:
        >>> import jax.numpy as jnp
        >>> from levjax import gp
        >>> gp.raise_if_failed(jnp.array(True), "my posterior")
        >>> gp.raise_if_failed(jnp.array(False), "my posterior")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        levjax.gp._params.NotPositiveDefiniteError: my posterior: the noisy Gram matrix ...
    """
    if _checks.is_concrete(ok) and not bool(np.all(np.asarray(ok))):
        raise NotPositiveDefiniteError(
            f"{what}: the noisy Gram matrix is not numerically positive definite even with "
            "jitter; increase params.noise or pass a larger jitter="
        )
