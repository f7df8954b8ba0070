"""The pipeline's stages: collect, leverages, train, evaluate."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from levjax import (
    _trees,
    baselines,
    data,
    gp,
    kernels,
    nn,
    policies,
    preprocessing,
    recipes,
    sim,
)
from levjax import evaluate as ev
from levjax._io import progress as progress_bar
from levjax.approx import RandomFeatures
from levjax.experiment.cache import Cache, CacheError, damaged_message
from levjax.experiment.config import Config
from levjax.experiment.keys import (
    collect_key,
    collect_options,
    evaluation_key,
    is_network,
    learner_of,
    leverage_key,
    net_options,
    num_inits,
    policy_key,
    policy_leverage_key,
    policy_options,
    stopping_options,
    training_partitions,
)
from levjax.experiment.names import TRACKS
from levjax.variants import get_variant

if TYPE_CHECKING:
    from jax.typing import ArrayLike

    from levjax.data import Demonstrations
    from levjax.policies import PolicyCard
    from levjax.sim import Track

__all__ = [
    "global_ids",
    "policy_params",
    "ileed_expertise",
    "policy_expertise",
    "check_supplied",
    "supplied_options",
    "collect_stage",
    "collection_plan",
    "evaluate_stage",
    "leverage_stage",
    "make_tracks",
    "policy_leverages",
    "training_set",
    "policy_card",
    "train_policy",
]


def make_tracks(length: float) -> dict:
    """The straight and the curved track, with the same segment layout so that one
    compiled rollout serves both (the straight one is split into zero-curvature pieces)."""
    curved = sim.curved(length)
    pieces = np.diff(np.append(np.asarray(curved.seg_start), float(curved.length)))
    straight = sim.from_segments(pieces, np.zeros_like(pieces), name="straight")
    return {"straight": straight, "curved": curved}


def collection_plan(cfg: Config) -> list[str]:
    """The track of every partition: partition ``j`` is collected on ``TRACKS[j % 2]``, so
    any prefix of partitions (the GP's 2 included) mixes both tracks."""
    return [TRACKS[j % 2] for j in range(cfg.num_partitions)]


def collect_stage(
    cfg: Config,
    features: str,
    tracks: dict[str, Track],
    cache: Cache,
    log: bool,
    salt: int | None = None,
) -> tuple[Demonstrations, dict, str]:
    """Demonstrations ``(P, n, ...)`` following :func:`collection_plan`, how their
    episodes ended (per track, :meth:`levjax.data.Episodes.summary`) and the stage's
    cache key. ``salt``: drive as another feature set's collection does (its PRNG salt,
    :attr:`levjax.sim.FeatureSet.key_salt`) and record ``features`` of those drives."""
    key = collect_key(cfg, features, salt)
    demos = cache.load("demos", key, ".npz", data.load)
    ended = cache.load_json("collection", key)
    if demos is not None and ended is not None:
        return demos, ended, key
    plan = collection_plan(cfg)
    if salt is None:
        salt = sim.get_feature_set(features).key_salt
    k = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), salt)
    parts, ended = {}, {}
    cells = list(dict.fromkeys(plan))  # first-appearance order
    for i, name in enumerate(progress_bar(cells, desc=f"collect {features}", enabled=log)):
        parts[name], episodes = data.collect_partitions(  # type: ignore[misc]  # a pair
            jax.random.fold_in(k, i),
            plan.count(name),
            tracks[name],
            dict(cfg.mix),
            per_demonstrator=cfg.per_demonstrator,
            features=features,
            return_episodes=True,
            **collect_options(cfg),
        )
        ended[name] = episodes.summary()
    used = dict.fromkeys(parts, 0)
    order = []
    for cell in plan:
        order.append((cell, used[cell]))
        used[cell] += 1
    demos = data.Demonstrations(
        *(
            jnp.stack([getattr(parts[cell], f)[j] for cell, j in order])
            for f in ("x", "y", "demonstrator", "mode")
        )
    )
    data.save(cache.path("demos", key, ".npz"), demos)
    cache.save_json("collection", key, ended)
    return demos, ended, key


def _leverage_approx(cfg: Config):
    """The random-feature model of the leverage stage (``None``: exact per partition)."""
    if not cfg.leverage_features:
        return None
    key = jax.random.fold_in(jax.random.key(cfg.seed), 15)
    return RandomFeatures(key, num_features=int(cfg.leverage_features))


def leverage_stage(
    cfg: Config,
    features: str,
    demos: Demonstrations,
    demos_key: str,
    cache: Cache,
    threads: int = 1,
) -> tuple[dict, str]:
    """Standardise, fit hyperparameters once, optimise all partitions' leverages
    (``threads``: feature sets computed at once, part of the cache key)."""
    key = leverage_key(cfg, demos_key, threads)
    fields = ("gamma", "lml", "num_iters", "mean", "std", "cv_scores", "cv_best")
    hit = cache.load_npz("leverage", key)
    if hit is not None:
        try:
            params = _params_from(cfg, hit, "")
            lev_params = _params_from(cfg, hit, "lev_")
            return {k: hit[k] for k in fields} | {
                "params": params,
                "leverage_params": lev_params,
                "seconds": float(hit["seconds"]),
            }, key
        except KeyError as err:
            raise CacheError(damaged_message(cache.path("leverage", key, ".npz"), err)) from None
    t0 = time.perf_counter()
    G = sum(c for _, c in cfg.mix)
    est = recipes.estimate_leverages(
        demos.x,
        demos.y,
        np.asarray(demos.demonstrator),
        num_groups=G,
        rule=cfg.leverage_rule,
        max_points=cfg.fit_points,
        steps=cfg.fit_steps,
        grid=cfg.grid,
        approx=_leverage_approx(cfg),
        kernel=kernel_of(cfg),
        ard=cfg.ard,
    )
    # the policies' hyperparameters (GP family): fitted at γ = 1 on the raw outputs
    z0 = est.scaler(np.asarray(demos.x[0], np.float64))
    y0 = np.asarray(demos.y[0], np.float64)
    params = gp.fit_hyperparameters(
        z0, y0, max_points=cfg.fit_points, steps=cfg.fit_steps, ard=cfg.ard, kernel=kernel_of(cfg)
    ).params
    lev_params = est.params
    out = {
        "gamma": est.gamma,
        "lml": est.lml,
        "num_iters": est.num_iters,
        "mean": np.asarray(est.scaler.mean),
        "std": np.asarray(est.scaler.std),
        "cv_scores": est.cv_scores,
        "cv_best": np.asarray(est.cv_best),
    }
    seconds = time.perf_counter() - t0
    cache.save_npz(
        "leverage",
        key,
        **_param_arrays(params, ""),
        **_param_arrays(lev_params, "lev_"),
        seconds=np.asarray(seconds),
        **out,
    )
    return out | {"params": params, "leverage_params": lev_params, "seconds": seconds}, key


def policy_leverages(
    cfg: Config,
    features: str,
    demos: Demonstrations,
    demos_key: str,
    tracks: dict[str, Track],
    cache: Cache,
    log: bool,
    threads: int = 1,
) -> tuple[dict, str, dict | None]:
    """The leverages ``features``'s policies train with: :func:`leverage_stage`'s, or,
    with ``cfg.leverages_from`` naming another feature set, those estimated on that
    set's features of the same drives (collected with ``features``'s salt and checked to
    be the same actions, demonstrators and modes), with ``features``'s own
    standardisation and GP hyperparameters. Returns ``(lev, key, own)``: ``own`` is the
    estimate on ``features`` itself when the leverages were borrowed (else ``None``)."""
    lev, key = leverage_stage(cfg, features, demos, demos_key, cache, threads)
    source = cfg.leverages_from
    if not source or source == features:
        return lev, key, None
    salt = sim.get_feature_set(features).key_salt
    src, _, src_key = collect_stage(cfg, source, tracks, cache, log, salt=salt)
    same = all(
        np.array_equal(np.asarray(getattr(src, f)), np.asarray(getattr(demos, f)))
        for f in ("y", "demonstrator", "mode")
    )
    if not same:
        raise ValueError(
            f"leverages_from={source!r}: its collection of {features!r}'s drives differs "
            f"from {features!r}'s (other actions or demonstrators): the two feature sets "
            "must be recorded from the same simulator states"
        )
    src_lev, _ = leverage_stage(cfg, source, src, src_key, cache, threads)
    fields = ("gamma", "lml", "num_iters", "cv_scores", "cv_best", "leverage_params")
    borrowed = lev | {f: src_lev[f] for f in fields}
    borrowed["seconds"] = lev["seconds"] + src_lev["seconds"]
    return borrowed, policy_leverage_key(cfg, features, key, threads), lev


def kernel_of(cfg: Config) -> kernels.Stationary:
    """The kernel family of ``cfg`` (its hyperparameters are fitted)."""
    return kernels.STATIONARY_KERNELS[cfg.kernel]()


def _param_arrays(p: gp.GPParams, prefix: str) -> dict:
    """``p`` as the leverage cache's arrays: the noise and every kernel field."""
    fields = {**p.kernel.fields(), "noise": p.noise}
    return {f"{prefix}{k}": np.asarray(v) for k, v in fields.items()}


def _params_from(cfg: Config, hit, prefix: str) -> gp.GPParams:
    """The inverse of :func:`_param_arrays` (``KeyError`` for a missing array)."""
    kernel = kernel_of(cfg)
    kernel = kernel.replace(**{k: hit[prefix + k] for k in kernel.fields()})
    return gp.GPParams.create(noise=hit[prefix + "noise"], kernel=kernel)


def policy_card(
    cfg: Config,
    features: str,
    name: str,
    policy: Any,
    demos: Demonstrations,
    lev: dict,
    eval_key: str,
) -> PolicyCard:
    """The :class:`levjax.policies.PolicyCard` of pipeline policy ``name``."""
    v = get_variant(name)
    x, y, g = training_set(demos, lev, v.training_set, cfg)
    extra = {
        "pipeline_policy": name,
        "eval_key": eval_key,
        "seed": cfg.seed,
        "track_length": cfg.track_length,
        "car_counts": list(cfg.car_counts),
        "runs": cfg.runs,
    }
    gamma = g if learner_of(name).leverages else None
    return policies.make_card(v.learner, features, policy, x=x, y=y, gamma=gamma, extra=extra)


def training_set(demos, lev, which: str, cfg: Config):
    """The flat ``(x, y, gamma)`` of training set ``which`` (``"gp"``: the first
    ``gp_partitions`` partitions, ``"dnn"``: ``dnn_partitions``), every point carrying its
    demonstrator's leverage from ``lev["gamma"]`` ``(P, D)``."""
    P = cfg.gp_partitions if which == "gp" else cfg.dnn_partitions
    x = np.asarray(demos.x[:P], np.float64)
    y = np.asarray(demos.y[:P], np.float64)
    g = np.take_along_axis(lev["gamma"][:P], np.asarray(demos.demonstrator[:P]), axis=1)
    d = x.shape[-1]
    return x.reshape(-1, d), y.reshape(-1, 2), g.reshape(-1)


def member_keys(key, K: int):
    """The PRNG keys of ``K`` initialisations: ``key`` itself for one; else a batch whose
    first entry is ``key`` (so the first member is the network one initialisation trains)."""
    if K == 1:
        return key
    return jnp.stack([key] + [jax.random.fold_in(key, k) for k in range(1, K)])


def first_member(policy, K: int):
    """The first of ``K`` stacked policies (``policy`` itself for one)."""
    return policy if K == 1 else _trees.index(policy, 0)


def train_policy(
    cfg: Config,
    features: str,
    name: str,
    demos: Demonstrations,
    lev: dict,
    lev_key: str,
    cache: Cache,
    log: bool,
) -> tuple[Callable[..., Any], Any, float]:
    """Train (or load) policy ``name``; returns ``(policy_fn, params, seconds)`` (the
    network learners' params stacked over :func:`num_inits` initialisations when > 1)."""
    v, spec = get_variant(name), learner_of(name)
    x, y, g = training_set(demos, lev, v.training_set, cfg)
    gamma = g if spec.leverages else None
    # the variant's PRNG key: initialisations, random features
    seed = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 100 + v.seed_salt())
    t0 = time.perf_counter()
    key = policy_key(cfg, features, name, lev_key)
    if is_network(name):
        policy = cache.load("policy", key, ".msgpack", nn.load)
        if policy is not None:
            return spec.apply, policy, 0.0
        opts = net_options(cfg, features, name) | supplied_options(demos, cfg, name)
        stop = stopping_options(cfg, name)
        if stop["holdout"]:
            opts = {**opts, **stop, "groups": global_ids(demos, cfg, v.training_set)}
        if "progress" in spec.options:
            opts["progress"] = log
        K = num_inits(cfg, name)
        fn, policy = _fit(v.learner, x, y, gamma, member_keys(seed, K), opts, cache, key, K)
        nn.save(cache.path("policy", key, ".msgpack"), policy)
        return fn, policy, time.perf_counter() - t0
    # the GP family shares the hyperparameters fitted in the leverage stage
    opts = policy_options(cfg, features, name)  # exactly what its cache keys hash
    if "params" in spec.options:
        opts["params"] = policy_params(lev, x)
    opts |= supplied_options(demos, cfg, name)
    fn, policy = _fit(v.learner, x, y, gamma, seed, opts, cache, key, 1)
    jax.block_until_ready(policy)
    return fn, policy, time.perf_counter() - t0


def _fit(learner, x, y, gamma, key, opts, cache, cache_key, K):
    """``make_policy``; for a learner that rates demonstrators, its scores (the mean over
    ``K`` initialisations, one per demonstrator) saved as ``expertise`` under
    ``cache_key``."""
    if baselines.get_learner(learner).expertise is None:
        return baselines.make_policy(learner, x, y, gamma, key=key, **opts)
    fn, policy, scores = baselines.make_policy(
        learner, x, y, gamma, key=key, return_expertise=True, **opts
    )
    e = np.asarray(scores).reshape(K, -1).mean(axis=0)
    cache.save_json("expertise", cache_key, e.tolist())
    return fn, policy


def check_supplied(name: str) -> None:
    """A ``ValueError`` unless the pipeline can supply what policy ``name``'s learner
    ``requires`` (nothing, ``groups`` or ``expert``)."""
    need = learner_of(name).requires
    if need not in (None, "groups", "expert"):
        raise ValueError(
            f"policy {name!r}: its learner {get_variant(name).learner!r} requires {need!r}, "
            "which the pipeline cannot supply (it supplies 'groups' and 'expert')"
        )


def supplied_options(demos, cfg: Config, name: str) -> dict:
    """The option a pipeline policy's learner ``requires``, from the demonstrations:
    ``groups``, the demonstrator ids (unique across partitions); ``expert``, the mask of
    the safe drivers (labels: an oracle)."""
    check_supplied(name)
    need = learner_of(name).requires
    if need == "groups":
        return {"groups": global_ids(demos, cfg, get_variant(name).training_set)}
    if need == "expert":
        P = training_partitions(cfg, name)
        return {"expert": np.asarray(demos.mode[:P]).reshape(-1) == sim.SAFE}
    return {}


def global_ids(demos, cfg: Config, which: str = "dnn"):
    """Demonstrator ids unique across the partitions of training set ``which`` (``"dnn"``
    or ``"gp"``; partition-local ids offset by ``p * D``): ILEED gives every demonstrator
    its own embedding, and early stopping holds whole demonstrators out."""
    P = cfg.gp_partitions if which == "gp" else cfg.dnn_partitions
    g = np.asarray(demos.demonstrator[:P])
    D = int(g.max()) + 1
    return (g + D * np.arange(g.shape[0])[:, None]).reshape(-1)


def policy_expertise(
    cfg: Config,
    features: str,
    name: str,
    demos: Demonstrations,
    lev: dict,
    lev_key: str,
    cache: Cache,
    log: bool,
) -> np.ndarray:
    """The per-demonstrator scores ``(P, D)`` (``P``: its training partitions) of policy
    ``name``, whose learner rates demonstrators (:attr:`levjax.baselines.Learner.
    expertise`; trained, or cached)."""
    if learner_of(name).expertise is None:
        raise ValueError(f"policy {name!r}: its learner does not rate demonstrators")
    key = policy_key(cfg, features, name, lev_key)
    hit = cache.load_json("expertise", key)
    if hit is None:
        train_policy(cfg, features, name, demos, lev, lev_key, cache, log)
        hit = cache.load_json("expertise", key)
    return np.asarray(hit).reshape(training_partitions(cfg, name), -1)


def ileed_expertise(cfg, features, demos, lev, lev_key, cache, log) -> np.ndarray:
    """Deprecated: ``policy_expertise(cfg, features, "ileed", ...)``."""
    import warnings

    warnings.warn(
        "ileed_expertise is deprecated; use policy_expertise(cfg, features, name, ...)",
        DeprecationWarning,
        stacklevel=2,
    )
    return policy_expertise(cfg, features, "ileed", demos, lev, lev_key, cache, log)


def policy_params(lev: dict, x: ArrayLike) -> gp.GPParams:
    """The GP family's hyperparameters for training set ``x`` ``(n, d)``: the leverage
    stage's (``lev["params"]``, fitted on globally standardised features) in the units
    of ``x``'s own standardisation (what :func:`train_policy` gives those learners)."""
    _, std = preprocessing.input_stats(x)
    p = lev["params"]
    return p.replace(lengthscale=jnp.asarray(p.lengthscale) * jnp.asarray(lev["std"] / std))


def evaluate_stage(
    cfg: Config,
    features: str,
    fn: Callable[..., Any],
    policy: Any,
    tracks: dict[str, Track],
    inits: int = 1,
) -> dict:
    """Scores on both tracks (+ one example trajectory per track) for one policy.

    With ``inits > 1`` ``policy`` holds that many stacked initialisations: all drive the
    same scenarios in one call; the scores are the first member's, ``"members"`` holds
    every member's collision ratio and lane deviation per car count and ``"ensemble"``
    the scores of their mean output (:func:`levjax.baselines.ensemble`).
    """
    out = {}
    # The example trajectory is the first evaluation run with ``trajectory_cars`` cars:
    # no rollout (and no compiled program) of its own.
    c, R = list(cfg.car_counts).index(cfg.trajectory_cars), int(cfg.runs)
    grid: dict[str, Any] = dict(num_cars=cfg.car_counts, runs=R, features=features)
    for t_name in TRACKS:
        k = evaluation_key(cfg.seed, t_name)
        s, traj = ev.evaluate(
            fn, policy, tracks[t_name], key=k, return_trajectories=True, members=inits > 1, **grid
        )
        extra = {}
        if inits > 1:
            extra["members"] = {
                "collision_ratio": np.asarray(s.collision_ratio).tolist(),
                "lane_deviation": np.asarray(s.lane_deviation).tolist(),
            }
            both = ev.evaluate(baselines.ensemble(fn), policy, tracks[t_name], key=k, **grid)
            extra["ensemble"] = {
                "collision_ratio": np.asarray(both.collision_ratio).tolist(),
                "lane_deviation": np.asarray(both.lane_deviation).tolist(),
            }
            s, traj = _trees.index((s, traj), 0)
        # the grid's layouts again (same key; the sampler is compiled already)
        scen = ev.scenarios(k, tracks[t_name], cfg.car_counts, R)
        valid = np.asarray(scen.car_valid[c * R])
        act = np.asarray(traj.active[c, 0])
        states = np.asarray(traj.states[c, 0])
        out[t_name] = (
            s.as_dict()
            | {
                "example": {
                    "s": states[act, 0].tolist(),
                    "d": states[act, 1].tolist(),
                    "collided": bool(np.asarray(s.collided)[c, 0]),
                    "car_s": np.asarray(scen.car_s[c * R])[valid].tolist(),
                    "car_lane": np.asarray(scen.car_lane[c * R])[valid].tolist(),
                }
            }
            | extra
        )
    return out
