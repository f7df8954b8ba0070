r"""Every policy of the paper's comparison behind one interface, plus behaviour cloning.

:func:`make_policy` ``(learner, x, y, gamma=None, ...) -> (policy_fn, policy_params)``
trains any of :data:`LEARNERS` on demonstrations; ``policy_fn(policy_params, features)``
takes raw features ``(F,)`` or a batch ``(B, F)`` and returns ``(cos θ, sin θ)``
``(2,)`` / ``(B, 2)`` (not necessarily unit norm; only the angle is used). Every
``policy_fn`` is a module-level pure function, so ``jax.jit``, ``vmap`` and
:func:`levjax.sim.rollout` compile it once per learner.

==================  =============================================================
learner             what
==================  =============================================================
``gp``              original GP: posterior mean of a GP on all data (``γ = 1``)
``leveraged_gp``    leveraged GP (paper §III-A): posterior mean at ``γ* = 1``
``leveraged_gp_rf`` the same with ``D`` random features (:mod:`levjax.approx`): any ``n``
``leveraged_dnn``   leveraged DNN (eq. 10, :mod:`levjax.nn`)
``leveraged_dnn_    the leveraged kernel's structure in a network: heads ``h₁, h₂``, a
heads``             demonstrator at ``γ`` fits ``cos(πγ/2) h₁ + sin(πγ/2) h₂``, the
                    policy is ``h₂`` (:func:`levjax.nn.leveraged_heads_loss`)
``leveraged_dnn_    an MLP taught by the leveraged GP on the demonstrated states and a
distilled``         cloud around them at the GP's lengthscale (:func:`distilled_dnn_policy`)
``leveraged_dnn_    a deep ensemble of ``members`` (default 5) eq. 10 networks, their
ensemble``          mean output (:func:`ensemble_learner`, :func:`apply_mlp_ensemble`)
``leveraged_dnn_    a deep ensemble of ``members`` networks taught by one leveraged GP
distilled_          teacher (the same teacher and cloud for all of them)
ensemble``
``weighted_bc``     BC with every point weighted by ``max(γ, 0)``
                    (:func:`levjax.nn.weighted_bc_loss`)
``bc``              behaviour cloning: the same MLP with ``γ = 1`` (MSE) — not in the
                    paper, the baseline a user would try first
``knn``             k-nearest-neighbour regression on standardised features
``robust_gp``       GP with a Student-t likelihood (EM on per-point noise precisions)
``ileed``           ILEED (ICML 2022): per-demonstrator expertise embeddings, needs
                    ``groups=`` (demonstrator ids, no labels; :mod:`levjax.expertise`)
``dwbc_oracle``     DWBC (ICML 2022): discriminator-weighted BC, needs ``expert=`` — a
                    labelled expert mask, so an oracle (:mod:`levjax.expertise`)
``bcnd``            BCND (ICLR 2021): an ensemble of BC networks reweighted by the
                    previous ensemble's likelihood of each action, a few rounds; no
                    ids, no labels (:mod:`levjax.expertise`)
==================  =============================================================

All GP-based policies and KNN standardise the inputs with the training statistics
(stored in the policy): raw driving features mix metres of free space (0-40) with a
lane deviation of about one metre, and one isotropic lengthscale cannot serve both.
"""

from __future__ import annotations

from levjax.baselines._common import apply_mlp_ensemble, ensemble
from levjax.baselines._distilled import distillation_teacher, distilled_dnn_policy
from levjax.baselines._gp import (
    FIT_DEFAULTS,
    FeatureGPPolicy,
    GPPolicy,
    apply_feature_gp,
    apply_gp,
    gp_policy,
    leveraged_gp_policy,
    leveraged_gp_rf_policy,
    robust_gp_policy,
)
from levjax.baselines._knn import DEFAULT_K, KNNPolicy, apply_knn, knn_policy
from levjax.baselines._registry import (
    BUILTIN_LEARNERS,
    ENSEMBLE_MEMBERS,
    LEARNERS,
    Learner,
    ensemble_learner,
    get_learner,
    make_policy,
    policy_fns,
    policy_types,
    register_learner,
    register_policy_fn,
    register_type,
)

__all__ = [
    "BUILTIN_LEARNERS",
    "DEFAULT_K",
    "ENSEMBLE_MEMBERS",
    "LEARNERS",
    "Learner",
    "FIT_DEFAULTS",
    "FeatureGPPolicy",
    "GPPolicy",
    "KNNPolicy",
    "apply_feature_gp",
    "apply_gp",
    "apply_knn",
    "apply_mlp_ensemble",
    "distillation_teacher",
    "distilled_dnn_policy",
    "ensemble",
    "ensemble_learner",
    "get_learner",
    "gp_policy",
    "knn_policy",
    "leveraged_gp_policy",
    "leveraged_gp_rf_policy",
    "make_policy",
    "policy_fns",
    "policy_types",
    "register_learner",
    "register_policy_fn",
    "register_type",
    "robust_gp_policy",
]
