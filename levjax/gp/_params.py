"""Hyperparameters, results, jitter and input checks of the leveraged GP."""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike, DTypeLike

__all__: list[str] = []


class NotPositiveDefiniteError(ValueError):
    """The noisy Gram matrix could not be Cholesky-factorised even with jitter."""


@flax.struct.dataclass
class GPParams:
    """Hyperparameters of the (leveraged) SE-kernel GP.

    Attributes:
        amplitude: ``g`` — the kernel's standard deviation, ``k(x, x) = g**2``; scalar.
        lengthscale: ``l`` — scalar, or ``(d,)`` for one lengthscale per input dimension.
        noise: ``σ_w`` — the observation noise *standard deviation*; scalar.
    """

    amplitude: jax.Array
    lengthscale: jax.Array
    noise: jax.Array

    @classmethod
    def create(cls, amplitude=1.0, lengthscale=1.0, noise=0.1, dtype=None) -> GPParams:
        """Build params from Python numbers or arrays (``dtype`` defaults to JAX's float)."""
        dtype = dtype or jnp.result_type(float)
        fields = {"amplitude": amplitude, "lengthscale": lengthscale, "noise": noise}
        for name, value in fields.items():
            if _checks.is_concrete(value) and np.asarray(value).dtype.kind not in "iuf":
                raise ValueError(f"{name} must be a positive number, got {value!r:.60}")
        return cls(**{k: jnp.asarray(v, dtype) for k, v in fields.items()})

    def to_unconstrained(self) -> GPParams:
        """Log-space copy: every field unconstrained on the real line (for optimisers)."""
        return jax.tree_util.tree_map(jnp.log, self)

    @classmethod
    def from_unconstrained(cls, raw: GPParams) -> GPParams:
        """Inverse of :meth:`to_unconstrained`."""
        return jax.tree_util.tree_map(jnp.exp, raw)

    def astype(self, dtype: DTypeLike) -> GPParams:
        return jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype), self)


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
    """Validate hyperparameter shapes (always) and values (when concrete): every field a
    real, finite, positive number (bools and strings refused)."""
    if not isinstance(params, GPParams):
        raise ValueError(f"params must be a GPParams, got {type(params).__name__}")
    for name in ("amplitude", "noise"):
        if jnp.ndim(getattr(params, name)) != 0:
            raise ValueError(
                f"params.{name} must be a scalar, got shape {jnp.shape(getattr(params, name))}"
            )
    ls_shape = jnp.shape(params.lengthscale)
    if len(ls_shape) > 1 or (len(ls_shape) == 1 and d is not None and ls_shape[0] != d):
        raise ValueError(
            f"params.lengthscale must be a scalar or have shape ({d},), got shape {ls_shape}"
        )
    for name in ("amplitude", "lengthscale", "noise"):
        value = getattr(params, name)
        if _checks.is_concrete(value) and np.asarray(value).dtype.kind not in "iuf":
            raise ValueError(f"params.{name} must be positive and finite, got {value!r:.60}")
        _checks.check_positive(f"params.{name}", value)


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
    """The diagonal every noisy Gram matrix adds: ``σ² + ε g²`` (``ε`` the relative jitter)."""
    return params.noise**2 + jitter * params.amplitude**2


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
