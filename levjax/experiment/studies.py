"""Contamination sweeps, built from the pipeline's stages.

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

Learning curves are :mod:`~levjax.experiment.curves`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from levjax import sim
from levjax._io import atomic_write, write_json
from levjax._io import progress as progress_bar
from levjax.experiment.names import TRACKS, in_study
from levjax.experiment.report import auc
from levjax.experiment.tables import breakdown_points, render_sweep

if TYPE_CHECKING:
    from levjax.experiment.config import Config

__all__ = [
    "BREAKDOWN",
    "STUDIES",
    "SWEEP_POLICIES",
    "Study",
    "cell_summary",
    "run_sweep",
    "score_summary",
    "sweep_config",
    "write_study",
]

#: a learner has broken down once its max collision ratio exceeds this
BREAKDOWN = 0.1

#: the learners a sweep scores: the built-in variants that list ``"sweep"`` (every
#: pipeline learner but the ones that only repeat another with other sizes or another
#: recipe)
SWEEP_POLICIES = in_study("sweep")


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
    from levjax.experiment.cache import check_output_dir
    from levjax.experiment.pipeline import check_config, run, versions

    check_config(cfg)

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
    return write_study(out, "sweep", result, render_sweep, "sweep_figures" if plots else None)


def write_study(
    out: Path, name: str, result: dict, render: Callable[[dict], str], figure: str | None
) -> dict:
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
