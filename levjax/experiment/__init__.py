"""The paper's §IV pipeline: collect → leverages → train → evaluate → report.

Modules: :mod:`~levjax.experiment.config` (:class:`Config`, :data:`SCALES`),
:mod:`~levjax.experiment.stages` (one function per stage), :mod:`~levjax.experiment.keys`
(what each stage reads and its cache key), :mod:`~levjax.experiment.metrics`,
:mod:`~levjax.experiment.cache`,
:mod:`~levjax.experiment.pipeline` (:func:`run`, :func:`run_seeds`),
:mod:`~levjax.experiment.report` (markdown), :mod:`~levjax.experiment.tables` (the
studies' and README's tables), :mod:`~levjax.experiment.studies`
(contamination sweeps), :mod:`~levjax.experiment.curves` (learning curves),
:mod:`~levjax.experiment.figures` (PNG; reads only a results dict, so it imports no
learner), :mod:`~levjax.experiment.flow` (Fig. 4 data).
Names are imported from their submodule on first use, so ``import levjax.experiment.figures``
loads neither the learners nor the simulator.

:func:`run` executes every stage for a :class:`Config` and writes into ``out``:

* ``results.json`` — every number, the config, the seeds, the library versions, timings;
* ``report.md`` — the tables;
* ``demonstrations/<features>.npz`` — the demonstrations (:func:`levjax.data.load`;
  ``levjax leverages`` reads it);
* ``policies/<features>-<policy>.npz`` — every trained policy with its card
  (:func:`levjax.policies.load`; ``levjax evaluate`` scores one);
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
3. **train** every policy of ``Config.policies`` (each a registered
   :class:`levjax.variants.Variant`: a learner, its training set, recipe, label and
   colour; by default the GP-family and KNN on the first ``gp_partitions`` partitions,
   the leveraged DNN and BC on the first ``dnn_partitions``, the DNN-small on the GP's
   data; the networks with the :class:`Config` recipe — minibatches, early stopping
   on held-out demonstrators — and ``leveraged_dnn_paper`` with :data:`PAPER_RECIPE`);
4. **evaluate** each policy on both tracks over ``car_counts`` x ``runs`` random
   scenarios (the same scenarios for every policy).
"""

from __future__ import annotations

import importlib

#: public name -> submodule that defines it
_EXPORTS = {
    "POLICIES": "names",
    "DEFAULT_POLICIES": "names",
    "PAPER_RECIPE": "names",
    "PAPER_RECIPE_POLICIES": "names",
    "LABELS": "names",
    "COLOURS": "names",
    "TRACKS": "names",
    "in_study": "names",
    "Config": "config",
    "SCALES": "config",
    "config_for": "config",
    "Cache": "cache",
    "CacheError": "cache",
    "check_output_dir": "cache",
    "collect_options": "keys",
    "stage_keys": "keys",
    "collect_stage": "stages",
    "collection_plan": "stages",
    "auc": "report",
    "ileed_expertise": "stages",
    "policy_expertise": "stages",
    "evaluate_stage": "stages",
    "evaluation_key": "keys",
    "policy_card": "stages",
    "leverage_stage": "stages",
    "leverage_summary": "metrics",
    "make_tracks": "stages",
    "train_policy": "stages",
    "flow_fields": "flow",
    "run": "pipeline",
    "run_seeds": "pipeline",
    "versions": "pipeline",
    "render_report": "report",
    "render_seed_summary": "report",
    "summarize_seeds": "report",
    "summary_rows": "report",
    "all_figures": "figures",
    "sweep_figures": "figures",
    "BREAKDOWN": "studies",
    "STUDIES": "studies",
    "SWEEP_POLICIES": "studies",
    "Study": "studies",
    "breakdown_points": "tables",
    "render_sweep": "tables",
    "run_sweep": "studies",
    "sweep_config": "studies",
    "CURVE_POLICIES": "curves",
    "CURVE_SIZES": "curves",
    "policy_costs": "curves",
    "EXACT_GP_MAX_POINTS": "curves",
    "curve_config": "curves",
    "curve_figure": "figures",
    "render_curve": "tables",
    "headline_tables": "tables",
    "kernel_table": "tables",
    "run_curve": "curves",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
