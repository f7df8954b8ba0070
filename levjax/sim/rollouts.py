"""Rollouts: one episode as a ``lax.scan`` over time steps, batches as its ``vmap``."""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from functools import partial
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

import levjax.sim._trig as _trig
from levjax import _checks
from levjax._sharding import shard_map
from levjax.sim._stations import collides_near, features_near, lane_stations, near_cars, seek_cars
from levjax.sim.env import (
    DEFAULT_PARAMS,
    Scenario,
    SimParams,
    Trajectory,
    check_action,
    check_params,
    feature_dim,
    finish_step,
    move_pose,
    num_steps,
    reset,
)
from levjax.sim.track import LANE_WIDTH, NUM_LANES, Track, check_track, lane_centre, lane_of

if TYPE_CHECKING:
    from jax.typing import ArrayLike

__all__ = ["PolicyFn", "make_batched_rollout", "rollout", "rollout_batch"]

PolicyFn = Callable[..., jax.Array]


def rollout(
    policy_fn: PolicyFn,
    policy_params: Any,
    scenario: Scenario,
    track: Track,
    params: SimParams = DEFAULT_PARAMS,
    *,
    features: str = "front",
    key: ArrayLike | None = None,
    exec_noise: ArrayLike = 0.0,
    noise_corr: ArrayLike = 0.0,
    noise_gate: ArrayLike = 0.0,
    horizon: int | None = None,
    step_info: bool = False,
    episode: ArrayLike = 0,
) -> Trajectory:
    """Drive one episode with ``policy_fn(policy_params, features) -> (cos, sin)``.

    Args:
        policy_fn: any pure function of ``(policy_params, features (F,))`` returning the
            desired heading relative to the lane as ``(cos θ, sin θ)`` (need not be unit
            norm: only its angle is used).
        policy_params: a pytree passed through to ``policy_fn``.
        scenario, track, params: the world.
        features: the feature set, ``"front"`` (4-d), ``"front_back"`` (7-d) or any
            registered one (:func:`levjax.sim.register_feature_set`).
        key: PRNG key for execution noise (required when ``exec_noise > 0``).
        exec_noise: standard deviation (rad) of a perturbation added to the *executed*
            heading; the trajectory records the policy's intended action (DART-style data
            collection: the data then include recovery states).
        noise_corr: step-to-step correlation ``ρ ∈ [0, 1)`` of that perturbation, an
            AR(1) process ``n_t = ρ n_{t-1} + sqrt(1 - ρ²) exec_noise ε_t`` (stationary
            standard deviation ``exec_noise``; 0 = white noise). White noise averages
            out within the heading controller's time constant; correlated noise makes
            the ego sway across its lane, so demonstrators visit each other's states.
        noise_gate: with a distance ``> 0`` (m), the perturbation is applied only while
            the road is clear: no car within ``noise_gate`` metres ahead of the ego's
            front, in any lane, none beside it (overlapping its length), and the ego's
            body inside the road (its side not past the road edge); elsewhere the ego
            executes its policy's own action, like a driver who lets its attention
            drift on an empty road and concentrates in traffic or at the edge (the
            AR(1) process runs on underneath). 0 (default) perturbs every step.
        horizon: episode length; default :func:`num_steps` of the track.
        step_info: call ``policy_fn(policy_params, features, key=k_t, step=t)`` with a
            fresh PRNG key ``k_t`` and the step index ``t`` every step (random or
            time-dependent policies; the built-in policies accept and ignore both).
            ``k_t`` is independent of the execution noise and derived from ``key``
            (or from ``PRNGKey(0)`` when ``key`` is None). A ``policy_fn`` that also
            takes ``episode_key`` and ``episode`` keywords (or ``**kwargs``) gets the
            episode's own PRNG key (the same at every step of the episode, independent
            of ``k_t`` and of the noise) and ``episode``: a choice that must hold for a
            stretch of the episode (a drift lasting a second) is drawn from it.
        episode: the episode's index (an int or a traced scalar), passed on as
            ``episode`` with ``step_info`` (:func:`rollout_batch` numbers its batch;
            :func:`levjax.data.collect_partitions` numbers each demonstrator's episodes).

    Returns:
        :class:`Trajectory` with ``T`` steps.

    Raises:
        ValueError: ``policy_fn`` returns anything but a real ``(2,)`` array (checked when
            it is traced: the shape is static), or an argument is out of range
            (``exec_noise``, ``noise_gate`` finite and ``>= 0``, ``noise_corr`` in
            ``[0, 1)``, ``exec_noise > 0`` without a ``key``, ``horizon`` an integer
            ``>= 1``; values only when concrete). A NaN or inf output under a user's
            ``jit`` is recorded in ``actions`` as it is (:func:`levjax.evaluate.evaluate`
            scores such a run as failed).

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
    _check_policy_fn(policy_fn)
    check_track(track)
    check_params(params)
    T = num_steps(track, params) if horizon is None else _checks.check_count("horizon", horizon)
    feature_dim(features)
    if key is not None:
        key = _checks.check_key("key", key)
    _check_noise(exec_noise, noise_corr, noise_gate)
    if _checks.is_concrete(episode):
        _checks.check_count("episode", episode, 0)
    if key is None and _checks.is_concrete(exec_noise) and np.any(np.asarray(exec_noise) > 0):
        raise ValueError("exec_noise > 0 needs a key (the PRNG key of the execution noise)")
    dtype = jnp.result_type(float)
    who = f"the output of policy_fn {getattr(policy_fn, '__name__', type(policy_fn).__name__)!r}"
    keys = jax.random.split(jax.random.PRNGKey(0) if key is None else key, T)

    rho = jnp.asarray(noise_corr, dtype)
    stations = lane_stations(scenario)  # sorted once: the cars are static
    per_episode = {}
    if step_info and _takes_episode(policy_fn):
        base = jax.random.PRNGKey(0) if key is None else key
        per_episode = dict(
            episode_key=jax.random.fold_in(base, 2), episode=jnp.asarray(episode, jnp.int32)
        )

    gate = jnp.asarray(noise_gate, dtype)

    def clear_road(state, near):
        """No car within ``gate`` m ahead of the front in any lane, none beside, and the
        ego's body inside the road's edges."""
        ahead = jnp.min(near.ahead - state.s) - params.car_length
        beside = jnp.any(state.s - near.behind < params.car_length)
        inside = jnp.abs(state.d) + 0.5 * params.car_width <= 0.5 * NUM_LANES * LANE_WIDTH
        return (gate <= 0) | ((ahead >= gate) & ~beside & inside)

    def body(carry, inputs):
        (state, prev, near), (k, t) = carry, inputs
        feat = features_near(state, near, params, features, scenario)
        if step_info:
            act = policy_fn(
                policy_params, feat, key=jax.random.fold_in(k, 1), step=t, **per_episode
            )
        else:
            act = policy_fn(policy_params, feat)
        act = check_action(act, who).astype(dtype)
        theta = jnp.arctan2(act[1], act[0])  # XLA's: see levjax.sim._trig
        if key is None:
            noise = jnp.zeros((), dtype)
        else:
            fresh = exec_noise * jax.random.normal(k, (), dtype)
            noise = rho * prev + jnp.sqrt(1.0 - rho**2) * fresh
        applied = jnp.where(clear_road(state, near), noise, 0.0)
        moved = move_pose(state, _trig.heading_angle(theta + applied), track, params)
        moved_near = seek_cars(stations, near, moved.s)
        new = finish_step(state, moved, collides_near(moved, moved_near, params), track)
        new_near = jax.tree_util.tree_map(
            lambda a, b: jnp.where(state.done, a, b), near, moved_near
        )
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
        return (new, noise, new_near), out

    steps = jnp.arange(T, dtype=jnp.int32)
    start = reset(scenario, dtype)
    init = (start, jnp.zeros((), dtype), near_cars(stations, start.s))
    _, outs = lax.scan(body, init, (keys, steps))
    return Trajectory(*outs)


def _check_policy_fn(fn) -> None:
    if not callable(fn):
        raise ValueError(f"policy_fn must be callable, got {type(fn).__name__}")


def _check_noise(exec_noise, noise_corr, noise_gate) -> None:
    """The execution-noise arguments of :func:`rollout` (concrete values only)."""
    _checks.check_values("exec_noise", exec_noise, 0.0)
    _checks.check_values("noise_corr", noise_corr, 0.0, 1.0, hi_open=True)
    _checks.check_values("noise_gate", noise_gate, 0.0)


def _takes_episode(fn) -> bool:
    """Whether ``fn`` accepts the ``episode_key`` and ``episode`` keywords."""
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):  # a builtin or C callable: the documented minimum only
        return False
    ps = sig.parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in ps):
        return True
    return {"episode_key", "episode"} <= set(sig.parameters)


def rollout_batch(
    policy_fn: PolicyFn,
    policy_params: Any,
    scenarios: Scenario,
    track: Track,
    params: SimParams = DEFAULT_PARAMS,
    *,
    features: str = "front",
    keys: ArrayLike | None = None,
    exec_noise: ArrayLike = 0.0,
    noise_corr: ArrayLike = 0.0,
    noise_gate: ArrayLike = 0.0,
    policy_axis: int | None = None,
    horizon: int | None = None,
    step_info: bool = False,
    episodes: ArrayLike | None = None,
) -> Trajectory:
    """:func:`rollout` vmapped over a batch of scenarios (leading axis ``B``).

    ``keys`` ``(B, 2)`` gives each rollout its own noise, and ``exec_noise`` and
    ``noise_gate`` may be ``(B,)`` arrays (each rollout its own noise level and gate);
    ``policy_axis=0`` also batches ``policy_params`` (e.g. one trained network per seed, one
    demonstrator per rollout).
    ``episodes`` ``(B,)`` are the episode indices passed with ``step_info`` (default
    ``arange(B)``). Every batched argument must have ``B`` entries (``keys`` ``(B, 2)``,
    ``exec_noise`` and ``noise_gate`` a scalar or ``(B,)``, ``policy_params`` leaves
    ``(B, ...)`` with ``policy_axis=0``); anything else is a ``ValueError``.
    Returns a :class:`Trajectory` with leading axes ``(B, T)``. Jit it at the call site
    (``jax.jit(rollout_batch, static_argnums=(0,), static_argnames=("features",))``) or use
    :func:`make_batched_rollout`.
    """

    def one(pp, sc, k, sd, gt, ep):
        return rollout(
            policy_fn,
            pp,
            sc,
            track,
            params,
            features=features,
            key=k,
            exec_noise=sd,
            noise_corr=noise_corr,
            noise_gate=gt,
            horizon=horizon,
            step_info=step_info,
            episode=ep,
        )

    _check_policy_fn(policy_fn)
    B = _batch_size(scenarios)
    _check_noise(exec_noise, noise_corr, noise_gate)
    for name, v in (("exec_noise", exec_noise), ("noise_gate", noise_gate)):
        if jnp.ndim(v) and jnp.shape(v) != (B,):
            raise ValueError(
                f"{name} must be a number or have shape ({B},) (one per scenario), "
                f"got shape {jnp.shape(v)}"
            )
    if keys is not None:
        keys = _checks.check_key("keys", keys, batch=True)
        if keys.shape[0] != B:
            raise ValueError(f"keys must hold {B} keys (one per scenario), got {keys.shape[0]}")
    if policy_axis is not None:
        _check_policy_axis(policy_params, policy_axis, B)
    noise_axis = 0 if jnp.ndim(exec_noise) else None
    gate_axis = 0 if jnp.ndim(noise_gate) else None
    episodes = jnp.arange(B, dtype=jnp.int32) if episodes is None else jnp.asarray(episodes)
    if episodes.shape != (B,) or episodes.dtype.kind not in "iu":
        raise ValueError(
            f"episodes must be ({B},) integer episode indices, got {episodes.dtype} of "
            f"shape {episodes.shape}"
        )
    if keys is None:
        return jax.vmap(
            lambda pp, sc, sd, gt, ep: one(pp, sc, None, sd, gt, ep),
            in_axes=(policy_axis, 0, noise_axis, gate_axis, 0),
        )(policy_params, scenarios, exec_noise, noise_gate, episodes)
    in_axes = (policy_axis, 0, 0, noise_axis, gate_axis, 0)
    return jax.vmap(one, in_axes=in_axes)(
        policy_params, scenarios, keys, exec_noise, noise_gate, episodes
    )


def _check_policy_axis(policy_params, policy_axis, B: int) -> None:
    """Every leaf of ``policy_params`` has ``B`` entries along ``policy_axis``."""
    if isinstance(policy_axis, bool) or not isinstance(policy_axis, (int, np.integer)):
        raise ValueError(f"policy_axis must be None or an integer axis, got {policy_axis!r}")
    leaves = jax.tree_util.tree_leaves(policy_params)
    sizes = set()
    for leaf in leaves:
        shape = np.shape(leaf)
        if not -len(shape) <= int(policy_axis) < len(shape):
            raise ValueError(
                f"policy_params: a leaf of shape {shape} has no axis {policy_axis} "
                "(policy_axis batches the policies, one per scenario)"
            )
        sizes.add(shape[int(policy_axis)])
    if not leaves or sizes != {B}:
        raise ValueError(
            f"policy_params with policy_axis={policy_axis} must hold {B} policies (one per "
            f"scenario) along that axis of every leaf, got sizes {sorted(sizes)}"
        )


def _batch_size(scenarios: Scenario) -> int:
    """``B``, the batch of a :class:`Scenario` pytree (every field ``(B, ...)``)."""
    if not isinstance(scenarios, Scenario):
        raise ValueError(f"scenarios must be a levjax.sim.Scenario, got {type(scenarios).__name__}")
    B = _checks.stack_size("scenarios", scenarios)
    if np.ndim(scenarios.car_s) != 2:
        raise ValueError(
            f"scenarios must be a batch (car_s of shape (B, max_cars)), got car_s of shape "
            f"{np.shape(scenarios.car_s)}"
        )
    return B


def make_batched_rollout(
    policy_fn: PolicyFn,
    *,
    features: str = "front",
    policy_axis: int | None = None,
    step_info: bool = False,
    devices: Sequence[Any] | None = None,
) -> Callable[..., Trajectory]:
    """A compiled batched rollout for one policy function.

    Returns ``run(policy_params, scenarios, track, params=SimParams(), keys=None,
    exec_noise=0.0) -> Trajectory`` (leading axes ``(B, T)``); compiled once per shape.

    ``devices`` (e.g. ``jax.devices()``) spreads the batch over several devices with
    ``shard_map``, each running its share of the rollouts (the batch is padded to a
    multiple of their number and the padding dropped again). The trajectories equal the
    one-device ones up to floating-point rounding: the sharded program is compiled on its
    own (measured: identical on the straight track, within 2e-12 m in float64 on the
    curved one, every collision and off-road flag the same). XLA runs one rollout batch
    on about one CPU core, so on a CPU machine this is how to use all cores: start Python
    with
    ``XLA_FLAGS=--xla_force_host_platform_device_count=<cores>`` to get one CPU device per
    core (a process-level setting, the caller's choice; benchmarks/simulator.py shows the
    gain).

    Examples:
        >>> import jax
        >>> from levjax import sim
        >>> track = sim.straight(200.0)
        >>> scs = sim.sample_scenarios(jax.random.PRNGKey(0), 3, 2, track)
        >>> driver = sim.DriverParams.typical("safe")
        >>> one = sim.make_batched_rollout(sim.driver_policy)(driver, scs, track)
        >>> spread = sim.make_batched_rollout(sim.driver_policy, devices=jax.devices())
        >>> bool((spread(driver, scs, track).states == one.states).all())
        True
    """
    _check_policy_fn(policy_fn)
    feature_dim(features)
    if devices is not None and policy_axis not in (None, 0):
        raise ValueError(f"with devices, policy_axis must be None or 0, got {policy_axis}")

    def batch(policy_params, scenarios, track, params, keys, exec_noise, T):
        return rollout_batch(
            policy_fn,
            policy_params,
            scenarios,
            track,
            params,
            features=features,
            keys=keys,
            exec_noise=exec_noise,
            policy_axis=policy_axis,
            horizon=T,
            step_info=step_info,
        )

    if devices is None:
        _run = jax.jit(batch, static_argnames=("T",))
    else:
        _run = _spread(batch, tuple(devices), policy_axis)

    def run(policy_params, scenarios, track, params=DEFAULT_PARAMS, keys=None, exec_noise=0.0):
        check_track(track)
        B = _batch_size(scenarios)
        _check_noise(exec_noise, 0.0, 0.0)
        if jnp.ndim(exec_noise) and jnp.shape(exec_noise) != (B,):
            raise ValueError(
                f"exec_noise must be a number or have shape ({B},), got {jnp.shape(exec_noise)}"
            )
        if keys is not None:
            keys = _checks.check_key("keys", keys, batch=True)
            if keys.shape[0] != B:
                raise ValueError(f"keys must hold {B} keys (one per scenario), got {keys.shape[0]}")
        elif _checks.is_concrete(exec_noise) and np.any(np.asarray(exec_noise) > 0):
            raise ValueError("exec_noise > 0 needs keys (one PRNG key per scenario)")
        return _run(
            policy_params, scenarios, track, params, keys, exec_noise, num_steps(track, params)
        )

    return run


def _spread(batch, devices, policy_axis):
    """``batch`` sharded over ``devices`` along the rollout axis (padded to a multiple)."""
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as Spec

    mesh = Mesh(np.array(devices), ("rollouts",))
    n = len(devices)

    @partial(jax.jit, static_argnames=("T",))
    def run(policy_params, scenarios, track, params, keys, exec_noise, T):
        B = scenarios.start_lane.shape[0]
        pad = -B % n

        def grow(a):  # repeat the last rollout's inputs into the padding
            return jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) if pad else a

        noise_batched = jnp.ndim(exec_noise) > 0
        batched = {
            "scenarios": scenarios,
            "keys": keys,
            "exec_noise": exec_noise if noise_batched else None,
            "policy_params": policy_params if policy_axis == 0 else None,
        }
        batched = jax.tree_util.tree_map(grow, batched)

        def shard(b):
            return batch(
                b["policy_params"] if policy_axis == 0 else policy_params,
                b["scenarios"],
                track,
                params,
                b["keys"],
                b["exec_noise"] if noise_batched else exec_noise,
                T,
            )

        out = shard_map(shard, mesh, Spec("rollouts"))(batched)
        return jax.tree_util.tree_map(lambda a: a[:B], out)

    return run
