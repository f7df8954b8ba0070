"""Demonstration data sets: collect them in the simulator, partition them, save and load.

Collection (DART-style): every demonstrator drives its own random scenarios while its
*executed* heading carries small random perturbations (its ``noise``); what is recorded
is its *intended* heading in the states it actually visited, so the data include
recovery states. An episode ends at a collision or when leaving the road (as in
:mod:`levjax.sim.env`), and the demonstrator then starts a fresh episode in a new random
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

from levjax._io import atomic_write
from levjax.sim import drivers as drv
from levjax.sim import env
from levjax.sim.track import Track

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


def _episodes(per_demonstrator: int) -> int:
    return max(2, math.ceil(per_demonstrator / 20))


def _collect_core(key, scen, track, sim_params, *, mix, per_demonstrator, kind, T):
    """``scen`` holds ``D * E`` scenarios (sampled outside: their count is static)."""
    k_drv, k_noise, k_pick = jax.random.split(key, 3)
    demos = drv.sample_demonstrators(k_drv, dict(mix))
    D = demos.mode.shape[0]
    E = _episodes(per_demonstrator)
    params = jax.tree_util.tree_map(lambda a: jnp.repeat(a, E, axis=0), demos)
    keys = jax.random.split(k_noise, D * E)

    def one(dp, sc, k):
        return env.rollout(
            drv.driver_policy,
            dp,
            sc,
            track,
            sim_params,
            kind=kind,
            key=k,
            exec_noise=dp.noise,
            num_steps_=T,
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


_STATIC = ("per_demonstrator", "kind", "T", "mix")


@partial(jax.jit, static_argnames=_STATIC)
def _partitions_impl(keys, scen, track, sim_params, **static):
    return jax.vmap(lambda k, sc: _collect_core(k, sc, track, sim_params, **static))(keys, scen)


def _check_collect_args(mix, per_demonstrator, kind, num_cars):
    env.feature_dim(kind)
    if int(per_demonstrator) < 1:
        raise ValueError(f"per_demonstrator must be >= 1, got {per_demonstrator}")
    if int(num_cars) < 0:
        raise ValueError(f"num_cars must be >= 0, got {num_cars}")
    drv.sample_demonstrators(jax.random.PRNGKey(0), mix)  # validates the mix
    return tuple(sorted((k, int(v)) for k, v in mix.items()))


def collect(
    key,
    track: Track,
    mix: dict[str, int],
    *,
    per_demonstrator: int = 100,
    kind: str = "front",
    num_cars: int = 15,
    sim_params: env.SimParams = env.DEFAULT_PARAMS,
) -> Demonstrations:
    """Collect ``per_demonstrator`` samples from each demonstrator of ``mix``, batched.

    Args:
        key: PRNG key.
        track: where to drive.
        mix: demonstrator counts, e.g. ``{"safe": 14, "inexperienced": 3, "aggressive": 3}``.
        per_demonstrator: samples per demonstrator.
        kind: ``"front"`` (4-d) or ``"front_back"`` (7-d) features.
        num_cars: cars per scenario.
        sim_params: simulator constants.

    Returns:
        :class:`Demonstrations` with ``n = per_demonstrator * sum(mix.values())`` rows,
        ordered by demonstrator (safe ones first, then inexperienced, then aggressive).
    """
    parts = collect_partitions(
        key,
        1,
        track,
        mix,
        per_demonstrator=per_demonstrator,
        kind=kind,
        num_cars=num_cars,
        sim_params=sim_params,
    )
    return jax.tree_util.tree_map(lambda a: a[0], parts)


def collect_partitions(
    key,
    num_partitions: int,
    track: Track,
    mix: dict[str, int],
    *,
    per_demonstrator: int = 100,
    kind: str = "front",
    num_cars: int = 15,
    sim_params: env.SimParams = env.DEFAULT_PARAMS,
) -> Demonstrations:
    """``num_partitions`` independent data sets (the paper's 20 x 2,000), in one call.

    Each partition has its own demonstrators (ids ``0..D-1`` local to it). Returns
    :class:`Demonstrations` with a leading partition axis ``P``.
    """
    if int(num_partitions) < 1:
        raise ValueError(f"num_partitions must be >= 1, got {num_partitions}")
    mix_t = _check_collect_args(mix, per_demonstrator, kind, num_cars)
    P = int(num_partitions)
    count = sum(v for _, v in mix_t) * _episodes(int(per_demonstrator))
    k_sc, k = jax.random.split(key)
    scen = env.sample_scenarios(k_sc, P * count, int(num_cars), track)
    scen = jax.tree_util.tree_map(lambda a: a.reshape((P, count) + a.shape[1:]), scen)
    static = dict(mix=mix_t, per_demonstrator=int(per_demonstrator), kind=kind)
    demos, enough = _partitions_impl(
        jax.random.split(k, P),
        scen,
        track,
        sim_params,
        T=env.num_steps(track, sim_params),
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
