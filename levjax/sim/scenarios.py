"""Scenarios: random passable layouts of static cars, and hand-made ones."""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from levjax import _checks
from levjax.sim.env import (
    Scenario,
)
from levjax.sim.track import LANE_WIDTH, NUM_LANES, Track, check_track

if TYPE_CHECKING:
    from jax.typing import ArrayLike

__all__ = [
    "END_MARGIN",
    "MIN_CAR_TRACK",
    "ROW_GAP",
    "START_CLEAR",
    "car_counts",
    "check_car_count",
    "make_scenario",
    "max_rows",
    "sample_scenarios",
]

# --------------------------------------------------------------------------------------
# Scenarios
# --------------------------------------------------------------------------------------

#: Layout rule constants (m): the start is clear for ``START_CLEAR``, no car in the last
#: ``END_MARGIN``, and consecutive rows of cars are at least ``ROW_GAP`` apart.
START_CLEAR, END_MARGIN, ROW_GAP = 60.0, 30.0, 55.0


#: The shortest track (m) that holds a row of cars: a clear start and a clear end.
MIN_CAR_TRACK = START_CLEAR + END_MARGIN


def max_rows(track: Track) -> int:
    """How many rows of cars fit on ``track`` under the layout rule (0 on a track shorter
    than ``START_CLEAR + END_MARGIN`` = 90 m)."""
    length = float(check_track(track).length)
    if length < MIN_CAR_TRACK:
        return 0
    return int((length - START_CLEAR - END_MARGIN) // ROW_GAP) + 1


def check_car_count(name: str, num_cars, track: Track) -> int:
    """``num_cars`` as an int in ``[0, 2 * max_rows(track)]``, or a ``ValueError`` naming
    ``name`` (saying so when the track is too short for any car)."""
    n = _checks.check_count(name, num_cars, 0)
    cap = 2 * max_rows(track)
    if n > cap:
        length = float(track.length)
        if cap == 0:
            raise ValueError(
                f"{name} must be 0 on this {length:g} m track, got {n}: it is too short for "
                f"any car (cars need a track of at least {MIN_CAR_TRACK:g} m: a "
                f"{START_CLEAR:g} m clear start and a {END_MARGIN:g} m clear end)"
            )
        raise ValueError(
            f"{name} must be in [0, {cap}] for a {length:.0f} m track (at most 2 cars in "
            f"each of its sim.max_rows(track) = {cap // 2} rows), got {n}"
        )
    return n


def car_counts(num_cars, track: Track, name: str = "num_cars") -> tuple[int, ...]:
    """One car count or a non-empty list of them, each :func:`check_car_count`-ed."""
    if isinstance(num_cars, (list, tuple)):
        values = list(num_cars)  # each element as given: np.asarray would turn True into 1
    else:
        shape = np.shape(num_cars) if hasattr(num_cars, "shape") else ()
        values = [num_cars] if shape == () else list(num_cars) if len(shape) == 1 else []
    if not values:
        raise ValueError(
            f"{name} must be a car count or a non-empty list of them, got {num_cars!r:.80}"
        )
    return tuple(check_car_count(name, v, track) for v in values)


@partial(jax.jit, static_argnums=(1, 2))
def _cut(out, num: int, max_cars: int):
    """The first ``num`` scenarios and ``max_cars`` cars of a bucketed batch (one program
    for the whole tree, not one eager slice per leaf)."""
    return jax.tree_util.tree_map(lambda a: a[:num, :max_cars] if a.ndim == 2 else a[:num], out)


def sample_scenarios(
    key: ArrayLike,
    num: int,
    num_cars: int,
    track: Track,
    *,
    max_cars: int | None = None,
    start_offset: float = 0.0,
    start_heading: float = 0.0,
) -> Scenario:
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

    ``key`` must be one PRNG key, ``num >= 1`` and ``num_cars``, ``max_cars`` integers
    (no bools or floats); a track shorter than 90 m holds no car.
    """
    key = _checks.check_key("key", key)
    num = _checks.check_count("num", num)
    num_cars = check_car_count("num_cars", num_cars, track)
    R_max = max_rows(track)
    max_cars = num_cars if max_cars is None else _checks.check_count("max_cars", max_cars, 0)
    if max_cars < num_cars:
        raise ValueError(f"max_cars ({max_cars}) must be >= num_cars ({num_cars})")
    start_offset = _checks.check_real(
        "start_offset", start_offset, 0.0, LANE_WIDTH / 2, hi_open=True
    )
    start_heading = _checks.check_real(
        "start_heading", start_heading, 0.0, float(jnp.pi / 2), hi_open=True
    )
    dtype = jnp.result_type(float)
    # One compiled sampler serves a range of sizes: the batch, the car slots and the rows
    # are rounded up (powers of two) and the result is cut back. Every scenario depends
    # on its own key only, and every draw is prefix-consistent (partitionable threefry),
    # so the cut equals the sampler of the exact sizes bit for bit. Inside a caller's
    # trace (e.g. an env's jitted reset) the sampler is inlined anyway: exact sizes.
    size = (lambda n, least: int(n)) if not _checks.is_concrete(key) else _bucket
    out = _sample_core(
        key,
        jnp.asarray(num_cars, jnp.int32),
        jnp.asarray(float(track.length), dtype),
        jnp.asarray(float(start_offset), dtype),
        jnp.asarray(float(start_heading), dtype),
        jnp.asarray(R_max, jnp.int32),
        size(num, 8),
        size(max_cars, 8),
        size(max(R_max, 1), 8),  # a track without rows: one masked row (no car is valid)
    )
    return _cut(out, num, max_cars)


def _bucket(n: int, least: int) -> int:
    """The power of two ``>= max(n, least)``."""
    return max(int(least), 1 << max(int(n) - 1, 0).bit_length())


@partial(jax.jit, static_argnums=(6, 7, 8))
def _sample_core(key, num_cars, length, start_offset, start_heading, fit, num, max_cars, R_max):
    """The layouts, compiled once per (batch, car slots, row slots ``R_max``): the car
    count, the track length, the rows that fit on it (``fit <= R_max``) and the start
    ranges are traced (one compile serves every value). Every random draw is made at its
    largest size (``R_max`` rows) and the rows beyond the ``R`` in use are masked; with
    JAX's partitionable threefry a draw's first ``R`` values equal a draw of size ``R``,
    and a permutation of ``R`` equals that of ``R_max`` with the values ``>= R`` removed
    (one sort round, up to ~1,600 rows), so the layouts are exactly those of a
    car-count-specialised sampler (tests/test_sim.py
    compares them with stored ones)."""
    R = jnp.clip(jnp.minimum(num_cars, fit), 1, None)
    n2 = num_cars - jnp.minimum(num_cars, fit)  # rows holding two cars
    dtype = jnp.result_type(float)
    slack = length - START_CLEAR - END_MARGIN - (R - 1).astype(dtype) * ROW_GAP
    rows = jnp.arange(R_max)
    used = rows < R

    def one(k):
        k_pos, k_two, k_lane, k_start, k_jit = jax.random.split(k, 5)
        k_d, k_psi = jax.random.fold_in(k_start, 1), jax.random.fold_in(k_start, 2)
        draw = jax.random.uniform(k_pos, (R_max,), dtype, 0.0, slack)
        u = jnp.sort(jnp.where(used, draw, jnp.inf))
        row_s = START_CLEAR + rows.astype(dtype) * ROW_GAP + u
        perm = jax.random.permutation(k_two, R_max)
        keep = perm < R  # the permutation of R: perm without the values >= R, in order
        chosen = keep & (jnp.cumsum(keep) <= n2)
        two = jnp.zeros((R_max,), bool).at[perm].set(chosen)

        def row(prev_open, inp):
            is_two, kk, live = inp
            k1, k2 = jax.random.split(kk)
            lanes = jnp.arange(NUM_LANES)
            # two-car row: the open lane o must be within one lane of every open lane before
            ok = ~jnp.any(prev_open[None, :] & (jnp.abs(lanes[None, :] - lanes[:, None]) > 1), 1)
            o = jax.random.categorical(k1, jnp.where(ok, 0.0, -jnp.inf))
            b = jax.random.randint(k2, (), 0, NUM_LANES)
            open_ = jnp.where(is_two, lanes == o, lanes != b)
            blocked = jnp.sort(jnp.where(open_, NUM_LANES, lanes))[:2]  # blocked lanes first
            return jnp.where(live, open_, prev_open), (blocked, jnp.stack([live, is_two & live]))

        _, (lanes2, valid2) = lax.scan(
            row, jnp.ones((NUM_LANES,), bool), (two, jax.random.split(k_lane, R_max), used)
        )
        jitter = jax.random.uniform(k_jit, (R_max, 2), dtype, -1.5, 1.5)
        car_s = (row_s[:, None] + jitter).reshape(-1)
        car_lane = lanes2.reshape(-1).astype(jnp.int32)
        real = jnp.repeat(used, 2)  # slots of the rows in use
        valid = valid2.reshape(-1) & (num_cars > 0)
        # rows beyond R stand in for the zero padding of a sampler with R rows
        car_s = jnp.where(real, car_s, 0.0)
        car_lane = jnp.where(real, car_lane, 0)
        total = 2 * R_max
        if total < max_cars:  # more slots than rows can fill: pad with invalid cars
            pad = max_cars - total
            car_s = jnp.concatenate([car_s, jnp.zeros((pad,), dtype)])
            car_lane = jnp.concatenate([car_lane, jnp.zeros((pad,), jnp.int32)])
            valid = jnp.concatenate([valid, jnp.zeros((pad,), bool)])
        order = jnp.argsort(~valid, stable=True)[:max_cars]
        start = jax.random.randint(k_start, (), 0, NUM_LANES)
        d0 = jax.random.uniform(k_d, (), dtype, -start_offset, start_offset)
        psi0 = jax.random.uniform(k_psi, (), dtype, -start_heading, start_heading)
        return Scenario(car_s[order], car_lane[order], valid[order], start, d0, psi0)

    return jax.vmap(one)(jax.random.split(key, num))


def make_scenario(
    cars: Sequence[tuple[float, int]],
    start_lane: int = 1,
    *,
    max_cars: int | None = None,
    start_d: float = 0.0,
    start_psi: float = 0.0,
) -> Scenario:
    """A hand-built scenario from ``[(s, lane), ...]`` (for tests and examples).

    Every ``s`` must be finite and every lane an integer (a lane outside ``[0, 2]`` puts
    the car off the road), ``start_lane`` one of 0, 1, 2, ``start_d`` and ``start_psi``
    finite, ``max_cars`` an integer.
    """
    try:
        pairs = [tuple(c) for c in cars]
    except TypeError:
        raise ValueError(f"cars must be a list of (s, lane) pairs, got {cars!r:.80}") from None
    for i, car in enumerate(pairs):
        if len(car) != 2:
            raise ValueError(f"cars[{i}] must be an (s, lane) pair, got {car!r:.80}")
        _checks.check_real(f"cars[{i}] s", car[0])
        if isinstance(car[1], (bool, np.bool_)) or np.asarray(car[1]).dtype.kind not in "iu":
            raise ValueError(f"cars[{i}] lane must be an integer, got {car[1]!r:.40}")
    _check_lane("start_lane", start_lane)
    _checks.check_real("start_d", start_d)
    _checks.check_real("start_psi", start_psi)
    m = len(pairs) if max_cars is None else _checks.check_count("max_cars", max_cars, 0)
    if m < len(pairs):
        raise ValueError(f"max_cars ({m}) must be >= the number of cars ({len(pairs)})")
    dtype = jnp.result_type(float)
    s = jnp.zeros((m,), dtype).at[: len(pairs)].set(jnp.asarray([c[0] for c in pairs], dtype))
    lane = (
        jnp.zeros((m,), jnp.int32)
        .at[: len(pairs)]
        .set(jnp.asarray([c[1] for c in pairs], jnp.int32))
    )
    valid = jnp.arange(m) < len(pairs)
    return Scenario(
        s,
        lane,
        valid,
        jnp.asarray(start_lane, jnp.int32),
        jnp.asarray(start_d, dtype),
        jnp.asarray(start_psi, dtype),
    )


def _check_lane(name: str, lane) -> int:
    n = _checks.check_count(name, lane, 0)
    if n >= NUM_LANES:
        raise ValueError(f"{name} must be a lane in [0, {NUM_LANES - 1}], got {n}")
    return n
