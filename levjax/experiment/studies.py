"""Studies built from the pipeline's stages: contamination sweeps and learning curves.

**Contamination sweeps.** A :class:`Study` varies the count of one demonstrator mode
(the others fixed, the safe drivers filling the rest of each partition); :func:`run_sweep`
runs the pipeline (:func:`~levjax.experiment.run`, nothing but its cache written per cell)
for every mix and seed, all cells sharing one cache (a re-run loads every finished cell),
and writes

* ``sweep.json`` — per study, mix and seed: each learner's max and mean collision ratio
  over car counts and its lane deviation per track, the leverage AUC (safe vs the rest),
  the safe drivers' crashed share of collection episodes, the seconds the cell took;
* ``sweep.md`` — the tables: each learner's metrics against the contaminated share (mean
  over seeds [min–max]) and its **breakdown point**, the smallest share at which its
  max collision ratio (worst track, seed mean) exceeds :data:`BREAKDOWN`;
* ``sweep_<study>.png`` — collision ratio and lane deviation against the share, one line
  per learner, the seeds' range shaded (matplotlib; :mod:`~levjax.experiment.figures`).

**Learning curves.** :func:`run_curve` collects one set of partitions of 1,000
demonstrations each (20 demonstrators x 50 steps, the configuration's mix), optimises
their leverages partition by partition (the paper's divide and conquer), and trains every
learner of :data:`CURVE_POLICIES` on the first ``n / 1,000`` partitions for every size
``n`` — the same demonstrations and leverages for every learner, nested across sizes —
then scores it as the pipeline does; ``curve.json``, ``curve.md`` and ``curve.png``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from levjax import sim
from levjax._io import atomic_write, write_json
from levjax._io import progress as progress_bar
from levjax.experiment.names import TRACKS, check_policies
from levjax.experiment.report import auc
from levjax.experiment.tables import breakdown_points, render_curve, render_sweep

if TYPE_CHECKING:
    from levjax.experiment.config import Config

__all__ = [
    "BREAKDOWN",
    "CURVE_POLICIES",
    "CURVE_SIZES",
    "EXACT_GP_MAX_POINTS",
    "STUDIES",
    "SWEEP_POLICIES",
    "Study",
    "cell_summary",
    "curve_config",
    "run_curve",
    "run_sweep",
    "score_summary",
    "sweep_config",
]

#: a learner has broken down once its max collision ratio exceeds this
BREAKDOWN = 0.1

#: the learners a sweep scores (every pipeline learner but the ones that only repeat
#: another with other sizes or another recipe)
SWEEP_POLICIES = (
    "original_gp",
    "leveraged_gp",
    "leveraged_dnn",
    "bc",
    "robust_gp",
    "knn",
    "ileed",
    "dwbc_oracle",
)


class Study(NamedTuple):
    """Mixes of ``total`` demonstrators: ``mode`` takes each of ``counts``, the modes of
    ``fixed`` keep their counts and the safe drivers fill the rest.

    Examples:
        >>> from levjax.experiment.studies import STUDIES
        >>> STUDIES["aggressive"].mixes()[1]
        (('safe', 15), ('inexperienced', 3), ('aggressive', 2))
        >>> STUDIES["aggressive"].shares()
        [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    """

    mode: str
    counts: tuple
    fixed: tuple = ()
    total: int = 20

    def mixes(self) -> list[tuple]:
        fixed = dict(self.fixed)
        out = []
        for c in self.counts:
            counts = {**fixed, self.mode: int(c)}
            safe = self.total - sum(counts.values())
            if safe < 1:
                raise ValueError(
                    f"study {self.mode!r}: {dict(counts)} leaves no safe demonstrator of "
                    f"{self.total}"
                )
            mix = {"safe": safe, **counts}
            out.append(tuple((m, mix[m]) for m in sim.MODES if m in mix))
        return out

    def shares(self) -> list[float]:
        """The share of ``mode`` among the demonstrators of every mix."""
        return [round(int(c) / self.total, 6) for c in self.counts]


#: the built-in studies: 20 demonstrators per partition, the aggressive count 0-10 with 3
#: inexperienced, and the inexperienced count 0-12 with 3 aggressive
STUDIES = {
    "aggressive": Study("aggressive", (0, 2, 4, 6, 8, 10), (("inexperienced", 3),)),
    "inexperienced": Study("inexperienced", (0, 3, 6, 9, 12), (("aggressive", 3),)),
}


def sweep_config(scale: str, **overrides: Any) -> Config:
    """The pipeline configuration a sweep runs at ``scale``: :func:`config_for` with
    :data:`SWEEP_POLICIES` and one initialisation per network (the spread comes from the
    seeds, each with its own data and initialisation)."""
    from levjax.experiment.config import config_for

    return config_for(scale, **({"policies": SWEEP_POLICIES, "inits": 1} | overrides))


def score_summary(scores: dict) -> dict:
    """Per track of one policy's pipeline scores (:func:`~levjax.experiment.evaluate_stage`):
    ``max_collision`` / ``mean_collision`` over the car counts and the ``lane_deviation``
    averaged over them."""
    return {
        t: {
            "max_collision": float(np.max(scores[t]["collision_ratio"])),
            "mean_collision": float(np.mean(scores[t]["collision_ratio"])),
            "lane_deviation": float(np.mean(scores[t]["lane_deviation"])),
        }
        for t in TRACKS
    }


def cell_summary(results: dict) -> dict:
    """What a sweep keeps of one pipeline ``results`` dict: per feature set the leverage
    AUC (safe vs the rest), the safe drivers' crashed share of collection episodes and
    every learner's :func:`score_summary`."""
    out = {}
    for f, lev in results["leverage"].items():
        g, m = np.asarray(lev["gamma"]).ravel(), np.asarray(lev["mode"]).ravel()
        crashed = [t["safe"]["crashed"] for t in results["collection"][f].values() if "safe" in t]
        scores = {name: score_summary(sc) for name, sc in results["scores"][f].items()}
        out[f] = {
            "auc": auc(g, m == sim.SAFE),
            "per_mode": {k: v["mean"] for k, v in lev["per_mode"].items()},
            "safe_crashed": float(np.max(crashed)) if crashed else None,
            "scores": scores,
        }
    return out


def run_sweep(
    cfg: Config,
    out: str | Path,
    *,
    studies: Sequence[str] | dict[str, Study] = ("aggressive", "inexperienced"),
    seeds: Sequence[int] = (0, 1, 2),
    fresh: bool = False,
    progress: bool = True,
    plots: bool = True,
) -> dict:
    """Run ``cfg``'s pipeline for every mix of every study and every seed into ``out``.

    Args:
        cfg: the base configuration (:func:`sweep_config`); its ``mix`` and ``seed`` are
            replaced per cell.
        out: output directory; ``out/cache`` is shared by every cell.
        studies: names of :data:`STUDIES` or :class:`Study` values (a mapping name ->
            study for your own).
        seeds: the seeds of every mix.
        fresh, progress, plots: as for :func:`~levjax.experiment.run`; ``progress`` is one
            bar over the cells.

    Returns the sweep dict (``sweep.json``).
    """
    named: dict[str, Study]
    if isinstance(studies, dict):
        named = dict(studies)
    else:
        unknown = [s for s in studies if s not in STUDIES]
        if unknown:
            raise ValueError(f"unknown studies {unknown}; use {sorted(STUDIES)}")
        named = {s: STUDIES[s] for s in studies}
    if not named:
        raise ValueError("studies must name at least one study")
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be a non-empty list of distinct integers, got {seeds}")
    check_policies(cfg.policies)
    from levjax.experiment.cache import check_output_dir
    from levjax.experiment.pipeline import run, versions

    out = check_output_dir(out)
    cells = [
        (name, i, mix, s)
        for name, study in named.items()
        for i, mix in enumerate(study.mixes())
        for s in seeds
    ]
    result: dict[str, Any] = {
        "config": cfg.as_dict(),
        "seeds": seeds,
        "versions": versions(),
        "breakdown": BREAKDOWN,
        "studies": {
            name: {
                "mode": st.mode,
                "counts": list(st.counts),
                "fixed": dict(st.fixed),
                "total": st.total,
                "shares": st.shares(),
                "cells": [],
            }
            for name, st in named.items()
        },
    }
    t_start = time.perf_counter()
    for name, i, mix, s in progress_bar(cells, desc="sweep", enabled=progress):
        t0 = time.perf_counter()
        res = run(
            dataclasses.replace(cfg, mix=mix, seed=s),
            out,
            fresh=fresh,
            progress=False,
            plots=False,
            save=False,
        )
        result["studies"][name]["cells"].append(
            {
                "index": i,
                "mix": dict(mix),
                "seed": s,
                "seconds": time.perf_counter() - t0,
                "cache_hits": len(res["cache_hits"]),
                "features": cell_summary(res),
            }
        )
    result["seconds"] = time.perf_counter() - t_start
    result["breakdown_points"] = breakdown_points(result)
    return _write(out, "sweep", result, render_sweep, "sweep_figures" if plots else None)


#: the learning curve's training-set sizes (multiples of the 1,000-point partition)
CURVE_SIZES = (1000, 2000, 4000, 8000, 20000, 50000)
#: the learning curve's learners
CURVE_POLICIES = ("leveraged_gp", "leveraged_gp_rf", "leveraged_dnn", "bc")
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
    from levjax.experiment.keys import eval_key, num_inits
    from levjax.experiment.names import POLICIES
    from levjax.experiment.pipeline import versions
    from levjax.experiment.stages import (
        collect_stage,
        evaluate_stage,
        leverage_stage,
        make_tracks,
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
    check_policies(cfg.policies)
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
            data_of[s, f] = (demos, *leverage_stage(c, f, demos, dkey, cache))
        demos, lev, lkey = data_of[s, f]
        k = n // part
        ck = dataclasses.replace(c, gp_partitions=k, dnn_partitions=k)
        row: dict[str, Any] = {"seed": s, "features": f, "size": n, "scores": {}, "seconds": {}}
        for name in cfg.policies:
            if POLICIES[name][0] == "leveraged_gp" and n > exact_gp_max:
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
                cache.save_json("eval", ekey, hit)
            row["scores"][name] = score_summary(hit)
            row["seconds"][name] = {"train": hit["train_s"], "eval": hit["eval_s"]}
        result["runs"].append(row)
    result["seconds"] = time.perf_counter() - t_start
    return _write(out, "curve", result, render_curve, "curve_figure" if plots else None)


def _write(out, name: str, result: dict, render, figure: str | None) -> dict:
    """``out/<name>.json``, ``out/<name>.md`` (``render(result)``) and, unless ``figure``
    is None, the figures of :mod:`~levjax.experiment.figures` function ``figure``;
    returns ``result`` with the figure names under ``"figures"``."""
    write_json(out / f"{name}.json", result)
    text = render(result)
    atomic_write(out / f"{name}.md", lambda f: f.write(text.encode()))
    result["figures"] = []
    if figure is not None:
        from levjax.experiment import figures

        result["figures"] = getattr(figures, figure)(result, out)
    return result
