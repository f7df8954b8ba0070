"""Demonstration data sets: collect them in the simulator, partition them, save and load.

Collection (DART-style): every demonstrator drives its own random scenarios while its
*executed* heading carries small random perturbations (its ``noise``); what is recorded
is its *intended* heading in the states it actually visited, so the data include
recovery states. An episode ends at a collision or when leaving the road (as in
:mod:`levjax.sim.rollouts`), and the demonstrator then starts a fresh episode in a new random
scenario: each demonstrator drives ``episodes`` episodes and contributes
``per_demonstrator`` samples drawn uniformly from all the steps it drove before those
ends. (So an aggressive driver's samples are its approaches to the cars it then hits.)
"""

from __future__ import annotations

import math
from functools import partial
from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from levjax import sim
from levjax._io import atomic_write
from levjax.sim import Track

__all__ = [
    "SCHEMA_VERSION",
    "Demonstrations",
    "collect",
    "collect_partitions",
    "load",
    "partition",
    "save",
]

SCHEMA_VERSION = 1


@flax.struct.dataclass
class Demonstrations:
    """Demonstrations (optionally with a leading partition axis ``P``).

    Attributes:
        x: ``(n, d)`` features.
        y: ``(n, 2)`` ``(cos, sin)`` of the demonstrator's intended heading.
        demonstrator: ``(n,)`` int demonstrator id (the group for leverage optimisation).
        mode: ``(n,)`` int true mode (0 safe, 1 inexperienced, 2 aggressive): for
            evaluation only; no learning code reads it.
    """

    x: jax.Array
    y: jax.Array
    demonstrator: jax.Array
    mode: jax.Array

    @property
    def num_demonstrations(self) -> int:
        return int(self.x.shape[-2])


def _episodes(per_demonstrator: int, num_counts: int = 1) -> int:
    # at least 4: an aggressive driver under correlated DART noise can end 3 episodes
    # within 50 steps (measured: the demo scale's 50 samples failed with 3)
    return max(4, math.ceil(per_demonstrator / 20), int(num_counts))


def _collect_core(
    key, scen, track, sim_params, noise, *, mix, per_demonstrator, kind, T, offset, tie, E
):
    """``scen`` holds ``D * E`` scenarios (sampled outside: their count is static)."""
    k_drv, k_noise, k_pick = jax.random.split(key, 3)
    demos = sim.sample_demonstrators(k_drv, dict(mix), inexperienced_offset=offset, tie_break=tie)
    D = demos.mode.shape[0]
    params = jax.tree_util.tree_map(lambda a: jnp.repeat(a, E, axis=0), demos)
    keys = jax.random.split(k_noise, D * E)

    def one(dp, sc, k):
        return sim.rollout(
            sim.driver_policy,
            dp,
            sc,
            track,
            sim_params,
            kind=kind,
            key=k,
            exec_noise=dp.noise * noise[0],
            noise_corr=noise[1],
            horizon=T,
        )

    traj = jax.vmap(one)(params, scen, keys)
    F = traj.features.shape[-1]
    feats = traj.features.reshape(D, E * T, F)
    acts = traj.actions.reshape(D, E * T, 2)
    active = traj.active.reshape(D, E * T)
    # Uniform sample without replacement among active steps (Gumbel top-k).
    score = jax.random.uniform(k_pick, active.shape) + jnp.where(active, 0.0, -jnp.inf)
    _, idx = jax.lax.top_k(score, per_demonstrator)
    enough = jnp.all(jnp.take_along_axis(active, idx, axis=1))
    x = jnp.take_along_axis(feats, idx[..., None], axis=1).reshape(D * per_demonstrator, F)
    y = jnp.take_along_axis(acts, idx[..., None], axis=1).reshape(D * per_demonstrator, 2)
    who = jnp.repeat(jnp.arange(D, dtype=jnp.int32), per_demonstrator)
    mode = jnp.repeat(demos.mode, per_demonstrator)
    return Demonstrations(x, y, who, mode), enough


_STATIC = ("per_demonstrator", "kind", "T", "mix", "offset", "tie", "E")


@partial(jax.jit, static_argnames=_STATIC)
def _partitions_impl(keys, scen, track, sim_params, noise, **static):
    def one(k, sc):
        return _collect_core(k, sc, track, sim_params, noise, **static)

    return jax.vmap(one)(keys, scen)


def _car_counts(num_cars) -> tuple[int, ...]:
    counts = (num_cars,) if np.ndim(num_cars) == 0 else tuple(np.asarray(num_cars).tolist())
    if not counts or any(int(c) != c or c < 0 for c in counts):
        raise ValueError(
            f"num_cars must be a count >= 0 or a non-empty list of them, got {num_cars}"
        )
    return tuple(int(c) for c in counts)


def collect(key, track: Track, mix: dict[str, int], **options) -> Demonstrations:
    """Collect ``per_demonstrator`` samples from each demonstrator of ``mix``, batched.

    :func:`collect_partitions` with one partition (``options`` are its keywords).

    Returns:
        :class:`Demonstrations` with ``n = per_demonstrator * sum(mix.values())`` rows,
        ordered by demonstrator (safe ones first, then inexperienced, then aggressive).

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
    return jax.tree_util.tree_map(lambda a: a[0], parts)


def collect_partitions(
    key,
    num_partitions: int,
    track: Track,
    mix: dict[str, int],
    *,
    per_demonstrator: int = 100,
    kind: str = "front",
    num_cars=15,
    start_offset: float = 0.0,
    start_heading: float = 0.0,
    inexperienced_offset=sim.INEXPERIENCED_OFFSET,
    tie_break: str = "left",
    noise_scale: float = 1.0,
    noise_time: float = 0.0,
    sim_params: sim.SimParams = sim.DEFAULT_PARAMS,
) -> Demonstrations:
    """``num_partitions`` independent data sets (the paper's 20 x 2,000), in one call.

    Args:
        key: PRNG key.
        num_partitions: ``P``.
        track: where to drive.
        mix: demonstrator counts, e.g. ``{"safe": 14, "inexperienced": 3, "aggressive": 3}``.
        per_demonstrator: samples per demonstrator.
        kind: ``"front"`` (4-d) or ``"front_back"`` (7-d) features.
        num_cars: cars per scenario, or a list of counts: then every demonstrator drives
            episodes at each of them in turn (at least one episode per count), so each
            demonstrator's data span the same traffic densities.
        start_offset, start_heading: random start pose of every episode (see
            :func:`levjax.sim.sample_scenarios`); 0 starts at the lane centre.
        inexperienced_offset: ``(lo, hi)`` range of the inexperienced drivers' offset
            (see :func:`levjax.sim.sample_demonstrators`).
        tie_break: the demonstrators' choice between two equally free lanes
            (see :func:`levjax.sim.sample_demonstrators`).
        noise_scale: multiplies every demonstrator's execution noise (DART strength).
        noise_time: correlation time (s) of the execution noise; 0 = white noise, else
            an AR(1) process with ``ρ = exp(-dt / noise_time)`` (see
            :func:`levjax.sim.rollout`).
        sim_params: simulator constants.

    Each partition has its own demonstrators (ids ``0..D-1`` local to it). Returns
    :class:`Demonstrations` with a leading partition axis ``P``.
    """
    if int(num_partitions) < 1:
        raise ValueError(f"num_partitions must be >= 1, got {num_partitions}")
    sim.feature_dim(kind)
    if int(per_demonstrator) < 1:
        raise ValueError(f"per_demonstrator must be >= 1, got {per_demonstrator}")
    counts = _car_counts(num_cars)
    if not (float(noise_scale) >= 0 and float(noise_time) >= 0):
        raise ValueError(
            f"noise_scale and noise_time must be >= 0, got {noise_scale}, {noise_time}"
        )
    rho = math.exp(-float(sim_params.dt) / float(noise_time)) if noise_time > 0 else 0.0
    offset = tuple(float(v) for v in inexperienced_offset)
    demo0 = sim.sample_demonstrators(
        jax.random.PRNGKey(0), mix, inexperienced_offset=offset, tie_break=tie_break
    )
    P, D = int(num_partitions), int(demo0.mode.shape[0])
    E = _episodes(int(per_demonstrator), len(counts))
    k_sc, k = jax.random.split(key)
    # Episode e of every demonstrator drives counts[e % C] cars; all slots padded to max.
    per_count = [
        sim.sample_scenarios(
            jax.random.fold_in(k_sc, j) if len(counts) > 1 else k_sc,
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
    scen = jax.tree_util.tree_map(
        lambda *a: jnp.stack(a)[which, jnp.arange(P * D * E)].reshape((P, D * E) + a[0].shape[1:]),
        *per_count,
    )
    static = dict(
        mix=tuple(sorted((m, int(v)) for m, v in mix.items())),
        per_demonstrator=int(per_demonstrator),
        kind=kind,
        offset=offset,
        tie=tie_break,
        E=E,
    )
    demos, enough = _partitions_impl(
        jax.random.split(k, P),
        scen,
        track,
        sim_params,
        jnp.asarray([float(noise_scale), rho]),
        T=sim.num_steps(track, sim_params),
        **static,
    )
    if not bool(jnp.all(enough)):
        raise RuntimeError("a demonstrator ended its episodes before driving enough steps")
    return demos


_FIELDS = {"x": np.floating, "y": np.floating, "demonstrator": np.integer, "mode": np.integer}


def save(path, demos: Demonstrations) -> Path:
    """Write ``demos`` to ``path`` (``.npz``) atomically: a temporary file in the same
    folder, then a rename, so an existing file is never left half-written."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    arrays = {k: np.asarray(getattr(demos, k)) for k in _FIELDS}
    return atomic_write(
        path, lambda f: np.savez(f, schema_version=np.int64(SCHEMA_VERSION), **arrays)
    )


def load(path) -> Demonstrations:
    """Read a file written by :func:`save` (no pickle); clear errors for bad files."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except Exception as err:  # zipfile / format errors: truncated or not an npz
        raise ValueError(f"{path}: not a readable levjax demonstrations file ({err})") from None
    version = data.get("schema_version")
    if version is None or int(version) != SCHEMA_VERSION:
        raise ValueError(f"{path}: schema_version {version} is not {SCHEMA_VERSION}")
    for name, kind in _FIELDS.items():
        if name not in data:
            raise ValueError(f"{path}: missing field {name!r}")
        if not np.issubdtype(data[name].dtype, kind):
            raise ValueError(f"{path}: field {name!r} has dtype {data[name].dtype}")
    x, y = data["x"], data["y"]
    lead = x.shape[:-1]
    if x.ndim < 2 or y.shape != lead + (2,):
        raise ValueError(f"{path}: y must have shape {lead + (2,)}, got {y.shape}")
    for name in ("demonstrator", "mode"):
        if data[name].shape != lead:
            raise ValueError(f"{path}: {name} must have shape {lead}, got {data[name].shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError(f"{path}: x or y holds NaN or inf")
    return Demonstrations(
        jnp.asarray(x), jnp.asarray(y), jnp.asarray(data["demonstrator"]), jnp.asarray(data["mode"])
    )


def partition(x, y, groups, size: int, *, key=None):
    """Split a data set by group into partitions of about ``size`` points, groups kept whole.

    Groups are dealt (in a random order when ``key`` is given) into
    ``P = max(1, round(n / size))`` partitions, each new group to the currently smallest
    partition. The result is padded to a common length with group id ``-1`` (the padding
    scheme of :func:`levjax.leverage.optimize_partitions`), and group ids are renumbered
    ``0..G_p-1`` inside each partition.

    Args:
        x: ``(n, d)``; y: ``(n,)`` or ``(n, p)``; groups: ``(n,)`` int ids.
        size: target partition size (points).
        key: optional PRNG key for the order in which groups are dealt.

    Returns:
        ``(x_parts (P, L, d), y_parts (P, L[, p]), group_parts (P, L), index (P, L))`` where
        ``index`` maps each slot back to its row in the input (``-1`` for padding).
    """
    x = np.asarray(x)
    y = np.asarray(y)
    g = np.asarray(groups)
    if x.shape[0] != y.shape[0] or g.shape != (x.shape[0],):
        raise ValueError(
            f"x, y and groups must share their first axis, got {x.shape}, {y.shape}, {g.shape}"
        )
    if int(size) < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    ids, counts = np.unique(g, return_counts=True)
    order = np.arange(ids.size)
    if key is not None:
        order = np.asarray(jax.random.permutation(key, ids.size))
    P = max(1, int(round(x.shape[0] / int(size))))
    P = min(P, ids.size)
    loads = np.zeros(P, np.int64)
    assign = np.empty(ids.size, np.int64)
    for i in order:  # setup over groups (tens), not data points
        p = int(np.argmin(loads))
        assign[i] = p
        loads[p] += counts[i]
    L = int(loads.max())
    index = np.full((P, L), -1, np.int64)
    gparts = np.full((P, L), -1, np.int32)
    for p in range(P):
        mine = np.flatnonzero(assign == p)
        rows = np.flatnonzero(np.isin(g, ids[mine]))
        index[p, : rows.size] = rows
        gparts[p, : rows.size] = np.searchsorted(ids[mine], g[rows])
    safe = np.maximum(index, 0)
    xp = np.where((index >= 0)[..., None], x[safe], 0)
    yp = np.where((index >= 0).reshape(index.shape + (1,) * (y.ndim - 1)), y[safe], 0)
    return xp, yp, gparts, index
