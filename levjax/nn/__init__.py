r"""Leveraged deep neural networks (paper §III-B): the leveraged cost, an MLP, training.

The leveraged cost function (eq. 10) lets a network learn from demonstrations of mixed
quality once their leverages :math:`\gamma_i \in [-1, 1]` are known (from
:mod:`levjax.leverage`):

.. math::

    L(\theta) = \frac{1}{n} \sum_{i=1}^{n} |\gamma_i| \,
        \lVert f_\theta(x_i) - \gamma_i y_i \rVert^2 + \lambda \lVert W \rVert^2

A good demonstration (``γ = 1``) is fitted as it is, a bad one (``γ = -1``) is fitted
with its output reversed, and a demonstration of unknown quality (``γ = 0``) is ignored.
The regulariser is an l2 penalty on the weight matrices only (every flax ``kernel``),
not on the biases: penalising biases would pull the outputs towards zero rather than
towards smooth functions, which is the usual convention (weight decay on weights).

A trained network is an :class:`MLPPolicy` pytree (parameters plus the input
standardisation), so ``apply_mlp(policy, features)`` takes *raw* features and plugs
into :func:`levjax.sim.rollout` as ``policy_fn``. Training is pure: several seeds are a
``vmap`` over keys (:func:`train` accepts a batch of keys), and the epochs run inside
jitted ``lax.scan`` chunks.
"""

from levjax._train import scan_epochs
from levjax.nn._distill import distill, teacher_targets
from levjax.nn._files import FORMAT, load, save
from levjax.nn._model import (
    MLP,
    OBJECTIVES,
    MLPPolicy,
    apply_mlp,
    init_mlp,
    leveraged_heads_loss,
    leveraged_loss,
    weight_norm,
    weighted_bc_loss,
)
from levjax.nn._train import TrainHistory, train

__all__ = [
    "FORMAT",
    "MLP",
    "MLPPolicy",
    "OBJECTIVES",
    "TrainHistory",
    "apply_mlp",
    "distill",
    "init_mlp",
    "leveraged_heads_loss",
    "leveraged_loss",
    "load",
    "save",
    "scan_epochs",
    "teacher_targets",
    "train",
    "weight_norm",
    "weighted_bc_loss",
]
