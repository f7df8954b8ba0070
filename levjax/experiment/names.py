"""The pipeline's policy and track names (no imports: the figures read them too)."""

from __future__ import annotations

from collections.abc import Sequence

__all__ = [
    "DEFAULT_POLICIES",
    "check_policies",
    "LABELS",
    "PAPER_RECIPE",
    "PAPER_RECIPE_POLICIES",
    "POLICIES",
    "TRACKS",
]


#: name -> (make_policy kind, training set: "gp" (gp_partitions) or "dnn" (dnn_partitions))
POLICIES = {
    "original_gp": ("gp", "gp"),
    "leveraged_gp": ("leveraged_gp", "gp"),
    "leveraged_dnn": ("leveraged_dnn", "dnn"),
    "leveraged_dnn_small": ("leveraged_dnn", "gp"),
    "leveraged_dnn_paper": ("leveraged_dnn", "dnn"),
    "knn": ("knn", "gp"),
    "robust_gp": ("robust_gp", "gp"),
    "bc": ("bc", "dnn"),
    "ileed": ("ileed", "dnn"),
    "dwbc_oracle": ("dwbc_oracle", "dnn"),
    # the random-feature leveraged GP (levjax.approx, 1,000 features) on the networks'
    # training set: the learning curve's GP beyond the exact one's sizes
    "leveraged_gp_rf": ("leveraged_gp_rf", "dnn"),
    # the leveraged kernel's two-head structure as a network (levjax.nn.leveraged_heads_loss)
    "leveraged_dnn_heads": ("leveraged_dnn_heads", "dnn"),
    # an MLP taught by the leveraged GP on the networks' states and a cloud around them
    # (levjax.baselines.distilled_dnn_policy): levjax's recommended leveraged network
    "leveraged_dnn_distilled": ("leveraged_dnn_distilled", "dnn"),
}
#: the policies the pipeline trains unless told otherwise (``Config.policies``)
DEFAULT_POLICIES = tuple(p for p in POLICIES if p not in ("leveraged_gp_rf", "leveraged_dnn_heads"))
LABELS = {
    "original_gp": "Original GP",
    "leveraged_gp": "Leveraged GP",
    "leveraged_dnn": "Leveraged DNN",
    "leveraged_dnn_small": "Leveraged DNN-small",
    "leveraged_dnn_paper": "Leveraged DNN (paper recipe)",
    "knn": "KNN",
    "robust_gp": "Robust GP",
    "bc": "Plain BC (DNN)",
    "ileed": "ILEED",
    "dwbc_oracle": "DWBC (oracle: uses labels)",
    "leveraged_gp_rf": "Leveraged GP (random features)",
    "leveraged_dnn_heads": "Leveraged DNN (two heads)",
    "leveraged_dnn_distilled": "Leveraged DNN (taught by the GP)",
}
TRACKS = ("straight", "curved")

#: The paper's training recipe (§IV: Adam at 0.01, full batch, 1,000 epochs). The
#: pipeline's networks use a faster default (:class:`~levjax.experiment.Config`: 60
#: epochs of minibatches of 512 at 3e-3 with a cosine decay, early stopping on 20 % of
#: the demonstrators held out, which reaches this recipe's held-out loss in a fraction of
#: its time: benchmarks/training.py); the policies named in
#: :data:`PAPER_RECIPE_POLICIES` are trained with this one, for comparison.
PAPER_RECIPE = {
    "epochs": 1000,
    "learning_rate": 1e-2,
    "batch_size": None,
    "schedule": "constant",
    "holdout": 0.0,
    "patience": None,
}
PAPER_RECIPE_POLICIES = ("leveraged_dnn_paper",)


def check_policies(policies: Sequence[str]) -> None:
    """A ``ValueError`` naming every entry of ``policies`` that is not in :data:`POLICIES`
    (checked before a run writes anything)."""
    unknown = set(policies) - set(POLICIES)
    if unknown:
        raise ValueError(f"unknown policies {sorted(unknown)}; use {sorted(POLICIES)}")
