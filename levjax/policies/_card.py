"""The :class:`PolicyCard`: what a policy file promises about its inputs, and its checks."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from typing import TYPE_CHECKING, Any

import jax
import numpy as np

from levjax import __version__

if TYPE_CHECKING:
    from jax.typing import ArrayLike

    from levjax.sim import SimParams

__all__ = [
    "EXTRA_KEYS",
    "MAX_EPISODE_STEPS",
    "MAX_RUNS",
    "MAX_TRACK_LENGTH",
    "PolicyCard",
    "SEED_RANGE",
    "data_hash",
    "episode_steps",
    "field_names",
    "is_int",
    "is_number",
    "check_seed",
    "is_seed",
    "make_card",
]

#: The seeds a PRNG key can be made of (``jax.random.PRNGKey`` takes a 64-bit integer:
#: its two 32-bit halves are the key): ``lo <= seed < hi``.
SEED_RANGE = (-(2**63), 2**63)
#: The longest track (m) a policy is evaluated on (the paper's are 1,000 m).
MAX_TRACK_LENGTH = 100_000.0
#: The most simulator steps one episode may take (``length / (speed * dt)``; the paper's
#: 1,000 m at 20 m/s and 0.1 s take 501): every step of every run is kept in memory.
MAX_EPISODE_STEPS = 100_000
#: The most evaluation runs per car count.
MAX_RUNS = 100_000


def is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def check_seed(name: str, value) -> int:
    """``value`` as a seed ``jax.random.PRNGKey`` takes: a Python or NumPy integer (not a
    bool) in :data:`SEED_RANGE`; a ``ValueError`` naming ``name`` otherwise."""
    ok = isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)
    if not (ok and SEED_RANGE[0] <= value < SEED_RANGE[1]):
        raise ValueError(f"{name} must be an integer in [-2**63, 2**63), got {value!r:.80}")
    return int(value)


def is_seed(v) -> bool:
    return is_int(v) and SEED_RANGE[0] <= v < SEED_RANGE[1]


def is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def field_names(obj):
    return [f.name for f in dataclasses.fields(obj)]


@dataclasses.dataclass(frozen=True)
class PolicyCard:
    """What a saved policy expects and where it came from (all JSON-able).

    Attributes:
        learner: the learner that trained it (a :data:`levjax.baselines.LEARNERS` key,
            or any name of a user's learner).
        features: the feature set (:data:`levjax.sim.FEATURE_SETS`), or ``"custom"``.
        feature_names: the input order.
        conventions: units and signs of every input and of the output.
        sim_params: the :class:`levjax.sim.SimParams` the features were computed with:
            positive finite numbers; a step (``speed * dt``) no longer than
            ``car_length`` (else the ego could pass through a car unseen) and at most
            :data:`MAX_EPISODE_STEPS` steps per episode on the card's track
            (``extra.track_length``, default 1,000 m).
        scaler: ``{"mean": [...], "std": [...]}`` — the input standardisation inside the
            policy (informational: the parameters hold it).
        dtype: the floating dtype of the parameters (``"float32"`` / ``"float64"``).
        levjax_version: the version that wrote the file.
        data_hash: :func:`data_hash` of the training data.
        extra: anything else (e.g. the pipeline's name and key of the policy).
    """

    learner: str
    features: str
    feature_names: tuple
    conventions: dict
    sim_params: dict
    scaler: dict
    dtype: str
    levjax_version: str
    data_hash: str
    extra: dict = dataclasses.field(default_factory=dict)

    def as_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> PolicyCard:
        """The card of a JSON dict, every field validated: a missing, unknown (e.g. a
        field of a future version) or mistyped field is a ``ValueError`` naming it.

        Unknown fields are an error, not ignored: a card is the policy's input contract,
        and a field this version does not understand may change what the inputs mean.
        ``extra`` is free-form except for the keys levjax itself reads
        (:data:`EXTRA_KEYS`), which are checked too.
        """
        if not isinstance(d, dict):
            raise ValueError(f"bad policy card: a JSON object expected, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        missing = sorted(n for n in names - set(d) if n != "extra")
        if missing or set(d) - names:
            raise ValueError(
                f"bad policy card: missing {missing}, unknown {sorted(set(d) - names)}"
            )
        for name in ("learner", "features", "levjax_version", "data_hash", "dtype"):
            _expect(isinstance(d[name], str) and d[name] != "", name, "a non-empty string", d)
        _expect(
            d["dtype"] in ("float16", "bfloat16", "float32", "float64"),
            "dtype",
            "a float dtype name",
            d,
        )
        fn = d["feature_names"]
        _expect(
            isinstance(fn, list) and fn and all(isinstance(v, str) for v in fn),
            "feature_names",
            "a non-empty list of strings",
            d,
        )
        conv = d["conventions"]
        _expect(
            isinstance(conv, dict) and all(isinstance(v, str) for v in conv.values()),
            "conventions",
            "an object of strings",
            d,
        )
        _check_sim_params(d["sim_params"])
        _check_scaler(d["scaler"], len(fn))
        extra = d.get("extra", {})
        _expect(isinstance(extra, dict), "extra", "a JSON object", {"extra": extra})
        for key, (ok, what) in EXTRA_KEYS.items():
            if key in extra:
                _expect(ok(extra[key]), f"extra.{key}", what, {f"extra.{key}": extra[key]})
        try:
            episode_steps(d["sim_params"], float(extra.get("track_length", 1000.0)))
        except ValueError as err:
            raise ValueError(f"bad policy card: {err}") from None
        if d["features"] != "custom":
            from levjax import sim

            _expect(
                d["features"] in sim.FEATURE_SETS,
                "features",
                f"'custom' or one of {list(sim.FEATURE_SETS)}",
                d,
            )
            if tuple(fn) != sim.FEATURE_NAMES[d["features"]]:
                raise ValueError(
                    f"bad policy card: feature_names has {len(fn)} features {fn}, but the "
                    f"feature set {d['features']!r} has {sim.feature_dim(d['features'])} "
                    f"{list(sim.FEATURE_NAMES[d['features']])}"
                )
        return cls(**{**d, "feature_names": tuple(fn), "extra": dict(extra)})


#: The keys of :attr:`PolicyCard.extra` that levjax reads (``levjax evaluate`` takes its
#: defaults from them), with the check each value must pass when present.
EXTRA_KEYS = {
    "seed": (is_seed, "an integer in [-2**63, 2**63)"),
    "runs": (lambda v: is_int(v) and 1 <= v <= MAX_RUNS, f"an integer in [1, {MAX_RUNS}]"),
    "car_counts": (
        lambda v: isinstance(v, list) and bool(v) and all(is_int(c) and c >= 0 for c in v),
        "a non-empty list of integers >= 0",
    ),
    "track_length": (
        lambda v: is_number(v) and 0 < v <= MAX_TRACK_LENGTH,
        f"a number in (0, {MAX_TRACK_LENGTH:.0f}] (m)",
    ),
}


def _expect(ok: object, name: str, what: str, d: dict) -> None:
    if not ok:
        value = d.get(name, d)
        raise ValueError(f"bad policy card: {name} must be {what}, got {value!r:.80}")


def _check_sim_params(sp) -> None:
    from levjax import sim

    want = set(field_names(sim.DEFAULT_PARAMS))
    _expect(isinstance(sp, dict), "sim_params", "a JSON object", {"sim_params": sp})
    if set(sp) != want:
        raise ValueError(
            f"bad policy card: sim_params must have the fields {sorted(want)}, got missing "
            f"{sorted(want - set(sp))}, unknown {sorted(set(sp) - want)}"
        )
    for k, v in sp.items():
        _expect(
            is_number(v) and v > 0,
            f"sim_params.{k}",
            "a positive finite number",
            {f"sim_params.{k}": v},
        )
    # a step longer than a car could pass through one unseen (collisions are checked
    # once per step), so such a simulator would score crashes as clean runs
    step = sp["speed"] * sp["dt"]
    if not step <= sp["car_length"]:
        raise ValueError(
            f"bad policy card: sim_params.speed x sim_params.dt = {sp['speed']:g} m/s x "
            f"{sp['dt']:g} s = {step:g} m per step exceeds sim_params.car_length "
            f"({sp['car_length']:g} m): the ego could drive through a car between two steps"
        )


def episode_steps(sim_params, length: float) -> int:
    """The simulator steps of one episode on a ``length`` m track
    (:func:`levjax.sim.num_steps`: ``length / (speed * dt) + 1``) for a card's checked
    ``sim_params``; a ``ValueError`` naming ``sim_params.dt`` when there would be more than
    :data:`MAX_EPISODE_STEPS` (the rollout keeps every step in memory)."""
    step = float(sim_params["speed"]) * float(sim_params["dt"])
    steps = float(length) / step if step > 0 else float("inf")
    if not steps < MAX_EPISODE_STEPS:
        raise ValueError(
            f"sim_params.dt = {sim_params['dt']:g} s at sim_params.speed = "
            f"{sim_params['speed']:g} m/s ({step:g} m per step) makes {steps:.3g} simulator "
            f"steps per episode on a {length:g} m track; at most {MAX_EPISODE_STEPS} are "
            "allowed (every step of every run is kept in memory)"
        )
    return int(steps) + 1


def _check_scaler(sc, num_features: int) -> None:
    _expect(isinstance(sc, dict), "scaler", "a JSON object", {"scaler": sc})
    if not sc:
        return
    if set(sc) != {"mean", "std"}:
        raise ValueError(
            f"bad policy card: scaler must be {{}} or have mean and std, got {sorted(sc)}"
        )
    for k in ("mean", "std"):
        v = sc[k]
        _expect(
            isinstance(v, list) and all(is_number(a) for a in v),
            f"scaler.{k}",
            "a list of finite numbers",
            {f"scaler.{k}": v},
        )
        if len(v) != num_features:
            raise ValueError(
                f"bad policy card: scaler.{k} has {len(v)} features but feature_names has "
                f"{num_features}"
            )


def data_hash(x: ArrayLike, y: ArrayLike, gamma: ArrayLike | None = None) -> str:
    """SHA-256 (hex, 16 digits) of the training data ``x``, ``y`` (and leverages),
    taken over their float64 values, so it does not depend on the dtype they were held in."""
    h = hashlib.sha256()
    for a in (x, y) + (() if gamma is None else (gamma,)):
        a = np.ascontiguousarray(np.asarray(a, np.float64))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _shared_scaler(scaler) -> dict:
    """The card's ``scaler``: one row of features, also for networks stacked on a leading
    axis (an ensemble's members, standardised by the same training data)."""
    out = {}
    for k in ("mean", "std"):
        v = np.asarray(getattr(scaler, k))
        rows = v.reshape(-1, v.shape[-1]) if v.ndim > 1 else v[None]
        if not np.array_equal(rows, np.broadcast_to(rows[:1], rows.shape)):
            raise ValueError(
                f"params.scaler.{k} differs between the stacked members; a card records one "
                "standardisation (save each member in its own file)"
            )
        out[k] = rows[0].tolist()
    return out


def make_card(
    learner: str,
    features: str,
    params: Any,
    *,
    x: ArrayLike,
    y: ArrayLike,
    gamma: ArrayLike | None = None,
    sim_params: SimParams | None = None,
    extra: dict | None = None,
) -> PolicyCard:
    """The card of a policy trained on ``x``, ``y`` (``gamma``) with feature set ``features``.

    ``params`` is the trained policy's pytree; its ``scaler`` (if any) and dtype go on
    the card. ``sim_params`` defaults to :data:`levjax.sim.DEFAULT_PARAMS`.
    """
    from levjax import sim

    if features == "custom":
        d = int(np.shape(x)[-1])
        names = tuple(f"x{i}" for i in range(d))
        conventions = {}
    else:
        sim.feature_dim(features)
        names = sim.FEATURE_NAMES[features]
        conventions = {k: sim.FEATURE_CONVENTIONS[k] for k in (*names, "output", "distances")}
    if np.shape(x)[-1] != len(names):
        raise ValueError(f"x has {np.shape(x)[-1]} features but {features!r} has {len(names)}")
    sp = sim.DEFAULT_PARAMS if sim_params is None else sim_params
    scaler = getattr(params, "scaler", None)
    dtypes = [np.asarray(a).dtype for a in jax.tree_util.tree_leaves(params)]
    floats = [dt for dt in dtypes if np.issubdtype(dt, np.floating)]
    return PolicyCard(
        learner=str(learner),
        features=str(features),
        feature_names=tuple(names),
        conventions=conventions,
        sim_params={k: float(getattr(sp, k)) for k in field_names(sp)},
        scaler={} if scaler is None else _shared_scaler(scaler),
        dtype=str(np.result_type(*floats)) if floats else "float32",
        levjax_version=__version__,
        data_hash=data_hash(x, y, gamma),
        extra=dict(extra or {}),
    )
