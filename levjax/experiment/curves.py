"""Learning curves, built from the pipeline's stages.

:func:`run_curve` collects one set of partitions of 1,000 demonstrations each (20
demonstrators x 50 steps, the configuration's mix), optimises their leverages partition
by partition (the paper's divide and conquer), and trains every learner of
:data:`CURVE_POLICIES` on the first ``n / 1,000`` partitions for every size ``n`` — the
same demonstrations and leverages for every learner, nested across sizes — then scores it
as the pipeline does, and measures what each trained policy costs to use
(:func:`policy_costs`: prediction time for one state and for a batch, the bytes of its
arrays); ``curve.json``, ``curve.md`` and ``curve.png``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from levjax._io import progress as progress_bar
from levjax.experiment.names import in_study
from levjax.experiment.tables import render_curve

if TYPE_CHECKING:
    from levjax.experiment.config import Config

from levjax.experiment.studies import score_summary, write_study

__all__ = [
    "CURVE_POLICIES",
    "CURVE_SIZES",
    "EXACT_GP_MAX_POINTS",
    "curve_config",
    "policy_costs",
    "run_curve",
]


#: the learning curve's training-set sizes (multiples of the 1,000-point partition)
CURVE_SIZES = (1000, 2000, 4000, 8000, 20000, 50000)
#: the learning curve's learners: the built-in variants that list ``"curve"``
CURVE_POLICIES = in_study("curve")
#: the largest training set of the exact leveraged GP (its n x n kernel and factor take
#: 2 x 3.2 GB in float64 at 20,000 points; 50,000 would need 40 GB)
EXACT_GP_MAX_POINTS = 20000
#: demonstrations per partition of a learning curve (20 demonstrators x 50 steps)
_CURVE_PER_DEMONSTRATOR = 50


def curve_config(scale: str, **overrides: Any) -> Config:
    """The pipeline configuration a learning curve runs at ``scale``: :func:`config_for`
    with :data:`CURVE_POLICIES`, 50 demonstrations per demonstrator (1,000 per partition
    of 20) and one initialisation per network."""
    from levjax.experiment.config import config_for

    base = {
        "policies": CURVE_POLICIES,
        "inits": 1,
        "per_demonstrator": _CURVE_PER_DEMONSTRATOR,
    }
    return config_for(scale, **(base | overrides))


def policy_costs(fn, policy, dim: int, *, batch: int = 8192, repeats: int = 7) -> dict:
    """What a trained policy costs to use: the seconds of one call of ``jax.jit(fn)`` on
    one state and on ``batch`` states (the median of ``repeats`` calls after a compiling
    one, results awaited), and the bytes of its arrays (what a saved policy holds).

    Examples:
        >>> import jax.numpy as jnp
        >>> from levjax.experiment import policy_costs
        >>> c = policy_costs(lambda w, x: x @ w, jnp.ones((3, 2)), 3, batch=16, repeats=3)
        >>> sorted(c), c["bytes"] == 3 * 2 * jnp.ones(()).dtype.itemsize
        (['bytes', 'predict_batch_s', 'predict_one_s'], True)
    """
    import jax
    import numpy as np

    run = jax.jit(fn)
    dtype = jax.numpy.result_type(float)
    out = {}
    for name, n in (("predict_one_s", 1), ("predict_batch_s", int(batch))):
        x = jax.random.normal(jax.random.PRNGKey(n), (n, int(dim)), dtype)
        jax.block_until_ready(run(policy, x))
        times = []
        for _ in range(int(repeats)):
            t0 = time.perf_counter()
            jax.block_until_ready(run(policy, x))
            times.append(time.perf_counter() - t0)
        out[name] = float(np.median(times))
    leaves = jax.tree_util.tree_leaves(policy)
    out["bytes"] = int(sum(getattr(v, "nbytes", 0) for v in leaves))
    return out


def run_curve(
    cfg: Config,
    out: str | Path,
    *,
    sizes: Sequence[int] = CURVE_SIZES,
    seeds: Sequence[int] = (0, 1, 2),
    exact_gp_max: int = EXACT_GP_MAX_POINTS,
    fresh: bool = False,
    progress: bool = True,
    plots: bool = True,
) -> dict:
    """Train and score ``cfg.policies`` on nested training sets of ``sizes`` points.

    Args:
        cfg: the configuration (:func:`curve_config`); its partitions' size
            (``per_demonstrator`` x demonstrators) must divide every size, and its
            ``gp_partitions`` / ``dnn_partitions`` are replaced per size.
        out: output directory (``out/cache`` holds every stage).
        sizes: training-set sizes.
        exact_gp_max: the exact leveraged GP is skipped above this size (default
            :data:`EXACT_GP_MAX_POINTS`).
        seeds: data, leverage and initialisation seeds (one collection per seed and
            feature set, of ``max(sizes)`` points).
        fresh, progress, plots: as for :func:`~levjax.experiment.run` (one bar over the
            sizes of every seed and feature set).

    Returns the curve dict (``curve.json``).
    """
    from levjax.experiment.cache import Cache, check_output_dir
    from levjax.experiment.keys import eval_key, learner_of, num_inits
    from levjax.experiment.pipeline import check_config, versions
    from levjax.experiment.stages import (
        collect_stage,
        evaluate_stage,
        first_member,
        make_tracks,
        policy_leverages,
        train_policy,
    )

    part = int(cfg.per_demonstrator) * sum(int(c) for _, c in cfg.mix)
    sizes = sorted({int(n) for n in sizes})
    bad = [n for n in sizes if n <= 0 or n % part]
    if not sizes or bad:
        raise ValueError(
            f"sizes must be positive multiples of the partition's {part} demonstrations "
            f"(per_demonstrator x demonstrators), got {bad or 'none'}"
        )
    check_config(cfg)
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be a non-empty list of distinct integers, got {seeds}")
    out = check_output_dir(out)
    cache = Cache(out / "cache", enabled=not fresh)
    tracks = make_tracks(cfg.track_length)
    P = sizes[-1] // part
    result: dict[str, Any] = {
        "config": cfg.as_dict(),
        "seeds": seeds,
        "sizes": sizes,
        "partition_points": part,
        "exact_gp_max_points": int(exact_gp_max),
        "versions": versions(),
        "runs": [],
    }
    t_start = time.perf_counter()
    jobs = [(s, f, n) for s in seeds for f in cfg.feature_sets for n in sizes]
    data_of: dict = {}
    for s, f, n in progress_bar(jobs, desc="curve", enabled=progress):
        c = dataclasses.replace(cfg, seed=s, gp_partitions=P, dnn_partitions=P)
        if (s, f) not in data_of:
            data_of.clear()  # one collection in memory at a time
            demos, _, dkey = collect_stage(c, f, tracks, cache, False)
            data_of[s, f] = (demos, *policy_leverages(c, f, demos, dkey, tracks, cache, False)[:2])
        demos, lev, lkey = data_of[s, f]
        k = n // part
        ck = dataclasses.replace(c, gp_partitions=k, dnn_partitions=k)
        row: dict[str, Any] = {"seed": s, "features": f, "size": n, "scores": {}, "seconds": {}}
        for name in cfg.policies:
            if learner_of(name).cubic and n > exact_gp_max:
                continue
            ekey = eval_key(ck, lkey, f, name)
            hit = cache.load_json("eval", ekey)
            if hit is None:
                fn, policy, train_s = train_policy(ck, f, name, demos, lev, lkey, cache, False)
                if hasattr(policy, "without_factor"):  # the mean needs no Cholesky factor
                    policy = policy.without_factor()
                t1 = time.perf_counter()
                hit = evaluate_stage(ck, f, fn, policy, tracks, num_inits(ck, name))
                hit["train_s"], hit["eval_s"] = train_s, time.perf_counter() - t1
                one = first_member(policy, num_inits(ck, name))  # one network of K
                hit["costs"] = policy_costs(fn, one, demos.x.shape[-1])
                cache.save_json("eval", ekey, hit)
            row["scores"][name] = score_summary(hit)
            row["seconds"][name] = {"train": hit["train_s"], "eval": hit["eval_s"]}
            if "costs" in hit:  # absent from cells cached before costs were measured
                row.setdefault("costs", {})[name] = hit["costs"]
        result["runs"].append(row)
    result["seconds"] = time.perf_counter() - t_start
    return write_study(out, "curve", result, render_curve, "curve_figure" if plots else None)
