"""The paper's §IV pipeline: collect → leverages → train → evaluate → report.

:func:`run` executes every stage for a :class:`Config` and writes into ``out``:

* ``results.json`` — every number, the config, the seeds, the library versions, timings;
* ``report.md`` — the tables;
* ``fig4_flow.png``, ``fig5_leverages.png``, ``fig6_metrics.png``,
  ``fig7_trajectories.png`` — the paper's figures (when matplotlib is installed);
* ``cache/`` — intermediate results (demonstrations, leverages, trained networks,
  evaluations), each file named by a hash of exactly the configuration it depends on.
  A re-run with the same config loads them instead of recomputing; a changed setting
  recomputes the stages that depend on it (and only those). Cache files are written
  atomically, loaded without pickle, and a damaged one raises :class:`CacheError`.

Stages, per feature kind (``front`` 4-d, ``front_back`` 7-d):

1. **collect** ``max(gp_partitions, dnn_partitions)`` partitions of 20 demonstrators
   (14 safe, 3 inexperienced, 3 aggressive by default), alternately on the straight and
   the curved track;
2. **leverages**: features are standardised (statistics of all partitions) and outputs
   centred (their mean removed); hyperparameters (one lengthscale per feature) are
   chosen on ``fit_points`` points of the first partition by ``leverage_rule`` (default:
   the robust leave-one-demonstrator-out rule of :mod:`levjax.selection`, no hand-set
   factor), then every partition's demonstrator leverages are optimised in one
   :func:`levjax.leverage.optimize_partitions` call;
3. **train** every policy of :data:`POLICIES` (the GP-family and KNN on the first
   ``gp_partitions`` partitions, the leveraged DNN and BC on the first
   ``dnn_partitions``, the DNN-small on the GP's data);
4. **evaluate** each policy on both tracks over ``car_counts`` x ``runs`` random
   scenarios (the same scenarios for every policy).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import platform
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from levjax import __version__, baselines, data, gp, leverage, nn, selection
from levjax import evaluate as ev
from levjax._io import atomic_write
from levjax._io import progress as progress_bar
from levjax.sim import drivers as drv
from levjax.sim import env
from levjax.sim import track as trk

#: name -> (make_policy kind, training set: "gp" (gp_partitions) or "dnn" (dnn_partitions))
POLICIES = {
    "original_gp": ("gp", "gp"),
    "leveraged_gp": ("leveraged_gp", "gp"),
    "leveraged_dnn": ("leveraged_dnn", "dnn"),
    "leveraged_dnn_small": ("leveraged_dnn", "gp"),
    "knn": ("knn", "gp"),
    "robust_gp": ("robust_gp", "gp"),
    "bc": ("bc", "dnn"),
}
LABELS = {
    "original_gp": "Original GP",
    "leveraged_gp": "Leveraged GP",
    "leveraged_dnn": "Leveraged DNN",
    "leveraged_dnn_small": "Leveraged DNN-small",
    "knn": "KNN",
    "robust_gp": "Robust GP",
    "bc": "Plain BC (DNN)",
}
TRACKS = ("straight", "curved")


class CacheError(RuntimeError):
    """A cache file exists but cannot be read."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything the pipeline depends on (all JSON-able)."""

    scale: str = "paper"
    seed: int = 0
    kinds: tuple = ("front", "front_back")
    policies: tuple = tuple(POLICIES)
    mix: tuple = (("safe", 14), ("inexperienced", 3), ("aggressive", 3))
    per_demonstrator: int = 100
    # Traffic densities: every demonstrator's episodes cycle through these car counts
    # (each partition holds all of them). Dense traffic: with 15 cars even a network
    # trained on the safe demonstrators alone collided in 90 % of 30-car runs; with 30 it
    # had no collision at 5-30 cars. (The previous design, one density per partition,
    # was worse at paper scale: on sparse partitions the aggressive drivers seldom see
    # a car and look safe.)
    collect_cars: tuple = (30,)
    # DART-style execution noise of the demonstrators: x their own level and correlation
    # time (s; 0 = white), and random start poses (m, rad) — state-coverage levers.
    # Correlated noise (x 2, 1 s) makes every driver sway across its lane, so safe and
    # inexperienced drivers visit the same lane deviations (measured on held-out seeds
    # 10, 11 with the cv rule: safe 0.88-0.99 -> 1.00, aggressive -0.12..-0.03 ->
    # -0.02..0.05; random starts changed nothing, cars 5-30 per demonstrator made the 4-d
    # safe leverages worse: 0.66-0.85; see examples/fidelity.py and the README).
    noise_scale: float = 2.0
    noise_time: float = 1.0
    start_offset: float = 0.0
    start_heading: float = 0.0
    inexperienced_offset: tuple = drv.INEXPERIENCED_OFFSET
    gp_partitions: int = 2
    dnn_partitions: int = 10
    track_length: float = 1000.0
    grid: int = 21
    fit_points: int = 1000
    fit_steps: int = 200
    # Hyperparameters of the leverage ascent: "cv" = the robust leave-one-demonstrator-
    # out rule (levjax.selection.select_hyperparameters) on the first partition, "fit" =
    # the LML fit at γ = 1 itself. Outputs are centred (their mean over all partitions
    # removed) for the ascent: a leverage scales and flips the GP's function, so with
    # the zero-mean prior and cos θ ≈ 1 any γ < 1 paid for the cos channel's mean.
    leverage_rule: str = "cv"
    hidden_front: tuple = (256, 256)
    hidden_front_back: tuple = (512, 512)
    epochs: int = 1000
    learning_rate: float = 1e-2
    batch_size: int | None = None
    schedule: str = "constant"
    knn_k: int = baselines.DEFAULT_K
    robust_iters: int = 10
    car_counts: tuple = ev.DEFAULT_CAR_COUNTS
    runs: int = 30
    trajectory_cars: int = 20

    def hidden(self, kind: str) -> tuple:
        return tuple(self.hidden_front if kind == "front" else self.hidden_front_back)

    @property
    def num_partitions(self) -> int:
        return max(self.gp_partitions, self.dnn_partitions)

    def as_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


#: The built-in scales. ``demo`` is a reduced run (fewer and smaller partitions, fewer
#: epochs and runs) that finishes in a few minutes on 2 CPU cores; ``paper`` is §IV.
SCALES = {
    "paper": Config(),
    "demo": Config(
        scale="demo",
        per_demonstrator=50,
        gp_partitions=2,
        dnn_partitions=4,
        fit_points=500,
        fit_steps=100,
        hidden_front=(64, 64),
        hidden_front_back=(64, 64),
        epochs=200,
        batch_size=256,
        schedule="cosine",
        robust_iters=5,
        car_counts=(5, 15, 30),
        runs=10,
    ),
}


def config_for(scale: str, **overrides) -> Config:
    """The :data:`SCALES` entry ``scale`` with fields replaced by ``overrides``."""
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}; use one of {sorted(SCALES)}")
    return dataclasses.replace(SCALES[scale], **overrides)


# --------------------------------------------------------------------------------------
# Cache
# --------------------------------------------------------------------------------------


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


class _Cache:
    def __init__(self, root: Path, enabled: bool = True):
        self.root, self.enabled = root, enabled
        root.mkdir(parents=True, exist_ok=True)
        self.hits: list[str] = []

    def path(self, stage: str, key: str, suffix: str) -> Path:
        return self.root / f"{stage}-{key}{suffix}"

    def load(self, stage, key, suffix, loader):
        """``loader(path)`` of a cached file, or None when absent (or the cache is off);
        any failure to read it is a :class:`CacheError`."""
        path = self.path(stage, key, suffix)
        if not (self.enabled and path.exists()):
            return None
        try:
            out = loader(path)
        except Exception as err:
            raise CacheError(_damaged(path, err)) from None
        self.hits.append(path.name)
        return out

    def load_npz(self, stage, key):
        return self.load(stage, key, ".npz", _read_npz)

    def save_npz(self, stage, key, **arrays):
        atomic_write(self.path(stage, key, ".npz"), lambda f: np.savez(f, **arrays))

    def load_json(self, stage, key):
        return self.load(stage, key, ".json", lambda p: json.loads(p.read_text()))

    def save_json(self, stage, key, obj):
        atomic_write(self.path(stage, key, ".json"), lambda f: f.write(json.dumps(obj).encode()))


def _read_npz(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _damaged(path, err) -> str:
    return (
        f"cache file {path} is damaged ({type(err).__name__}); delete it "
        "(or the whole cache folder) or re-run with --fresh"
    )


def check_output_dir(out) -> Path:
    """Create ``out`` if needed and make sure it is writable (``OSError`` otherwise)."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".probe"):
            pass
    except OSError as err:
        raise OSError(f"output directory {out} is not writable: {err.strerror or err}") from None
    return out


# --------------------------------------------------------------------------------------
# Stages
# --------------------------------------------------------------------------------------


def make_tracks(length: float) -> dict:
    """The straight and the curved track, with the same segment layout so that one
    compiled rollout serves both (the straight one is split into zero-curvature pieces)."""
    curved = trk.curved(length)
    pieces = np.diff(np.append(np.asarray(curved.seg_start), float(curved.length)))
    straight = trk.from_segments(pieces, np.zeros_like(pieces), name="straight")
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
    mean, std = nn.input_stats(x.reshape(-1, x.shape[-1]))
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
    for name, m in drv.MODES.items():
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
        "good_vs_bad": float(np.mean((gamma > 0.75) == (modes == drv.SAFE))),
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
            return nn.apply_policy, policy, 0.0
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
    _, std = nn.input_stats(x)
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


def flow_fields(kind: str = "front", grid=(41, 15)) -> dict:
    """Fig. 4 data: each demonstrator mode's desired heading over a grid of positions
    ``(s, d)`` on a straight road with one car in the centre lane at s = 60 m."""
    track = trk.straight(200.0)
    scen = env.make_scenario([(60.0, 1)], start_lane=1)
    s = np.linspace(0.0, 80.0, grid[0])
    d = np.linspace(-5.0, 5.0, grid[1])
    S, D = np.meshgrid(s, d)
    states = env.State(
        jnp.asarray(S.ravel()),
        jnp.asarray(D.ravel()),
        jnp.zeros(S.size),
        jnp.zeros(S.size, bool),
        jnp.zeros(S.size, bool),
        jnp.zeros(S.size, bool),
    )
    feats = jax.vmap(lambda st: env.features(st, scen, env.DEFAULT_PARAMS, kind))(states)
    out = {"s": s.tolist(), "d": d.tolist(), "car": [60.0, 0.0], "length": float(track.length)}
    for name, m in drv.MODES.items():
        dp = drv.DriverParams(
            mode=jnp.asarray(m),
            threshold=jnp.asarray(33.0),
            lookahead=jnp.asarray(11.5),
            offset=jnp.asarray(0.7 if m == drv.INEXPERIENCED else 0.0),
            max_angle=jnp.asarray(0.45),
            noise=jnp.asarray(0.0),
            prefer_left=jnp.asarray(True),
        )
        act = np.asarray(jax.vmap(lambda f, dp=dp: drv.driver_policy(dp, f))(feats))
        theta = np.arctan2(act[:, 1], act[:, 0]).reshape(S.shape)
        out[name] = theta.tolist()
    return out


# --------------------------------------------------------------------------------------
# The whole pipeline
# --------------------------------------------------------------------------------------


def versions() -> dict:
    import flax
    import optax

    return {
        "levjax": __version__,
        "jax": jax.__version__,
        "flax": flax.__version__,
        "optax": optax.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "backend": jax.default_backend(),
    }


def run(cfg: Config, out, *, fresh: bool = False, progress: bool = True, plots: bool = True):
    """Run the pipeline for ``cfg`` into ``out``; returns the results dict.

    Args:
        cfg: the configuration (:func:`config_for` builds the built-in scales).
        out: output directory (created; must be writable).
        fresh: ignore the cache (recompute and overwrite cache entries).
        progress: tqdm bars for the stages (if tqdm is installed).
        plots: write the figures (needs matplotlib; skipped with a note otherwise).
    """
    for kind in cfg.kinds:
        env.feature_dim(kind)
    if cfg.leverage_rule not in ("cv", "fit"):
        raise ValueError(f"leverage_rule must be 'cv' or 'fit', got {cfg.leverage_rule!r}")
    unknown = set(cfg.policies) - set(POLICIES)
    if unknown:
        raise ValueError(f"unknown policies {sorted(unknown)}; use {sorted(POLICIES)}")
    out = check_output_dir(out)
    cache = _Cache(out / "cache", enabled=not fresh)
    tracks = make_tracks(cfg.track_length)
    t_start = time.perf_counter()
    results = {
        "config": cfg.as_dict(),
        "seed": cfg.seed,
        "versions": versions(),
        "leverage": {},
        "scores": {},
        "timings": {},
    }
    for kind in cfg.kinds:
        timings = results["timings"].setdefault(kind, {})
        t0 = time.perf_counter()
        demos, demos_key = collect_stage(cfg, kind, tracks, cache, progress)
        timings["collect_s"] = time.perf_counter() - t0
        lev, lev_key = leverage_stage(cfg, kind, demos, demos_key, cache)
        timings["leverage_s"] = lev["seconds"]
        modes = np.asarray(demos.mode[:, :: cfg.per_demonstrator])
        results["leverage"][kind] = leverage_summary(lev["gamma"], modes) | {
            "gamma": np.asarray(lev["gamma"]).tolist(),
            "mode": modes.tolist(),
            "num_iters": np.asarray(lev["num_iters"]).tolist(),
            "params": _params_dict(lev["params"]),
            "leverage_params": _params_dict(lev["leverage_params"]),
            "rule": {
                "name": cfg.leverage_rule,
                "lengthscale_scales": list(selection.DEFAULT_LENGTHSCALE_SCALES),
                "noise_scales": list(selection.DEFAULT_NOISE_SCALES),
                "scores": np.asarray(lev["cv_scores"]).tolist(),
                "best": np.asarray(lev["cv_best"]).tolist(),
            },
        }
        scores = results["scores"].setdefault(kind, {})
        for name in progress_bar(cfg.policies, desc=f"policies {kind}", enabled=progress):
            ekey = _eval_key(cfg, lev_key, kind, name)
            hit = cache.load_json("eval", ekey)
            if hit is None:
                fn, policy, t_train = train_policy(
                    cfg, kind, name, demos, lev, lev_key, cache, progress
                )
                t1 = time.perf_counter()
                hit = evaluate_stage(cfg, kind, fn, policy, tracks)
                hit["train_s"], hit["eval_s"] = t_train, time.perf_counter() - t1
                cache.save_json("eval", ekey, hit)
            scores[name] = hit
    results["flow"] = flow_fields()
    results["timings"]["total_s"] = time.perf_counter() - t_start
    results["cache_hits"] = list(cache.hits)
    atomic_write(out / "results.json", lambda f: f.write(json.dumps(results, indent=1).encode()))
    report = render_report(results)
    atomic_write(out / "report.md", lambda f: f.write(report.encode()))
    results["figures"] = []
    if plots:
        from levjax import plots as plots_mod

        results["figures"] = plots_mod.all_figures(results, out)
    return results


def run_seeds(cfg: Config, seeds, out, **options) -> dict:
    """:func:`run` once per seed into ``out/seed-<s>/``, then the spread over seeds.

    Writes ``out/summary.json`` and ``out/summary.md`` (mean, min and max over seeds of
    every leverage statistic and every score cell); ``options`` go to :func:`run`.
    Returns the summary dict.
    """
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be a non-empty list of distinct integers, got {seeds}")
    out = check_output_dir(out)
    runs = {s: run(dataclasses.replace(cfg, seed=s), out / f"seed-{s}", **options) for s in seeds}
    summary = summarize_seeds(runs)
    atomic_write(out / "summary.json", lambda f: f.write(json.dumps(summary, indent=1).encode()))
    text = render_seed_summary(summary)
    atomic_write(out / "summary.md", lambda f: f.write(text.encode()))
    return summary


def _spread(values) -> dict:
    a = np.asarray(values, np.float64)
    return {"mean": a.mean(0).tolist(), "min": a.min(0).tolist(), "max": a.max(0).tolist()}


def summarize_seeds(runs: dict) -> dict:
    """Mean / min / max over seeds of the per-seed results (``{seed: results}``)."""
    first = next(iter(runs.values()))
    out = {"seeds": list(runs), "config": first["config"], "leverage": {}, "scores": {}}
    for kind in first["leverage"]:
        levs = [r["leverage"][kind] for r in runs.values()]
        out["leverage"][kind] = {
            "per_mode": {
                mode: _spread([lv["per_mode"][mode]["mean"] for lv in levs])
                for mode in levs[0]["per_mode"]
            },
            "mode_recovered": _spread([lv["mode_recovered"] for lv in levs]),
            "good_vs_bad": _spread([lv["good_vs_bad"] for lv in levs]),
        }
    for kind, per_policy in first["scores"].items():
        for name in per_policy:
            for t_name in TRACKS:
                cells = [r["scores"][kind][name][t_name] for r in runs.values()]
                out["scores"].setdefault(kind, {}).setdefault(name, {})[t_name] = {
                    m: _spread([c[m] for c in cells]) for m in ("collision_ratio", "lane_deviation")
                }
    out["total_s"] = {s: r["timings"]["total_s"] for s, r in runs.items()}
    return out


def render_seed_summary(summary) -> str:
    cfg = summary["config"]

    def cell(sp, fmt="{:.2f}"):
        m, lo, hi = (np.atleast_1d(sp[k]) for k in ("mean", "min", "max"))
        return " ".join(
            (fmt + " [" + fmt + "–" + fmt + "]").format(a, b, c)
            for a, b, c in zip(m, lo, hi, strict=True)
        )

    lines = [
        f"# levjax §IV over seeds {summary['seeds']} — scale `{cfg['scale']}`",
        "",
        "Each cell: mean over seeds [min–max].",
        "",
        "## Leverages per true mode (each seed's mean over its demonstrators)",
        "",
    ]
    rows = []
    for kind, lev in summary["leverage"].items():
        for mode, sp in lev["per_mode"].items():
            rows.append([kind, mode, cell(sp)])
        rows.append([kind, "modes recovered", cell(lev["mode_recovered"])])
        rows.append([kind, "safe vs not", cell(lev["good_vs_bad"])])
    lines += [_md_table(["features", "mode", "mean γ"], rows), ""]
    counts = " ".join(str(c) for c in cfg["car_counts"])
    lines += ["## Collision ratio and lane deviation", "", f"Per number of cars ({counts}).", ""]
    rows = []
    for kind, per_policy in summary["scores"].items():
        for t_name in TRACKS:
            for name, sc in per_policy.items():
                s = sc[t_name]
                rows.append(
                    [kind, t_name, LABELS[name], cell(s["collision_ratio"]),
                     cell(s["lane_deviation"])]
                )  # fmt: skip
    lines += [
        _md_table(["features", "track", "policy", "collision ratio", "lane deviation (m)"], rows),
        "",
    ]
    return "\n".join(lines)


def _params_dict(p) -> dict:
    return {
        "amplitude": float(p.amplitude),
        "lengthscale": np.asarray(p.lengthscale).tolist(),
        "noise": float(p.noise),
    }


def summary_rows(results) -> list[list[str]]:
    """One row per (kind, track, policy): collision ratio and lane deviation per car count."""
    rows = []
    for kind, per_policy in results["scores"].items():
        for t_name in TRACKS:
            for name, sc in per_policy.items():
                s = sc[t_name]
                rows.append(
                    [
                        kind,
                        t_name,
                        LABELS[name],
                        " ".join(f"{v:.2f}" for v in s["collision_ratio"]),
                        " ".join(f"{v:.2f}" for v in s["lane_deviation"]),
                    ]
                )
    return rows


def _md_table(headers, rows) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def render_report(results) -> str:
    cfg = results["config"]
    lines = [
        f"# levjax reproduction of the paper's §IV — scale `{cfg['scale']}`",
        "",
        f"Seed {cfg['seed']}; {max(cfg['gp_partitions'], cfg['dnn_partitions'])} "
        f"partitions of {sum(c for _, c in cfg['mix'])} demonstrators x "
        f"{cfg['per_demonstrator']} samples ({', '.join(f'{c} {m}' for m, c in cfg['mix'])}); "
        f"GP-family on {cfg['gp_partitions']} partitions, DNN/BC on {cfg['dnn_partitions']}; "
        f"{cfg['epochs']} epochs; {cfg['runs']} runs per car count.",
        "",
    ]
    if cfg["scale"] != "paper":
        lines += [
            f"**This is the reduced `{cfg['scale']}` scale, not the paper's setting.**",
            "",
        ]
    lines += ["## Leverages per true mode", ""]
    rows = []
    for kind, lev in results["leverage"].items():
        for mode, st in lev["per_mode"].items():
            rows.append(
                [kind, mode, st["count"], f"{st['mean']:.2f}", f"{st['std']:.2f}",
                 f"{st['min']:.2f}", f"{st['max']:.2f}"]
            )  # fmt: skip
    lines += [_md_table(["features", "mode", "n", "mean γ", "std", "min", "max"], rows), ""]
    rows = [
        [k, f"{v['mode_recovered']:.2f}", f"{v['good_vs_bad']:.2f}"]
        for k, v in results["leverage"].items()
    ]
    lines += [
        _md_table(["features", "modes recovered (thresholds 0.25 / 0.75)", "safe vs not"], rows),
        "",
    ]
    rows = []
    for kind, lev in results["leverage"].items():
        rule = lev.get("rule", {})
        p = lev.get("leverage_params", lev["params"])
        choice = "-"
        if rule.get("scores"):
            i, j = rule["best"]
            choice = (
                f"lengthscales x {rule['lengthscale_scales'][i]:g}, "
                f"noise x {rule['noise_scales'][j]:g}"
            )
        ls = " ".join(f"{v:.2f}" for v in np.atleast_1d(p["lengthscale"]))
        rows.append([kind, rule.get("name", "-"), choice, ls, f"{p['noise']:.4f}"])
    lines += [
        "Hyperparameters of the leverage ascent (standardised inputs, centred outputs; "
        "the rule's multipliers apply to the LML fit at γ = 1):",
        "",
        _md_table(["features", "rule", "rule's choice", "lengthscales", "noise"], rows),
        "",
    ]
    counts = " ".join(str(c) for c in cfg["car_counts"])
    lines += [
        "## Collision ratio and lane deviation",
        "",
        f"Values per number of cars ({counts}).",
        "",
        _md_table(
            ["features", "track", "policy", "collision ratio", "lane deviation (m)"],
            summary_rows(results),
        ),
        "",
        "## Timings (s)",
        "",
    ]
    rows = []
    for kind, per_policy in results["scores"].items():
        t = results["timings"][kind]
        rows.append([kind, "collect", f"{t['collect_s']:.1f}"])
        rows.append([kind, "leverages", f"{t['leverage_s']:.1f}"])
        for name, sc in per_policy.items():
            rows.append(
                [kind, f"{LABELS[name]} train / eval", f"{sc['train_s']:.1f} / {sc['eval_s']:.1f}"]
            )
    lines += [_md_table(["features", "stage", "seconds"], rows), ""]
    lines += [f"Total: {results['timings']['total_s']:.1f} s (cached stages count 0).", ""]
    return "\n".join(lines)
