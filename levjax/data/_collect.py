"""Collecting demonstrations in the simulator: built-in and user-defined demonstrators."""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from functools import partial
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks, _trees, sim
from levjax.data._types import (
    Demonstrations,
    Demonstrator,
    Episodes,
    mode_names,
)
from levjax.sim import Track
from levjax.sim.scenarios import car_counts
from levjax.sim.track import check_track

if TYPE_CHECKING:
    from jax.typing import ArrayLike

__all__ = ["collect", "collect_partitions"]


def _episode_outcomes(traj, D):
    """``(D, E)`` outcome, steps and progress of demonstrator-major rollouts."""
    hit = jnp.any(traj.collision, axis=-1)
    off = jnp.any(traj.off_road, axis=-1)
    outcome = jnp.where(hit, 1, jnp.where(off, 2, 0)).astype(jnp.int32)
    steps = jnp.sum(traj.active, axis=-1, dtype=jnp.int32)
    progress = steps / traj.active.shape[-1]
    return tuple(a.reshape(D, -1) for a in (outcome, steps, progress))


def _episodes(per_demonstrator: int, num_counts: int = 1) -> int:
    # at least 4: an aggressive driver under correlated DART noise can end 3 episodes
    # within 50 steps (measured: the demo scale's 50 samples failed with 3)
    return max(4, math.ceil(per_demonstrator / 20), int(num_counts))


@functools.cache
def _driving_view(features: str) -> str:
    """The name of a feature set the built-in demonstrators drive with whose features
    after its first four are ``features``'s: ``features`` itself when it starts with the
    front distances and the deviation, else ``"front+<features>"`` (registered once: the
    front four, then ``features``'s own). The demonstrators read the front four; the
    collection records the rest."""
    fs = sim.get_feature_set(features)
    if fs.drivable:
        return features
    front = sim.FEATURE_NAMES["front"]
    clash = [n for n in fs.names if n in front]
    if clash:
        raise ValueError(
            f"features={features!r} holds {clash} but does not start with {list(front)}: "
            "put the front distances and the deviation first, or collect it with "
            "demonstrators= of your own"
        )
    base = fs.fn
    view = sim.FeatureSet(
        f"front+{features}",
        front + fs.names,
        lambda p: jnp.concatenate([p.front, p.dev[None], jnp.asarray(base(p)).astype(p.dev.dtype)]),
        label=f"front + {fs.display}",
        salt=fs.key_salt,
        cars=fs.cars,
    )
    return sim.register_feature_set(view).name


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


def _finite(traj):
    """Whether every active step's action and features are finite (one flag)."""
    ok = jnp.all(jnp.isfinite(traj.actions), axis=-1) & jnp.all(jnp.isfinite(traj.features), -1)
    return jnp.all(ok | ~traj.active)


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
    xs, ys, modes, oks, ends, dmodes, fins = [], [], [], [], [], [], []
    if mix:
        demos = sim.sample_demonstrators(
            k_drv, dict(mix), inexperienced_offset=offset, tie_break=tie
        )
        D = demos.mode.shape[0]
        params = jax.tree_util.tree_map(lambda a: jnp.repeat(a, E, axis=0), demos)
        keys = jax.random.split(k_noise, D * E)
        gate = params.threshold if own else jnp.broadcast_to(noise[2], (D * E,))
        view = _driving_view(static["features"])
        traj = drive(
            sim.driver_policy,
            params,
            scen,
            keys,
            params.noise * noise[0],
            gate,
            info=False,
            features=view,
        )
        if view != static["features"]:  # the demonstrators' front four: not recorded
            traj = traj.replace(features=traj.features[..., len(sim.FEATURE_NAMES["front"]) :])
        x, y, ok = _pick(k_pick, traj, D, per)
        xs, ys, modes, oks = [x], [y], [jnp.repeat(demos.mode, per)], [ok]
        ends, dmodes, fins = [_episode_outcomes(traj, D)], [demos.mode], [_finite(traj)]
    start = 0
    for i, (group, (pp, sd, gt)) in enumerate(zip(groups, custom, strict=True)):
        fn, info, D, mode_id, label = group
        params = jax.tree_util.tree_map(lambda a: jnp.repeat(a, E, axis=0), pp)
        sc = jax.tree_util.tree_map(lambda a, s=start, n=D * E: a[s : s + n], scen_c)
        start += D * E
        keys = jax.random.split(jax.random.fold_in(k_noise, i + 1), D * E)
        gate = jnp.repeat(gt, E) if own else jnp.broadcast_to(noise[2], (D * E,))
        try:
            traj = drive(fn, params, sc, keys, jnp.repeat(sd, E) * noise[0], gate, info=info)
        except ValueError as err:  # raised while tracing its policy_fn: name whose it is
            raise ValueError(f"Demonstrator {label!r}: {err}") from None
        fins.append(_finite(traj))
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
    return Demonstrations(x, y, who, mode), episodes, jnp.stack(oks), jnp.stack(fins)


_STATIC = ("per", "features", "T", "mix", "offset", "tie", "E", "groups", "own_gate")


@partial(jax.jit, static_argnames=_STATIC)
def _partitions_jit(keys, scen, scen_c, track, sim_params, noise, custom, **static):
    def one(k, sc, scc):
        return _collect_core(k, sc, scc, track, sim_params, noise, custom, **static)

    return jax.vmap(one)(keys, scen, scen_c)


def collect(
    key: ArrayLike, track: Track, mix: dict[str, int], **options: Any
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
    return _trees.index(parts, 0)  # a pair's leaves too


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
    return _interleave(per_count, P, D * E, E)


@partial(jax.jit, static_argnums=(1, 2, 3))
def _interleave(per_count, P: int, DE: int, E: int):
    """One batch of ``(P, DE)`` scenarios from one batch of ``P * DE`` per car count: episode
    ``e`` of each demonstrator from car count ``e % len(per_count)`` (one program for the
    whole tree, not one eager operation per leaf)."""
    which = jnp.tile(jnp.arange(E) % len(per_count), P * DE // E)
    return jax.tree_util.tree_map(
        lambda *a: jnp.stack(a)[which, jnp.arange(P * DE)].reshape((P, DE) + a[0].shape[1:]),
        *per_count,
    )


def collect_partitions(
    key: ArrayLike,
    num_partitions: int,
    track: Track,
    mix: dict[str, int],
    *,
    demonstrators: Sequence[Demonstrator] = (),
    per_demonstrator: int = 100,
    features: str = "front",
    num_cars: int | Sequence[int] = 15,
    start_offset: float = 0.0,
    start_heading: float = 0.0,
    inexperienced_offset: tuple[float, float] = sim.INEXPERIENCED_OFFSET,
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
        features: ``"front"`` (4-d), ``"front_back"`` (7-d) or any registered feature
            set (:func:`levjax.sim.register_feature_set`): what is recorded. The
            built-in demonstrators drive by the front distances and the deviation; for a
            set that does not start with them (e.g. ``"lidar"``) they read them beside
            it (through a set ``"front+<features>"`` registered on first use) and only
            the set's own features are recorded, so the data are the same drives, step
            for step, as those of a set that adds the front four to it (``"lidar"``'s
            are ``"front_lidar"``'s last 32 columns, for the same key).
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
    key = _checks.check_key("key", key)
    P = _checks.check_count("num_partitions", num_partitions)
    sim.feature_dim(features)
    check_track(track)
    sim.check_params(sim_params)
    per_demonstrator = _checks.check_count("per_demonstrator", per_demonstrator)
    rho, own_gate, gate = _noise_settings(noise_scale, noise_time, noise_gate, sim_params)
    if isinstance(demonstrators, Demonstrator):
        demonstrators = (demonstrators,)
    try:
        demonstrators = tuple(demonstrators)
    except TypeError:
        raise ValueError(
            f"demonstrators must be a list of Demonstrator objects, got {demonstrators!r:.60}"
        ) from None
    for dm in demonstrators:
        if not isinstance(dm, Demonstrator):
            raise ValueError(f"demonstrators must be Demonstrator objects, got {type(dm).__name__}")
        dm.check()
    try:
        offset = tuple(float(v) for v in inexperienced_offset)
    except (TypeError, ValueError):
        raise ValueError(
            f"inexperienced_offset must be (lo, hi), got {inexperienced_offset!r:.60}"
        ) from None
    if not isinstance(mix, Mapping):
        raise ValueError(f"mix must be a dict of counts per mode, got {type(mix).__name__}")
    mix = {m: _checks.check_count(f"mix[{m!r}]", v, 0) for m, v in mix.items()}
    mix = {m: v for m, v in mix.items() if v != 0 or m not in sim.MODES}
    if mix:
        _driving_view(features)  # a feature set they cannot drive with: refused here
    if mix or not demonstrators:
        demo0 = sim.sample_demonstrators(
            jax.random.PRNGKey(0), mix, inexperienced_offset=offset, tie_break=tie_break
        )
        D = int(demo0.mode.shape[0])
    else:
        D = 0
    counts = car_counts(num_cars, track)
    names = mode_names(demonstrators)
    groups, custom = _custom_groups(demonstrators, names)
    if episodes is None:
        E = _episodes(per_demonstrator, len(counts))
    else:
        E = _checks.check_count("episodes (one per car count at least)", episodes, len(counts))
    k_sc, k = jax.random.split(key)
    start = (start_offset, start_heading)
    scen = _scenarios(k_sc, P, D, E, counts, track, *start) if D else None
    Dc = sum(g[2] for g in groups)
    k_c = jax.random.fold_in(k_sc, 7919)  # the user-defined demonstrators' own stream
    scen_c = _scenarios(k_c, P, Dc, E, counts, track, *start) if Dc else None
    demos, ended_eps, enough, finite = _partitions_jit(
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
    labels = (["built-in"] if D else []) + [dm.mode for dm in demonstrators]
    bad = np.logical_not(np.asarray(finite).all(axis=0)).reshape(-1)
    if bad.any():
        who = ", ".join(repr(w) for w, b in zip(labels, bad.tolist(), strict=True) if b)
        raise ValueError(
            f"the {who} demonstrator's actions (or the states they led to) hold NaN or inf: "
            "a Demonstrator's policy_fn must return a finite (cos θ, sin θ) at every step "
            "(nothing was collected)"
        )
    short = np.logical_not(np.asarray(enough).all(axis=0)).reshape(
        -1
    )  # per group: the built-in ones, each type
    if short.any():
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


def _noise_settings(noise_scale, noise_time, noise_gate, sim_params):
    """``(ρ, own_gate, gate)``: the execution noise's AR(1) coefficient, whether each
    demonstrator's own gate applies, and the common gate distance (all checked)."""
    noise_scale = _checks.check_real("noise_scale", noise_scale, 0.0)
    noise_time = _checks.check_real("noise_time", noise_time, 0.0)
    rho = math.exp(-float(sim_params.dt) / noise_time) if noise_time > 0 else 0.0
    own_gate = isinstance(noise_gate, str)
    if own_gate and noise_gate != "own":
        raise ValueError(f"noise_gate must be 'own' or a distance >= 0 (m), got {noise_gate!r}")
    if not own_gate:
        try:
            noise_gate = _checks.check_real("noise_gate", noise_gate, 0.0)
        except ValueError:
            raise ValueError(
                f"noise_gate must be 'own' or a finite distance >= 0 (m), got {noise_gate!r:.60}"
            ) from None
    return rho, own_gate, 0.0 if own_gate else noise_gate


def _custom_groups(demonstrators, names):
    """The static ``(policy_fn, step_info, count, mode id)`` and the traced ``(params,
    noise, gate)`` of every user-defined demonstrator type."""
    groups, custom = [], []
    for dm in demonstrators:
        n = dm.count
        # shapes () or (n,) and values finite and >= 0: checked when dm was made
        sd = jnp.broadcast_to(jnp.asarray(dm.noise, jnp.result_type(float)), (n,))
        gt = jnp.broadcast_to(jnp.asarray(dm.noise_gate, jnp.result_type(float)), (n,))
        groups.append((dm.policy_fn, bool(dm.step_info), n, names.index(dm.mode), dm.mode))
        custom.append((dm.params, sd, gt))
    return groups, custom
