"""The simulator's records: its constants, a scenario, the ego's state and a rollout
(re-exported by :mod:`levjax.sim.env`; here so that the modules of ``levjax.sim`` can
name them without importing the environment)."""

from __future__ import annotations

import flax.struct
import jax

__all__ = ["DEFAULT_PARAMS", "Scenario", "SimParams", "State", "Trajectory"]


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
