"""k-nearest-neighbour regression on standardised features."""

from __future__ import annotations

from typing import TYPE_CHECKING

import flax.struct
import jax
import jax.numpy as jnp

from levjax import _checks
from levjax.baselines._common import prepare, rows
from levjax.kernels import sq_dist
from levjax.preprocessing import Standardizer

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__ = ["DEFAULT_K", "KNNPolicy", "apply_knn", "knn_policy"]

#: Default number of neighbours of :func:`knn_policy`.
DEFAULT_K = 5


@flax.struct.dataclass
class KNNPolicy:
    """k-nearest-neighbour regression: the mean output of the ``k`` nearest training
    points in standardised feature space (Euclidean)."""

    z: jax.Array
    y: jax.Array
    scaler: Standardizer
    k: int = flax.struct.field(pytree_node=False, default=DEFAULT_K)


def apply_knn(
    policy: KNNPolicy,
    features: ArrayLike,
    key: ArrayLike | None = None,
    step: ArrayLike | None = None,
) -> Array:
    """KNN prediction for raw features ``(F,)`` or ``(B, F)`` (``key`` and ``step`` are
    accepted and ignored)."""
    x, single = rows(features, policy.z.shape[-1])
    z = policy.scaler(x).astype(policy.z.dtype)
    # selection on float32 keys: XLA's CPU top_k is far slower on float64 ones (a
    # closed-loop evaluation selects at every step)
    _, idx = jax.lax.top_k(-sq_dist(z, policy.z).astype(jnp.float32), policy.k)
    out = jnp.mean(policy.y[idx], axis=-2)
    return out[0] if single else out


def knn_policy(x: ArrayLike, y: ArrayLike, *, k: int = DEFAULT_K) -> KNNPolicy:
    """Fit (store) a KNN policy; ``k`` defaults to :data:`DEFAULT_K` = 5."""
    z, y2, _, scaler = prepare(x, y)
    k = _checks.check_count("k", k)
    if k > z.shape[0]:
        raise ValueError(f"k must be in [1, {z.shape[0]}] (the number of points), got {k}")
    return KNNPolicy(z, y2, scaler, k)
