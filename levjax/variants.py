"""The experiment pipeline's policies as records: :class:`Variant` and its registry.

A variant names its learner (:data:`levjax.baselines.LEARNERS`) rather than holding it,
so this module imports nothing: the figures and tables read labels and colours without
loading a learner. The pipeline checks that every variant it runs has a registered
learner (:func:`levjax.experiment.check_policies`).
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, NamedTuple

__all__ = [
    "BUILTIN_VARIANTS",
    "PAPER_RECIPE",
    "STUDIES",
    "VARIANTS",
    "Variant",
    "get_variant",
    "TRAINING_SETS",
    "register_variant",
]

#: The paper's training recipe for its networks (§IV: Adam at 0.01, full batch, 1,000
#: epochs, no early stopping), as :func:`levjax.nn.train` options: the ``recipe`` of the
#: built-in variant ``leveraged_dnn_paper``.
PAPER_RECIPE = MappingProxyType(
    {
        "epochs": 1000,
        "learning_rate": 1e-2,
        "batch_size": None,
        "schedule": "constant",
        "holdout": 0.0,
        "patience": None,
    }
)

#: the default lists a variant may belong to: ``"pipeline"`` (what ``Config.policies``
#: holds unless told otherwise), ``"curve"`` (the learning curve's), ``"sweep"`` (the
#: contamination sweeps')
STUDIES = ("pipeline", "curve", "sweep")
#: the training sets of the pipeline: ``"gp"`` its first ``gp_partitions`` partitions
#: (the exact GP's share), ``"dnn"`` its first ``dnn_partitions``
TRAINING_SETS = ("gp", "dnn")


class Variant(NamedTuple):
    """One policy of the experiment pipeline (:mod:`levjax.experiment`): a registered
    :class:`~levjax.baselines.Learner` (by name), the data it trains on, its training
    recipe and how the reports show it. Everything the pipeline knows about a policy is here, so a
    user's learner joins the pipeline, its cache, tables and figures with one
    :func:`register_variant`.

    Attributes:
        name: the pipeline policy's name (``Config.policies``, file names, results keys).
        learner: the name of a registered learner (:data:`levjax.baselines.LEARNERS`).
        label: what tables and figures call it.
        colour: its matplotlib colour in figures (``None``: matplotlib's cycle).
        training_set: ``"dnn"``: the first ``Config.dnn_partitions`` partitions, or
            ``"gp"``: the first ``Config.gp_partitions`` (the exact GP's share).
        recipe: network training options that replace the pipeline's own (``Config``'s
            epochs, learning rate, batch size, schedule, holdout, patience) for this
            variant, e.g. :data:`PAPER_RECIPE`.
        salt: folded into the run's seed for this variant's PRNG key (initialisations,
            random features); ``None``: a checksum of ``name``, so the key never depends
            on what else is registered.
        studies: which default lists of :data:`STUDIES` it is in.

    The pipeline supplies a learner's ``requires`` option itself: ``"groups"`` gets the
    demonstrator ids (unique across partitions), ``"expert"`` the mask of the safe
    drivers (a labelled oracle). A learner with ``expertise`` (ILEED) has its
    per-demonstrator scores reported beside the leverages.
    """

    name: str
    learner: str
    label: str
    colour: str | None = None
    training_set: str = "dnn"
    recipe: Mapping[str, Any] = MappingProxyType({})
    salt: int | None = None
    studies: tuple = ("pipeline",)

    def seed_salt(self) -> int:
        """The PRNG salt of this variant (``salt``, or a checksum of ``name``)."""
        if self.salt is not None:
            return int(self.salt)
        return zlib.crc32(self.name.encode()) % (1 << 30) + 10_000


#: name -> :class:`Variant`, the built-in ones first, in the order tables list them.
VARIANTS: dict[str, Variant] = {}


def register_variant(variant: Variant, *, replace: bool = False) -> Variant:
    """Add ``variant`` to :data:`VARIANTS` (the pipeline trains, caches, scores, tabulates
    and draws it by name). Its learner must be registered already; a name already
    registered is refused unless ``replace=True``. (Whether its learner is registered, and
    is a network where it has a ``recipe``, is checked when a pipeline runs it.)

    Examples:
        The leveraged GP on the networks' (larger) training set, as a policy of its own:

        >>> from levjax import experiment, variants
        >>> v = variants.register_variant(variants.Variant(
        ...     "leveraged_gp_big", "leveraged_gp", "Leveraged GP (all partitions)",
        ...     colour="navy", studies=()), replace=True)
        >>> cfg = experiment.config_for("demo", policies=("leveraged_gp", "leveraged_gp_big"))
        >>> experiment.keys.training_partitions(cfg, "leveraged_gp_big")
        4
    """
    if not isinstance(variant, Variant):
        raise ValueError(f"variant must be a levjax.variants.Variant, got {type(variant)}")
    if not (isinstance(variant.name, str) and variant.name.isidentifier()):
        raise ValueError(f"a variant's name must be an identifier, got {variant.name!r}")
    if not (isinstance(variant.learner, str) and variant.learner):
        raise ValueError(f"variant {variant.name!r}: learner must be a learner's name")
    if not (isinstance(variant.label, str) and variant.label):
        raise ValueError(f"variant {variant.name!r}: label must be a non-empty string")
    if variant.colour is not None and not isinstance(variant.colour, str):
        raise ValueError(f"variant {variant.name!r}: colour must be a string or None")
    if variant.training_set not in TRAINING_SETS:
        raise ValueError(
            f"variant {variant.name!r}: training_set must be one of {TRAINING_SETS}, "
            f"got {variant.training_set!r}"
        )
    unknown = set(variant.recipe) - set(PAPER_RECIPE)
    if unknown:
        raise ValueError(
            f"variant {variant.name!r}: recipe keys {sorted(unknown)} are not among "
            f"{sorted(PAPER_RECIPE)}"
        )
    if variant.salt is not None and (
        not isinstance(variant.salt, int) or isinstance(variant.salt, bool) or variant.salt < 0
    ):
        raise ValueError(f"variant {variant.name!r}: salt must be a non-negative int or None")
    bad = set(variant.studies) - set(STUDIES)
    if bad or isinstance(variant.studies, str):
        raise ValueError(
            f"variant {variant.name!r}: studies must be a tuple of {STUDIES}, "
            f"got {variant.studies!r}"
        )
    if variant.name in VARIANTS and not replace:
        raise ValueError(f"a variant {variant.name!r} is already registered (replace=True)")
    VARIANTS[variant.name] = variant._replace(
        recipe=MappingProxyType(dict(variant.recipe)), studies=tuple(variant.studies)
    )
    return VARIANTS[variant.name]


def get_variant(name: str) -> Variant:
    """The registered :class:`Variant` ``name`` (a ``ValueError`` naming the known ones)."""
    if not isinstance(name, str) or name not in VARIANTS:
        raise ValueError(f"unknown policies [{name!r}]; use {sorted(VARIANTS)}")
    return VARIANTS[name]


def _register_builtins() -> None:
    paper_sweep = ("pipeline", "sweep")
    builtins = [
        Variant("original_gp", "gp", "Original GP", "tab:gray", "gp", studies=paper_sweep),
        Variant(
            "leveraged_gp",
            "leveraged_gp",
            "Leveraged GP",
            "tab:blue",
            "gp",
            studies=("pipeline", "curve", "sweep"),
        ),
        Variant(
            "leveraged_dnn",
            "leveraged_dnn",
            "Leveraged DNN",
            "tab:red",
            studies=("pipeline", "curve", "sweep"),
        ),
        Variant("leveraged_dnn_small", "leveraged_dnn", "Leveraged DNN-small", "tab:orange", "gp"),
        Variant(
            "leveraged_dnn_paper",
            "leveraged_dnn",
            "Leveraged DNN (paper recipe)",
            "darkred",
            recipe=PAPER_RECIPE,
        ),
        Variant("knn", "knn", "KNN", "tab:purple", "gp", studies=paper_sweep),
        Variant("robust_gp", "robust_gp", "Robust GP", "tab:brown", "gp", studies=paper_sweep),
        Variant("bc", "bc", "Plain BC (DNN)", "tab:olive", studies=("pipeline", "curve", "sweep")),
        Variant("ileed", "ileed", "ILEED", "darkcyan", studies=paper_sweep),
        Variant(
            "dwbc_oracle",
            "dwbc_oracle",
            "DWBC (oracle: uses labels)",
            "tab:pink",
            studies=paper_sweep,
        ),
        # the random-feature leveraged GP (levjax.approx, 1,000 features) on the networks'
        # training set: the learning curve's GP beyond the exact one's sizes
        Variant(
            "leveraged_gp_rf",
            "leveraged_gp_rf",
            "Leveraged GP (random features)",
            "tab:green",
            studies=("curve",),
        ),
        Variant(
            "leveraged_dnn_heads",
            "leveraged_dnn_heads",
            "Leveraged DNN (two heads)",
            "gold",
            studies=(),
        ),
        # one network taught by the leveraged GP (levjax.baselines.distilled_dnn_policy)
        Variant(
            "leveraged_dnn_distilled",
            "leveraged_dnn_distilled",
            "Leveraged DNN (taught by the GP)",
            "tab:cyan",
            studies=(),
        ),
        # levjax's recommended leveraged network: an ensemble of those, one teacher
        Variant(
            "leveraged_dnn_distilled_ensemble",
            "leveraged_dnn_distilled_ensemble",
            "Leveraged DNN (taught, ensemble of 5)",
            "navy",
            studies=("pipeline", "curve", "sweep"),
        ),
        # the deep ensemble of eq. 10's networks (a peer: averaging without a teacher)
        Variant(
            "leveraged_dnn_ensemble",
            "leveraged_dnn_ensemble",
            "Leveraged DNN (eq. 10, ensemble of 5)",
            "salmon",
            studies=(),
        ),
        # BCND (Sasaki & Yamashina, 2021): a peer that needs no demonstrator ids
        Variant("bcnd", "bcnd", "BCND (no ids)", "black", studies=()),
    ]
    # the built-ins' PRNG salts are their positions (what the pipeline has always used)
    for i, v in enumerate(builtins):
        register_variant(v._replace(salt=i))


_register_builtins()
#: The names of the built-in variants (what :data:`VARIANTS` holds before any user's).
BUILTIN_VARIANTS = tuple(VARIANTS)
