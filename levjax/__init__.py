"""levjax: robust learning from demonstrations of mixed, unlabelled quality, in JAX.

The library is a set of subpackages, each one concept, imported on first use
(``import levjax; levjax.gp.posterior`` works, and ``import levjax`` itself loads no JAX):

* :mod:`levjax.kernels` — SE kernel, leverage factors, the leveraged Gram matrix
* :mod:`levjax.linalg` — Cholesky and triangular solves (blocked beyond LAPACK's reach)
* :mod:`levjax.gp` — leveraged GP: hyperparameters, LML, posterior, fitting
* :mod:`levjax.approx` — the random-feature leveraged GP (``O(n D²)``, any ``n``)
* :mod:`levjax.leverage` — leverage optimisation: coordinate ascent, partitions, sharding
* :mod:`levjax.selection` — hyperparameters for the ascent: leave-demonstrators-out rule
* :mod:`levjax.preprocessing` — the input standardisation every policy shares
* :mod:`levjax.nn` — leveraged DNN: the cost (eq. 10), training, policy files
* :mod:`levjax.baselines` — every policy behind one ``make_policy`` (GP, KNN, robust GP, BC)
* :mod:`levjax.sim` — the vectorised track-driving simulator and its demonstrators
* :mod:`levjax.data` — demonstrations: collection, files, partitioning by demonstrator
* :mod:`levjax.evaluate` — collision ratio and lane deviation over batched rollouts
* :mod:`levjax.policies` — trained policies as files, with their contract (a card)
* :mod:`levjax.recipes` — the pipeline's leverage recipe for anyone's data
* :mod:`levjax.gym` — Gymnasium environments (the ``gym`` extra; not imported here)
* :mod:`levjax.variants` — the pipeline's policies as records (learner, data, label, colour)
* :mod:`levjax.experiment` — the paper's §IV pipeline, report and figures (not imported here)

Imports point one way, along a graph of packages (the learning core imports neither
the simulator nor a learner; ``docs/design.md`` draws the graph and
``tests/test_layout.py`` enforces it).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: the library's subpackages, loaded by attribute access
SUBPACKAGES = (
    "approx",
    "baselines",
    "data",
    "evaluate",
    "experiment",
    "gp",
    "kernels",
    "leverage",
    "linalg",
    "nn",
    "policies",
    "preprocessing",
    "recipes",
    "selection",
    "sim",
    "variants",
)

__all__ = ["SUBPACKAGES", "__version__", *SUBPACKAGES]


def __getattr__(name: str):
    if name in SUBPACKAGES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(SUBPACKAGES))
