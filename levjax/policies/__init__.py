"""Trained policies as files: the policy, its parameters and its contract (a card).

:func:`save` writes ``(policy_fn, params, card)`` to one ``.npz`` file, atomically and
without pickle: the arrays of ``params`` as ``.npz`` members and, in a JSON member, the
name of ``policy_fn``, the structure of ``params`` and the :class:`PolicyCard`.
:func:`load` reads it back with no cache, no training data and no private function::

    fn, params, card = policies.load("out/demo/policies/front-leveraged_gp.npz")
    action = fn(params, features)      # (cos θ, sin θ), features in card.feature_names

Every learner of :mod:`levjax.baselines` is supported (GP, leveraged GP, robust GP, KNN,
networks). A later learner registers its apply function with :func:`register_policy_fn`
and its parameter pytree classes with :func:`register_type`; files name them, never
import them by path.

The card records what a user of the file needs to feed it: the learner, the feature set
with its order, units and signs (:data:`levjax.sim.FEATURE_CONVENTIONS`), the simulator
constants (:class:`levjax.sim.SimParams`), the input standardiser, the dtype, the levjax
version and a hash of the training data (:func:`data_hash`). :func:`load` refuses a
card whose simulator would take more than :data:`MAX_EPISODE_STEPS` steps per episode
(:func:`episode_steps`) or step further than a car's length, and a file whose card,
policy function and arrays do not fit together.
"""

from __future__ import annotations

from levjax.policies._card import (
    EXTRA_KEYS,
    MAX_EPISODE_STEPS,
    MAX_RUNS,
    MAX_TRACK_LENGTH,
    SEED_RANGE,
    PolicyCard,
    check_seed,
    data_hash,
    episode_steps,
    make_card,
)
from levjax.policies._files import FORMAT, VERSION, load, save
from levjax.policies._registry import register_policy_fn, register_type

__all__ = [
    "EXTRA_KEYS",
    "FORMAT",
    "MAX_EPISODE_STEPS",
    "MAX_RUNS",
    "MAX_TRACK_LENGTH",
    "SEED_RANGE",
    "VERSION",
    "PolicyCard",
    "check_seed",
    "data_hash",
    "episode_steps",
    "load",
    "make_card",
    "register_policy_fn",
    "register_type",
    "save",
]
