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
==================  =============================================================

All GP-based policies and KNN standardise the inputs with the training statistics
(stored in the policy): raw driving features mix metres of free space (0-40) with a
lane deviation of about one metre, and one isotropic lengthscale cannot serve both.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable, Mapping
from functools import lru_cache, partial
from types import MappingProxyType
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from levjax import _checks, approx, expertise, gp, linalg, nn
from levjax.kernels import se_kernel, sq_dist
from levjax.preprocessing import Standardizer, standardize

__all__ = [
    "BUILTIN_LEARNERS",
    "DEFAULT_K",
    "LEARNERS",
    "Learner",
    "FIT_DEFAULTS",
    "FeatureGPPolicy",
    "GPPolicy",
    "KNNPolicy",
    "apply_feature_gp",
    "apply_gp",
    "apply_knn",
    "ensemble",
    "get_learner",
    "gp_policy",
    "knn_policy",
    "leveraged_gp_policy",
    "leveraged_gp_rf_policy",
    "make_policy",
    "register_learner",
    "robust_gp_policy",
]

#: Default number of neighbours of :func:`knn`.
DEFAULT_K = 5


def _rows(x):
    """``(F,) -> ((1, F), True)``, ``(B, F) -> ((B, F), False)``."""
    x = jnp.asarray(x)
    return (x[None], True) if x.ndim == 1 else (x, False)


def _prepare(x, y, gamma=None):
    x, y, gamma, _ = _checks.training_data(x, y, gamma)
    z, scaler = standardize(x, x.dtype)
    return z, y, gamma, scaler


# --------------------------------------------------------------------------------------
# GP policies
# --------------------------------------------------------------------------------------


@flax.struct.dataclass
class GPPolicy:
    """A GP posterior over standardised inputs (original, leveraged or robust GP).

    Attributes:
        posterior: :class:`levjax.gp.GPPosterior` (inputs standardised).
        scaler: the :class:`levjax.preprocessing.Standardizer` of the training inputs.
        weights: ``(n,)`` per-point noise precision weights (the robust GP's EM
            weights; ones for the others): point ``i`` has noise variance
            ``σ² / weights[i]``.
    """

    posterior: gp.GPPosterior
    scaler: Standardizer
    weights: jax.Array

    def without_factor(self) -> GPPolicy:
        """The same policy without the ``(n, n)`` Cholesky factor (an empty ``(0, 0)``
        array instead): the posterior mean, all :func:`apply_gp` evaluates, is unchanged
        to the bit; only the predictive variance needs the factor. What the pipeline
        saves (a 4,000-point GP policy: 128 MB with the factor, 0.3 MB without)."""
        post = self.posterior
        light = dataclasses.replace(post, chol=jnp.zeros((0, 0), post.chol.dtype))
        return dataclasses.replace(self, posterior=light)


def apply_gp(policy: GPPolicy, features, key=None, step=None):
    """Posterior mean at ``γ* = 1`` for raw features ``(F,)`` or ``(B, F)`` (``key`` and
    ``step`` are accepted and ignored)."""
    x, single = _rows(features)
    out = gp.mean_core(policy.posterior, policy.scaler(x))
    return out[0] if single else out


@flax.struct.dataclass
class FeatureGPPolicy:
    """The random-feature leveraged GP's posterior over standardised inputs
    (:mod:`levjax.approx`), without the precision's Cholesky factor: the mean, all
    :func:`apply_feature_gp` evaluates, needs only the ``2D`` weights (``O(D)`` memory
    and time per action, whatever the number of demonstrations).

    Attributes:
        posterior: :class:`levjax.approx.FeaturePosterior` (``chol`` empty).
        scaler: the :class:`levjax.preprocessing.Standardizer` of the training inputs.
    """

    posterior: approx.FeaturePosterior
    scaler: Standardizer


def apply_feature_gp(policy: FeatureGPPolicy, features, key=None, step=None):
    """Posterior mean at ``γ* = 1`` for raw features ``(F,)`` or ``(B, F)``."""
    x, single = _rows(features)
    out = approx.mean_core(policy.posterior, policy.scaler(x))
    return out[0] if single else out


def leveraged_gp_rf_policy(
    x,
    y,
    gamma,
    *,
    key=None,
    num_features: int = 1000,
    params: gp.GPParams | None = None,
    jitter=None,
    **fit_options,
) -> FeatureGPPolicy:
    """The random-feature leveraged GP policy (``num_features`` = ``D``; frequencies
    drawn from ``key``, default ``PRNGKey(0)``): the leveraged GP's policy for any
    number of demonstrations, trained in ``O(n D²)``.

    Examples:
        >>> import jax.numpy as jnp
        >>> from levjax import baselines
        >>> x = jnp.linspace(-1.0, 1.0, 60)[:, None]
        >>> y = jnp.concatenate([jnp.cos(x), jnp.sin(x)], axis=1)
        >>> gamma = jnp.where(jnp.arange(60) < 45, 1.0, -1.0)  # the last 15 reversed
        >>> pol = baselines.leveraged_gp_rf_policy(x, gamma[:, None] * y, gamma, num_features=200)
        >>> bool(jnp.allclose(baselines.apply_feature_gp(pol, x[:5]), y[:5], atol=0.05))
        True
    """
    if gamma is None:
        raise ValueError("gamma is required for a leveraged GP policy")
    z, y, gamma, scaler = _prepare(x, y, gamma)
    if params is None:
        params = _fit(z, y, gamma, fit_options)
    key = jax.random.PRNGKey(0) if key is None else key
    rf = approx.RandomFeatures(key, num_features=int(num_features))
    post = approx.posterior(params, z, y, gamma, approx=rf, jitter=jitter)
    return FeatureGPPolicy(post.replace(chol=jnp.zeros((0, 0), z.dtype)), scaler)


#: The policies' hyperparameter fit when none is given (``fit_options`` override these):
#: the ARD LML fit of :func:`levjax.gp.fit_hyperparameters` on 1,000 evenly spread points.
FIT_DEFAULTS = {"max_points": 1000, "steps": 200, "ard": True}


def _fit(z, y, gamma, fit_options) -> gp.GPParams:
    return gp.fit_hyperparameters(z, y, gamma, **{**FIT_DEFAULTS, **fit_options}).params


def _gp_policy(x, y, gamma, params, jitter, fit_options):
    z, y, gamma, scaler = _prepare(x, y, gamma)
    if params is None:
        params = _fit(z, y, gamma, fit_options)
    post = gp.posterior(params, z, y, gamma, jitter=jitter)
    return GPPolicy(post, scaler, jnp.ones((z.shape[0],), z.dtype))


def gp_policy(x, y, *, params: gp.GPParams | None = None, jitter=None, **fit_options):
    """The original GP policy: every demonstration counts as good (``γ = 1``).

    Args:
        x: ``(n, d)`` raw features; y: ``(n, p)`` outputs.
        params: hyperparameters for the *standardised* inputs; default
            :func:`levjax.gp.fit_hyperparameters` with :data:`FIT_DEFAULTS`
            (``fit_options`` override them).
    """
    return _gp_policy(x, y, None, params, jitter, fit_options)


def leveraged_gp_policy(
    x, y, gamma, *, params: gp.GPParams | None = None, jitter=None, **fit_options
):
    """The leveraged GP policy: posterior mean at ``γ* = 1`` given per-point leverages."""
    if gamma is None:
        raise ValueError("gamma is required for a leveraged GP policy")
    return _gp_policy(x, y, gamma, params, jitter, fit_options)


@partial(jax.jit, static_argnames=("iters",))
def _robust_core(params, z, y2, dof, iters, jitter):
    n, p = y2.shape
    dtype = z.dtype
    kse = se_kernel(z, z, params.amplitude, params.lengthscale)
    eps = jitter * params.amplitude**2
    eye = jnp.eye(n, dtype=dtype)

    def factor(w, s2):
        noise = s2 / w
        chol = linalg.cholesky(kse + jnp.diag(noise + eps))
        return chol, noise

    def em(carry, _):
        w, s2 = carry
        chol, noise = factor(w, s2)
        alpha = linalg.cho_solve(chol, y2)
        f = y2 - noise[:, None] * alpha  # K_SE α = y - D α
        linv = linalg.solve_lower(chol, eye)
        kinv_diag = jnp.sum(linv * linv, axis=0)
        var_f = jnp.maximum(noise - noise**2 * kinv_diag, 0.0)  # posterior variance of f_i
        r2 = jnp.sum((y2 - f) ** 2, axis=1) + p * var_f  # E‖y_i - f_i‖²
        w = (dof + p) / (dof + r2 / s2)  # E-step: precision weights
        s2 = jnp.sum(w * r2) / (n * p)  # M-step: the scale
        return (w, s2), s2

    (w, s2), _ = jax.lax.scan(
        em, (jnp.ones((n,), dtype), params.noise.astype(dtype) ** 2), None, length=iters
    )
    chol, _ = factor(w, s2)
    alpha = linalg.cho_solve(chol, y2)
    return chol, alpha, linalg.chol_ok(chol), w, jnp.sqrt(s2)


def robust_gp_policy(
    x,
    y,
    *,
    params: gp.GPParams | None = None,
    dof: float = 4.0,
    iters: int = 20,
    jitter=None,
    **fit_options,
):
    r"""A GP with a multivariate Student-t likelihood, fitted by EM.

    The Student-t noise is a scale mixture of Gaussians,
    :math:`y_i \mid f_i, w_i \sim \mathcal N(f_i, \sigma^2 / w_i)`,
    :math:`w_i \sim \mathrm{Gamma}(\nu/2, \nu/2)`. EM alternates (Liu & Rubin, 1995,
    "ML estimation of the t distribution using EM and its extensions, ECM and ECME",
    *Statistica Sinica* 5) the E-step
    :math:`w_i = (\nu + p) / (\nu + \mathbb E\lVert y_i - f_i\rVert^2 / \sigma^2)`,
    with the expectation under the current Gaussian posterior of :math:`f` (posterior
    mean residual plus :math:`p` times the posterior variance), and the M-step
    :math:`\sigma^2 = \sum_i w_i \mathbb E\lVert y_i - f_i\rVert^2 / (np)`; the policy is
    the GP posterior under the final heteroscedastic noise :math:`\sigma^2 / w_i`.
    Points far from the fit get small weights, i.e. large noise, and stop pulling the
    mean. (A Laplace or EP treatment of the same likelihood is Jylänki, Vanhatalo &
    Vehtari, 2011, "Robust Gaussian process regression with a Student-t likelihood",
    *JMLR* 12; EM is the simpler choice with the same fixed points for the weights.)

    The kernel hyperparameters are fitted once with a Gaussian likelihood
    (:func:`levjax.gp.fit_hyperparameters`, :data:`FIT_DEFAULTS`) unless ``params`` is
    given, and then held fixed; EM starts from their noise level.

    Args:
        x: ``(n, d)`` raw features; y: ``(n, p)`` outputs.
        params: hyperparameters for the standardised inputs (default: fitted).
        dof: degrees of freedom ``ν > 0`` (small = heavier tails = more robust).
        iters: EM iterations (each one ``O(n³)``).
    """
    if not dof > 0:
        raise ValueError(f"dof must be positive, got {dof}")
    if int(iters) < 1:
        raise ValueError(f"iters must be >= 1, got {iters}")
    z, y2, _, scaler = _prepare(x, y)
    if params is None:
        params = _fit(z, y2, None, fit_options)
    gp.check_params(params, z.shape[1])
    params = params.astype(z.dtype)
    jit = gp.resolve_jitter(jitter, z.dtype)
    chol, alpha, ok, w, noise = _robust_core(
        params, z, y2, jnp.asarray(dof, z.dtype), int(iters), jit
    )
    if not bool(ok):
        raise gp.NotPositiveDefiniteError("robust_gp_policy: EM produced a singular Gram matrix")
    params = dataclasses.replace(params, noise=noise)
    post = gp.GPPosterior(params, z, jnp.ones((z.shape[0],), z.dtype), chol, alpha, ok)
    return GPPolicy(post, scaler, w)


# --------------------------------------------------------------------------------------
# k nearest neighbours
# --------------------------------------------------------------------------------------


@flax.struct.dataclass
class KNNPolicy:
    """k-nearest-neighbour regression: the mean output of the ``k`` nearest training
    points in standardised feature space (Euclidean)."""

    z: jax.Array
    y: jax.Array
    scaler: Standardizer
    k: int = flax.struct.field(pytree_node=False, default=DEFAULT_K)


def apply_knn(policy: KNNPolicy, features, key=None, step=None):
    """KNN prediction for raw features ``(F,)`` or ``(B, F)`` (``key`` and ``step`` are
    accepted and ignored)."""
    x, single = _rows(features)
    z = policy.scaler(x).astype(policy.z.dtype)
    # selection in float32: XLA's CPU top_k is ~80x slower on float64 keys (measured:
    # 68 s against 0.8 s for 180 rollouts x 501 steps over 4,000 points)
    _, idx = jax.lax.top_k(-sq_dist(z, policy.z).astype(jnp.float32), policy.k)
    out = jnp.mean(policy.y[idx], axis=-2)
    return out[0] if single else out


@lru_cache(maxsize=64)
def ensemble(policy_fn):
    """The ensemble of ``K`` policies stacked on a leading axis: ``ensemble(policy_fn)
    (stacked_params, features)`` is the mean of the members' outputs (for headings
    ``(cos θ, sin θ)``, whose angle is all a rollout uses, the circular mean direction).

    The same ``policy_fn`` always gives the same function (cached), so rollouts of an
    ensemble compile once.

    Examples:
        >>> import jax, jax.numpy as jnp
        >>> from levjax import baselines, nn
        >>> x = jnp.linspace(-1, 1, 32)[:, None]
        >>> y = jnp.concatenate([jnp.cos(x), jnp.sin(x)], 1)
        >>> keys = jax.random.split(jax.random.PRNGKey(0), 5)  # 5 initialisations
        >>> nets, _ = nn.train(keys, x, y, hidden=(8,), epochs=20)
        >>> mean = baselines.ensemble(nn.apply_mlp)(nets, x)
        >>> each = jax.vmap(nn.apply_mlp, (0, None))(nets, x)
        >>> mean.shape, bool(jnp.allclose(mean, each.mean(0)))
        ((32, 2), True)
    """

    def mean_policy(stacked, features, **kwargs):
        return jnp.mean(jax.vmap(lambda p: policy_fn(p, features, **kwargs))(stacked), axis=0)

    return mean_policy


def knn_policy(x, y, *, k: int = DEFAULT_K) -> KNNPolicy:
    """Fit (store) a KNN policy; ``k`` defaults to :data:`DEFAULT_K` = 5."""
    z, y2, _, scaler = _prepare(x, y)
    if not 1 <= int(k) <= z.shape[0]:
        raise ValueError(f"k must be in [1, {z.shape[0]}] (the number of points), got {k}")
    return KNNPolicy(z, y2, scaler, int(k))


# --------------------------------------------------------------------------------------
# One interface
# --------------------------------------------------------------------------------------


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
    """

    name: str
    train: Callable[..., Any]
    apply: Callable[..., Any]
    types: tuple = ()
    leverages: bool = False
    requires: str | None = None
    network: bool = False
    options: Mapping[str, Any] = MappingProxyType({})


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
    if learner.name in LEARNERS and not replace:
        raise ValueError(f"a learner {learner.name!r} is already registered (replace=True)")
    LEARNERS[learner.name] = learner
    return learner


def get_learner(name: str) -> Learner:
    """The registered :class:`Learner` ``name`` (a ``ValueError`` naming the known ones)."""
    if not isinstance(name, str) or name not in LEARNERS:
        raise ValueError(f"unknown learner {name!r}; use one of {sorted(LEARNERS)}")
    return LEARNERS[name]


def make_policy(learner: str, x, y, gamma=None, *, key=None, **options):
    """Train a policy of any :data:`LEARNERS` on demonstrations.

    Args:
        learner: one of :data:`LEARNERS` (the learner, e.g. ``"leveraged_dnn"``).
        x: ``(n, d)`` raw features; y: ``(n, p)`` actions ``(cos, sin)``.
        gamma: ``(n,)`` leverages: required by the leveraged learners, refused by the others
            (``LEARNERS[learner]`` says which).
        key: PRNG key (the network learners; default ``PRNGKey(0)``).
        options: passed to the learner: :func:`levjax.nn.train` (``hidden``,
            ``learning_rate``, ``epochs``, ``batch_size``, ``weight_decay``,
            ``progress``), :func:`gp_policy` / :func:`leveraged_gp_policy` (``params``,
            ``jitter``, fit options), :func:`leveraged_gp_rf_policy` (``num_features``,
            ``params``, ``jitter``, fit options; ``key`` draws the frequencies),
            :func:`robust_gp_policy` (``dof``, ``iters``, ...),
            :func:`knn_policy` (``k``), :func:`levjax.expertise.train_ileed` (``groups``,
            ...), :func:`levjax.expertise.train_dwbc` (``expert``, ...).

    Returns:
        ``(policy_fn, policy_params)`` with ``policy_fn(policy_params, features)``.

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
    key = jax.random.PRNGKey(0) if key is None else key
    return spec.apply, spec.train(x, y, gamma, key=key, **options)


def _keyword_options(fn, drop=()) -> dict:
    """``fn``'s keyword parameters and their defaults (the options a learner passes on)."""
    return {
        k: v.default
        for k, v in inspect.signature(fn).parameters.items()
        if v.kind == v.KEYWORD_ONLY and k not in drop
    }


def _register_builtins() -> None:
    gp_types = (GPPolicy, gp.GPPosterior, gp.GPParams, Standardizer)
    fit = {"params": None, "jitter": None, **FIT_DEFAULTS}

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

    def expertise_learner(name, train, label):
        """ILEED or the DWBC oracle: MLP policies trained with ``label=`` (ids or labels)."""

        def train_expertise(x, y, gamma, *, key, **o):
            labels = o.pop(label)
            return train(key, x, y, labels, **o).policy

        options = {label: inspect.Parameter.empty, **_keyword_options(train)}
        return Learner(name, train_expertise, nn.apply_mlp, net_types, False, label, True, options)

    builtins = [
        Learner("gp", train_gp, apply_gp, gp_types, options=fit),
        Learner("leveraged_gp", train_leveraged_gp, apply_gp, gp_types, True, options=fit),
        Learner(
            "leveraged_gp_rf",
            train_rf,
            apply_feature_gp,
            (FeatureGPPolicy, approx.FeaturePosterior, gp.GPParams, Standardizer),
            True,
            options=rf_opts,
        ),
        network("leveraged_dnn", "eq10"),
        network("leveraged_dnn_heads", "heads"),
        network("weighted_bc", "weighted"),
        network("bc", "eq10", leverages=False),
        expertise_learner("ileed", expertise.train_ileed, "groups"),
        expertise_learner("dwbc_oracle", expertise.train_dwbc, "expert"),
        Learner("knn", train_knn, apply_knn, (KNNPolicy, Standardizer), options={"k": DEFAULT_K}),
        Learner(
            "robust_gp",
            train_robust,
            apply_gp,
            gp_types,
            options={**fit, **_keyword_options(robust_gp_policy, drop=("params", "jitter"))},
        ),
    ]
    for learner in builtins:
        register_learner(learner)


_register_builtins()
#: The names of the built-in learners (what :data:`LEARNERS` holds before any user's).
BUILTIN_LEARNERS = tuple(LEARNERS)
