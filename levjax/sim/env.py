r"""The track-driving environment: state, features, dynamics, collisions, rollouts.

gymnax style: :class:`SimParams` and :class:`Scenario` are pytrees of (traceable) numbers,
the track is a pytree too, and every function is pure, so ``vmap`` batches scenarios,
keys and policy parameters alike. A rollout is a ``lax.scan`` over time steps.

Dynamics (exact unicycle in Frenet coordinates, docs/design.md):

.. math::

    \dot s = \frac{v \cos\psi}{1 - \kappa(s) d}, \qquad \dot d = v \sin\psi,
    \qquad \dot\psi = \omega - \kappa(s)\,\dot s

integrated exactly: over a control period the ego drives a circular arc at constant
speed ``v`` and angular velocity ``ω`` (closed form in Cartesian coordinates), and the
end pose is projected back onto the track. The
low-level controller turns the policy's desired heading :math:`\theta_{dev}` (relative to
the lane) into :math:`\omega = \kappa v + k_\psi (\theta_{dev} - \psi)`, clipped to
``±max_omega`` (a curvature feed-forward plus heading feedback).

Collisions: the ego's box (its 4.9 m x 2.5 m rectangle, bounded in Frenet coordinates
using its heading) overlaps a car's box. Off-road: the ego's centre leaves the road
(``|d| > 5.25``). Either one ends the episode: the ego stops there and the remaining steps
are inactive (``Trajectory.active`` is False). Reaching the end of the track also ends it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

import levjax.sim._trig as _trig
from levjax import _checks
from levjax.sim._stations import half_extents, perception
from levjax.sim._types import DEFAULT_PARAMS, Scenario, SimParams, State, Trajectory
from levjax.sim.feature_sets import (
    FEATURE_CONVENTIONS,
    FEATURE_NAMES,
    FEATURE_SETS,
    feature_dim,
    feature_vector,
)
from levjax.sim.track import (
    LANE_WIDTH,
    NUM_LANES,
    Track,
    curvature,
    lane_centre,
    lane_of,
    project,
    to_cartesian,
)

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike, DTypeLike

__all__ = [
    "DEFAULT_PARAMS",
    "FEATURE_CONVENTIONS",
    "FEATURE_NAMES",
    "FEATURE_SETS",
    "Scenario",
    "SimParams",
    "State",
    "Trajectory",
    "car_box",
    "check_action",
    "check_params",
    "collides",
    "controller",
    "feature_dim",
    "features",
    "integrate",
    "is_off_road",
    "num_steps",
    "reset",
    "step",
]


def check_params(params: SimParams, name: str = "sim_params") -> SimParams:
    """Raise a ``ValueError`` naming the field unless ``params`` is a :class:`SimParams`
    whose (concrete) fields are all finite and positive; traced fields pass unchecked."""
    if not isinstance(params, SimParams):
        raise ValueError(f"{name} must be a levjax.sim.SimParams, got {type(params).__name__}")
    for field in ("speed", "dt", "heading_gain", "max_omega", "sensor_range", "car_length"):
        _checks.check_values(f"{name}.{field}", getattr(params, field), 0.0, lo_open=True)
    _checks.check_values(f"{name}.car_width", params.car_width, 0.0, lo_open=True)
    return params


def check_action(action, who: str = "action") -> jax.Array:
    """``action`` as a real ``(2,)`` array ``(cos θ, sin θ)`` (the shape is checked always,
    also under tracing; NaN or inf only when concrete); a ``ValueError`` naming ``who``
    and the shape it got otherwise."""
    try:
        a = jnp.asarray(action)
    except TypeError:
        raise ValueError(
            f"{who} must be the heading (cos θ, sin θ), an array of shape (2,), "
            f"got {type(action).__name__}"
        ) from None
    if a.shape != (2,) or a.dtype.kind not in "iuf":
        raise ValueError(
            f"{who} must be the heading (cos θ, sin θ), a real array of shape (2,), "
            f"got {a.dtype} of shape {a.shape}"
        )
    _checks.check_values(who, a)
    return a


def num_steps(track: Track, params: SimParams = DEFAULT_PARAMS) -> int:
    """Episode length (static): enough steps to drive the whole track (``params`` checked:
    every field finite and positive)."""
    check_params(params)
    return int(float(track.length) / (params.speed * params.dt)) + 1


def reset(scenario: Scenario, dtype: DTypeLike = jnp.float32) -> State:
    """The ego at the start of the track: in its start lane, ``start_d`` off its centre,
    at heading ``start_psi`` relative to it (``dtype``: a floating dtype)."""
    if not jnp.issubdtype(jnp.dtype(dtype), jnp.floating):
        raise ValueError(f"dtype must be a floating dtype, got {jnp.dtype(dtype)}")
    z = jnp.zeros((), dtype)
    f = jnp.zeros((), bool)
    d = lane_centre(scenario.start_lane).astype(dtype) + jnp.asarray(scenario.start_d, dtype)
    return State(z, d, jnp.asarray(scenario.start_psi, dtype), f, f, f)


def features(
    state: State, scenario: Scenario, params: SimParams = DEFAULT_PARAMS, features: str = "front"
) -> Array:
    """Policy inputs, relative to the ego's current lane (conventions: docs/design.md):
    the registered feature set ``features`` (:mod:`levjax.sim.feature_sets`) of the ego's
    :class:`~levjax.sim.feature_sets.Perception`.

    ``"front"`` (4-d): ``(d_L^F, d_C^F, d_R^F, d_dev)`` — the free distance to the nearest car
    ahead in the left / current / right lane (bumper to bumper, capped at the sensor
    range; 0 where that lane does not exist), and the signed deviation from the lane
    centre. ``"front_back"`` (7-d) adds ``(d_L^B, d_C^B, d_R^B)`` behind.
    """
    feature_dim(features)
    lane = lane_of(state.d)
    dev = state.d - lane_centre(lane)
    rel = scenario.car_lane[None, :] - (lane + jnp.array([1, 0, -1]))[:, None]  # (3, C)
    in_lane = (rel == 0) & scenario.car_valid[None, :]
    gap = scenario.car_s - state.s  # centre to centre, (C,)
    rng = jnp.asarray(params.sensor_range, state.d.dtype)
    ahead = jnp.where(in_lane & (gap > 0), gap - params.car_length, jnp.inf)
    front = jnp.clip(jnp.min(ahead, axis=1, initial=jnp.inf), 0.0, rng)  # no car: range
    exists = (lane + jnp.array([1, 0, -1]) >= 0) & (lane + jnp.array([1, 0, -1]) < NUM_LANES)
    front = jnp.where(exists, front, 0.0)
    behind = jnp.where(in_lane & (gap <= 0), -gap - params.car_length, jnp.inf)
    back = jnp.where(exists, jnp.clip(jnp.min(behind, axis=1, initial=jnp.inf), 0.0, rng), 0.0)
    return feature_vector(
        features, perception(front, back, dev, state, lane, scenario, params, features)
    )


def collides(state: State, scenario: Scenario, params: SimParams = DEFAULT_PARAMS) -> Array:
    """Whether the ego's box overlaps any valid car's box."""
    ext_s, ext_d = half_extents(state.psi, params)
    ds = jnp.abs(scenario.car_s - state.s)
    dd = jnp.abs(lane_centre(scenario.car_lane) - state.d)
    hit = (ds < ext_s + 0.5 * params.car_length) & (dd < ext_d + 0.5 * params.car_width)
    return jnp.any(hit & scenario.car_valid)


def car_box(
    s: float, d: float, params: SimParams = DEFAULT_PARAMS
) -> tuple[float, float, float, float]:
    """A car's rectangle centred at ``(s, d)`` as ``(corner_s, corner_d, length, width)``
    (for drawing; the ego and the static cars share this size)."""
    s, d = _checks.check_real("s", s), _checks.check_real("d", d)
    length, width = float(params.car_length), float(params.car_width)
    return float(s) - length / 2, float(d) - width / 2, length, width


def is_off_road(state: State, track: Track) -> Array:
    return jnp.abs(state.d) > 0.5 * NUM_LANES * LANE_WIDTH


def controller(
    state: State, action: ArrayLike, track: Track, params: SimParams = DEFAULT_PARAMS
) -> Array:
    """Angular velocity that turns the ego towards the desired heading ``action``
    (``(2,)``: :func:`check_action`)."""
    action = check_action(action)
    return heading_controller(state, jnp.arctan2(action[1], action[0]), track, params)


def heading_controller(state: State, theta, track: Track, params: SimParams):
    """:func:`controller` for a desired heading given as an angle ``theta`` (rad)."""
    err = _trig.wrap(theta - state.psi)
    ff = curvature(track, state.s) * params.speed
    return jnp.clip(ff + params.heading_gain * err, -params.max_omega, params.max_omega)


def integrate(
    state: State, omega: ArrayLike, track: Track, params: SimParams = DEFAULT_PARAMS
) -> Array:
    """Advance the pose by one control period ``dt`` at constant ``omega``, exactly.

    The unicycle moves on a circular arc (a line when ``omega = 0``) in Cartesian
    coordinates; the result is projected back onto the track (:func:`track.project`),
    so crossing a change of curvature inside a step costs no accuracy.
    """
    x, y, th = to_cartesian(track, state.s, state.d, state.psi)
    h, v = params.dt, params.speed
    small = jnp.abs(omega) < 1e-9
    w = jnp.where(small, 1.0, omega)
    s0, c0 = _trig.sincos(th)
    s1, c1 = _trig.sincos(th + w * h)
    dx = jnp.where(small, v * h * c0, v / w * (s1 - s0))
    dy = jnp.where(small, v * h * s0, -v / w * (c1 - c0))
    s, d, psi = project(track, x + dx, y + dy, th + omega * h, near=state.s)
    return jnp.stack([s, d, psi])


def move_pose(state: State, theta, track: Track, params: SimParams):
    """The pose after one control period towards heading ``theta`` (rad), flags
    unchanged (no checks yet)."""
    y = integrate(state, heading_controller(state, theta, track, params), track, params)
    return State(y[0], y[1], y[2], state.done, state.collided, state.off_road)


def finish_step(state: State, moved: State, hit, track: Track):
    """Set the end-of-episode flags of ``moved``; a finished ``state`` stays put."""
    off = is_off_road(moved, track)
    end = moved.s >= track.length
    new = State(moved.s, moved.d, moved.psi, hit | off | end, hit, off)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(state.done, a, b), state, new)


def step(
    state: State,
    action: ArrayLike,
    scenario: Scenario,
    track: Track,
    params: SimParams = DEFAULT_PARAMS,
) -> State:
    """One control period: controller, dynamics, then collision / off-road / end checks.

    A finished episode (``state.done``) stays where it is. ``action`` must be a real
    ``(2,)`` array, and finite when concrete (:func:`check_action`).
    """
    action = check_action(action)
    moved = move_pose(state, jnp.arctan2(action[1], action[0]), track, params)
    return finish_step(state, moved, collides(moved, scenario, params), track)
