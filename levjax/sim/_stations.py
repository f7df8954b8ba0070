"""Per-lane sorted stations: what a rollout uses instead of comparing with every car each
step.

The cars are static, so each lane's stations are sorted once per scenario, and the rollout
carries, per lane, how many of them lie at or behind the ego (``idx``). The nearest car
ahead in a lane is then ``stations[lane, idx]`` and the nearest behind
``stations[lane, idx - 1]``; both results equal :func:`levjax.sim.features` and
:func:`levjax.sim.collides` bit for bit (a minimum over cars of a monotone function of
``car_s`` is that function of the nearest car, and a box overlap in ``s`` with a farther
car of the same lane implies one with the nearer), which tests/test_sim.py checks on
random scenarios.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

import levjax.sim._trig as _trig
from levjax.sim.feature_sets import Perception, feature_vector, get_feature_set
from levjax.sim.track import NUM_LANES, lane_centre, lane_of

if TYPE_CHECKING:
    from levjax.sim._types import Scenario, SimParams, State

__all__ = [
    "Near",
    "collides_near",
    "count_behind",
    "features_near",
    "half_extents",
    "lane_stations",
    "near_at",
    "near_cars",
    "perception",
    "seek_cars",
]


def half_extents(psi, params):
    """Half extents of the ego's rotated box along s and d."""
    s, c = (jnp.abs(v) for v in _trig.sincos(psi))
    hl, hw = 0.5 * params.car_length, 0.5 * params.car_width
    return hl * c + hw * s, hl * s + hw * c


def lane_stations(scenario: Scenario):
    """``(NUM_LANES, max_cars + 1)`` sorted car stations per lane, ``+inf`` padded (the
    last column is always ``+inf``; invalid cars and cars off the lanes are dropped)."""
    car_s = jnp.asarray(scenario.car_s)
    lanes = jnp.arange(NUM_LANES)[:, None]
    mine = (scenario.car_lane[None, :] == lanes) & scenario.car_valid[None, :]
    st = jnp.sort(jnp.where(mine, car_s[None, :], jnp.inf), axis=1)
    return jnp.concatenate([st, jnp.full((NUM_LANES, 1), jnp.inf, st.dtype)], axis=1)


def count_behind(stations, s):
    """Per lane, how many cars stand at or behind ``s`` (``car_s <= s``)."""
    return jnp.sum(stations <= s, axis=1).astype(jnp.int32)


class Near(NamedTuple):
    """Per lane: how many cars stand at or behind the ego (``idx``), and the stations
    of the nearest car ahead (``stations[idx]``) and behind (``stations[idx - 1]``,
    ``-inf`` when there is none)."""

    idx: jax.Array
    ahead: jax.Array
    behind: jax.Array


def near_at(stations, idx):
    ahead = jnp.take_along_axis(stations, idx[:, None], axis=1)[:, 0]
    prev = jnp.take_along_axis(stations, jnp.maximum(idx - 1, 0)[:, None], axis=1)[:, 0]
    return Near(idx, ahead, jnp.where(idx > 0, prev, -jnp.inf))


def near_cars(stations, s):
    """The :class:`Near` cars of a station ``s`` (O(cars); once per rollout)."""
    return near_at(stations, count_behind(stations, s))


def seek_cars(stations, near: Near, s):
    """Move ``near`` to the new station ``s``. Comparing with the carried neighbours
    decides whether anything changed; the ego moves a couple of metres a step, so that
    is zero or one car per lane, but any jump (either way) works."""
    last = stations.shape[1] - 1

    def moves(n):
        return ((n.idx < last) & (n.ahead <= s)).astype(jnp.int32) - (n.behind > s)

    def body(n):
        return near_at(stations, n.idx + moves(n))

    # one unconditional move covers every ordinary step; the loop only runs for jumps
    return lax.while_loop(lambda n: jnp.any(moves(n) != 0), body, body(near))


def features_near(state: State, near: Near, params: SimParams, features: str, scenario=None):
    """:func:`features` from the :class:`Near` cars (bit-identical); a feature set that
    reads every car gets them from ``scenario``."""
    lane = lane_of(state.d)
    dev = state.d - lane_centre(lane)
    rel = lane + jnp.array([1, 0, -1])
    exists = (rel >= 0) & (rel < NUM_LANES)
    li = jnp.clip(rel, 0, NUM_LANES - 1)
    rng = jnp.asarray(params.sensor_range, state.d.dtype)
    front = jnp.clip(near.ahead[li] - state.s - params.car_length, 0.0, rng)
    front = jnp.where(exists, front, 0.0)
    behind = -(near.behind[li] - state.s) - params.car_length  # no car: +inf
    back = jnp.where(exists, jnp.clip(behind, 0.0, rng), 0.0)
    return feature_vector(
        features, perception(front, back, dev, state, lane, scenario, params, features)
    )


def perception(front, back, dev, state, lane, scenario, params, features: str) -> Perception:
    """The :class:`Perception` of ``state``: every car of ``scenario`` too when the
    feature set ``features`` reads them (``cars=True``)."""
    if not get_feature_set(features).cars:
        return Perception(front, back, dev, state.psi, lane)
    if scenario is None:
        raise ValueError(f"feature set {features!r} reads every car: pass the scenario")
    dtype = state.d.dtype
    rel = jnp.stack(
        [scenario.car_s - state.s, lane_centre(scenario.car_lane).astype(dtype) - state.d], -1
    )
    size = jnp.asarray([params.car_length, params.car_width], dtype)
    speed = jnp.asarray(params.speed, dtype)
    return Perception(front, back, dev, state.psi, lane, rel, scenario.car_valid, size, speed)


def collides_near(state: State, near: Near, params: SimParams):
    """:func:`collides` against the nearest car on each side in each lane (``near`` is
    for ``state.s``); the same boolean as checking every car."""
    ext_s, ext_d = half_extents(state.psi, params)
    cars = jnp.stack([near.behind, near.ahead], axis=1)  # (lanes, 2)
    ds = jnp.abs(cars - state.s)
    dd = jnp.abs(lane_centre(jnp.arange(NUM_LANES)) - state.d)[:, None]
    hit = (ds < ext_s + 0.5 * params.car_length) & (dd < ext_d + 0.5 * params.car_width)
    return jnp.any(hit)
