"""One record per learner (:class:`Learner`), the registry, and :func:`make_policy`."""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Literal, NamedTuple, overload

import jax

from levjax import _checks, _trees, approx, expertise, gp, kernels, nn
from levjax.baselines._common import apply_mlp_ensemble
from levjax.baselines._distilled import distilled_dnn_policy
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
from levjax.preprocessing import Standardizer

if TYPE_CHECKING:
    from jax.typing import ArrayLike

__all__ = [
    "BUILTIN_LEARNERS",
    "ENSEMBLE_MEMBERS",
    "LEARNERS",
    "Learner",
    "ensemble_learner",
    "get_learner",
    "make_policy",
    "policy_fns",
    "policy_types",
    "register_learner",
    "register_policy_fn",
    "register_type",
]


class Learner(NamedTuple):
    """Everything levjax needs to know about one learner: one record, one registration.

    :func:`make_policy`, the policy files (:mod:`levjax.policies`: the ``apply`` function
    and the pytree ``types`` they may hold) and the pipeline (which learners take
    leverages, train networks, need demonstrator ids or labels) all read it.

    Attributes:
        name: the learner's name (``make_policy(name, ...)``, a policy card's learner).
        train: ``train(x, y, gamma, *, key, **options) -> params``: raw features
            ``(n, d)``, actions ``(n, p)``, leverages ``(n,)`` or ``None``.
        apply: ``apply(params, features) -> actions``: a module-level pure function (a
            policy file stores its name), ``(F,)`` -> ``(p,)`` and ``(B, F)`` -> ``(B, p)``.
        types: the ``flax.struct`` classes ``params`` is built from (a policy file may
            hold them).
        leverages: whether ``train`` needs ``gamma`` (else it refuses one).
        requires: a keyword option it cannot train without (``"groups"``: demonstrator
            ids; ``"expert"``: a labelled expert mask), or ``None``.
        network: whether it trains :mod:`levjax.nn` networks (the pipeline trains several
            initialisations of those in one vmapped call).
        options: every option ``train`` accepts, with its default (``inspect.Parameter.
            empty`` for a required one); :func:`make_policy` refuses any other.
        expertise: for a learner that also rates every demonstrator (its ``requires`` is
            ``"groups"``): ``expertise(x, y, gamma, *, key, **options) -> (params,
            scores)`` with one score per demonstrator id (``(K, G)`` for ``K`` keys);
            ``make_policy(..., return_expertise=True)`` calls it. ``None`` otherwise.
        cubic: whether training costs grow with the cube of the number of points (an
            exact GP): the learning curve stops it at
            :data:`levjax.experiment.EXACT_GP_MAX_POINTS`.
    """

    name: str
    train: Callable[..., Any]
    apply: Callable[..., Any]
    types: tuple = ()
    leverages: bool = False
    requires: str | None = None
    network: bool = False
    options: Mapping[str, Any] = MappingProxyType({})
    expertise: Callable[..., Any] | None = None
    cubic: bool = False


#: name -> :class:`Learner`, the built-in ones first (:func:`register_learner` adds more).
LEARNERS: dict[str, Learner] = {}


def register_learner(learner: Learner, *, replace: bool = False) -> Learner:
    """Add ``learner`` to :data:`LEARNERS`: :func:`make_policy` trains it, policy files
    save and load it, ``levjax train --learner`` offers it.

    A name already registered is refused unless ``replace=True``.

    Examples:
        A user's learner (here: the mean action, whatever the input):

        >>> import jax.numpy as jnp
        >>> from levjax import baselines
        >>> def apply_mean(params, features):
        ...     f = jnp.asarray(features)
        ...     return jnp.broadcast_to(params["mean"], f.shape[:-1] + params["mean"].shape)
        >>> def train_mean(x, y, gamma, *, key, shrink=0.0):
        ...     return {"mean": (1.0 - shrink) * jnp.mean(jnp.asarray(y), axis=0)}
        >>> _ = baselines.register_learner(baselines.Learner(
        ...     "mean_action", train_mean, apply_mean, options={"shrink": 0.0}), replace=True)
        >>> fn, params = baselines.make_policy("mean_action", jnp.zeros((4, 3)), jnp.ones((4, 2)))
        >>> fn(params, jnp.zeros((5, 3))).shape
        (5, 2)
    """
    if not isinstance(learner, Learner):
        raise ValueError(f"learner must be a levjax.baselines.Learner, got {type(learner)}")
    if not (isinstance(learner.name, str) and learner.name.isidentifier()):
        raise ValueError(f"a learner's name must be an identifier, got {learner.name!r}")
    if not (callable(learner.train) and callable(learner.apply)):
        raise ValueError(f"learner {learner.name!r}: train and apply must be callable")
    if learner.requires is not None and learner.requires not in learner.options:
        raise ValueError(
            f"learner {learner.name!r} requires {learner.requires!r}, which is not one of "
            f"its options {sorted(learner.options)}"
        )
    if learner.expertise is not None and not callable(learner.expertise):
        raise ValueError(f"learner {learner.name!r}: expertise must be callable or None")
    if learner.name in LEARNERS and not replace:
        raise ValueError(f"a learner {learner.name!r} is already registered (replace=True)")
    LEARNERS[learner.name] = learner
    return learner


# Policy functions and pytree classes a policy file may name beyond the learners' own
# (register_policy_fn / register_type: a hand-written controller, a user's params class).
_EXTRA_FNS: dict[str, Callable[..., Any]] = {}
_EXTRA_TYPES: dict[str, type] = {}


def policy_fns() -> dict:
    """Every policy function a policy file may name: each registered learner's ``apply``
    and every :func:`register_policy_fn` (name -> function)."""
    return {spec.apply.__name__: spec.apply for spec in LEARNERS.values()} | _EXTRA_FNS


def policy_types() -> dict:
    """Every pytree class a policy file may hold: each learner's ``types`` and every
    :func:`register_type` (class name -> class)."""
    return {t.__name__: t for spec in LEARNERS.values() for t in spec.types} | _EXTRA_TYPES


def register_policy_fn(name: str, fn: Callable[..., Any]) -> None:
    """Make ``fn`` savable under ``name`` (a module-level pure function of
    ``(params, features)``; ``name``, a non-empty string, is what files record) without
    registering a learner. Registering the same function twice is a no-op."""
    if not (isinstance(name, str) and name):
        raise ValueError(f"name must be a non-empty string, got {name!r:.60}")
    if not callable(fn):
        raise ValueError(f"fn must be callable, got {type(fn).__name__}")
    known = policy_fns().get(name)
    if known is not None and known is not fn:
        raise ValueError(f"a different policy function is already registered as {name!r}")
    _EXTRA_FNS[name] = fn


def register_type(cls) -> None:
    """Make instances of the ``flax.struct`` dataclass ``cls`` savable inside ``params``."""
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise ValueError(f"cls must be a (flax.struct) dataclass class, got {cls!r}")
    known = policy_types().get(cls.__name__)
    if known is not None and known is not cls:
        raise ValueError(f"a different class is already registered as {cls.__name__!r}")
    _EXTRA_TYPES[cls.__name__] = cls


def get_learner(name: str) -> Learner:
    """The registered :class:`Learner` ``name`` (a ``ValueError`` naming the known ones)."""
    if not isinstance(name, str) or name not in LEARNERS:
        raise ValueError(f"unknown learner {name!r}; use one of {sorted(LEARNERS)}")
    return LEARNERS[name]


@overload
def make_policy(
    learner: str,
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike | None = None,
    *,
    key: ArrayLike | None = None,
    return_expertise: Literal[False] = False,
    **options: Any,
) -> tuple[Callable[..., Any], Any]: ...


@overload
def make_policy(
    learner: str,
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike | None = None,
    *,
    key: ArrayLike | None = None,
    return_expertise: Literal[True],
    **options: Any,
) -> tuple[Callable[..., Any], Any, Any]: ...


def make_policy(
    learner: str,
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike | None = None,
    *,
    key: ArrayLike | None = None,
    return_expertise: bool = False,
    **options: Any,
) -> tuple[Callable[..., Any], Any] | tuple[Callable[..., Any], Any, Any]:
    """Train a policy of any :data:`LEARNERS` on demonstrations.

    Args:
        learner: one of :data:`LEARNERS` (the learner, e.g. ``"leveraged_dnn"``).
        x: ``(n, d)`` raw features; y: ``(n, p)`` actions ``(cos, sin)``.
        gamma: ``(n,)`` leverages: required by the leveraged learners, refused by the others
            (``LEARNERS[learner]`` says which).
        key: PRNG key (the network learners; default ``PRNGKey(0)``): one key, or for
            a network learner a non-empty batch of keys (one network each); anything
            else, an empty batch included, is refused.
        options: passed to the learner: :func:`levjax.nn.train` (``hidden``,
            ``learning_rate``, ``epochs``, ``batch_size``, ``weight_decay``,
            ``progress``), :func:`gp_policy` / :func:`leveraged_gp_policy` (``params``,
            ``jitter``, fit options), :func:`leveraged_gp_rf_policy` (``num_features``,
            ``params``, ``jitter``, fit options; ``key`` draws the frequencies),
            :func:`robust_gp_policy` (``dof``, ``iters``, ...),
            :func:`knn_policy` (``k``), :func:`levjax.expertise.train_ileed` (``groups``,
            ...), :func:`levjax.expertise.train_dwbc` (``expert``, ...).
        return_expertise: also return the learner's score of every demonstrator (a
            learner with :attr:`Learner.expertise`, e.g. ``"ileed"``; refused for others).

    Returns:
        ``(policy_fn, policy_params)`` with ``policy_fn(policy_params, features)``;
        with ``return_expertise``, ``(policy_fn, policy_params, scores)``: ``scores``
        ``(G,)`` per demonstrator id (``(K, G)`` for a batch of ``K`` keys).

    Examples:
        Every learner returns ``(policy_fn, params)`` with the same call:

        >>> import jax.numpy as jnp
        >>> from levjax import baselines
        >>> x = jnp.linspace(-1.0, 1.0, 40)[:, None]
        >>> y = jnp.concatenate([jnp.cos(x), jnp.sin(x)], axis=1)
        >>> gamma = jnp.where(jnp.arange(40) < 30, 1.0, -1.0)  # the last 10 reversed
        >>> fn, policy = baselines.make_policy("leveraged_gp", x, gamma[:, None] * y, gamma)
        >>> bool(jnp.allclose(fn(policy, x[:5]), y[:5], atol=0.05))
        True
        >>> fn, policy = baselines.make_policy("knn", x, y, k=3)
        >>> fn(policy, x[:5]).shape
        (5, 2)
    """
    spec = get_learner(learner)
    if not isinstance(return_expertise, bool):
        raise ValueError(f"return_expertise must be a bool, got {return_expertise!r}")
    if return_expertise and spec.expertise is None:
        raise ValueError(
            f"learner {learner!r} does not rate demonstrators (return_expertise=True is for "
            f"{sorted(n for n, s in LEARNERS.items() if s.expertise is not None)})"
        )
    if spec.leverages and gamma is None:
        raise ValueError(f"gamma is required for learner {learner!r}")
    if not spec.leverages and gamma is not None:
        raise ValueError(f"learner {learner!r} does not use leverages; pass gamma=None")
    unknown = set(options) - set(spec.options)
    if unknown:
        raise ValueError(
            f"unknown options for {learner!r}: {sorted(unknown)}; it takes {sorted(spec.options)}"
        )
    if spec.requires is not None and spec.requires not in options:
        raise ValueError(f"learner {learner!r} needs {spec.requires}=")
    if key is None:
        key = jax.random.PRNGKey(0)
    elif spec.network or learner not in BUILTIN_LEARNERS:
        key, _ = _one_or_batch(key)  # network learners train one network per key
    else:
        key = _checks.check_key("key", key)
    if return_expertise:
        params, scores = spec.expertise(x, y, gamma, key=key, **options)  # type: ignore[misc]
        return spec.apply, params, scores
    return spec.apply, spec.train(x, y, gamma, key=key, **options)


def _one_or_batch(key) -> tuple:
    """``(key, one)``: a PRNG key (``one`` true) or a non-empty batch of them, checked
    (``ValueError`` naming ``key`` otherwise)."""
    try:
        return _checks.check_key("key", key), True
    except ValueError:
        return _checks.check_key("key", key, batch=True), False


#: Networks in one ensemble of an ensemble learner unless its ``members`` option says.
ENSEMBLE_MEMBERS = 5


def ensemble_learner(name: str, base: Learner, members: int = ENSEMBLE_MEMBERS) -> Learner:
    """A deep ensemble of network learner ``base``: ``members`` networks trained by
    ``base.train`` from keys split off each key (one vmapped call for all of them), stacked
    on a leading axis (``(members, ...)``; ``(K, members, ...)`` for a batch of ``K``
    keys, one ensemble each) and applied by :func:`apply_mlp_ensemble`, their mean
    output. It takes ``base``'s options and ``members`` (an integer >= 1).

    Examples:
        A deep ensemble of behaviour cloning, registered as a user's learner:

        >>> import jax.numpy as jnp
        >>> from levjax import baselines
        >>> spec = baselines.ensemble_learner("bc_ensemble", baselines.get_learner("bc"))
        >>> _ = baselines.register_learner(spec, replace=True)
        >>> x = jnp.linspace(-1.0, 1.0, 16)[:, None]
        >>> y = jnp.concatenate([jnp.cos(x), jnp.sin(x)], axis=1)
        >>> fn, nets = baselines.make_policy("bc_ensemble", x, y, members=2, hidden=(4,), epochs=2)
        >>> nets.params["Dense_0"]["kernel"].shape, fn(nets, x).shape
        ((2, 1, 4), (16, 2))
    """
    if not base.network or base.apply is not nn.apply_mlp:
        raise ValueError(f"an ensemble learner needs an MLP network learner, got {base.name!r}")

    def train_ensemble(x, y, gamma, *, key, members=members, **o):
        m = _checks.check_count("members", members)
        key, one = _one_or_batch(key)
        keys = key[None] if one else key
        split = jax.vmap(lambda k: jax.random.split(k, m))(keys)  # (K, m, ...)
        flat = split.reshape((-1,) + split.shape[2:])
        nets = _trees.split_leading(base.train(x, y, gamma, key=flat, **o), split.shape[:2])
        return _trees.index(nets, 0) if one else nets

    return base._replace(
        name=name,
        train=train_ensemble,
        apply=apply_mlp_ensemble,
        options={**base.options, "members": members},
    )


def _keyword_options(fn, drop=()) -> dict:
    """``fn``'s keyword parameters and their defaults (the options a learner passes on)."""
    return {
        k: v.default
        for k, v in inspect.signature(fn).parameters.items()
        if v.kind == v.KEYWORD_ONLY and k not in drop
    }


def _register_builtins() -> None:
    # the kernel values a GP policy file may hold (FeatureMap's map is a function, not
    # a file's content)
    kernel_types = (
        kernels.SquaredExponential,
        kernels.Matern12,
        kernels.Matern32,
        kernels.Matern52,
        kernels.RationalQuadratic,
        kernels.Sum,
        kernels.Product,
    )
    gp_types = (GPPolicy, gp.GPPosterior, gp.GPParams, Standardizer, *kernel_types)
    fit = {"params": None, "jitter": None, "kernel": None, **FIT_DEFAULTS}

    def train_gp(x, y, gamma, *, key, **o):
        return gp_policy(x, y, **o)

    def train_leveraged_gp(x, y, gamma, *, key, **o):
        return leveraged_gp_policy(x, y, gamma, **o)

    def train_rf(x, y, gamma, *, key, **o):
        return leveraged_gp_rf_policy(x, y, gamma, key=key, **o)

    def train_robust(x, y, gamma, *, key, **o):
        return robust_gp_policy(x, y, **o)

    def train_knn(x, y, gamma, *, key, **o):
        return knn_policy(x, y, **o)

    net_types = (nn.MLPPolicy, Standardizer)
    net_opts = _keyword_options(nn.train, drop=("desc", "objective", "chunk"))
    rf_opts = {**fit, **_keyword_options(leveraged_gp_rf_policy, drop=("key",))}

    def network(name, objective, leverages=True):
        def train_network(x, y, gamma, *, key, **o):
            return nn.train(key, x, y, gamma, desc=name, objective=objective, **o)[0]

        return Learner(
            name, train_network, nn.apply_mlp, net_types, leverages, None, True, net_opts
        )

    def train_distilled(x, y, gamma, *, key, **o):
        return distilled_dnn_policy(x, y, gamma, key=key, **o)

    distilled_opts = {
        **{k: v for k, v in net_opts.items() if k != "validation"},
        **_keyword_options(distilled_dnn_policy, drop=("key", "groups")),
    }

    def train_bcnd(x, y, gamma, *, key, **o):
        return expertise.train_bcnd(key, x, y, **o).policy

    def expertise_learner(name, train, label, rates=False):
        """ILEED or the DWBC oracle: MLP policies trained with ``label=`` (ids or labels);
        ``rates``: the result's ``expertise`` (one score per demonstrator) is reported."""

        def fit(x, y, gamma, *, key, **o):
            labels = o.pop(label)
            return train(key, x, y, labels, **o)

        def train_expertise(x, y, gamma, *, key, **o):
            return fit(x, y, gamma, key=key, **o).policy

        def with_scores(x, y, gamma, *, key, **o):
            res = fit(x, y, gamma, key=key, **o)
            return res.policy, res.expertise

        options = {label: inspect.Parameter.empty, **_keyword_options(train)}
        return Learner(
            name,
            train_expertise,
            nn.apply_mlp,
            net_types,
            False,
            label,
            True,
            options,
            expertise=with_scores if rates else None,
        )

    builtins = [
        Learner("gp", train_gp, apply_gp, gp_types, options=fit, cubic=True),
        Learner(
            "leveraged_gp", train_leveraged_gp, apply_gp, gp_types, True, options=fit, cubic=True
        ),
        Learner(
            "leveraged_gp_rf",
            train_rf,
            apply_feature_gp,
            (FeatureGPPolicy, approx.FeaturePosterior, gp.GPParams, Standardizer, *kernel_types),
            True,
            options=rf_opts,
        ),
        network("leveraged_dnn", "eq10"),
        network("leveraged_dnn_heads", "heads"),
        Learner(
            "leveraged_dnn_distilled",
            train_distilled,
            nn.apply_mlp,
            net_types,
            True,
            None,
            True,
            distilled_opts,
        ),
        network("weighted_bc", "weighted"),
        network("bc", "eq10", leverages=False),
        expertise_learner("ileed", expertise.train_ileed, "groups", rates=True),
        expertise_learner("dwbc_oracle", expertise.train_dwbc, "expert"),
        Learner(
            "bcnd",
            train_bcnd,
            expertise.apply_bcnd,
            (expertise.BCNDPolicy, *net_types),
            options=_keyword_options(expertise.train_bcnd),
        ),
        Learner("knn", train_knn, apply_knn, (KNNPolicy, Standardizer), options={"k": DEFAULT_K}),
        Learner(
            "robust_gp",
            train_robust,
            apply_gp,
            gp_types,
            options={**fit, **_keyword_options(robust_gp_policy, drop=("params", "jitter"))},
            cubic=True,
        ),
    ]
    by_name = {learner.name: learner for learner in builtins}
    builtins += [
        ensemble_learner("leveraged_dnn_ensemble", by_name["leveraged_dnn"]),
        ensemble_learner("leveraged_dnn_distilled_ensemble", by_name["leveraged_dnn_distilled"]),
    ]
    for learner in builtins:
        register_learner(learner)


_register_builtins()
#: The names of the built-in learners (what :data:`LEARNERS` holds before any user's).
BUILTIN_LEARNERS = tuple(LEARNERS)
