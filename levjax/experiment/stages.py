"""The pipeline's stages: collect, leverages, train, evaluate."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from levjax import baselines, data, gp, leverage, nn, preprocessing, selection, sim
from levjax import evaluate as ev
from levjax._io import progress as progress_bar
from levjax.experiment.cache import CacheError, _Cache, _damaged, _digest
from levjax.experiment.config import Config
from levjax.experiment.names import POLICIES, TRACKS

__all__ = [
    "collect_options",
    "collect_stage",
    "collection_plan",
    "evaluate_stage",
    "leverage_hyperparameters",
    "leverage_stage",
    "leverage_summary",
    "make_tracks",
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


def collect_options(cfg: Config) -> dict:
    """The :func:`levjax.data.collect_partitions` keywords of ``cfg``'s collection."""
    return dict(
        num_cars=tuple(int(c) for c in cfg.collect_cars),
        noise_scale=cfg.noise_scale,
        noise_time=cfg.noise_time,
        start_offset=cfg.start_offset,
        start_heading=cfg.start_heading,
        inexperienced_offset=tuple(cfg.inexperienced_offset),
        tie_break=cfg.tie_break,
    )


def collect_stage(cfg: Config, kind: str, tracks, cache: _Cache, log):
    """Demonstrations ``(P, n, ...)`` following :func:`collection_plan`."""
    key = _digest(
        [
            "collect",
            cfg.seed,
            kind,
            cfg.mix,
            cfg.per_demonstrator,
            cfg.num_partitions,
            cfg.track_length,
            data.SCHEMA_VERSION,
            sorted(collect_options(cfg).items()),
        ]
    )
    demos = cache.load("demos", key, ".npz", data.load)
    if demos is not None:
        return demos, key
    plan = collection_plan(cfg)
    k = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 1 if kind == "front" else 2)
    parts = {}
    cells = list(dict.fromkeys(plan))  # first-appearance order
    for i, name in enumerate(progress_bar(cells, desc=f"collect {kind}", enabled=log)):
        parts[name] = data.collect_partitions(
            jax.random.fold_in(k, i),
            plan.count(name),
            tracks[name],
            dict(cfg.mix),
            per_demonstrator=cfg.per_demonstrator,
            kind=kind,
            **collect_options(cfg),
        )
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
    return demos, key


def leverage_stage(cfg: Config, kind: str, demos, demos_key, cache: _Cache):
    """Standardise, fit hyperparameters once, optimise all partitions' leverages."""
    key = _digest(
        [
            "leverage",
            demos_key,
            cfg.grid,
            cfg.fit_points,
            cfg.fit_steps,
            cfg.leverage_rule,
        ]
    )
    fields = ("gamma", "lml", "num_iters", "mean", "std", "cv_scores", "cv_best")
    hit = cache.load_npz("leverage", key)
    if hit is not None:
        try:
            params = gp.GPParams.create(hit["amplitude"], hit["lengthscale"], hit["noise"])
            lev_params = gp.GPParams.create(*(hit[f"lev_{k}"] for k in _PARAM_FIELDS))
            return {k: hit[k] for k in fields} | {
                "params": params,
                "leverage_params": lev_params,
                "seconds": float(hit["seconds"]),
            }, key
        except KeyError as err:
            raise CacheError(_damaged(cache.path("leverage", key, ".npz"), err)) from None
    t0 = time.perf_counter()
    x = np.asarray(demos.x, np.float64)
    mean, std = preprocessing.input_stats(x.reshape(-1, x.shape[-1]))
    z = (x - mean) / std
    y = np.asarray(demos.y, np.float64)
    # the policies' hyperparameters (GP family): fitted at γ = 1 on the raw outputs
    fit = dict(max_points=cfg.fit_points, steps=cfg.fit_steps, ard=True)
    params = baselines.fit_gp_params(z[0], y[0], **fit)
    yc = y - y.reshape(-1, y.shape[-1]).mean(0)
    lev_params, scores, best = leverage_hyperparameters(
        z[0], yc[0], np.asarray(demos.demonstrator[0]), rule=cfg.leverage_rule, **fit
    )
    G = sum(c for _, c in cfg.mix)
    res = leverage.optimize_partitions(
        lev_params, z, yc, np.asarray(demos.demonstrator), num_groups=G, grid=cfg.grid
    )
    out = {
        "gamma": np.asarray(res.gamma),
        "lml": np.asarray(res.lml),
        "num_iters": np.asarray(res.num_iters),
        "mean": mean,
        "std": std,
        "cv_scores": scores,
        "cv_best": np.asarray(best),
    }
    seconds = time.perf_counter() - t0
    cache.save_npz(
        "leverage",
        key,
        **{k: np.asarray(getattr(params, k)) for k in _PARAM_FIELDS},
        **{f"lev_{k}": np.asarray(getattr(lev_params, k)) for k in _PARAM_FIELDS},
        seconds=np.asarray(seconds),
        **out,
    )
    return out | {"params": params, "leverage_params": lev_params, "seconds": seconds}, key


_PARAM_FIELDS = ("amplitude", "lengthscale", "noise")


def leverage_hyperparameters(z, yc, groups, *, rule: str, max_points: int, steps: int, ard=True):
    """The leverage ascent's hyperparameters for centred outputs ``yc`` by ``rule``
    (``"cv"`` or ``"fit"``); returns ``(params, cv score grid, chosen (a, b))`` (the grid
    is empty for ``"fit"``)."""
    base = baselines.fit_gp_params(z, yc, max_points=max_points, steps=steps, ard=ard)
    if rule == "fit":
        return base, np.zeros((0, 0)), (0, 0)
    if rule != "cv":
        raise ValueError(f"leverage_rule must be 'cv' or 'fit', got {rule!r}")
    stride = max(1, z.shape[0] // int(max_points))
    sel = selection.select_hyperparameters(
        z[::stride], yc[::stride], np.asarray(groups)[::stride], base=base
    )
    return sel.params, sel.scores, sel.best


def leverage_summary(gamma, modes) -> dict:
    """Per-mode leverage statistics and how well thresholds recover the modes.

    ``gamma``, ``modes``: ``(P, D)``. A demonstrator is classified *safe* if
    ``γ > 0.75``, *inexperienced* if ``0.25 < γ <= 0.75`` and *aggressive* otherwise
    (the midpoints between the paper's 1, 0.5 and 0); ``good_vs_bad`` is the fraction
    classified correctly as safe / not safe at ``γ > 0.75``.
    """
    gamma, modes = np.asarray(gamma, np.float64), np.asarray(modes)
    per_mode = {}
    for name, m in sim.MODES.items():
        g = gamma[modes == m]
        if g.size:
            per_mode[name] = {
                "mean": float(g.mean()),
                "std": float(g.std()),
                "min": float(g.min()),
                "max": float(g.max()),
                "count": int(g.size),
            }
    pred = np.where(gamma > 0.75, 0, np.where(gamma > 0.25, 1, 2))
    return {
        "per_mode": per_mode,
        "mode_recovered": float(np.mean(pred == modes)),
        "good_vs_bad": float(np.mean((gamma > 0.75) == (modes == sim.SAFE))),
    }


def _training_set(demos, lev, which: str, cfg: Config):
    P = cfg.gp_partitions if which == "gp" else cfg.dnn_partitions
    x = np.asarray(demos.x[:P], np.float64)
    y = np.asarray(demos.y[:P], np.float64)
    g = np.take_along_axis(lev["gamma"][:P], np.asarray(demos.demonstrator[:P]), axis=1)
    d = x.shape[-1]
    return x.reshape(-1, d), y.reshape(-1, 2), g.reshape(-1)


def _net_options(cfg: Config, kind: str) -> dict:
    """The :func:`levjax.nn.train` options of the network policies."""
    return dict(
        hidden=cfg.hidden(kind),
        epochs=cfg.epochs,
        learning_rate=cfg.learning_rate,
        batch_size=cfg.batch_size,
        schedule=cfg.schedule,
    )


def train_policy(cfg: Config, kind: str, name: str, demos, lev, lev_key, cache: _Cache, log):
    """Train (or load) policy ``name``; returns ``(policy_fn, params, seconds)``."""
    mk, which = POLICIES[name]
    x, y, g = _training_set(demos, lev, which, cfg)
    gamma = g if baselines.KINDS[mk] else None
    t0 = time.perf_counter()
    if mk in baselines.NETWORK_KINDS:
        opts = _net_options(cfg, kind)
        key = _digest(["policy", lev_key, name, opts, cfg.seed])
        policy = cache.load("policy", key, ".msgpack", nn.load)
        if policy is not None:
            return nn.apply_mlp, policy, 0.0
        seed = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 100 + list(POLICIES).index(name))
        fn, policy = baselines.make_policy(mk, x, y, gamma, key=seed, progress=log, **opts)
        nn.save(cache.path("policy", key, ".msgpack"), policy)
        return fn, policy, time.perf_counter() - t0
    # the GP family shares the hyperparameters fitted in the leverage stage
    z_params = _rescale_params(lev, x)
    if mk == "knn":
        fn, policy = baselines.make_policy(mk, x, y, k=cfg.knn_k)
    elif mk == "robust_gp":
        fn, policy = baselines.make_policy(mk, x, y, params=z_params, iters=cfg.robust_iters)
    else:
        fn, policy = baselines.make_policy(mk, x, y, gamma, params=z_params)
    jax.block_until_ready(policy)
    return fn, policy, time.perf_counter() - t0


def _rescale_params(lev, x):
    """The leverage stage's hyperparameters (for globally standardised features) in the
    units of this training set's own standardisation."""
    _, std = preprocessing.input_stats(x)
    p = lev["params"]
    return p.replace(lengthscale=jnp.asarray(p.lengthscale) * jnp.asarray(lev["std"] / std))


def evaluate_stage(cfg, kind, fn, policy, tracks):
    """Scores on both tracks (+ one example trajectory per track) for one policy."""
    out = {}
    for t_name in TRACKS:
        k = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 1000 + TRACKS.index(t_name))
        s = ev.evaluate(
            fn, policy, tracks[t_name], num_cars=cfg.car_counts, runs=cfg.runs, key=k, kind=kind
        )
        ex_key = jax.random.fold_in(k, 7)
        ex_scores, traj = ev.evaluate(
            fn,
            policy,
            tracks[t_name],
            num_cars=(cfg.trajectory_cars,),
            runs=1,
            key=ex_key,
            kind=kind,
            return_trajectories=True,
        )
        scen = ev.scenarios(ex_key, tracks[t_name], (cfg.trajectory_cars,), 1)
        act = np.asarray(traj.active[0, 0])
        out[t_name] = s.as_dict() | {
            "example": {
                "s": np.asarray(traj.states[0, 0, :, 0])[act].tolist(),
                "d": np.asarray(traj.states[0, 0, :, 1])[act].tolist(),
                "collided": bool(np.asarray(ex_scores.collided)[0, 0]),
                "car_s": np.asarray(scen.car_s[0])[np.asarray(scen.car_valid[0])].tolist(),
                "car_lane": np.asarray(scen.car_lane[0])[np.asarray(scen.car_valid[0])].tolist(),
            }
        }
    return out


def _eval_key(cfg, lev_key, kind, name):
    mk, which = POLICIES[name]
    parts = cfg.gp_partitions if which == "gp" else cfg.dnn_partitions
    net = (
        list(_net_options(cfg, kind).values())
        if mk in baselines.NETWORK_KINDS
        else [cfg.knn_k, cfg.robust_iters]
    )
    return _digest(
        [
            "eval",
            lev_key,
            name,
            parts,
            net,
            cfg.seed,
            list(cfg.car_counts),
            cfg.runs,
            cfg.trajectory_cars,
        ]
    )
