"""The pipeline's policy and track names, read from :mod:`levjax.variants` (which imports
nothing, so the figures read them without loading a learner)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from levjax._views import RegistryView
from levjax.variants import PAPER_RECIPE, VARIANTS

__all__ = [
    "COLOURS",
    "DEFAULT_POLICIES",
    "check_policies",
    "LABELS",
    "PAPER_RECIPE",
    "PAPER_RECIPE_POLICIES",
    "POLICIES",
    "TRACKS",
    "in_study",
]


#: name -> (learner, training set: "gp" (gp_partitions) or "dnn" (dnn_partitions)) of
#: every registered variant (a read-only view of :data:`levjax.variants.VARIANTS`)
POLICIES: Mapping[str, tuple[str, str]] = RegistryView(
    VARIANTS, lambda v: (v.learner, v.training_set)
)
#: name -> what tables and figures call it (read-only view)
LABELS: Mapping[str, str] = RegistryView(VARIANTS, lambda v: v.label)
#: name -> its colour in figures, ``None`` for matplotlib's cycle (read-only view)
COLOURS: Mapping[str, str | None] = RegistryView(VARIANTS, lambda v: v.colour)
TRACKS = ("straight", "curved")


def in_study(study: str) -> tuple[str, ...]:
    """The registered variants that list ``study`` (``"pipeline"``, ``"curve"``,
    ``"sweep"``) among their :attr:`~levjax.variants.Variant.studies`, in registration
    order."""
    return tuple(n for n, v in VARIANTS.items() if study in v.studies)


#: the policies the pipeline trains unless told otherwise (``Config.policies``): the
#: built-in variants that list ``"pipeline"``
DEFAULT_POLICIES = in_study("pipeline")
#: the built-in variants trained with :data:`PAPER_RECIPE` rather than the pipeline's
#: recipe (:class:`~levjax.experiment.Config`: 60 epochs of minibatches of 512 at 3e-3
#: with a cosine decay, early stopping on 20 % of the demonstrators held out)
PAPER_RECIPE_POLICIES = tuple(n for n, v in VARIANTS.items() if dict(v.recipe) == PAPER_RECIPE)


def check_policies(policies: Sequence[str]) -> None:
    """A ``ValueError`` naming every entry of ``policies`` that is not a registered
    variant (:data:`levjax.variants.VARIANTS`), checked before a run writes anything."""
    unknown = set(policies) - set(VARIANTS)
    if unknown:
        raise ValueError(f"unknown policies {sorted(unknown)}; use {sorted(VARIANTS)}")
