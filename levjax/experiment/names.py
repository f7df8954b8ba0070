"""The pipeline's policy and track names (no imports: the figures read them too)."""

from __future__ import annotations

__all__ = ["LABELS", "POLICIES", "TRACKS"]


#: name -> (make_policy kind, training set: "gp" (gp_partitions) or "dnn" (dnn_partitions))
POLICIES = {
    "original_gp": ("gp", "gp"),
    "leveraged_gp": ("leveraged_gp", "gp"),
    "leveraged_dnn": ("leveraged_dnn", "dnn"),
    "leveraged_dnn_small": ("leveraged_dnn", "gp"),
    "knn": ("knn", "gp"),
    "robust_gp": ("robust_gp", "gp"),
    "bc": ("bc", "dnn"),
    "ileed": ("ileed", "dnn"),
    "dwbc_oracle": ("dwbc_oracle", "dnn"),
}
LABELS = {
    "original_gp": "Original GP",
    "leveraged_gp": "Leveraged GP",
    "leveraged_dnn": "Leveraged DNN",
    "leveraged_dnn_small": "Leveraged DNN-small",
    "knn": "KNN",
    "robust_gp": "Robust GP",
    "bc": "Plain BC (DNN)",
    "ileed": "ILEED",
    "dwbc_oracle": "DWBC (oracle: uses labels)",
}
TRACKS = ("straight", "curved")
