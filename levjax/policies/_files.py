"""The policy file: ``.npz`` members for the arrays, one JSON member for the rest."""

from __future__ import annotations

import dataclasses
import io
import json
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from levjax._io import atomic_write, dumps_json
from levjax.policies._card import PolicyCard, field_names, is_int
from levjax.policies._registry import fn_name, known_fns, known_types

__all__ = ["FORMAT", "VERSION", "load", "save"]

FORMAT = "levjax-policy"
VERSION = 1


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
        if known_types().get(name) is not type(obj):
            raise ValueError(
                f"params holds a {name}, which is not a registered type; register it with "
                "levjax.policies.register_type"
            )
        fields = {f: _encode(getattr(obj, f), arrays) for f in field_names(obj)}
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
        if not is_int(val) or not 0 <= val < len(arrays):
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
        cls = known_types().get(val) if isinstance(val, str) else None
        if cls is None:
            raise ValueError(f"unknown type {val!r} (register it with register_type)")
        fields = node["fields"]
        want = set(field_names(cls))
        # a type whose fields changed names the sets files written before may hold
        # (e.g. GPParams: amplitude, lengthscale, noise) and accepts them as keywords
        earlier = [set(f) for f in getattr(cls, "legacy_fields", ())]
        if isinstance(fields, dict) and set(fields) in earlier:
            want = set(fields)
        if not isinstance(fields, dict) or set(fields) != want:
            got = sorted(fields) if isinstance(fields, dict) else fields
            raise ValueError(
                f"params: a {val} must have the fields {sorted(want)}, got {got!r:.80}"
            )
        return cls(**{k: _decode(v, arrays) for k, v in fields.items()})
    raise ValueError(f"unknown node {tag!r}")


def _references(node, found: list) -> list:
    """Every ``{"array": i}`` index in the JSON tree ``node``, in order, found by the
    codec's tags (so that a dict key or a field named ``"array"`` is not taken for one);
    a malformed node is skipped here and named by :func:`_decode`."""
    if not (isinstance(node, dict) and node):
        return found
    tag, val = next(iter(node.items()))
    if tag == "array" and len(node) == 1:
        found.append(val)
    elif tag == "dict" and isinstance(val, dict):
        for v in val.values():
            _references(v, found)
    elif tag in ("list", "tuple") and isinstance(val, list):
        for v in val:
            _references(v, found)
    elif tag == "type" and isinstance(node.get("fields"), dict):
        for v in node["fields"].values():
            _references(v, found)
    return found


def _arrays(members: dict, tree) -> list:
    """The file's arrays ``a0, a1, ...`` in order: every one present, and each used by
    exactly one node of ``params`` (as :func:`save` writes them), so that a member that is
    missing, left over or shared by two fields is named rather than misread."""
    numbered = {
        k for k in members if k[:1] == "a" and k[1:].isdecimal() and k[1:] == str(int(k[1:]))
    }
    other = sorted(set(members) - numbered)
    if other:
        raise ValueError(f"unknown members {other} (a policy file holds meta, a0, a1, ...)")
    refs = _references(tree, [])
    bad = [r for r in refs if not is_int(r)]
    if bad:
        raise ValueError(f"params: array index {bad[0]!r:.40} is not an integer")
    count = max([int(k[1:]) + 1 for k in numbered] + [0])
    missing = [f"a{i}" for i in range(count) if f"a{i}" not in numbered]
    if missing:
        raise ValueError(f"array member {missing[0]!r} is missing")
    beyond = [r for r in refs if not 0 <= r < count]
    if beyond:
        held = f"a0 to a{count - 1}" if count else "none"
        raise ValueError(
            f"params: array index {beyond[0]} is not one of the file's arrays ({held}): "
            f"member 'a{beyond[0]}' is missing"
        )
    seen: dict[int, int] = {}
    for r in refs:
        seen[r] = seen.get(r, 0) + 1
    twice = sorted(r for r, c in seen.items() if c > 1)
    if twice:
        raise ValueError(f"params uses array a{twice[0]} for {seen[twice[0]]} fields (one each)")
    unused = sorted(set(range(count)) - set(seen))
    if unused:
        raise ValueError(f"array member a{unused[0]} is not used by params")
    return [members[f"a{i}"] for i in range(count)]


def _check_fits(name: str, fn, params, card: PolicyCard) -> None:
    """A built-in learner's file: its card's learner, its policy function, its
    parameters' type, their static fields and their array shapes agree (a trial call
    of ``fn`` on the card's feature count, abstractly: nothing is computed)."""
    from levjax import baselines

    spec = baselines.LEARNERS.get(card.learner)
    if spec is not None and spec.apply is not fn:
        raise ValueError(
            f"its card's learner {card.learner!r} applies {spec.apply.__name__!r}, but its "
            f"policy_fn is {name!r}"
        )
    builtins = [baselines.LEARNERS[n] for n in baselines.BUILTIN_LEARNERS]
    tops = {s.types[0] for s in builtins if s.apply is fn and s.types}
    if not tops:
        return  # a user's policy function: its parameters are the user's contract
    if type(params) not in tops:
        want = " or ".join(sorted(t.__name__ for t in tops))
        raise ValueError(
            f"policy_fn {name!r} takes a {want}, but params is a {type(params).__name__}"
        )
    features = len(card.feature_names)
    if isinstance(params, _mlp_type()):
        _check_mlp(params, features)
    elif type(params).__name__ == "KNNPolicy":
        points = int(np.shape(params.z)[-2]) if np.ndim(params.z) >= 2 else 0
        if not (is_int(params.k) and 1 <= params.k <= points):
            raise ValueError(
                f"params.fields.k must be an integer in [1, {points}] (its stored points), "
                f"got {params.k!r:.40}"
            )
    _trial_call(name, fn, params, card)


def _mlp_type():
    from levjax import nn

    return nn.MLPPolicy


def _check_mlp(p, features: int) -> None:
    """An :class:`levjax.nn.MLPPolicy`'s ``hidden``, ``heads`` and layers agree."""
    hidden = p.hidden
    if not (isinstance(hidden, (list, tuple)) and all(is_int(h) and h >= 1 for h in hidden)):
        raise ValueError(
            f"params.fields.hidden must be a list of integers >= 1, got {hidden!r:.60}"
        )
    if not (is_int(p.heads) and p.heads >= 1):
        raise ValueError(f"params.fields.heads must be an integer >= 1, got {p.heads!r:.40}")
    layers = p.params
    want = [f"Dense_{i}" for i in range(len(hidden) + 1)]
    if not isinstance(layers, dict) or sorted(layers) != sorted(want):
        got = sorted(layers) if isinstance(layers, dict) else type(layers).__name__
        raise ValueError(
            f"params.fields.hidden {list(hidden)} needs the layers {want} in "
            f"params.fields.params, got {got}"
        )
    width = features
    for i, layer in enumerate(want):
        ws = layers[layer]
        if not (isinstance(ws, dict) and set(ws) == {"kernel", "bias"}):
            raise ValueError(f"params.fields.params.{layer} must hold a kernel and a bias")
        k, b = np.shape(ws["kernel"]), np.shape(ws["bias"])
        out = hidden[i] if i < len(hidden) else (k[-1] if k else 0)
        if len(k) < 2 or k[-2:] != (width, out) or b != k[:-2] + (out,):
            what = f"hidden[{i}] = {out}" if i < len(hidden) else "the output layer"
            raise ValueError(
                f"params.fields.params.{layer}: a kernel (..., {width}, {out}) and a bias "
                f"(..., {out}) expected ({what}; the previous layer has {width} outputs), "
                f"got kernel {k} and bias {b}"
            )
        width = out
    if width < p.heads or width % p.heads:
        raise ValueError(
            f"params.fields.heads = {p.heads} does not divide the network's {width} outputs"
        )


def _trial_call(name: str, fn, params, card: PolicyCard) -> None:
    """``fn(params, x)`` for two rows of the card's features, traced without computing:
    it must run and return ``(2, p)`` actions (``p = 2`` for the simulator's features);
    a stacked file (``K`` policies on a leading axis) is tried member by member."""
    from levjax import sim

    leaves, treedef = jax.tree_util.tree_flatten(params)
    is_array = [isinstance(a, (np.ndarray, np.generic, jax.Array)) for a in leaves]

    def call(arrays, x):
        it = iter(arrays)
        full = [next(it) if a else leaf for leaf, a in zip(leaves, is_array, strict=True)]
        return fn(jax.tree_util.tree_unflatten(treedef, full), x)

    arrays = [a for a, ok in zip(leaves, is_array, strict=True) if ok]
    x = jax.ShapeDtypeStruct((2, len(card.feature_names)), np.float32)
    try:
        with warnings.catch_warnings():  # (float64 arrays traced with x64 off say so)
            warnings.simplefilter("ignore")
            shape = jax.eval_shape(call, arrays, x).shape
    except Exception as err:  # flax, lax and numpy raise many types for a misfit
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                stacked = jax.vmap(call, in_axes=(0, None))
                shape = jax.eval_shape(stacked, arrays, x).shape[1:]
        except Exception:
            first = str(err).strip().splitlines()[0][:200] if str(err).strip() else ""
            raise ValueError(
                f"its arrays do not fit its policy_fn {name!r} on {len(card.feature_names)} "
                f"features ({type(err).__name__}: {first})"
            ) from None
    outputs = 2 if card.features in sim.FEATURE_SETS else None
    if len(shape) != 2 or shape[0] != 2 or shape[1] < 1 or shape[1] != (outputs or shape[1]):
        want = f"(2, {outputs})" if outputs else "(2, p)"
        raise ValueError(
            f"its policy_fn {name!r} returns actions of shape {tuple(shape)} for 2 inputs, "
            f"{want} expected"
        )


def save(path: str | Path, policy_fn: Callable[..., Any], params: Any, card: PolicyCard) -> Path:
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
        "policy_fn": fn_name(policy_fn),
        "params": _encode(params, arrays),
        "card": card.as_dict(),
    }
    members = {f"a{i}": a for i, a in enumerate(arrays)}
    if any(a.dtype == object for a in arrays):
        raise ValueError("params holds an object array, which cannot be saved without pickle")
    odd = sorted({str(a.dtype) for a in arrays if a.dtype.kind not in "biuf"})
    if odd:  # load reads only these kinds
        raise ValueError(f"params may hold only bool, integer and float arrays, got {odd}")
    members["meta"] = np.frombuffer(dumps_json(meta).encode(), np.uint8)

    def write(f):
        buf = io.BytesIO()
        np.savez(buf, **members)
        f.write(buf.getvalue())

    return atomic_write(path, write)


def load(path: str | Path) -> tuple[Callable[..., Any], Any, PolicyCard]:
    """Read a policy file: ``(policy_fn, params, card)``.

    The arrays come back as NumPy arrays with the dtypes they were saved in (pass them
    to ``jax.numpy`` yourself to choose the device and dtype); ``policy_fn(params, x)``
    works on them as they are. A missing, truncated, foreign or newer-version file is a
    ``ValueError`` naming the path, and so is a file whose parts disagree: an array
    member missing, left over or used twice; a built-in learner's file whose card names
    another learner's policy function, whose parameters are another learner's type,
    whose static fields (``hidden``, ``heads``, ``k``) do not fit its arrays, or whose
    arrays do not fit its policy function on the card's features (tried abstractly:
    nothing is computed); a card the :class:`PolicyCard` checks refuse.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a directory, not a policy file (.npz)")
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
    if not isinstance(version, int) or not is_int(version) or version < 1:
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
        arrays = _arrays(members, meta["params"])
        if any(a.dtype.kind not in "biuf" for a in arrays):
            raise ValueError("params may hold only bool, integer and float arrays")
        params = _decode(meta["params"], arrays)
        name = meta["policy_fn"]
        fn = known_fns().get(name) if isinstance(name, str) else None
        if fn is None:
            raise ValueError(f"unknown policy function {name!r:.60}")
        card = PolicyCard.from_dict(meta["card"])
        scaler_mean = getattr(getattr(params, "scaler", None), "mean", None)
        mean = () if scaler_mean is None else np.shape(scaler_mean)
        if mean and mean[-1] != len(card.feature_names):
            raise ValueError(
                f"its parameters take {mean[-1]} features but its card lists "
                f"{len(card.feature_names)} ({card.features!r})"
            )
        _check_fits(name, fn, params, card)
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, RecursionError) as err:
        raise ValueError(f"{path} is a damaged levjax policy file: {err}") from None
    return fn, params, card
