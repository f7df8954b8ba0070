"""Gymnasium interface to the track-driving simulator (the ``gym`` extra).

Importing this module registers ``levjax/TrackDrive-v0``::

    import gymnasium, levjax.gym
    env = gymnasium.make("levjax/TrackDrive-v0", track="curved", num_cars=10)
    envs = gymnasium.make_vec("levjax/TrackDrive-v0", num_envs=256,
                              vectorization_mode="vector_entry_point")

:class:`TrackDriveEnv` is one episode at a time; :class:`TrackDriveVectorEnv` steps a
whole batch through the JAX simulator in one compiled call.

* **Episode**: a random scenario of ``num_cars`` static cars on the chosen track
  (:func:`levjax.sim.sample_scenarios`), the ego at the start of its lane's centre.
* **Observation**: the feature vector of ``features`` (``"front"`` 4-d,
  ``"front_back"`` 7-d, or any set registered with :func:`levjax.sim.register_feature_set`;
  :data:`levjax.sim.FEATURE_NAMES`), float32.
* **Action**: the desired heading ``θ`` (rad) relative to the lane, positive to the left,
  a ``(1,)`` array (or a scalar; ``(N, 1)`` or ``(N,)`` for the vector env) in
  ``[-π/2, π/2]`` (clipped); the simulator's heading controller turns it into an angular
  velocity (at most ``max_omega``). Any other shape, a non-numeric dtype, NaN or inf
  raises ``ValueError`` naming the action and its shape, so a bad number never enters
  the simulator (and an episode never runs on with NaN rewards).
* **Reward**: progress along the track in units of one step's travel at full speed,
  ``Δs / (v dt)`` (1 per step when driving straight along the lane), minus
  ``collision_penalty`` on the step that collides or leaves the road.
* **Termination** on a collision or leaving the road; **truncation** when the ego
  reaches the end of the track.
* **Seeding**: ``reset(seed=s)`` (a Python or numpy integer >= 0) makes the episode sequence
  reproducible; the vector env seeds sub-env ``i`` with ``s + i`` (Gymnasium's
  convention), so sub-env ``i`` sees exactly the episodes of a single env reset with ``s + i``.
* **Autoreset** (vector env): ``AutoresetMode.NEXT_STEP`` — after a sub-env's episode
  ends, its next ``step`` ignores the action, starts a new episode and returns its first
  observation with reward 0 and both flags False.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from functools import lru_cache, partial
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from jax.typing import ArrayLike

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv

from levjax import _checks, _trees, sim
from levjax.sim.scenarios import check_car_count

__all__ = ["ENV_ID", "MAX_HEADING", "TrackDriveEnv", "TrackDriveVectorEnv"]

# the optional extras the examples below need (the repository's conftest.py skips them without)
__doctest_requires__ = ("gymnasium",)

ENV_ID = "levjax/TrackDrive-v0"

#: The action bound (rad): headings beyond ±π/2 would drive backwards along the lane.
MAX_HEADING = float(np.pi / 2)

_TRACKS = {"straight": sim.straight, "curved": sim.curved}


def _observation_space(features: str, params: sim.SimParams) -> spaces.Box:
    F = sim.feature_dim(features)
    high = np.full(F, float(params.sensor_range), np.float32)
    low = np.zeros(F, np.float32)
    # the lane deviation: the lane index is clipped to the road, so off the road it
    # exceeds half a lane; the episode ends within one step of leaving the road
    low[3], high[3] = -sim.NUM_LANES * sim.LANE_WIDTH, sim.NUM_LANES * sim.LANE_WIDTH
    return spaces.Box(low, high, dtype=np.float32)


def _reset(key, *, track, params, features, num_cars):
    scen = _trees.index(sim.sample_scenarios(key, 1, num_cars, track), 0)
    state = sim.reset(scen)
    return state, scen, sim.features(state, scen, params, features)


def _step(state, theta, scen, *, track, params, features, penalty):
    theta = jnp.clip(theta, -MAX_HEADING, MAX_HEADING)
    new = sim.step(state, jnp.stack([jnp.cos(theta), jnp.sin(theta)]), scen, track, params)
    failed = new.collided | new.off_road
    reward = (new.s - state.s) / (params.speed * params.dt) - penalty * failed
    truncated = (new.s >= track.length) & ~failed
    return new, sim.features(new, scen, params, features), reward, failed, truncated


def _core(*config) -> _Core:
    """The :class:`_Core` of one configuration, built once: every env of the same
    configuration (e.g. the ``N`` sub-envs of a Gymnasium ``SyncVectorEnv``) shares its
    compiled programs instead of compiling its own (an unhashable configuration gets its
    own)."""
    config = _checked(*config)  # before the cache: it would take True for 1, 2.0 for 2
    try:
        return _shared_core(*config)
    except TypeError:  # unhashable (e.g. array-valued sim_params)
        return _Core(*config)


def _checked(track, length, num_cars, features, sim_params, collision_penalty) -> tuple:
    """The configuration checked and normalised (Python ints and floats)."""
    if not isinstance(track, str) or track not in _TRACKS:
        raise ValueError(f"track must be one of {sorted(_TRACKS)}, got {track!r}")
    length = _checks.check_real("length", length, 0.0, lo_open=True)
    sim.feature_dim(features)
    sim.check_params(sim_params)
    num_cars = check_car_count("num_cars", num_cars, _TRACKS[track](length))
    collision_penalty = _checks.check_real("collision_penalty", collision_penalty, 0.0)
    return track, length, num_cars, features, sim_params, collision_penalty


@lru_cache(maxsize=32)
def _shared_core(*config) -> _Core:
    return _Core(*config)


class _Core:
    """The compiled reset and step of one configuration, shared by both envs."""

    def __init__(self, track, length, num_cars, features, sim_params, collision_penalty):
        track, length, num_cars, features, sim_params, collision_penalty = _checked(
            track, length, num_cars, features, sim_params, collision_penalty
        )
        self.track = _TRACKS[track](length)
        self.params = sim_params
        world = dict(track=self.track, params=sim_params, features=features)
        reset = partial(_reset, num_cars=int(num_cars), **world)
        step = partial(_step, penalty=float(collision_penalty), **world)
        self.reset = jax.jit(reset)
        self.step = jax.jit(step)
        reset_batch = jax.vmap(reset)
        self.reset_batch = jax.jit(reset_batch)
        self.step_batch = jax.jit(jax.vmap(step))

        @jax.jit
        def reset_at(idx, seeds, state, scen):
            """New episodes for the sub-envs ``idx`` (padded with out-of-range ids, which
            are dropped); one compile per padded size (powers of two)."""
            s0, sc0, o0 = reset_batch(jax.vmap(jax.random.PRNGKey)(seeds))
            put = partial(jax.tree_util.tree_map, lambda a, b: a.at[idx].set(b, mode="drop"))
            return put(state, s0), put(scen, sc0), o0

        self.reset_at = reset_at
        self.observation_space = _observation_space(features, sim_params)
        self.action_space = spaces.Box(-MAX_HEADING, MAX_HEADING, (1,), np.float32)


def _seed(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**31 - 1))


def _key(rng: np.random.Generator):
    return jax.random.PRNGKey(_seed(rng))


def _obs(x):
    return np.array(x, np.float32)  # a writable copy, never a view of a device buffer


def _headings(action, shapes: tuple[tuple[int, ...], ...], name: str) -> np.ndarray:
    """The heading(s) of a valid action, flattened; a ValueError naming ``name`` and its
    shape for any other (wrong shape, not a real number, NaN or inf)."""
    try:
        a = np.asarray(action)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a numeric array, got {type(action).__name__}") from err
    if a.shape not in shapes:
        want = " or ".join(str(s) for s in shapes)
        raise ValueError(f"{name} must have shape {want}, got shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"{name} must hold real numbers, got dtype {a.dtype} (shape {a.shape})")
    shape = a.shape
    a = a.astype(np.float64).reshape(-1)
    if not np.all(np.isfinite(a)):
        bad = np.flatnonzero(~np.isfinite(a)).tolist()
        raise ValueError(f"{name} of shape {shape} holds NaN or inf at flat index {bad}")
    return a


def _seed_value(seed):
    """A Python int from any integer seed (numpy integers included), None kept."""
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer or None, got {seed!r}")
    if seed < 0:  # gymnasium's seeding refuses it with its own error type
        raise ValueError(f"seed must be >= 0, got {seed!r}")
    return int(seed)


class TrackDriveEnv(gymnasium.Env):
    """One ego car on a 3-lane track with static cars (module docs for the contract).

    Args:
        track: ``"straight"`` or ``"curved"``.
        length: track length (m, finite and > 0; the curved track needs more than its
            100 m lead-in).
        num_cars: static cars per episode, an integer (at most 2 per 55 m row: 34 on
            1,000 m; a track shorter than 90 m holds none).
        features: ``"front"`` or ``"front_back"``.
        sim_params: simulator constants.
        collision_penalty: subtracted from the reward on a collision or leaving the road.

    Examples:
        >>> import numpy as np
        >>> from levjax.gym import TrackDriveEnv
        >>> env = TrackDriveEnv(length=300.0, num_cars=4)
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, obs.dtype
        ((4,), dtype('float32'))
        >>> obs, reward, terminated, truncated, info = env.step(np.zeros(1, np.float32))
        >>> round(float(reward), 3), terminated, truncated
        (1.0, False, False)
    """

    metadata: dict = {"render_modes": []}

    def __init__(
        self,
        track: str = "straight",
        *,
        length: float = 1000.0,
        num_cars: int = 15,
        features: str = "front",
        sim_params: sim.SimParams = sim.DEFAULT_PARAMS,
        collision_penalty: float = 10.0,
    ):
        self._core = _core(track, length, num_cars, features, sim_params, collision_penalty)
        # each env its own space objects (a space carries its own sampling generator)
        self.observation_space = copy.deepcopy(self._core.observation_space)
        self.action_space = copy.deepcopy(self._core.action_space)
        self._state = None

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=_seed_value(seed))
        c = self._core
        self._state, self._scen, obs = c.reset(_key(self.np_random))
        return _obs(obs), {}

    def step(self, action: ArrayLike) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._state is None:
            raise RuntimeError("call reset before step")
        theta = jnp.asarray(_headings(action, ((1,), ()), "action")[0])
        c = self._core
        self._state, obs, r, term, trunc = c.step(self._state, theta, self._scen)
        return _obs(obs), float(r), bool(term), bool(trunc), {}


class TrackDriveVectorEnv(VectorEnv):
    """``num_envs`` :class:`TrackDriveEnv` s stepped together in one compiled JAX call.

    Same arguments as :class:`TrackDriveEnv` plus ``num_envs``; autoreset mode
    ``NEXT_STEP`` (module docs).

    Examples:
        >>> import numpy as np
        >>> from levjax.gym import TrackDriveVectorEnv
        >>> envs = TrackDriveVectorEnv(3, length=300.0, num_cars=4)
        >>> obs, info = envs.reset(seed=0)
        >>> obs.shape
        (3, 4)
        >>> obs, rewards, terminated, truncated, info = envs.step(np.zeros((3, 1), np.float32))
        >>> rewards.round(3).tolist(), terminated.tolist()
        ([1.0, 1.0, 1.0], [False, False, False])
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int,
        track: str = "straight",
        *,
        length: float = 1000.0,
        num_cars: int = 15,
        features: str = "front",
        sim_params: sim.SimParams = sim.DEFAULT_PARAMS,
        collision_penalty: float = 10.0,
    ):
        self.num_envs = _checks.check_count("num_envs", num_envs)
        self._core = _core(track, length, num_cars, features, sim_params, collision_penalty)
        self.single_observation_space = copy.deepcopy(self._core.observation_space)
        self.single_action_space = copy.deepcopy(self._core.action_space)
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, self.num_envs
        )
        self.action_space = gymnasium.vector.utils.batch_space(
            self.single_action_space, self.num_envs
        )
        self._rngs = [seeding.np_random()[0] for _ in range(self.num_envs)]
        self._state = None
        self._ended = np.zeros(self.num_envs, bool)

    def reset(
        self, *, seed: int | Sequence[int] | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        seeds: list[int | None]
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)):
            seeds = [_seed_value(seed) + i for i in range(self.num_envs)]  # type: ignore[operator]
        else:
            try:
                seeds = [_seed_value(s) for s in seed]  # type: ignore[union-attr]
            except TypeError:
                msg = f"seed must be an int or {self.num_envs} seeds, got {seed!r}"
                raise ValueError(msg) from None
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must be an int or {self.num_envs} seeds, got {len(seeds)}")
        self._rngs = [seeding.np_random(s)[0] for s in seeds]
        keys = jnp.stack([_key(r) for r in self._rngs])
        c = self._core
        self._state, self._scen, obs = c.reset_batch(keys)
        self._ended[:] = False
        return _obs(obs), {}

    def step(
        self, actions: ArrayLike
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        if self._state is None:
            raise RuntimeError("call reset before step")
        c = self._core
        n = self.num_envs
        theta = jnp.asarray(_headings(actions, ((n, 1), (n,)), "actions"))
        state, obs, r, term, trunc = c.step_batch(self._state, theta, self._scen)
        obs, r = _obs(obs), np.array(r, np.float64)
        term, trunc = np.array(term, bool), np.array(trunc, bool)
        if self._ended.any():
            # NEXT_STEP autoreset: the sub-envs whose episode ended last step start anew
            # (only their generators are drawn from, and only they are re-sampled)
            idx = np.flatnonzero(self._ended)
            m = min(self.num_envs, 1 << int(idx.size - 1).bit_length())  # padded size
            pad = np.full(m, self.num_envs, np.int32)
            pad[: idx.size] = idx
            seeds = np.zeros(m, np.uint32)
            seeds[: idx.size] = [_seed(self._rngs[i]) for i in idx]
            state, self._scen, o0 = c.reset_at(
                jnp.asarray(pad), jnp.asarray(seeds), state, self._scen
            )
            obs[idx], r[idx], term[idx], trunc[idx] = _obs(o0)[: idx.size], 0.0, False, False
        self._state = state
        self._ended = term | trunc
        return obs, r, term, trunc, {}


if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="levjax.gym:TrackDriveEnv",
        vector_entry_point="levjax.gym:TrackDriveVectorEnv",
    )
