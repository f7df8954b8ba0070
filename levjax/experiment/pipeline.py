"""The whole pipeline, one seed or several."""

from __future__ import annotations

import dataclasses
import platform
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax
import numpy as np

from levjax import __version__, _checks, baselines, data, kernels, policies, selection, sim
from levjax._io import atomic_write, write_json
from levjax._io import progress as progress_bar
from levjax.experiment.cache import Cache, check_output_dir
from levjax.experiment.config import Config
from levjax.experiment.flow import flow_fields
from levjax.experiment.keys import eval_key, learner_of, num_inits
from levjax.experiment.metrics import leverage_summary
from levjax.experiment.names import check_policies
from levjax.experiment.report import (
    auc,
    params_dict,
    render_report,
    render_seed_summary,
    summarize_seeds,
)
from levjax.experiment.stages import (
    check_supplied,
    collect_stage,
    evaluate_stage,
    first_member,
    make_tracks,
    policy_card,
    policy_expertise,
    policy_leverages,
    train_policy,
)
from levjax.variants import get_variant

__all__ = ["check_config", "run", "run_seeds", "versions"]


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


def run(
    cfg: Config,
    out: str | Path,
    *,
    fresh: bool = False,
    progress: bool = True,
    plots: bool = True,
    save: bool = True,
    workers: int | None = None,
) -> dict:
    """Run the pipeline for ``cfg`` into ``out``; returns the results dict.

    Args:
        cfg: the configuration (:func:`config_for` builds the built-in scales).
        out: output directory (created; must be writable).
        fresh: ignore the cache (recompute and overwrite cache entries).
        progress: tqdm bars for the stages (if tqdm is installed).
        plots: write the figures (needs matplotlib; skipped with a note otherwise).
        save: write the run's files (results, report, demonstrations, policies, figures);
            ``False`` writes only ``out/cache`` and returns the results (what a sweep of
            many configurations sharing one cache needs, :func:`~levjax.experiment.run_sweep`).
        workers: feature sets run at the same time, one thread each (default 1: one
            after the other). More than 1 is refused while JAX's CPU backend dispatches
            asynchronously (its default): two threads running the leverage ascent at
            once there corrupt one of them with jax 0.9 and hang with jax 0.10
            (docs/diagnosis.md, "Concurrency"); with
            ``jax.config.update("jax_cpu_enable_async_dispatch", False)`` set before JAX
            starts, the threads give the serial results. The threads run with the
            caller's float64 setting; other thread-local JAX settings (e.g. a
            ``jax.default_device`` block) do not reach them: use 1 for those.
    """
    check_config(cfg)
    threads = _workers(workers, len(cfg.feature_sets))
    out = check_output_dir(out)
    cache = Cache(out / "cache", enabled=not fresh)
    tracks = make_tracks(cfg.track_length)
    t_start = time.perf_counter()
    results: dict[str, Any] = {
        "config": cfg.as_dict(),
        "seed": cfg.seed,
        "versions": versions(),
        "collection": {},
        "leverage": {},
        "scores": {},
        "policies": {},
        "timings": {},
    }

    def one(features):
        return _feature_set(cfg, features, tracks, cache, out, progress, save, threads)

    # the feature sets are independent runs: one thread each, so that their compilations
    # and computations share the cores (XLA releases the GIL); every part is assembled in
    # cfg.feature_sets order, so the results do not depend on which thread ends first
    parts = _in_threads(one, cfg.feature_sets, threads)
    for features, part in zip(cfg.feature_sets, parts, strict=True):
        for field, value in part.items():
            results[field][features] = value
    results["flow"] = flow_fields()
    results["timings"]["total_s"] = time.perf_counter() - t_start
    results["timings"]["workers"] = threads
    results["cache_hits"] = sorted(cache.hits)  # sorted: the threads append in any order
    if not save:
        return results | {"figures": []}
    write_json(out / "results.json", results)
    report = render_report(results)
    atomic_write(out / "report.md", lambda f: f.write(report.encode()))
    results["figures"] = []
    if plots:
        from levjax.experiment import figures as plots_mod

        results["figures"] = plots_mod.all_figures(results, out)
    return results


def _feature_set(cfg, features, tracks, cache, out, progress, save, threads=1) -> dict:
    """Every stage of one feature set: ``{results field: this feature set's entry}``."""
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    demos, ended, demos_key = collect_stage(cfg, features, tracks, cache, progress)
    if save:
        data.save(out / "demonstrations" / f"{features}.npz", demos)
    timings["collect_s"] = time.perf_counter() - t0
    lev, lev_key, own = policy_leverages(
        cfg, features, demos, demos_key, tracks, cache, progress, threads
    )
    timings["leverage_s"] = lev["seconds"]
    modes = np.asarray(demos.mode[:, :: cfg.per_demonstrator])
    record = _leverage_record(cfg, lev, modes, demos.mode_names)
    if own is not None:  # borrowed: what this set's own features would have given
        record["from"] = cfg.leverages_from
        record["own"] = leverage_summary(own["gamma"], modes, demos.mode_names) | {
            "gamma": np.asarray(own["gamma"]).tolist()
        }
    scores, paths = {}, {}
    for name in progress_bar(cfg.policies, desc=f"policies {features}", enabled=progress):
        stage = (cfg, features, name, demos, lev, lev_key, cache, progress)
        scores[name], path = _policy_stages(*stage, tracks, out, save)
        paths[name] = str(path.relative_to(out))
    for name in cfg.policies:  # the learners that rate every demonstrator themselves
        if learner_of(name).expertise is not None:
            e = policy_expertise(cfg, features, name, demos, lev, lev_key, cache, progress)
            gamma = np.asarray(lev["gamma"])
            record[name] = _expertise_record(e, gamma, modes, demos.mode_names)
    part = {"collection": ended, "leverage": record, "scores": scores, "timings": timings}
    return part | ({"policies": paths} if save else {})


def _in_threads(fn, items, threads: int) -> list:
    """``[fn(item) for item in items]``, ``threads`` at a time, in ``items``' order.

    Each thread runs with the caller's float64 setting: a ``with jax.enable_x64(True)``
    block is thread-local, and its threads would otherwise compute in float32."""
    if threads <= 1:
        return [fn(item) for item in items]
    x64 = bool(jax.numpy.result_type(float) == np.float64)

    def call(item):
        with _enable_x64(x64):
            return fn(item)

    with ThreadPoolExecutor(max_workers=threads) as pool:
        return list(pool.map(call, items))


def _enable_x64(value: bool):
    """JAX's thread-local x64 context (``jax.enable_x64``; ``jax.experimental``'s before)."""
    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(value)
    from jax.experimental import enable_x64  # type: ignore[attr-defined]

    return enable_x64(value)


def _workers(workers: int | None, feature_sets: int) -> int:
    """Threads for ``feature_sets`` feature sets: ``workers`` (default 1), at most one
    per feature set; more than one only where concurrent executions are safe
    (:func:`run`)."""
    if workers is None:
        workers = 1
    elif not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"workers must be a positive int or None, got {workers!r}")
    threads = max(1, min(workers, feature_sets))
    if threads > 1 and _cpu_async_dispatch():
        raise ValueError(
            f"workers={workers}: two threads running the leverage ascent at once on JAX's "
            "CPU backend with async dispatch corrupt or hang it (docs/diagnosis.md); use "
            "workers=1, or set jax.config.update('jax_cpu_enable_async_dispatch', False) "
            "before JAX starts"
        )
    return threads


def _cpu_async_dispatch() -> bool:
    """Whether JAX computes on its CPU backend with asynchronous dispatch (the setting
    is read when the backend starts; this reads it as configured)."""
    return jax.default_backend() == "cpu" and bool(jax.config.read("jax_cpu_enable_async_dispatch"))


def _saved(path, eval_key) -> bool:
    """Whether ``path`` holds the policy the pipeline evaluated under ``eval_key``."""
    try:
        return policies.load(path)[2].extra.get("eval_key") == eval_key
    except (OSError, ValueError):
        return False


def run_seeds(cfg: Config, seeds: Sequence[int], out: str | Path, **options: Any) -> dict:
    """:func:`run` once per seed into ``out/seed-<s>/``, then the spread over seeds.

    Writes ``out/summary.json`` and ``out/summary.md`` (mean, min and max over seeds of
    every leverage statistic and every score cell); ``options`` go to :func:`run`.
    Returns the summary dict.
    """
    if isinstance(seeds, (str, bytes)) or not hasattr(seeds, "__iter__"):
        raise ValueError(f"seeds must be a non-empty list of distinct integers, got {seeds!r:.80}")
    seeds = [policies.check_seed("seeds", s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be a non-empty list of distinct integers, got {seeds}")
    out = check_output_dir(out)
    runs = {s: run(dataclasses.replace(cfg, seed=s), out / f"seed-{s}", **options) for s in seeds}
    summary = summarize_seeds(runs)
    write_json(out / "summary.json", summary)
    text = render_seed_summary(summary)
    atomic_write(out / "summary.md", lambda f: f.write(text.encode()))
    return summary


#: the Config fields that are counts: integers >= 1 (bools and floats refused)
_COUNT_FIELDS = (
    "per_demonstrator",
    "gp_partitions",
    "dnn_partitions",
    "grid",
    "fit_points",
    "fit_steps",
    "epochs",
    "inits",
    "knn_k",
    "robust_iters",
    "runs",
)


def check_config(cfg: Config) -> None:
    """What :func:`run` (and the studies built on it) need of the process and of ``cfg``
    before any work: a ``ValueError`` naming the field, before anything is written."""
    if jax.numpy.result_type(float) != np.float64:
        raise ValueError(
            "the pipeline computes in float64: enable it with "
            "jax.config.update('jax_enable_x64', True) before calling run (the levjax "
            "command does)"
        )
    policies.check_seed("seed", cfg.seed)
    for name in _COUNT_FIELDS:
        _checks.check_count(name, getattr(cfg, name))
    for name in ("feature_sets", "policies"):
        values = getattr(cfg, name)
        if isinstance(values, str) or not values or len(set(values)) != len(values):
            # results and files are keyed by name: a repeated one would be run twice
            # and overwrite itself
            raise ValueError(
                f"{name} must be a non-empty sequence of distinct names, got {values!r}"
            )
    for features in cfg.feature_sets:
        sim.feature_dim(features)
    if not isinstance(cfg.leverages_from, str):
        raise ValueError(f"leverages_from must be '' or a feature set, got {cfg.leverages_from!r}")
    if cfg.leverages_from:
        try:
            sim.feature_dim(cfg.leverages_from)
        except ValueError as err:
            raise ValueError(f"leverages_from: {err}") from None
    if cfg.kernel not in kernels.STATIONARY_KERNELS:
        raise ValueError(
            f"kernel must be one of {sorted(kernels.STATIONARY_KERNELS)}, got {cfg.kernel!r}"
        )
    if not isinstance(cfg.ard, bool):
        raise ValueError(f"ard must be true or false, got {cfg.ard!r}")
    if cfg.leverage_rule not in ("cv", "fit"):
        raise ValueError(f"leverage_rule must be 'cv' or 'fit', got {cfg.leverage_rule!r}")
    lf = cfg.leverage_features
    if not (isinstance(lf, int) and lf >= 0 and lf % 2 == 0):
        raise ValueError(f"leverage_features must be 0 or an even int >= 2, got {lf!r}")
    if cfg.trajectory_cars not in cfg.car_counts:
        raise ValueError(
            f"trajectory_cars ({cfg.trajectory_cars}) must be one of car_counts "
            f"{tuple(cfg.car_counts)}: the example trajectory is the first evaluation run "
            "with that many cars"
        )
    check_policies(cfg.policies)
    for name in cfg.policies:
        v = get_variant(name)
        if v.learner not in baselines.LEARNERS:
            raise ValueError(
                f"policy {name!r}: its learner {v.learner!r} is not registered; use one of "
                f"{sorted(baselines.LEARNERS)} or levjax.baselines.register_learner"
            )
        spec = baselines.get_learner(v.learner)
        if v.recipe and not spec.network:
            raise ValueError(f"policy {name!r}: a recipe is for network learners only")
        check_supplied(name)


def _leverage_record(cfg: Config, lev: dict, modes, mode_names) -> dict:
    """``results["leverage"][features]``: the leverage stage's output as JSON."""
    return leverage_summary(lev["gamma"], modes, mode_names) | {
        "gamma": np.asarray(lev["gamma"]).tolist(),
        "mode": modes.tolist(),
        "mode_names": list(mode_names),
        "num_iters": np.asarray(lev["num_iters"]).tolist(),
        "params": params_dict(lev["params"]),
        "leverage_params": params_dict(lev["leverage_params"]),
        "rule": {
            "name": cfg.leverage_rule,
            "lengthscale_scales": list(selection.DEFAULT_LENGTHSCALE_SCALES),
            "noise_scales": list(selection.DEFAULT_NOISE_SCALES),
            "scores": np.asarray(lev["cv_scores"]).tolist(),
            "best": np.asarray(lev["cv_best"]).tolist(),
        },
    }


def _policy_stages(cfg, features, name, demos, lev, lev_key, cache, progress, tracks, out, save):
    """Train (unless cached) and score policy ``name``, and save its file: ``(scores,
    path of the file)``."""
    ekey = eval_key(cfg, lev_key, features, name)
    hit = cache.load_json("eval", ekey)
    path = out / "policies" / f"{features}-{name}.npz"
    trained = None
    if hit is None:
        trained = train_policy(cfg, features, name, demos, lev, lev_key, cache, progress)
        t1 = time.perf_counter()
        fn, policy = trained[0], trained[1]
        hit = evaluate_stage(cfg, features, fn, policy, tracks, num_inits(cfg, name))
        hit["train_s"], hit["eval_s"] = trained[2], time.perf_counter() - t1
        cache.save_json("eval", ekey, hit)
    if save and (trained is not None or not _saved(path, ekey)):
        fn, policy, _ = trained or train_policy(
            cfg, features, name, demos, lev, lev_key, cache, progress
        )
        policy = first_member(policy, num_inits(cfg, name))  # the file: one network
        if isinstance(policy, baselines.GPPolicy):
            policy = policy.without_factor()  # the mean needs no Cholesky factor
        card = policy_card(cfg, features, name, policy, demos, lev, ekey)
        policies.save(path, fn, policy, card)
    return hit, path


def _expertise_record(expertise, gamma, modes, mode_names) -> dict:
    """A learner's per-demonstrator scores beside the leverages of the same
    demonstrators, per mode (``results["leverage"][features][policy]``)."""
    P = expertise.shape[0]
    g, m = gamma[:P], modes[:P]
    safe = m == sim.SAFE
    return {
        "expertise": expertise.tolist(),
        "per_mode": {
            name: {
                "leverage": float(g[m == k].mean()),
                "expertise": float(expertise[m == k].mean()),
            }
            for k, name in enumerate(mode_names)
            if np.any(m == k)
        },
        "auc_leverage": auc(g, safe),
        "auc_expertise": auc(expertise, safe),
        "partitions": P,
    }
