"""Scoring a policy in the simulator: collision ratio and lane deviation (paper §IV).

:func:`evaluate` drives ``runs`` random scenarios for every car count in one batched,
compiled rollout (scenarios of all car counts share one padded car axis), and returns
per-car-count metrics:

* **collision ratio**: the fraction of runs that end in a collision *or* off the road;
* **lane deviation**: the mean absolute distance from the centre of the current lane
  over the steps a run was active (averaged over runs).

A run in which the policy ever outputs NaN or inf is a failure: it counts as collided
(``non_finite`` marks it, ``non_finite_runs`` counts them), and its lane deviation and
progress stop at the last step before the bad output, so a policy that outputs nothing
but NaN scores a collision ratio of 1, never a perfect 0.

Car placements and the ego's start lane come from :func:`levjax.sim.sample_scenarios`
(seeded by ``key``); the same key gives every policy the same scenarios.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import lru_cache
from typing import TYPE_CHECKING, Any, Literal, overload

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks, sim
from levjax.sim import Track
from levjax.sim.scenarios import car_counts
from levjax.sim.track import check_track, padded

if TYPE_CHECKING:
    from jax.typing import ArrayLike

__all__ = ["DEFAULT_CAR_COUNTS", "Scores", "evaluate", "scenarios"]

DEFAULT_CAR_COUNTS = (5, 10, 15, 20, 25, 30)


@flax.struct.dataclass
class Scores:
    """Metrics per car count (arrays of shape ``(C,)`` unless noted).

    Attributes:
        num_cars: the car counts.
        collision_ratio: fraction of runs with a collision or leaving the road.
        lane_deviation: mean absolute lane deviation (m) over active steps, run-averaged.
        collided: ``(C, R)`` bool, per run (collision or off-road).
        run_deviation: ``(C, R)`` per-run mean absolute lane deviation.
        progress: ``(C, R)`` distance driven along the track (m).
        non_finite: ``(C, R)`` bool, per run: the policy output NaN or inf at some active
            step (such a run also counts as collided).
        non_finite_runs: ``(C,)`` how many runs had a non-finite policy output.
    """

    num_cars: jax.Array
    collision_ratio: jax.Array
    lane_deviation: jax.Array
    collided: jax.Array
    run_deviation: jax.Array
    progress: jax.Array
    non_finite: jax.Array
    non_finite_runs: jax.Array

    def as_dict(self) -> dict:
        """Plain-Python version (for JSON)."""
        return {k: np.asarray(v).tolist() for k, v in vars(self).items()}


@lru_cache(maxsize=64)
def _runner(policy_fn, features: str):
    return sim.make_batched_rollout(policy_fn, features=features)


def scenarios(key: ArrayLike, track: Track, num_cars: Sequence[int], runs: int) -> sim.Scenario:
    """``runs`` scenarios per car count, stacked on one axis ``(C * runs,)`` with a shared
    car axis of ``max(num_cars)`` slots (the evaluation grid's layouts); the arguments
    are checked as for :func:`evaluate`."""
    key = _checks.check_key("key", key)
    counts = car_counts(num_cars, track)
    runs = _checks.check_count("runs", runs)
    m = max(counts)
    keys = jax.random.split(key, len(counts))
    parts = [
        sim.sample_scenarios(k, runs, c, track, max_cars=m)
        for k, c in zip(keys, counts, strict=True)
    ]
    return jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *parts)


@overload
def evaluate(
    policy_fn: Callable[..., Any],
    policy_params: Any,
    track: Track,
    *,
    num_cars: Sequence[int] = ...,
    runs: int = ...,
    key: ArrayLike,
    features: str = ...,
    sim_params: sim.SimParams = ...,
    return_trajectories: Literal[False] = ...,
    members: bool = ...,
) -> Scores: ...


@overload
def evaluate(
    policy_fn: Callable[..., Any],
    policy_params: Any,
    track: Track,
    *,
    num_cars: Sequence[int] = ...,
    runs: int = ...,
    key: ArrayLike,
    features: str = ...,
    sim_params: sim.SimParams = ...,
    return_trajectories: Literal[True],
    members: bool = ...,
) -> tuple[Scores, sim.Trajectory]: ...


def evaluate(
    policy_fn: Callable[..., Any],
    policy_params: Any,
    track: Track,
    *,
    num_cars: Sequence[int] = DEFAULT_CAR_COUNTS,
    runs: int = 30,
    key: ArrayLike,
    features: str = "front",
    sim_params: sim.SimParams = sim.DEFAULT_PARAMS,
    return_trajectories: bool = False,
    members: bool = False,
) -> Scores | tuple[Scores, sim.Trajectory]:
    """Score ``policy_fn(policy_params, features) -> (cos, sin)`` on ``track``.

    Args:
        policy_fn, policy_params: the policy (e.g. from :func:`levjax.baselines.make_policy`).
        track: :func:`levjax.sim.straight` or :func:`levjax.sim.curved` (or any track).
        num_cars: the car counts to test: each in ``[0, 2 * sim.max_rows(track)]`` —
            cars stand in rows at least 55 m apart, at most two per row, so 34 on the
            1,000 m tracks (:func:`levjax.sim.sample_scenarios`).
        runs: random scenarios per car count.
        key: PRNG key for the scenarios.
        features: the policy's feature set, ``"front"``, ``"front_back"`` or any
            registered one (:func:`levjax.sim.register_feature_set`).
        sim_params: simulator constants.
        return_trajectories: also return the :class:`levjax.sim.Trajectory` batch
            (leading axes ``(C, R, T)``).
        members: ``policy_params`` holds ``K`` policies stacked on a leading axis (e.g.
            ``K`` initialisations of one network: :func:`levjax.nn.train` with ``K``
            keys); every member drives the same scenarios, all in one vmapped call, and
            every array of the :class:`Scores` (and of the trajectories) gets a leading
            axis ``K``.

    Returns:
        :class:`Scores` (and the trajectories when asked).

    Raises:
        ValueError: ``policy_fn`` returns anything but a real ``(2,)`` array (e.g. a
            width-1 or width-3 output, a scalar), a car count or ``runs`` is not an
            integer in range (no bools or floats), ``key`` is not one PRNG key, or a
            field of ``sim_params`` is not finite and positive. (A NaN or inf output is
            not an error: such runs count as failed, module docs.)

    Examples:
        >>> import jax, jax.numpy as jnp
        >>> from levjax import evaluate, sim
        >>> keep_lane = lambda params, feats: jnp.array([1.0, 0.0])
        >>> scores = evaluate.evaluate(keep_lane, None, sim.straight(300.0), num_cars=(0, 4),
        ...                            runs=5, key=jax.random.PRNGKey(0))
        >>> scores.num_cars.tolist(), scores.collided.shape, float(scores.collision_ratio[0])
        ([0, 4], (2, 5), 0.0)
    """
    if not callable(policy_fn):
        raise ValueError(f"policy_fn must be callable, got {type(policy_fn).__name__}")
    sim.feature_dim(features)
    check_track(track)
    sim.check_params(sim_params)
    counts = list(car_counts(num_cars, track))
    R, C = _checks.check_count("runs", runs), len(counts)
    for flag, value in (("members", members), ("return_trajectories", return_trajectories)):
        if not isinstance(value, (bool, np.bool_)):
            raise ValueError(f"{flag} must be True or False, got {value!r:.40}")
    scen = scenarios(key, track, counts, R)
    # padded: the straight and the curved track share one compiled rollout
    run = _runner(policy_fn, features)
    counts, world = jnp.asarray(counts), padded(track)
    if not members:
        traj = run(policy_params, scen, world, sim_params)
        traj = jax.tree_util.tree_map(lambda a: a.reshape((C, R) + a.shape[1:]), traj)
        scores = _scores(traj, counts)
        return (scores, traj) if return_trajectories else scores
    K = _checks.stack_size("policy_params with members=True", policy_params)
    # the batched rollout's own compiled program, traced once more with a member axis
    traj = jax.vmap(lambda p: run(p, scen, world, sim_params))(policy_params)
    traj = jax.tree_util.tree_map(lambda a: a.reshape((K, C, R) + a.shape[2:]), traj)
    scores = _member_scores(traj, counts)
    return (scores, traj) if return_trajectories else scores


def _scores_core(traj: sim.Trajectory, counts):
    # a step counts while the episode runs and every output so far was finite (a NaN
    # heading makes the state NaN, and NaN never collides: without this it would score
    # as a perfect run)
    finite = jnp.all(jnp.isfinite(traj.actions), axis=-1) | ~traj.active
    ok = traj.active & (jnp.cumsum(~finite, axis=-1) == 0)
    non_finite = ~jnp.all(finite, axis=-1)
    collided = jnp.any((traj.collision | traj.off_road) & ok, axis=-1) | non_finite
    steps = jnp.maximum(jnp.sum(ok, axis=-1), 1)
    run_dev = jnp.sum(jnp.where(ok, jnp.abs(traj.lane_dev), 0.0), axis=-1) / steps
    s = traj.states[..., 0]
    progress = jnp.max(jnp.where(ok, s, 0.0), axis=-1)
    return Scores(
        num_cars=counts,
        collision_ratio=jnp.mean(collided.astype(run_dev.dtype), axis=-1),
        lane_deviation=jnp.mean(run_dev, axis=-1),
        collided=collided,
        run_deviation=run_dev,
        progress=progress,
        non_finite=non_finite,
        non_finite_runs=jnp.sum(non_finite, axis=-1),
    )


_scores = jax.jit(_scores_core)
_member_scores = jax.jit(jax.vmap(_scores_core, (0, None)))
