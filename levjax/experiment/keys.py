"""What every pipeline stage reads from a :class:`Config`, and the cache keys that hash it.

Each key hashes exactly the options its stage reads (and the key of the stage it reads
from), so changing a :class:`Config` field recomputes the stages that depend on it and no
others (tests/test_experiment.py changes every field in turn).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax

from levjax import baselines, data, sim
from levjax.experiment.cache import digest
from levjax.experiment.config import Config
from levjax.experiment.names import TRACKS
from levjax.variants import get_variant

if TYPE_CHECKING:
    from jax import Array

__all__ = [
    "CONFIG_OPTIONS",
    "collect_key",
    "collect_options",
    "eval_key",
    "evaluation_key",
    "hashed_options",
    "is_network",
    "learner_of",
    "leverage_key",
    "net_options",
    "num_inits",
    "policy_key",
    "policy_options",
    "stage_keys",
    "stopping_options",
    "training_partitions",
]


def collect_options(cfg: Config) -> dict:
    """The :func:`levjax.data.collect_partitions` keywords of ``cfg``'s collection."""
    return dict(
        num_cars=tuple(int(c) for c in cfg.collect_cars),
        noise_scale=cfg.noise_scale,
        noise_time=cfg.noise_time,
        noise_gate=cfg.noise_gate,
        start_offset=cfg.start_offset,
        start_heading=cfg.start_heading,
        inexperienced_offset=tuple(cfg.inexperienced_offset),
        tie_break=cfg.tie_break,
    )


def collect_key(cfg: Config, features: str, salt: int | None = None) -> str:
    """The collection's key; ``salt``: another feature set's PRNG salt (its drives)."""
    own = salt is None or salt == sim.get_feature_set(features).key_salt
    return digest(
        [
            "collect",
            cfg.seed,
            features,
            cfg.mix,
            cfg.per_demonstrator,
            cfg.num_partitions,
            cfg.track_length,
            data.SCHEMA_VERSION,
            sorted(collect_options(cfg).items()),
            *([] if own else [f"salt={salt}"]),
        ]
    )


def leverage_key(cfg: Config, demos_key: str, threads: int = 1) -> str:
    """The leverage stage's key; ``threads``: feature sets the run computed at once (an
    estimate made beside another may be corrupt, docs/diagnosis.md: it gets a key of
    its own, which a serial run never reads)."""
    return digest(
        [
            "leverage",
            demos_key,
            cfg.grid,
            cfg.fit_points,
            cfg.fit_steps,
            cfg.leverage_rule,
            # (absent for the defaults, so caches of the default estimate stay valid)
            *([f"features={cfg.leverage_features}"] if cfg.leverage_features else []),
            *([f"kernel={cfg.kernel}"] if cfg.kernel != "squared_exponential" else []),
            *(["isotropic"] if not cfg.ard else []),
            # leverages in the convention of leverage.canonical_leverages
            "canonical",
            # computed with the feature sets one after the other; entries of runs whose
            # feature sets ran in threads (the default before) may hold leverages
            # corrupted by the race of docs/diagnosis.md and are not read again
            "serial" if threads == 1 else f"threads={threads}",
        ]
    )


def policy_leverage_key(cfg: Config, features: str, lev_key: str, threads: int = 1) -> str:
    """The key of the leverages ``features``'s policies train with: the leverage stage's
    ``lev_key``, or, with ``cfg.leverages_from`` naming another feature set, one that
    hashes that set's estimate on the same drives too."""
    source = cfg.leverages_from
    if not source or source == features:
        return lev_key
    drives = collect_key(cfg, source, sim.get_feature_set(features).key_salt)
    return digest([lev_key, "leverages from", source, leverage_key(cfg, drives, threads)])


def stage_keys(cfg: Config) -> dict:
    """The cache key of every stage the pipeline runs for ``cfg``: ``("collect", f)``,
    ``("leverage", f)``, ``("policy", f, name)`` (trained networks and ILEED's expertise)
    and ``("eval", f, name)`` for every feature set ``f`` and policy ``name``.

    Each key hashes exactly the options its stage reads (and the key of the stage it
    reads from), so changing a :class:`Config` field recomputes the stages that depend
    on it and no others (tests/test_experiment.py changes every field in turn).
    """
    keys: dict[tuple, str] = {}
    for f in cfg.feature_sets:
        keys["collect", f] = collect_key(cfg, f)
        # the leverages its policies read (another set's with cfg.leverages_from)
        keys["leverage", f] = lev = policy_leverage_key(
            cfg, f, leverage_key(cfg, keys["collect", f])
        )
        for name in cfg.policies:
            if is_network(name):
                keys["policy", f, name] = policy_key(cfg, f, name, lev)
            keys["eval", f, name] = eval_key(cfg, lev, f, name)
    return keys


def learner_of(name: str) -> baselines.Learner:
    """The registered learner of pipeline policy ``name`` (its variant's)."""
    return baselines.get_learner(get_variant(name).learner)


def net_options(cfg: Config, features: str, name: str | None = None) -> dict:
    """The optimiser settings of network policy ``name``: ``cfg``'s, replaced by its
    variant's ``recipe`` (``None``: ``cfg``'s own)."""
    opts = dict(
        hidden=cfg.hidden(features),
        epochs=cfg.epochs,
        learning_rate=cfg.learning_rate,
        batch_size=cfg.batch_size,
        schedule=cfg.schedule,
    )
    recipe = get_variant(name).recipe if name is not None else {}
    opts.update({k: v for k, v in recipe.items() if k in opts})
    return opts


def stopping_options(cfg: Config, name: str) -> dict:
    """:func:`levjax.nn.train`'s early-stopping options of network policy ``name``
    (none for a learner without them)."""
    if "holdout" not in learner_of(name).options:
        return {"holdout": 0.0, "patience": None}
    opts = {"holdout": cfg.holdout, "patience": cfg.patience}
    recipe = get_variant(name).recipe
    return {k: recipe.get(k, v) for k, v in opts.items()}


def is_network(name: str) -> bool:
    return learner_of(name).network


def num_inits(cfg: Config, name: str) -> int:
    """How many initialisations pipeline policy ``name`` trains (``cfg.inits`` for the
    network learners, 1 for the others)."""
    return max(1, int(cfg.inits)) if is_network(name) else 1


def policy_options(cfg: Config, features: str, name: str) -> dict:
    """Exactly the :class:`Config` options the training of pipeline policy ``name``
    reads (beyond its data): what its cache keys hash."""
    if is_network(name):
        stop = stopping_options(cfg, name)
        K = num_inits(cfg, name)  # (absent for one, so those caches stay valid)
        return (
            net_options(cfg, features, name)
            | (stop if stop["holdout"] else {})
            | ({"inits": K} if K > 1 else {})
        )
    options = learner_of(name).options
    # a learner that trains networks of its own (BCND) gets the networks' settings too
    nets = {k: v for k, v in net_options(cfg, features, name).items() if k in options}
    return {o: getattr(cfg, f) for o, f in CONFIG_OPTIONS.items() if o in options} | nets


#: learner option -> the :class:`Config` field the pipeline sets it from (GP family, KNN)
CONFIG_OPTIONS = {"k": "knn_k", "iters": "robust_iters"}


def hashed_options(cfg: Config, features: str, name: str) -> dict:
    """What the cache keys of policy ``name`` hash of its options: :func:`policy_options`
    and the learner's own defaults for every option the pipeline leaves to it (so a
    changed default is a new key, never a stale cached policy)."""
    opts = policy_options(cfg, features, name)
    left = {k: v for k, v in learner_of(name).options.items() if k not in opts}
    return opts | {"learner_defaults": left}


def policy_key(cfg: Config, features: str, name: str, lev_key: str) -> str:
    """Cache key of a trained network policy (and of ILEED's expertise)."""
    opts = hashed_options(cfg, features, name)
    if opts.get("holdout"):  # held-out demonstrators drawn in content order (nn.train)
        opts = opts | {"holdout_order": "content"}
    return digest(["policy", lev_key, name, training_partitions(cfg, name), opts, cfg.seed])


def training_partitions(cfg: Config, name: str) -> int:
    """How many partitions policy ``name`` trains on (its training set)."""
    return cfg.gp_partitions if get_variant(name).training_set == "gp" else cfg.dnn_partitions


def evaluation_key(seed: int, track: str) -> Array:
    """The PRNG key of the pipeline's evaluation scenarios on ``track`` for ``seed``
    (``levjax evaluate --seed`` uses it, so its scores equal the pipeline's)."""
    if track not in TRACKS:
        raise ValueError(f"track must be one of {TRACKS}, got {track!r}")
    return jax.random.fold_in(jax.random.PRNGKey(int(seed)), 1000 + TRACKS.index(track))


def eval_key(cfg: Config, lev_key: str, features: str, name: str) -> str:
    return digest(
        [
            "eval",
            lev_key,
            name,
            training_partitions(cfg, name),
            hashed_options(cfg, features, name),
            cfg.seed,
            list(cfg.car_counts),
            cfg.runs,
            cfg.trajectory_cars,
            "example: the first grid run",
            "scores with non_finite",
        ]
    )
