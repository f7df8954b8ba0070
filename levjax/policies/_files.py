"""The policy file: ``.npz`` members for the arrays, one JSON member for the rest."""

from __future__ import annotations

import dataclasses
import io
import json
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
        if not isinstance(fields, dict) or set(fields) != want:
            got = sorted(fields) if isinstance(fields, dict) else fields
            raise ValueError(
                f"params: a {val} must have the fields {sorted(want)}, got {got!r:.80}"
            )
        return cls(**{k: _decode(v, arrays) for k, v in fields.items()})
    raise ValueError(f"unknown node {tag!r}")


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
        arrays = [members[f"a{i}"] for i in range(len(members))]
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
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as err:
        raise ValueError(f"{path} is a damaged levjax policy file: {err}") from None
    return fn, params, card
