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

from collections.abc import Callable
from functools import partial

import flax.struct
import jax
import jax.numpy as jnp
from jax import lax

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

__all__ = [
    "DEFAULT_PARAMS",
    "FEATURE_KINDS",
    "Scenario",
    "SimParams",
    "State",
    "Trajectory",
    "car_box",
    "collides",
    "controller",
    "feature_dim",
    "features",
    "integrate",
    "is_off_road",
    "make_batched_rollout",
    "make_scenario",
    "max_rows",
    "num_steps",
    "reset",
    "rollout",
    "rollout_batch",
    "sample_scenarios",
    "step",
]

FEATURE_KINDS = {"front": 4, "front_back": 7}


@flax.struct.dataclass
class SimParams:
    """Simulator constants (the paper's where it gives them, TrackDrive's otherwise)."""

    speed: float = 20.0  # m/s (72 km/h)
    dt: float = 0.1  # s (10 Hz control)
    heading_gain: float = 4.0  # 1/s
    max_omega: float = 1.0  # rad/s
    sensor_range: float = 40.0  # m
    car_length: float = 4.9  # m
    car_width: float = 2.5  # m


DEFAULT_PARAMS = SimParams()


@flax.struct.dataclass
class Scenario:
    """Static cars and the ego's start.

    Attributes:
        car_s: ``(max_cars,)`` arc length of each car's centre.
        car_lane: ``(max_cars,)`` int lane of each car.
        car_valid: ``(max_cars,)`` bool; invalid slots are ignored (so scenarios with
            different numbers of cars batch together).
        start_lane: int lane of the ego at ``s = 0``.
        start_d: lateral offset (m) of the ego's start from that lane's centre (left > 0).
        start_psi: heading (rad) of the ego's start relative to the lane.
    """

    car_s: jax.Array
    car_lane: jax.Array
    car_valid: jax.Array
    start_lane: jax.Array
    start_d: jax.Array
    start_psi: jax.Array


@flax.struct.dataclass
class State:
    """Ego state: Frenet pose, and whether the episode has ended (and why)."""

    s: jax.Array
    d: jax.Array
    psi: jax.Array
    done: jax.Array
    collided: jax.Array
    off_road: jax.Array


@flax.struct.dataclass
class Trajectory:
    """A rollout, time-major: every field has leading axis ``T``.

    ``states (T, 3)`` is ``(s, d, ψ)`` before each step; ``features (T, F)`` what the policy
    saw; ``actions (T, 2)`` its ``(cos θ_dev, sin θ_dev)``; ``collision``/``off_road``
    ``(T,)`` whether the step ended in one; ``lane_dev (T,)`` the signed deviation from
    the current lane's centre; ``active (T,)`` whether the episode was still running.
    """

    states: jax.Array
    features: jax.Array
    actions: jax.Array
    collision: jax.Array
    off_road: jax.Array
    lane_dev: jax.Array
    active: jax.Array


def num_steps(track: Track, params: SimParams = DEFAULT_PARAMS) -> int:
    """Episode length (static): enough steps to drive the whole track."""
    return int(float(track.length) / (params.speed * params.dt)) + 1


def reset(scenario: Scenario, dtype=jnp.float32) -> State:
    """The ego at the start of the track: in its start lane, ``start_d`` off its centre,
    at heading ``start_psi`` relative to it."""
    z = jnp.zeros((), dtype)
    f = jnp.zeros((), bool)
    d = lane_centre(scenario.start_lane).astype(dtype) + jnp.asarray(scenario.start_d, dtype)
    return State(z, d, jnp.asarray(scenario.start_psi, dtype), f, f, f)


def feature_dim(kind: str) -> int:
    if kind not in FEATURE_KINDS:
        raise ValueError(f"kind must be one of {sorted(FEATURE_KINDS)}, got {kind!r}")
    return FEATURE_KINDS[kind]


def features(state: State, scenario: Scenario, params: SimParams = DEFAULT_PARAMS, kind="front"):
    """Policy inputs, relative to the ego's current lane (conventions: docs/design.md).

    ``"front"`` (4-d): ``(d_L^F, d_C^F, d_R^F, d_dev)`` — the free distance to the nearest car
    ahead in the left / current / right lane (bumper to bumper, capped at the sensor
    range; 0 where that lane does not exist), and the signed deviation from the lane
    centre. ``"front_back"`` (7-d) adds ``(d_L^B, d_C^B, d_R^B)`` behind.
    """
    feature_dim(kind)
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
    if kind == "front":
        return jnp.concatenate([front, dev[None]]).astype(state.d.dtype)
    behind = jnp.where(in_lane & (gap <= 0), -gap - params.car_length, jnp.inf)
    back = jnp.where(exists, jnp.clip(jnp.min(behind, axis=1, initial=jnp.inf), 0.0, rng), 0.0)
    return jnp.concatenate([front, dev[None], back]).astype(state.d.dtype)


def _half_extents(psi, params):
    """Half extents of the ego's rotated box along s and d."""
    c, s = jnp.abs(jnp.cos(psi)), jnp.abs(jnp.sin(psi))
    hl, hw = 0.5 * params.car_length, 0.5 * params.car_width
    return hl * c + hw * s, hl * s + hw * c


def collides(state: State, scenario: Scenario, params: SimParams = DEFAULT_PARAMS):
    """Whether the ego's box overlaps any valid car's box."""
    ext_s, ext_d = _half_extents(state.psi, params)
    ds = jnp.abs(scenario.car_s - state.s)
    dd = jnp.abs(lane_centre(scenario.car_lane) - state.d)
    hit = (ds < ext_s + 0.5 * params.car_length) & (dd < ext_d + 0.5 * params.car_width)
    return jnp.any(hit & scenario.car_valid)


def car_box(s, d, params: SimParams = DEFAULT_PARAMS):
    """A car's rectangle centred at ``(s, d)`` as ``(corner_s, corner_d, length, width)``
    (for drawing; the ego and the static cars share this size)."""
    length, width = float(params.car_length), float(params.car_width)
    return float(s) - length / 2, float(d) - width / 2, length, width


def is_off_road(state: State, track: Track):
    return jnp.abs(state.d) > 0.5 * NUM_LANES * LANE_WIDTH


def controller(state: State, action, track: Track, params: SimParams = DEFAULT_PARAMS):
    """Angular velocity that turns the ego towards the desired heading ``action``."""
    theta = jnp.arctan2(action[1], action[0])
    err = jnp.arctan2(jnp.sin(theta - state.psi), jnp.cos(theta - state.psi))
    ff = curvature(track, state.s) * params.speed
    return jnp.clip(ff + params.heading_gain * err, -params.max_omega, params.max_omega)


def integrate(state: State, omega, track: Track, params: SimParams = DEFAULT_PARAMS):
    """Advance the pose by one control period ``dt`` at constant ``omega``, exactly.

    The unicycle moves on a circular arc (a line when ``omega = 0``) in Cartesian
    coordinates; the result is projected back onto the track (:func:`track.project`),
    so crossing a change of curvature inside a step costs no accuracy.
    """
    x, y, th = to_cartesian(track, state.s, state.d, state.psi)
    h, v = params.dt, params.speed
    small = jnp.abs(omega) < 1e-9
    w = jnp.where(small, 1.0, omega)
    dx = jnp.where(small, v * h * jnp.cos(th), v / w * (jnp.sin(th + w * h) - jnp.sin(th)))
    dy = jnp.where(small, v * h * jnp.sin(th), -v / w * (jnp.cos(th + w * h) - jnp.cos(th)))
    s, d, psi = project(track, x + dx, y + dy, th + omega * h)
    return jnp.stack([s, d, psi])


def step(
    state: State, action, scenario: Scenario, track: Track, params: SimParams = DEFAULT_PARAMS
):
    """One control period: controller, dynamics, then collision / off-road / end checks.

    A finished episode (``state.done``) stays where it is.
    """
    y = integrate(state, controller(state, action, track, params), track, params)
    moved = State(y[0], y[1], y[2], state.done, state.collided, state.off_road)
    hit = collides(moved, scenario, params)
    off = is_off_road(moved, track)
    end = moved.s >= track.length
    new = State(
        moved.s,
        moved.d,
        moved.psi,
        hit | off | end,
        hit,
        off,
    )
    return jax.tree_util.tree_map(lambda a, b: jnp.where(state.done, a, b), state, new)


PolicyFn = Callable[..., jax.Array]


def rollout(
    policy_fn: PolicyFn,
    policy_params,
    scenario: Scenario,
    track: Track,
    params: SimParams = DEFAULT_PARAMS,
    *,
    kind: str = "front",
    key=None,
    exec_noise=0.0,
    noise_corr=0.0,
    num_steps_: int | None = None,
) -> Trajectory:
    """Drive one episode with ``policy_fn(policy_params, features) -> (cos, sin)``.

    Args:
        policy_fn: any pure function of ``(policy_params, features (F,))`` returning the
            desired heading relative to the lane as ``(cos θ, sin θ)`` (need not be unit
            norm: only its angle is used).
        policy_params: a pytree passed through to ``policy_fn``.
        scenario, track, params: the world.
        kind: ``"front"`` or ``"front_back"`` features.
        key: PRNG key for execution noise (required when ``exec_noise > 0``).
        exec_noise: standard deviation (rad) of a perturbation added to the *executed*
            heading; the trajectory records the policy's intended action (DART-style data
            collection: the data then include recovery states).
        noise_corr: step-to-step correlation ``ρ ∈ [0, 1)`` of that perturbation, an
            AR(1) process ``n_t = ρ n_{t-1} + sqrt(1 - ρ²) exec_noise ε_t`` (stationary
            standard deviation ``exec_noise``; 0 = white noise). White noise averages
            out within the heading controller's time constant; correlated noise makes
            the ego sway across its lane, so demonstrators visit each other's states.
        num_steps_: episode length; default :func:`num_steps` of the track.

    Returns:
        :class:`Trajectory` with ``T`` steps.

    Examples:
        A policy that always aims along the lane, on an empty straight road:

        >>> import jax.numpy as jnp
        >>> from levjax import sim
        >>> keep_lane = lambda params, feats: jnp.array([1.0, 0.0])
        >>> traj = sim.rollout(keep_lane, None, sim.make_scenario([]), sim.straight(200.0))
        >>> traj.states.shape, traj.features.shape
        ((101, 3), (101, 4))
        >>> bool(traj.collision.any() | traj.off_road.any()), float(abs(traj.lane_dev).max())
        (False, 0.0)
    """
    T = num_steps(track, params) if num_steps_ is None else int(num_steps_)
    feature_dim(kind)
    dtype = jnp.result_type(float)
    keys = jax.random.split(jax.random.PRNGKey(0) if key is None else key, T)

    rho = jnp.asarray(noise_corr, dtype)

    def body(carry, k):
        state, prev = carry
        feat = features(state, scenario, params, kind)
        act = jnp.asarray(policy_fn(policy_params, feat), dtype)
        theta = jnp.arctan2(act[1], act[0])
        if key is None:
            noise = jnp.zeros((), dtype)
        else:
            fresh = exec_noise * jax.random.normal(k, (), dtype)
            noise = rho * prev + jnp.sqrt(1.0 - rho**2) * fresh
        executed = jnp.stack([jnp.cos(theta + noise), jnp.sin(theta + noise)])
        new = step(state, executed, scenario, track, params)
        active = ~state.done
        lane_dev = state.d - lane_centre(lane_of(state.d))
        out = (
            jnp.stack([state.s, state.d, state.psi]),
            feat,
            act,
            new.collided & active,
            new.off_road & active,
            lane_dev,
            active,
        )
        return (new, noise), out

    _, outs = lax.scan(body, (reset(scenario, dtype), jnp.zeros((), dtype)), keys)
    return Trajectory(*outs)


def rollout_batch(
    policy_fn: PolicyFn,
    policy_params,
    scenarios: Scenario,
    track: Track,
    params: SimParams = DEFAULT_PARAMS,
    *,
    kind: str = "front",
    keys=None,
    exec_noise=0.0,
    noise_corr=0.0,
    policy_axis: int | None = None,
    num_steps_: int | None = None,
) -> Trajectory:
    """:func:`rollout` vmapped over a batch of scenarios (leading axis ``B``).

    ``keys`` ``(B, 2)`` gives each rollout its own noise; ``policy_axis=0`` also batches
    ``policy_params`` (e.g. one trained network per seed, one demonstrator per rollout).
    Returns a :class:`Trajectory` with leading axes ``(B, T)``. Jit it at the call site
    (``jax.jit(rollout_batch, static_argnums=(0,), static_argnames=("kind",))``) or use
    :func:`make_batched_rollout`.
    """

    def one(pp, sc, k):
        return rollout(
            policy_fn,
            pp,
            sc,
            track,
            params,
            kind=kind,
            key=k,
            exec_noise=exec_noise,
            noise_corr=noise_corr,
            num_steps_=num_steps_,
        )

    if keys is None:
        return jax.vmap(lambda pp, sc: one(pp, sc, None), in_axes=(policy_axis, 0))(
            policy_params, scenarios
        )
    return jax.vmap(one, in_axes=(policy_axis, 0, 0))(policy_params, scenarios, keys)


def make_batched_rollout(policy_fn: PolicyFn, *, kind: str = "front", policy_axis=None):
    """A compiled batched rollout for one policy function.

    Returns ``run(policy_params, scenarios, track, params=SimParams(), keys=None,
    exec_noise=0.0) -> Trajectory`` (leading axes ``(B, T)``); compiled once per shape.
    """
    feature_dim(kind)

    @partial(jax.jit, static_argnames=("T",))
    def _run(policy_params, scenarios, track, params, keys, exec_noise, T):
        return rollout_batch(
            policy_fn,
            policy_params,
            scenarios,
            track,
            params,
            kind=kind,
            keys=keys,
            exec_noise=exec_noise,
            policy_axis=policy_axis,
            num_steps_=T,
        )

    def run(policy_params, scenarios, track, params=DEFAULT_PARAMS, keys=None, exec_noise=0.0):
        return _run(
            policy_params, scenarios, track, params, keys, exec_noise, num_steps(track, params)
        )

    return run


# --------------------------------------------------------------------------------------
# Scenarios
# --------------------------------------------------------------------------------------

#: Layout rule constants (m): the start is clear for ``START_CLEAR``, no car in the last
#: ``END_MARGIN``, and consecutive rows of cars are at least ``ROW_GAP`` apart.
START_CLEAR, END_MARGIN, ROW_GAP = 60.0, 30.0, 55.0


def max_rows(track: Track) -> int:
    """How many rows of cars fit on ``track`` under the layout rule."""
    return int((float(track.length) - START_CLEAR - END_MARGIN) // ROW_GAP) + 1


def sample_scenarios(
    key,
    num: int,
    num_cars: int,
    track: Track,
    *,
    max_cars: int | None = None,
    start_offset: float = 0.0,
    start_heading: float = 0.0,
):
    """Random passable layouts of ``num_cars`` static cars (``num`` of them, batched).

    The layout rule (uniform placement mostly measures the layout, not the policy): cars
    stand in *rows* at least ``ROW_GAP`` = 55 m apart along the track (after a clear
    ``START_CLEAR`` = 60 m start), one or two cars per row, never three; a two-car row
    leaves one lane open, and that lane is adjacent to (or equal to) every lane that was
    open in the previous row. So a driver in any lane that was open has an open lane at
    most one lane change away, and has a whole row gap to make that change: every
    layout is passable with at most one lane change between rows.

    Args:
        key: PRNG key.
        num: number of scenarios.
        num_cars: cars per scenario (``0 <= num_cars <= 2 * max_rows(track)``).
        track: the track (its length sets how many rows fit).
        max_cars: car slots per scenario (default ``num_cars``); use the same value for
            scenarios with different car counts that must batch together.
        start_offset: the ego starts uniformly within ``±start_offset`` metres of its
            start lane's centre (``0 <= start_offset < LANE_WIDTH / 2``).
        start_heading: ... and at a heading uniform in ``±start_heading`` rad
            (``0 <= start_heading < π / 2``). Random starts make every demonstrator
            sweep the lane while it recovers, so different demonstrators visit the same
            states (what a leverage needs to compare them).

    Returns:
        :class:`Scenario` with leading axis ``num``.
    """
    num_cars, max_cars = int(num_cars), int(num_cars if max_cars is None else max_cars)
    R_max = max_rows(track)
    if num_cars < 0 or num_cars > 2 * R_max:
        raise ValueError(
            f"num_cars must be in [0, {2 * R_max}] for a {float(track.length):.0f} m track, "
            f"got {num_cars}"
        )
    if max_cars < num_cars:
        raise ValueError(f"max_cars ({max_cars}) must be >= num_cars ({num_cars})")
    if not 0.0 <= float(start_offset) < LANE_WIDTH / 2:
        raise ValueError(f"start_offset must be in [0, {LANE_WIDTH / 2}), got {start_offset}")
    if not 0.0 <= float(start_heading) < jnp.pi / 2:
        raise ValueError(f"start_heading must be in [0, pi/2), got {start_heading}")
    return _sample_core(
        key,
        int(num),
        num_cars,
        max_cars,
        R_max,
        float(track.length),
        float(start_offset),
        float(start_heading),
    )


@partial(jax.jit, static_argnums=(1, 2, 3, 4, 5, 6, 7))
def _sample_core(key, num, num_cars, max_cars, R_max, length, start_offset, start_heading):
    R = max(min(num_cars, R_max), 1)
    n2 = num_cars - min(num_cars, R_max)  # rows holding two cars
    slack = length - START_CLEAR - END_MARGIN - (R - 1) * ROW_GAP
    dtype = jnp.result_type(float)

    def one(k):
        k_pos, k_two, k_lane, k_start, k_jit = jax.random.split(k, 5)
        k_d, k_psi = jax.random.fold_in(k_start, 1), jax.random.fold_in(k_start, 2)
        u = jnp.sort(jax.random.uniform(k_pos, (R,), dtype, 0.0, slack))
        row_s = START_CLEAR + jnp.arange(R, dtype=dtype) * ROW_GAP + u
        two = jnp.zeros((R,), bool).at[jax.random.permutation(k_two, R)[:n2]].set(True)

        def row(prev_open, inp):
            is_two, kk = inp
            k1, k2 = jax.random.split(kk)
            lanes = jnp.arange(NUM_LANES)
            # two-car row: the open lane o must be within one lane of every open lane before
            ok = ~jnp.any(prev_open[None, :] & (jnp.abs(lanes[None, :] - lanes[:, None]) > 1), 1)
            o = jax.random.categorical(k1, jnp.where(ok, 0.0, -jnp.inf))
            b = jax.random.randint(k2, (), 0, NUM_LANES)
            open_ = jnp.where(is_two, lanes == o, lanes != b)
            blocked = jnp.sort(jnp.where(open_, NUM_LANES, lanes))[:2]  # blocked lanes first
            return open_, (blocked, jnp.stack([jnp.ones((), bool), is_two]))

        _, (lanes2, valid2) = lax.scan(
            row, jnp.ones((NUM_LANES,), bool), (two, jax.random.split(k_lane, R))
        )
        jitter = jax.random.uniform(k_jit, (R, 2), dtype, -1.5, 1.5)
        car_s = (row_s[:, None] + jitter).reshape(-1)
        car_lane = lanes2.reshape(-1).astype(jnp.int32)
        valid = valid2.reshape(-1) & (num_cars > 0)
        order = jnp.argsort(~valid, stable=True)[:max_cars] if 2 * R >= max_cars else None
        if order is None:  # more slots than candidates: pad with invalid cars
            pad = max_cars - 2 * R
            car_s = jnp.concatenate([car_s, jnp.zeros((pad,), dtype)])
            car_lane = jnp.concatenate([car_lane, jnp.zeros((pad,), jnp.int32)])
            valid = jnp.concatenate([valid, jnp.zeros((pad,), bool)])
            order = jnp.argsort(~valid, stable=True)
        start = jax.random.randint(k_start, (), 0, NUM_LANES)
        d0 = jax.random.uniform(k_d, (), dtype, -start_offset, start_offset)
        psi0 = jax.random.uniform(k_psi, (), dtype, -start_heading, start_heading)
        return Scenario(car_s[order], car_lane[order], valid[order], start, d0, psi0)

    return jax.vmap(one)(jax.random.split(key, num))


def make_scenario(
    cars,
    start_lane: int = 1,
    *,
    max_cars: int | None = None,
    start_d: float = 0.0,
    start_psi: float = 0.0,
) -> Scenario:
    """A hand-built scenario from ``[(s, lane), ...]`` (for tests and examples)."""
    cars = list(cars)
    m = len(cars) if max_cars is None else int(max_cars)
    if m < len(cars):
        raise ValueError(f"max_cars ({m}) must be >= the number of cars ({len(cars)})")
    dtype = jnp.result_type(float)
    s = jnp.zeros((m,), dtype).at[: len(cars)].set(jnp.asarray([c[0] for c in cars], dtype))
    lane = (
        jnp.zeros((m,), jnp.int32).at[: len(cars)].set(jnp.asarray([c[1] for c in cars], jnp.int32))
    )
    valid = jnp.arange(m) < len(cars)
    return Scenario(
        s,
        lane,
        valid,
        jnp.asarray(start_lane, jnp.int32),
        jnp.asarray(start_d, dtype),
        jnp.asarray(start_psi, dtype),
    )
