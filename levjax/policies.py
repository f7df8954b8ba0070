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
version and a hash of the training data (:func:`data_hash`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
from pathlib import Path

import jax
import numpy as np

from levjax import __version__
from levjax._io import atomic_write, dumps_json

__all__ = [
    "EXTRA_KEYS",
    "FORMAT",
    "VERSION",
    "PolicyCard",
    "data_hash",
    "load",
    "make_card",
    "register_policy_fn",
    "register_type",
    "save",
]

FORMAT = "levjax-policy"
VERSION = 1


# The built-in policy functions and pytree types are the registered learners' own
# (levjax.baselines.LEARNERS: each Learner names its apply function and types), looked
# up on first use so that this module imports no learner; register_policy_fn and
# register_type add others.
def _learner_fns() -> dict:
    from levjax import baselines

    return {spec.apply.__name__: spec.apply for spec in baselines.LEARNERS.values()}


def _learner_types() -> dict:
    from levjax import baselines

    return {t.__name__: t for spec in baselines.LEARNERS.values() for t in spec.types}


_CUSTOM_FNS: dict = {}
_CUSTOM_TYPES: dict = {}


def _known_fns() -> dict:
    return {**_learner_fns(), **_CUSTOM_FNS}


def _known_types() -> dict:
    return {**_learner_types(), **_CUSTOM_TYPES}


def register_policy_fn(name: str, fn) -> None:
    """Make ``fn`` savable under ``name`` (a module-level pure function of
    ``(params, features)``). Registering the same function twice is a no-op."""
    if not callable(fn):
        raise ValueError(f"fn must be callable, got {type(fn).__name__}")
    known = _known_fns().get(name)
    if known is not None and known is not fn:
        raise ValueError(f"a different policy function is already registered as {name!r}")
    _CUSTOM_FNS[name] = fn


def register_type(cls) -> None:
    """Make instances of the ``flax.struct.dataclass`` ``cls`` savable inside ``params``."""
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise ValueError(f"cls must be a (flax.struct) dataclass class, got {cls!r}")
    known = _known_types().get(cls.__name__)
    if known is not None and known is not cls:
        raise ValueError(f"a different class is already registered as {cls.__name__!r}")
    _CUSTOM_TYPES[cls.__name__] = cls


def _fn_name(fn) -> str:
    for name, known in _known_fns().items():
        if known is fn:
            return name
    raise ValueError(
        f"policy_fn {getattr(fn, '__name__', fn)!r} is not a registered policy function; "
        f"use one of {sorted(_known_fns())} or register it with "
        "levjax.policies.register_policy_fn"
    )


@dataclasses.dataclass(frozen=True)
class PolicyCard:
    """What a saved policy expects and where it came from (all JSON-able).

    Attributes:
        learner: the learner that trained it (a :data:`levjax.baselines.LEARNERS` key,
            or any name of a user's learner).
        features: the feature set (:data:`levjax.sim.FEATURE_SETS`), or ``"custom"``.
        feature_names: the input order.
        conventions: units and signs of every input and of the output.
        sim_params: the :class:`levjax.sim.SimParams` the features were computed with.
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


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


#: The keys of :attr:`PolicyCard.extra` that levjax reads (``levjax evaluate`` takes its
#: defaults from them), with the check each value must pass when present.
EXTRA_KEYS = {
    "seed": (_is_int, "an integer"),
    "runs": (lambda v: _is_int(v) and v >= 1, "an integer >= 1"),
    "car_counts": (
        lambda v: isinstance(v, list) and bool(v) and all(_is_int(c) and c >= 0 for c in v),
        "a non-empty list of integers >= 0",
    ),
    "track_length": (lambda v: _is_number(v) and v > 0, "a positive finite number"),
}


def _expect(ok: object, name: str, what: str, d: dict) -> None:
    if not ok:
        value = d.get(name, d)
        raise ValueError(f"bad policy card: {name} must be {what}, got {value!r:.80}")


def _check_sim_params(sp) -> None:
    from levjax import sim

    want = set(_fields(sim.DEFAULT_PARAMS))
    _expect(isinstance(sp, dict), "sim_params", "a JSON object", {"sim_params": sp})
    if set(sp) != want:
        raise ValueError(
            f"bad policy card: sim_params must have the fields {sorted(want)}, got missing "
            f"{sorted(want - set(sp))}, unknown {sorted(set(sp) - want)}"
        )
    for k, v in sp.items():
        _expect(
            _is_number(v) and v > 0,
            f"sim_params.{k}",
            "a positive finite number",
            {f"sim_params.{k}": v},
        )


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
            isinstance(v, list) and all(_is_number(a) for a in v),
            f"scaler.{k}",
            "a list of finite numbers",
            {f"scaler.{k}": v},
        )
        if len(v) != num_features:
            raise ValueError(
                f"bad policy card: scaler.{k} has {len(v)} features but feature_names has "
                f"{num_features}"
            )


def data_hash(x, y, gamma=None) -> str:
    """SHA-256 (hex, 16 digits) of the training data ``x``, ``y`` (and leverages),
    taken over their float64 values, so it does not depend on the dtype they were held in."""
    h = hashlib.sha256()
    for a in (x, y) + (() if gamma is None else (gamma,)):
        a = np.ascontiguousarray(np.asarray(a, np.float64))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def make_card(
    learner: str, features: str, params, *, x, y, gamma=None, sim_params=None, extra=None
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
        sim_params={k: float(getattr(sp, k)) for k in _fields(sp)},
        scaler={}
        if scaler is None
        else {"mean": np.asarray(scaler.mean).tolist(), "std": np.asarray(scaler.std).tolist()},
        dtype=str(np.result_type(*floats)) if floats else "float32",
        levjax_version=__version__,
        data_hash=data_hash(x, y, gamma),
        extra=dict(extra or {}),
    )


def _fields(obj):
    return [f.name for f in dataclasses.fields(obj)]


# -------------------------------------------------------------------------------------
# the pytree codec: nested JSON for the structure, .npz members for the arrays
# -------------------------------------------------------------------------------------


def _encode(obj, arrays: list):
    if isinstance(obj, (jax.Array, np.ndarray, np.generic)):
        arrays.append(np.asarray(obj))
        return {"array": len(arrays) - 1}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return {"value": obj}
    if isinstance(obj, dict):
        if not all(isinstance(k, str) for k in obj):
            raise ValueError("params: dict keys must be strings")
        return {"dict": {k: _encode(v, arrays) for k, v in obj.items()}}
    if isinstance(obj, (list, tuple)) and type(obj) in (list, tuple):
        return {type(obj).__name__: [_encode(v, arrays) for v in obj]}
    if dataclasses.is_dataclass(obj):
        name = type(obj).__name__
        if _known_types().get(name) is not type(obj):
            raise ValueError(
                f"params holds a {name}, which is not a registered type; register it with "
                "levjax.policies.register_type"
            )
        fields = {f: _encode(getattr(obj, f), arrays) for f in _fields(obj)}
        return {"type": name, "fields": fields}
    raise ValueError(f"params holds a {type(obj).__name__}, which cannot be saved")


def _decode(node, arrays):
    """The pytree a JSON node describes; a ValueError for any node :func:`_encode` does
    not write (the file's JSON is untrusted input)."""
    if not isinstance(node, dict) or not node:
        raise ValueError(f"params: a node must be a non-empty object, got {node!r:.60}")
    tag, val = next(iter(node.items()))
    if set(node) != ({"type", "fields"} if tag == "type" else {tag}):
        raise ValueError(f"params: unexpected keys {sorted(node)} in a node")
    if tag == "array":
        if not _is_int(val) or not 0 <= val < len(arrays):
            raise ValueError(f"params: array index {val!r} is not one of the file's arrays")
        return arrays[val]
    if tag == "value":
        if not (val is None or isinstance(val, (bool, int, float, str))):
            raise ValueError(f"params: a value must be a number, string or null, got {val!r:.60}")
        return val
    if tag == "dict":
        if not isinstance(val, dict):
            raise ValueError(f"params: a dict node must hold an object, got {val!r:.60}")
        return {k: _decode(v, arrays) for k, v in val.items()}
    if tag in ("list", "tuple"):
        if not isinstance(val, list):
            raise ValueError(f"params: a {tag} node must hold a list, got {val!r:.60}")
        items = [_decode(v, arrays) for v in val]
        return tuple(items) if tag == "tuple" else items
    if tag == "type":
        cls = _known_types().get(val) if isinstance(val, str) else None
        if cls is None:
            raise ValueError(f"unknown type {val!r} (register it with register_type)")
        fields = node["fields"]
        want = set(_fields(cls))
        if not isinstance(fields, dict) or set(fields) != want:
            got = sorted(fields) if isinstance(fields, dict) else fields
            raise ValueError(
                f"params: a {val} must have the fields {sorted(want)}, got {got!r:.80}"
            )
        return cls(**{k: _decode(v, arrays) for k, v in fields.items()})
    raise ValueError(f"unknown node {tag!r}")


def save(path, policy_fn, params, card: PolicyCard) -> Path:
    """Write a policy to ``path`` (``.npz``), atomically: an existing file is replaced only
    once the new one is complete, and a failure leaves it as it was.

    Args:
        path: the file (``.npz``; parent folders are created).
        policy_fn: a registered apply function (:func:`levjax.baselines.make_policy`
            returns one).
        params: its parameter pytree.
        card: :class:`PolicyCard` (:func:`make_card`).

    Returns:
        the path.

    Examples:
        >>> import tempfile, jax, numpy as np
        >>> from levjax import baselines, policies
        >>> x = np.random.default_rng(0).normal(size=(30, 4)); y = np.tanh(x[:, :2])
        >>> fn, params = baselines.make_policy("knn", x, y, k=3)
        >>> card = policies.make_card("knn", "front", params, x=x, y=y)
        >>> path = policies.save(tempfile.mkdtemp() + "/knn.npz", fn, params, card)
        >>> fn2, params2, card2 = policies.load(path)
        >>> bool(np.array_equal(fn(params, x[:5]), fn2(params2, x[:5]))), card2 == card
        (True, True)
    """
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path must end in .npz, got {path.name!r}")
    if not isinstance(card, PolicyCard):
        raise ValueError(f"card must be a PolicyCard, got {type(card).__name__}")
    arrays: list = []
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "policy_fn": _fn_name(policy_fn),
        "params": _encode(params, arrays),
        "card": card.as_dict(),
    }
    members = {f"a{i}": a for i, a in enumerate(arrays)}
    if any(a.dtype == object for a in arrays):
        raise ValueError("params holds an object array, which cannot be saved without pickle")
    members["meta"] = np.frombuffer(dumps_json(meta).encode(), np.uint8)

    def write(f):
        buf = io.BytesIO()
        np.savez(buf, **members)
        f.write(buf.getvalue())

    return atomic_write(path, write)


def load(path):
    """Read a policy file: ``(policy_fn, params, card)``.

    The arrays come back as NumPy arrays with the dtypes they were saved in (pass them
    to ``jax.numpy`` yourself to choose the device and dtype); ``policy_fn(params, x)``
    works on them as they are. A missing, truncated, foreign or newer-version file is a
    ``ValueError`` naming the path.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no policy file at {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            members = {k: z[k] for k in z.files}
        meta = json.loads(members.pop("meta").tobytes().decode())
    except Exception as err:  # zipfile, json and numpy raise several types for bad data
        raise ValueError(f"{path} is not a levjax policy file ({type(err).__name__})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not a levjax policy file")
    version = meta.get("version")
    if not _is_int(version) or version < 1:
        raise ValueError(f"{path}: version must be an integer >= 1, got {version!r:.40}")
    if version > VERSION:
        raise ValueError(
            f"{path} was written by a newer levjax (policy file version {version}, "
            f"this one reads up to {VERSION})"
        )
    try:
        want = {"format", "version", "policy_fn", "params", "card"}
        if set(meta) != want:
            raise ValueError(
                f"its header must have the fields {sorted(want)}, got missing "
                f"{sorted(want - set(meta))}, unknown {sorted(set(meta) - want)}"
            )
        arrays = [members[f"a{i}"] for i in range(len(members))]
        if any(a.dtype.kind not in "biuf" for a in arrays):
            raise ValueError("params may hold only bool, integer and float arrays")
        params = _decode(meta["params"], arrays)
        name = meta["policy_fn"]
        fn = _known_fns().get(name) if isinstance(name, str) else None
        if fn is None:
            raise ValueError(f"unknown policy function {name!r:.60}")
        card = PolicyCard.from_dict(meta["card"])
        mean = np.shape(getattr(getattr(params, "scaler", None), "mean", None))
        if mean and mean[-1] != len(card.feature_names):
            raise ValueError(
                f"its parameters take {mean[-1]} features but its card lists "
                f"{len(card.feature_names)} ({card.features!r})"
            )
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as err:
        raise ValueError(f"{path} is a damaged levjax policy file: {err}") from None
    return fn, params, card
