r"""Track geometry in curvilinear (Frenet) coordinates.

A track is a centreline of piecewise-constant curvature :math:`\kappa(s)` (straights and
circular arcs) with three lanes of 3.5 m. A pose on the track is ``(s, d, ψ)``: arc length
along the centreline, signed lateral offset (positive to the left) and heading relative
to the centreline. Lane ``0`` is the right lane (``d = -3.5``), ``1`` the centre lane
(``d = 0``), ``2`` the left lane (``d = +3.5``); the road edges are at ``d = ±5.25``.

:func:`to_cartesian` maps ``(s, d, ψ)`` to ``(x, y, heading)`` exactly (arcs are
integrated in closed form), for plots and for checking the dynamics.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

import levjax.sim._trig as _trig
from levjax import _checks

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__ = [
    "LANE_WIDTH",
    "NUM_LANES",
    "Track",
    "centreline",
    "check_track",
    "curvature",
    "curved",
    "from_segments",
    "lane_centre",
    "lane_lines",
    "lane_of",
    "padded",
    "project",
    "straight",
    "to_cartesian",
]

NUM_LANES = 3
LANE_WIDTH = 3.5


@flax.struct.dataclass
class Track:
    """A track: segments of constant curvature, with their start poses precomputed.

    Built by :func:`from_segments` with float64 NumPy fields, so a track built before
    ``jax_enable_x64`` is switched on computes in float64 afterwards (and in float32
    without it): the dtype is decided where the track is used.

    Attributes:
        seg_start: ``(S,)`` arc length at which each segment starts (``seg_start[0] = 0``).
        seg_kappa: ``(S,)`` curvature of each segment (1/m, positive = turning left).
        seg_x, seg_y, seg_theta: ``(S,)`` Cartesian pose of the centreline at each start.
        length: total arc length (m).
        name: static label.
    """

    seg_start: jax.Array
    seg_kappa: jax.Array
    seg_x: jax.Array
    seg_y: jax.Array
    seg_theta: jax.Array
    length: jax.Array
    name: str = flax.struct.field(pytree_node=False, default="track")

    @property
    def num_lanes(self) -> int:
        return NUM_LANES

    @property
    def lane_width(self) -> float:
        return LANE_WIDTH

    @property
    def half_width(self) -> float:
        return 0.5 * NUM_LANES * LANE_WIDTH


def check_track(track, name: str = "track") -> Track:
    """``track`` itself if it is a :class:`Track`, else a ``ValueError`` naming ``name``."""
    if not isinstance(track, Track):
        raise ValueError(
            f"{name} must be a levjax.sim.Track (sim.straight, sim.curved or "
            f"sim.from_segments), got {type(track).__name__}"
        )
    return track


def _arc(delta, kappa):
    """Displacement of a unit-speed arc of length ``delta``, in the segment's start frame:
    ``(Δ sinc-like S, Δ C)`` with ``S = sin(a)/a``, ``C = (1 - cos a)/a``, ``a = κΔ``."""
    a = kappa * delta
    small = jnp.abs(a) < 1e-6
    a_safe = jnp.where(small, 1.0, a)
    sin, cos = _trig.sincos(a_safe)
    s_fac = jnp.where(small, 1.0 - a * a / 6.0, sin / a_safe)
    c_fac = jnp.where(small, a / 2.0, (1.0 - cos) / a_safe)
    return delta * s_fac, delta * c_fac


def from_segments(lengths: ArrayLike, curvatures: ArrayLike, name: str = "track") -> Track:
    """Build a :class:`Track` from segment lengths (m) and curvatures (1/m)."""
    try:
        lengths = np.asarray(lengths, np.float64)
        kappa = np.asarray(curvatures, np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"lengths and curvatures must be arrays of numbers ({err})") from None
    if lengths.ndim != 1 or lengths.shape != kappa.shape or lengths.size == 0:
        raise ValueError("lengths and curvatures must be non-empty 1-d arrays of equal size")
    if not np.all(np.isfinite(lengths)) or not np.all(np.isfinite(kappa)):
        raise ValueError(
            f"segment lengths and curvatures must be finite, got lengths {lengths.tolist()} "
            f"and curvatures {kappa.tolist()}"
        )
    if np.any(lengths <= 0):
        raise ValueError(f"segment lengths must be positive, got {lengths.tolist()}")
    r_min = 1.0 / max(np.abs(kappa).max(), 1e-12)
    if r_min < 2 * NUM_LANES * LANE_WIDTH:
        raise ValueError(f"curvature radius {r_min:.1f} m is too tight for a 3-lane road")
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    xs, ys, th = [0.0], [0.0], [0.0]
    for length, k in zip(lengths[:-1], kappa[:-1], strict=True):  # setup over segments
        ds, dc = (np.asarray(v) for v in _arc(length, k))
        xs.append(xs[-1] + np.cos(th[-1]) * ds - np.sin(th[-1]) * dc)
        ys.append(ys[-1] + np.sin(th[-1]) * ds + np.cos(th[-1]) * dc)
        th.append(th[-1] + k * length)
    # float64 NumPy leaves: the dtype is chosen where the track is used (JAX's default
    # float at that time, inside jit or jnp), not frozen when it is built
    return Track(
        starts,
        kappa,
        np.asarray(xs, np.float64),
        np.asarray(ys, np.float64),
        np.asarray(th, np.float64),
        np.asarray(lengths.sum(), np.float64),
        name,
    )


def straight(length: float = 1000.0) -> Track:
    """A straight 3-lane track of the given length (m, positive and finite)."""
    length = _checks.check_real("length", length, 0.0, lo_open=True)
    return from_segments([length], [0.0], name="straight")


def curved(length: float = 1000.0, radius: float = 150.0, lead_in: float = 100.0) -> Track:
    """S-curves: a straight lead-in, then arcs of alternating curvature ``±1/radius``,
    each turning one radian (``radius`` m long), up to ``length`` m in total.

    ``radius >= 100`` keeps 20 m/s drivable (lateral acceleration ≤ 4 m/s²); every
    argument must be a finite number.
    """
    length = _checks.check_real("length", length, 0.0, lo_open=True)
    lead_in = _checks.check_real("lead_in", lead_in, 0.0, lo_open=True)
    try:
        radius = _checks.check_real("radius", radius, 100.0)
    except ValueError as err:
        raise ValueError(f"{err} (radius >= 100 m keeps 20 m/s drivable)") from None
    if not lead_in < length:
        raise ValueError(
            f"length must be finite and longer than the straight lead-in ({lead_in} m), "
            f"got length {length}"
        )
    arcs = max(1, int(np.ceil((length - lead_in) / radius)))
    lengths = [lead_in] + [radius] * arcs
    lengths[-1] -= sum(lengths) - length
    kappa = [0.0] + [(1.0 if i % 2 == 0 else -1.0) / radius for i in range(arcs)]
    return from_segments(lengths, kappa, name="curved")


#: Segment slots of :func:`padded` tracks (the 1,000 m S-curves have 9 segments).
PADDED_SEGMENTS = 16


def padded(track: Track, segments: int | None = None) -> Track:
    """The same road with its segment arrays padded to ``segments`` slots (default
    :data:`PADDED_SEGMENTS`, or the next power of two for longer tracks; padding starts
    at ``+inf``, so no arc length ever falls in it) and the name ``"padded"``.

    Every track function gives the same values on it, bit for bit; what changes is the
    shape: a straight and a curved track padded alike share one compiled rollout
    (:func:`levjax.evaluate.evaluate` and :func:`levjax.data.collect_partitions` pad).
    """
    S = int(np.shape(check_track(track).seg_start)[0])
    if segments is None:
        segments = max(PADDED_SEGMENTS, 1 << (S - 1).bit_length())
    segments = _checks.check_count("segments", segments)
    if segments < S:
        raise ValueError(f"segments ({segments}) must be >= the track's {S} segments")

    def pad(a, value):
        a = np.asarray(a)
        return np.concatenate([a, np.full((segments - S,), value, a.dtype)])

    return Track(
        pad(track.seg_start, np.inf),
        pad(track.seg_kappa, 0.0),
        pad(track.seg_x, 0.0),
        pad(track.seg_y, 0.0),
        pad(track.seg_theta, 0.0),
        np.asarray(track.length),
        "padded",
    )


def _device(track: Track) -> Track:
    """The track's fields as JAX arrays of the default float (no-op under ``jit``)."""
    return jax.tree_util.tree_map(jnp.asarray, track)


def _segment(track: Track, s):
    idx = jnp.sum(s[..., None] >= track.seg_start, axis=-1) - 1
    return jnp.clip(idx, 0, track.seg_start.shape[0] - 1)


def curvature(track: Track, s: ArrayLike) -> Array:
    """Curvature ``κ(s)`` of the centreline (any shape of ``s``)."""
    track = _device(track)
    return track.seg_kappa[_segment(track, jnp.asarray(s))]


def centreline(track: Track, s: ArrayLike) -> tuple[Array, Array, Array]:
    """Cartesian pose ``(x, y, θ)`` of the centreline at arc length ``s``."""
    track = _device(track)
    s = jnp.asarray(s)
    i = _segment(track, s)
    start, k, th0 = track.seg_start[i], track.seg_kappa[i], track.seg_theta[i]
    x0, y0 = track.seg_x[i], track.seg_y[i]
    delta = s - start
    ds, dc = _arc(delta, k)
    sin, cos = _trig.sincos(th0)
    x = x0 + cos * ds - sin * dc
    y = y0 + sin * ds + cos * dc
    return x, y, th0 + k * delta


def to_cartesian(
    track: Track, s: ArrayLike, d: ArrayLike, psi: ArrayLike
) -> tuple[Array, Array, Array]:
    """Map Frenet ``(s, d, ψ)`` to Cartesian ``(x, y, heading)``."""
    x, y, th = centreline(track, s)
    sin, cos = _trig.sincos(th)
    return x - d * sin, y + d * cos, th + psi


def lane_centre(lane: ArrayLike) -> Array:
    """Lateral offset of a lane's centre (lane 0 = right, 1 = centre, 2 = left)."""
    return (jnp.asarray(lane) - (NUM_LANES - 1) / 2) * LANE_WIDTH


def lane_lines() -> tuple[tuple[float, float], tuple[float, ...]]:
    """Lateral offsets (m) of the road's lines: ``(edges, dividers)``, each a tuple from
    right to left (``(-5.25, 5.25)`` and ``(-1.75, 1.75)`` for 3 lanes of 3.5 m)."""
    half = NUM_LANES * LANE_WIDTH / 2
    edges = (-half, half)
    dividers = tuple(-half + LANE_WIDTH * k for k in range(1, NUM_LANES))
    return edges, dividers


def lane_of(d: ArrayLike) -> Array:
    """Index of the lane containing lateral offset ``d`` (clipped to the road)."""
    return jnp.clip(jnp.round(d / LANE_WIDTH + (NUM_LANES - 1) / 2), 0, NUM_LANES - 1).astype(
        jnp.int32
    )


def project(
    track: Track,
    x: ArrayLike,
    y: ArrayLike,
    heading: ArrayLike,
    *,
    near: ArrayLike | None = None,
) -> tuple[Array, Array, Array]:
    """Inverse of :func:`to_cartesian`: the Frenet pose ``(s, d, ψ)`` of a Cartesian pose.

    Closed form on every segment (a line or an arc); the segment whose arc-length
    parameter falls inside it and that is nearest wins (the first and last segments
    extend beyond the track's ends). Scalar inputs.

    ``near``: an arc length close to the pose's own (a rollout passes the previous step's
    ``s``): only the segment holding it and its neighbour across the nearer of its ends
    are tried, 2 closed forms instead of one per segment. The same result whenever the
    pose lies within half a segment's length of ``near`` (every segment is at least 100 m
    long; the ego moves 2 m a step); tests/test_sim.py checks it against the search over
    every segment.
    """
    track = _device(track)
    S = track.seg_start.shape[0]
    real = jnp.isfinite(track.seg_start)  # False on the padding of padded()
    num_real = jnp.sum(real)
    ends = jnp.concatenate([track.seg_start, track.length[None]])
    fields = jnp.stack(
        [track.seg_x, track.seg_y, track.seg_theta, track.seg_kappa, ends[1:] - ends[:-1]], 1
    )
    if near is None or S <= 2:
        cand = jnp.arange(S)
    else:  # near's segment, and its neighbour across the nearer of its two ends
        near = jnp.asarray(near)
        i = _segment(track, near)
        j = jnp.where(near - ends[i] < ends[i + 1] - near, i - 1, i + 1)
        cand = jnp.clip(jnp.stack([i, j]), 0, num_real - 1)
    x0, y0, th0, k, seg_len = jnp.moveaxis(fields[cand], -1, 0)  # one gather
    px, py = x - x0, y - y0
    ty, tx = _trig.sincos(th0)
    # straight segments
    u_line = px * tx + py * ty
    d_line = -px * ty + py * tx
    # arcs: centre at p0 + n / κ
    curved_ = jnp.abs(k) > 1e-12
    k_safe = jnp.where(curved_, k, 1.0)
    cx, cy = -ty / k_safe, tx / k_safe  # centre relative to p0
    qx, qy = px - cx, py - cy
    sg = jnp.sign(k_safe)
    phi = _trig.arctan2(qx * sg, -qy * sg)
    u_arc = _trig.wrap(phi - th0) / k_safe
    d_arc = sg * (1.0 / jnp.abs(k_safe) - _trig.hypot(qx, qy))
    u = jnp.where(curved_, u_arc, u_line)
    d = jnp.where(curved_, d_arc, d_line)
    lo = jnp.where(cand == 0, -jnp.inf, jnp.where(real[cand], -1e-6, jnp.inf))
    hi = jnp.where(cand == num_real - 1, jnp.inf, seg_len + 1e-6)
    inside = (u >= lo) & (u <= hi)
    best = jnp.argmin(jnp.where(inside, jnp.abs(d), jnp.inf))
    s = track.seg_start[cand[best]] + u[best]
    psi = _trig.wrap(heading - (th0[best] + k[best] * u[best]))
    return s, d[best], psi
