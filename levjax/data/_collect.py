"""Collecting demonstrations in the simulator: built-in and user-defined demonstrators."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from functools import partial
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks, sim
from levjax.sim import Track

__all__ = [
    "OUTCOMES",
    "Demonstrations",
    "Demonstrator",
    "Episodes",
    "collect",
    "collect_partitions",
    "mode_names",
]

#: The names of the built-in modes, by id.
BUILTIN_NAMES = tuple(sim.MODE_NAMES[i] for i in sorted(sim.MODE_NAMES))


@flax.struct.dataclass
class Demonstrations:
    """Demonstrations (optionally with a leading partition axis ``P``).

    Attributes:
        x: ``(n, d)`` features.
        y: ``(n, 2)`` ``(cos, sin)`` of the demonstrator's intended heading.
        demonstrator: ``(n,)`` int demonstrator id (the group for leverage optimisation).
        mode: ``(n,)`` int true mode, an index into ``mode_names``: for evaluation only;
            no learning code reads it.
        mode_names: static; the name of every mode id: the built-in ``("safe",
            "inexperienced", "aggressive")`` followed by the labels of any user-defined
            :class:`Demonstrator` types.
    """

    x: jax.Array
    y: jax.Array
    demonstrator: jax.Array
    mode: jax.Array
    mode_names: tuple = flax.struct.field(pytree_node=False, default=BUILTIN_NAMES)

    @property
    def num_demonstrations(self) -> int:
        return int(self.x.shape[-2])


#: How a collection episode ended (:attr:`Episodes.outcome`).
OUTCOMES = ("drove", "collision", "off_road")


@flax.struct.dataclass
class Episodes:
    """How every collection episode ended (optionally with a leading partition axis).

    Attributes:
        outcome: ``(D, E)`` int: 0 the demonstrator drove until the horizon (the end of
            the track), 1 a collision, 2 off the road (an index into :data:`OUTCOMES`).
        steps: ``(D, E)`` int: active steps of the episode (when it drove: the horizon,
            or a step less when the end of the track came on its last step).
        progress: ``(D, E)`` ``steps`` over the horizon: 1 drove the whole track (the
            ego's speed is constant, so this is the share of the track driven).
        mode: ``(D,)`` int mode of every demonstrator (as :attr:`Demonstrations.mode`).
        mode_names: static, as :attr:`Demonstrations.mode_names`.

    ``D`` counts every demonstrator in the order of the :class:`Demonstrations` ids,
    ``E`` the episodes each drove.
    """

    outcome: jax.Array
    steps: jax.Array
    progress: jax.Array
    mode: jax.Array
    mode_names: tuple = flax.struct.field(pytree_node=False, default=BUILTIN_NAMES)

    def summary(self) -> dict:
        """Per mode (over every partition and episode): ``episodes``, the shares ending
        in a ``collision``, ``off_road`` and either (``crashed``), and the
        ``median_steps`` and ``median_progress`` of an episode.

        Example:
            >>> import jax
            >>> from levjax import data, sim
            >>> _, ep = data.collect(jax.random.PRNGKey(0), sim.straight(300.0),
            ...                      {"safe": 2, "aggressive": 1}, per_demonstrator=10,
            ...                      num_cars=4, return_episodes=True)
            >>> s = ep.summary()
            >>> s["safe"]["crashed"], s["aggressive"]["crashed"], s["safe"]["median_progress"]
            (0.0, 1.0, 1.0)
        """
        outcome = np.asarray(self.outcome)
        mode = np.broadcast_to(np.asarray(self.mode)[..., None], outcome.shape).reshape(-1)
        outcome = outcome.reshape(-1)
        steps = np.asarray(self.steps).reshape(-1)
        progress = np.asarray(self.progress).reshape(-1)
        out = {}
        for k, name in enumerate(self.mode_names):
            m = mode == k
            if not m.any():
                continue
            out[name] = {
                "episodes": int(m.sum()),
                "collision": float(np.mean(outcome[m] == 1)),
                "off_road": float(np.mean(outcome[m] == 2)),
                "crashed": float(np.mean(outcome[m] != 0)),
                "median_steps": float(np.median(steps[m])),
                "median_progress": float(np.median(progress[m])),
            }
        return out


def _episode_outcomes(traj, D):
    """``(D, E)`` outcome, steps and progress of demonstrator-major rollouts."""
    hit = jnp.any(traj.collision, axis=-1)
    off = jnp.any(traj.off_road, axis=-1)
    outcome = jnp.where(hit, 1, jnp.where(off, 2, 0)).astype(jnp.int32)
    steps = jnp.sum(traj.active, axis=-1, dtype=jnp.int32)
    progress = steps / traj.active.shape[-1]
    return tuple(a.reshape(D, -1) for a in (outcome, steps, progress))


@dataclasses.dataclass(frozen=True, eq=False)
class Demonstrator:
    """A user-defined demonstrator type, collected beside the built-in ones.

    Attributes:
        mode: its label (a new name gets the next mode id; a built-in name shares that
            mode's id).
        policy_fn: ``policy_fn(params, features) -> (cos θ, sin θ)`` as for
            :func:`levjax.sim.rollout`, or with ``step_info=True``
            ``policy_fn(params, features, key=..., step=...)``: a fresh PRNG key and the
            step index every step (for random or time-dependent drivers); a
            ``policy_fn`` that also takes ``episode_key`` and ``episode`` gets the
            episode's own key and its index among this demonstrator's episodes (for a
            choice that holds for a stretch of an episode; :func:`levjax.sim.rollout`).
        params: a pytree whose leaves have a leading axis ``D``: one entry per
            demonstrator of this type (the same ``D`` demonstrators drive in every
            partition, each in its own scenarios).
        noise: execution-noise standard deviation (rad), a scalar or ``(D,)``; it is
            multiplied by ``noise_scale`` like the built-in drivers' own levels.
        noise_gate: its distance (m), a scalar or ``(D,)``, for
            ``collect_partitions(noise_gate="own")``: the perturbation stops while a car
            is that close ahead or beside (0: always perturbed; see
            :func:`levjax.sim.rollout`).
        step_info: pass ``key`` and ``step`` (and ``episode_key``, ``episode``) to
            ``policy_fn``.
    """

    mode: str
    policy_fn: Callable
    params: Any
    noise: Any = 0.0
    noise_gate: Any = 0.0
    step_info: bool = False

    @property
    def count(self) -> int:
        return _checks.stack_size(f"Demonstrator {self.mode!r}: params", self.params)


def mode_names(demonstrators=()) -> tuple:
    """The ``mode_names`` of data collected with these user-defined demonstrators."""
    names = list(BUILTIN_NAMES)
    for dm in demonstrators:
        if dm.mode not in names:
            names.append(dm.mode)
    return tuple(names)


def _episodes(per_demonstrator: int, num_counts: int = 1) -> int:
    # at least 4: an aggressive driver under correlated DART noise can end 3 episodes
    # within 50 steps (measured: the demo scale's 50 samples failed with 3)
    return max(4, math.ceil(per_demonstrator / 20), int(num_counts))


def _drive(
    fn, params, scen, keys, exec_noise, gate, *, track, sim_params, rho, features, T, E, info
):
    """One rollout per demonstrator-episode: params, scenarios, keys and noise levels
    all batched on their leading axis (demonstrator-major: row ``d * E + e`` is episode
    ``e`` of demonstrator ``d``)."""
    return sim.rollout_batch(
        fn,
        params,
        scen,
        track,
        sim_params,
        features=features,
        keys=keys,
        exec_noise=exec_noise,
        noise_corr=rho,
        noise_gate=gate,
        policy_axis=0,
        horizon=T,
        step_info=info,
        episodes=jnp.arange(keys.shape[0], dtype=jnp.int32) % E,
    )


def _pick(key, traj, D, per_demonstrator):
    """``per_demonstrator`` active steps of each of ``D`` demonstrators, uniformly."""
    F = traj.features.shape[-1]
    feats = traj.features.reshape(D, -1, F)
    acts = traj.actions.reshape(D, -1, 2)
    active = traj.active.reshape(D, -1)
    # Uniform sample without replacement among active steps (Gumbel top-k).
    score = jax.random.uniform(key, active.shape) + jnp.where(active, 0.0, -jnp.inf)
    _, idx = jax.lax.top_k(score, per_demonstrator)
    enough = jnp.all(jnp.take_along_axis(active, idx, axis=1))
    x = jnp.take_along_axis(feats, idx[..., None], axis=1).reshape(D * per_demonstrator, F)
    y = jnp.take_along_axis(acts, idx[..., None], axis=1).reshape(D * per_demonstrator, 2)
    return x, y, enough


def _collect_core(key, scen, scen_c, track, sim_params, noise, custom, *, groups, **static):
    """One partition. ``scen`` holds the built-in drivers' ``D * E`` scenarios, ``scen_c``
    the user-defined ones' (sampled outside: their count is static)."""
    mix, per, E, offset, tie, own = (
        static.pop(k) for k in ("mix", "per", "E", "offset", "tie", "own_gate")
    )
    drive = partial(_drive, track=track, sim_params=sim_params, rho=noise[1], E=E, **static)
    k_drv, k_noise, k_pick = jax.random.split(key, 3)
    xs, ys, modes, oks, ends, dmodes = [], [], [], [], [], []
    if mix:
        demos = sim.sample_demonstrators(
            k_drv, dict(mix), inexperienced_offset=offset, tie_break=tie
        )
        D = demos.mode.shape[0]
        params = jax.tree_util.tree_map(lambda a: jnp.repeat(a, E, axis=0), demos)
        keys = jax.random.split(k_noise, D * E)
        gate = params.threshold if own else jnp.broadcast_to(noise[2], (D * E,))
        traj = drive(
            sim.driver_policy, params, scen, keys, params.noise * noise[0], gate, info=False
        )
        x, y, ok = _pick(k_pick, traj, D, per)
        xs, ys, modes, oks = [x], [y], [jnp.repeat(demos.mode, per)], [ok]
        ends, dmodes = [_episode_outcomes(traj, D)], [demos.mode]
    start = 0
    for i, ((fn, info, D, mode_id), (pp, sd, gt)) in enumerate(zip(groups, custom, strict=True)):
        params = jax.tree_util.tree_map(lambda a: jnp.repeat(a, E, axis=0), pp)
        sc = jax.tree_util.tree_map(lambda a, s=start, n=D * E: a[s : s + n], scen_c)
        start += D * E
        keys = jax.random.split(jax.random.fold_in(k_noise, i + 1), D * E)
        gate = jnp.repeat(gt, E) if own else jnp.broadcast_to(noise[2], (D * E,))
        traj = drive(fn, params, sc, keys, jnp.repeat(sd, E) * noise[0], gate, info=info)
        x, y, ok = _pick(jax.random.fold_in(k_pick, i + 1), traj, D, per)
        xs.append(x)
        ys.append(y)
        modes.append(jnp.full((D * per,), mode_id, jnp.int32))
        oks.append(ok)
        ends.append(_episode_outcomes(traj, D))
        dmodes.append(jnp.full((D,), mode_id, jnp.int32))
    x, y, mode = jnp.concatenate(xs), jnp.concatenate(ys), jnp.concatenate(modes)
    who = jnp.repeat(jnp.arange(x.shape[0] // per, dtype=jnp.int32), per)
    episodes = Episodes(
        *(jnp.concatenate(a) for a in zip(*ends, strict=True)), jnp.concatenate(dmodes)
    )
    return Demonstrations(x, y, who, mode), episodes, jnp.stack(oks)


_STATIC = ("per", "features", "T", "mix", "offset", "tie", "E", "groups", "own_gate")


@partial(jax.jit, static_argnames=_STATIC)
def _partitions_impl(keys, scen, scen_c, track, sim_params, noise, custom, **static):
    def one(k, sc, scc):
        return _collect_core(k, sc, scc, track, sim_params, noise, custom, **static)

    return jax.vmap(one)(keys, scen, scen_c)


def _car_counts(num_cars) -> tuple[int, ...]:
    counts = (num_cars,) if np.ndim(num_cars) == 0 else tuple(np.asarray(num_cars).tolist())
    if not counts or any(int(c) != c or c < 0 for c in counts):
        raise ValueError(
            f"num_cars must be a count >= 0 or a non-empty list of them, got {num_cars}"
        )
    return tuple(int(c) for c in counts)


def collect(
    key, track: Track, mix: dict[str, int], **options
) -> Demonstrations | tuple[Demonstrations, Episodes]:
    """Collect ``per_demonstrator`` samples from each demonstrator of ``mix``, batched.

    :func:`collect_partitions` with one partition (``options`` are its keywords).

    Returns:
        :class:`Demonstrations` with ``n = per_demonstrator * D`` rows, ordered by
        demonstrator (safe ones first, then inexperienced, aggressive, then every
        user-defined :class:`Demonstrator` in the order given); with
        ``return_episodes=True`` the pair ``(demonstrations, episodes)``
        (:class:`Episodes`: how every episode ended).

    Example:
        >>> import jax
        >>> from levjax import data, sim
        >>> demos = data.collect(jax.random.PRNGKey(0), sim.straight(300.0),
        ...                      {"safe": 2, "aggressive": 1}, per_demonstrator=10,
        ...                      num_cars=(2, 4))
        >>> demos.x.shape, demos.demonstrator.tolist()[::10], demos.mode.tolist()[::10]
        ((30, 4), [0, 1, 2], [0, 0, 2])
    """
    parts = collect_partitions(key, 1, track, mix, **options)
    return jax.tree_util.tree_map(lambda a: a[0], parts)  # a pair's leaves too


def _scenarios(key, P, D, E, counts, track, start_offset, start_heading):
    """``(P, D * E)`` scenarios; episode ``e`` of every demonstrator has ``counts[e % C]``
    cars, all padded to ``max(counts)`` slots."""
    per_count = [
        sim.sample_scenarios(
            jax.random.fold_in(key, j) if len(counts) > 1 else key,
            P * D * E,
            c,
            track,
            max_cars=max(counts),
            start_offset=start_offset,
            start_heading=start_heading,
        )
        for j, c in enumerate(counts)
    ]
    which = jnp.tile(jnp.arange(E) % len(counts), P * D)
    return jax.tree_util.tree_map(
        lambda *a: jnp.stack(a)[which, jnp.arange(P * D * E)].reshape((P, D * E) + a[0].shape[1:]),
        *per_count,
    )


def collect_partitions(
    key,
    num_partitions: int,
    track: Track,
    mix: dict[str, int],
    *,
    demonstrators=(),
    per_demonstrator: int = 100,
    features: str = "front",
    num_cars=15,
    start_offset: float = 0.0,
    start_heading: float = 0.0,
    inexperienced_offset=sim.INEXPERIENCED_OFFSET,
    tie_break: str = "left",
    noise_scale: float = 1.0,
    noise_time: float = 0.0,
    noise_gate: float | str = "own",
    sim_params: sim.SimParams = sim.DEFAULT_PARAMS,
    episodes: int | None = None,
    return_episodes: bool = False,
) -> Demonstrations | tuple[Demonstrations, Episodes]:
    """``num_partitions`` independent data sets (the paper's 20 x 2,000), in one call.

    Args:
        key: PRNG key.
        num_partitions: ``P``.
        track: where to drive.
        mix: built-in demonstrator counts, e.g. ``{"safe": 14, "inexperienced": 3,
            "aggressive": 3}`` (may be empty when ``demonstrators`` is not).
        demonstrators: user-defined :class:`Demonstrator` types driving beside them.
        per_demonstrator: samples per demonstrator.
        features: ``"front"`` (4-d) or ``"front_back"`` (7-d) features.
        num_cars: cars per scenario, or a list of counts: then every demonstrator drives
            episodes at each of them in turn (at least one episode per count), so each
            demonstrator's data span the same traffic densities.
        start_offset, start_heading: random start pose of every episode (see
            :func:`levjax.sim.sample_scenarios`); 0 starts at the lane centre.
        inexperienced_offset: ``(lo, hi)`` range of the inexperienced drivers' offset
            (see :func:`levjax.sim.sample_demonstrators`).
        tie_break: the built-in demonstrators' choice between two equally free lanes
            (see :func:`levjax.sim.sample_demonstrators`).
        noise_scale: multiplies every demonstrator's execution noise (DART strength).
        noise_time: correlation time (s) of the execution noise; 0 = white noise, else
            an AR(1) process with ``ρ = exp(-dt / noise_time)`` (see
            :func:`levjax.sim.rollout`).
        noise_gate: when the execution noise is switched off (see
            :func:`levjax.sim.rollout`): ``"own"`` (default) while a car stands closer
            ahead than the demonstrator's own lane-change ``threshold`` (30-36 m), or
            beside it, or its body crosses the road edge — the built-in drivers are
            perturbed only on a clear road and concentrate in traffic, so the safe ones
            drive the whole track (measured under the paper's noise: 1-2 % of their
            episodes crash; a user-defined :class:`Demonstrator` uses its
            ``noise_gate``); a distance (m) for every demonstrator; 0 perturbs every
            step (the only behaviour before this option: the safe drivers then crashed
            in 84-93 % of their episodes under the paper's correlated noise).
        sim_params: simulator constants.
        episodes: episodes each demonstrator drives (its samples are drawn uniformly
            from all their active steps); default ``max(4, per_demonstrator / 20,
            len(num_cars))``. Raise it when episodes end early (a collision or leaving
            the road) and a demonstrator would drive fewer than ``per_demonstrator``
            steps; at least one per car count.
        return_episodes: also return how every episode ended (:class:`Episodes`).

    Each partition has its own built-in demonstrators (ids ``0..D-1`` local to it; the
    user-defined ones follow them). Returns :class:`Demonstrations` with a leading
    partition axis ``P`` (and, with ``return_episodes``, :class:`Episodes` with it too).
    Adding user-defined demonstrators leaves the built-in ones' data unchanged (they
    draw from their own random streams).
    """
    if int(num_partitions) < 1:
        raise ValueError(f"num_partitions must be >= 1, got {num_partitions}")
    sim.feature_dim(features)
    if int(per_demonstrator) < 1:
        raise ValueError(f"per_demonstrator must be >= 1, got {per_demonstrator}")
    counts = _car_counts(num_cars)
    if not (float(noise_scale) >= 0 and float(noise_time) >= 0):
        raise ValueError(
            f"noise_scale and noise_time must be >= 0, got {noise_scale}, {noise_time}"
        )
    demonstrators = tuple(demonstrators)
    for dm in demonstrators:
        if not isinstance(dm, Demonstrator):
            raise ValueError(f"demonstrators must be Demonstrator objects, got {type(dm).__name__}")
    rho = math.exp(-float(sim_params.dt) / float(noise_time)) if noise_time > 0 else 0.0
    own_gate = isinstance(noise_gate, str)
    if own_gate and noise_gate != "own":
        raise ValueError(f"noise_gate must be 'own' or a distance >= 0 (m), got {noise_gate!r}")
    if not own_gate and not float(noise_gate) >= 0:
        raise ValueError(f"noise_gate must be 'own' or a distance >= 0 (m), got {noise_gate}")
    gate = 0.0 if own_gate else float(noise_gate)
    offset = tuple(float(v) for v in inexperienced_offset)
    mix = {m: int(v) for m, v in mix.items() if int(v) != 0 or m not in sim.MODES}
    if mix or not demonstrators:
        demo0 = sim.sample_demonstrators(
            jax.random.PRNGKey(0), mix, inexperienced_offset=offset, tie_break=tie_break
        )
        D = int(demo0.mode.shape[0])
    else:
        D = 0
    names = mode_names(demonstrators)
    groups, custom = [], []
    for dm in demonstrators:
        n = dm.count
        sd = jnp.broadcast_to(jnp.asarray(dm.noise, jnp.result_type(float)), (n,))
        if not np.all(np.asarray(dm.noise_gate, np.float64) >= 0):
            raise ValueError(
                f"Demonstrator {dm.mode!r}: noise_gate must be >= 0 (m), got {dm.noise_gate}"
            )
        gt = jnp.broadcast_to(jnp.asarray(dm.noise_gate, jnp.result_type(float)), (n,))
        groups.append((dm.policy_fn, bool(dm.step_info), n, names.index(dm.mode)))
        custom.append((dm.params, sd, gt))
    P = int(num_partitions)
    if episodes is None:
        E = _episodes(int(per_demonstrator), len(counts))
    elif int(episodes) != episodes or int(episodes) < len(counts):
        raise ValueError(
            f"episodes must be an integer >= {len(counts)} (one per car count), got {episodes}"
        )
    else:
        E = int(episodes)
    k_sc, k = jax.random.split(key)
    start = (start_offset, start_heading)
    scen = _scenarios(k_sc, P, D, E, counts, track, *start) if D else None
    Dc = sum(g[2] for g in groups)
    k_c = jax.random.fold_in(k_sc, 7919)  # the user-defined demonstrators' own stream
    scen_c = _scenarios(k_c, P, Dc, E, counts, track, *start) if Dc else None
    demos, ended_eps, enough = _partitions_impl(
        jax.random.split(k, P),
        scen,
        scen_c,
        sim.track.padded(track),  # one compile for the straight and the curved track
        sim_params,
        jnp.asarray([float(noise_scale), rho, gate]),
        tuple(custom),
        T=sim.num_steps(track, sim_params),
        mix=tuple(sorted(mix.items())),
        per=int(per_demonstrator),
        features=features,
        offset=offset,
        tie=tie_break,
        E=E,
        groups=tuple(groups),
        own_gate=own_gate,
    )
    ended_eps = ended_eps.replace(mode_names=names)
    short = np.logical_not(np.asarray(enough).all(axis=0)).reshape(
        -1
    )  # per group: the built-in ones, each type
    if short.any():
        labels = (["built-in"] if D else []) + [dm.mode for dm in demonstrators]
        ended = "; ".join(
            f"{name}: {v['crashed']:.0%} crashed, median {v['median_steps']:.0f} steps"
            for name, v in ended_eps.summary().items()
        )
        raise RuntimeError(
            f"a {'/'.join(w for w, s_ in zip(labels, short.tolist(), strict=True) if s_)} "
            f"demonstrator ended its {E} episodes before driving {per_demonstrator} steps "
            f"({ended}): pass a larger episodes= or less execution noise"
        )
    demos = demos.replace(mode_names=names)
    return (demos, ended_eps) if return_episodes else demos
