"""The simulator's trigonometry: XLA's functions in float64, polynomials in float32.

XLA's CPU ``sin``, ``cos`` and ``arctan2`` are not vectorised (5-7 ns and 14-19 ns per
float32 element, against 0.7-2 ns for these polynomials), and a rollout step needs about
30 of them per ego. In float32 these functions use Cody-Waite argument reduction and the
single-precision minimax polynomials of Cephes (``sinf``, ``cosf``, ``atanf``): within
8e-8 (sin, cos) and 3e-7 (arctan2) of the exact value for the angles a simulator sees
(``|x| < 10⁴``), not bit-identical to XLA's. In float64 they are XLA's own, so float64
rollouts (the pipeline's) are unchanged to the bit.

Where the rollout step turns the policy's heading vector into an angle it keeps XLA's
``arctan2``: with a polynomial there, XLA fuses the whole cheap chain of the step into each
of its consumers and recomputes it in every one, and the step ran at half the speed
(measured; docs/changelog.md, "Simulator").
tests/test_sim.py checks the functions and the rollouts built on them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__ = ["arctan2", "heading_angle", "hypot", "sincos", "wrap"]

# π/2 in three parts whose products with a small integer are exact in float32
_PIO2 = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)
_TWO_OVER_PI = 0.6366197723675814


def _fast(x) -> bool:
    return jnp.result_type(x) == jnp.float32


def _sincos32(x):
    k = jnp.round(x * _TWO_OVER_PI)
    r = ((x - k * _PIO2[0]) - k * _PIO2[1]) - k * _PIO2[2]  # r in [-π/4, π/4]
    z = r * r
    s = ((-1.9515295891e-4 * z + 8.3321608736e-3) * z - 1.6666654611e-1) * z * r + r
    c = ((2.443315711809948e-5 * z - 1.388731625493765e-3) * z + 4.166664568298827e-2) * z * z
    c = c - 0.5 * z + 1.0
    q = k.astype(jnp.int32) & 3
    sin = jnp.where(q == 0, s, jnp.where(q == 1, c, jnp.where(q == 2, -s, -c)))
    cos = jnp.where(q == 0, c, jnp.where(q == 1, -s, jnp.where(q == 2, -c, s)))
    return sin, cos


def sincos(x: ArrayLike) -> tuple[Array, Array]:
    """``(sin x, cos x)``."""
    x = jnp.asarray(x)
    if _fast(x):
        return _sincos32(x)
    return jnp.sin(x), jnp.cos(x)


def _atan_poly(u):
    """Cephes ``atanf``'s polynomial: ``atan u`` for ``|u| <= tan(π/8)``."""
    z = u * u
    p = ((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1
    return p * z * u + u


def arctan2(y: ArrayLike, x: ArrayLike) -> Array:
    """``arctan2(y, x)`` in ``[-π, π]`` (``0`` at the origin, as NumPy)."""
    y, x = jnp.asarray(y), jnp.asarray(x)
    if not _fast(y + x):
        return jnp.arctan2(y, x)
    ax, ay = jnp.abs(x), jnp.abs(y)
    hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    t = lo / jnp.where(hi == 0, 1.0, hi)  # in [0, 1]
    mid = t > 0.4142135623730950  # tan(π/8): reduce by π/4
    u = jnp.where(mid, (t - 1.0) / (t + 1.0), t)
    a = _atan_poly(u) + jnp.where(mid, np.float32(np.pi / 4), np.float32(0.0))
    a = jnp.where(ay > ax, np.float32(np.pi / 2) - a, a)
    a = jnp.where(x < 0, np.float32(np.pi) - a, a)
    return jnp.where(jnp.signbit(y), -a, a)


_TWO_PI = (6.28125, 1.935307179586476925e-3)  # 2π = hi + lo, hi exact times small ints


def wrap(a: ArrayLike) -> Array:
    """The angle ``a`` wrapped into ``[-π, π]`` (``arctan2(sin a, cos a)``; in float32 up
    to the rounding of ``a / 2π``: about ``2e-7 |a|`` beyond ``±π``)."""
    a = jnp.asarray(a)
    if not _fast(a):
        return jnp.arctan2(jnp.sin(a), jnp.cos(a))
    k = jnp.round(a * np.float32(1.0 / (2.0 * np.pi)))
    return (a - k * _TWO_PI[0]) - k * _TWO_PI[1]


def hypot(x: ArrayLike, y: ArrayLike) -> Array:
    """``sqrt(x² + y²)`` (float32: without XLA's overflow-safe scaling, which a pose on a
    track never needs)."""
    x, y = jnp.asarray(x), jnp.asarray(y)
    if _fast(x + y):
        return jnp.sqrt(x * x + y * y)
    return jnp.hypot(x, y)


def heading_angle(theta: ArrayLike) -> Array:
    """The heading ``theta`` as the controller reads it from the unit vector
    ``(cos θ, sin θ)``: in float64 through that vector and XLA's ``arctan2`` (bit for bit
    what a rollout computed before it passed angles), in float32 ``theta`` itself (the
    controller wraps the heading error, so the round trip changes nothing but round-off)."""
    theta = jnp.asarray(theta)
    if _fast(theta):
        return theta
    return jnp.arctan2(jnp.sin(theta), jnp.cos(theta))
