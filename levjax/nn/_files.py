"""Policy files: an :class:`MLPPolicy` as msgpack (flax.serialization; no pickle)."""

from __future__ import annotations

from pathlib import Path

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from levjax._io import atomic_write
from levjax.nn._model import MLPPolicy
from levjax.preprocessing import Standardizer

__all__ = ["FORMAT", "load", "save"]

FORMAT = "levjax.nn.MLPPolicy/1"


def save(path: str | Path, policy: MLPPolicy) -> Path:
    """Write ``policy`` to ``path`` (msgpack) atomically; an existing file is replaced only
    once the new one is complete. A policy :func:`load` would refuse (layers that do not
    fit ``hidden``, NaN or inf parameters or statistics, a non-positive std) is a
    ``ValueError`` and nothing is written."""
    if not isinstance(policy, MLPPolicy):
        raise ValueError(f"policy must be an MLPPolicy, got {type(policy).__name__}")
    try:
        _check_network(
            policy.params, policy.scaler.mean, policy.scaler.std, policy.hidden, policy.heads
        )
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"policy cannot be saved (load would refuse it): {err}") from None
    path = Path(path)
    state = {
        "format": FORMAT,
        "hidden": list(policy.hidden),
        "heads": int(policy.heads),
        "x_mean": np.asarray(policy.scaler.mean),
        "x_std": np.asarray(policy.scaler.std),
        "params": jax.tree_util.tree_map(
            np.asarray, flax.serialization.to_state_dict(policy.params)
        ),
    }
    payload = flax.serialization.msgpack_serialize(state)
    return atomic_write(path, lambda f: f.write(payload))


def load(path: str | Path) -> MLPPolicy:
    """Read a policy written by :func:`save` (raises ``ValueError`` on a bad file)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no policy file at {path}")
    try:
        state = flax.serialization.msgpack_restore(path.read_bytes())
    except Exception as err:  # msgpack raises several types for corrupt data
        raise ValueError(f"{path} is not a levjax policy file ({type(err).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ValueError(f"{path} is not a levjax policy file (format {FORMAT} expected)")
    try:
        hidden = tuple(int(h) for h in state["hidden"])
        heads = int(state.get("heads", 1))  # files written before 0.2 hold one head
        if heads not in (1, 2):
            raise ValueError(f"heads must be 1 or 2, got {heads}")
        params = jax.tree_util.tree_map(jnp.asarray, dict(state["params"]))
        mean, std = jnp.asarray(state["x_mean"]), jnp.asarray(state["x_std"])
        _check_network(params, mean, std, hidden, heads)
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path} is a damaged levjax policy file: {err}") from None
    return MLPPolicy(params, Standardizer(mean, std), hidden, heads)


def _check_network(params, mean, std, hidden, heads) -> None:
    """A ``ValueError`` unless ``params`` are the layers of an :class:`MLP` with widths
    ``hidden`` on ``mean``'s ``d`` inputs (any leading stack axes shared by every array),
    every array finite floating point, ``std > 0`` and ``heads`` (1 or 2) dividing the
    outputs."""
    mean, std = np.asarray(mean), np.asarray(std)
    if mean.ndim < 1 or mean.shape != std.shape:
        raise ValueError(
            f"x_mean and x_std must share a shape (..., d), got {mean.shape} and {std.shape}"
        )
    lead, width = mean.shape[:-1], mean.shape[-1]
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)):
        raise ValueError("x_mean and x_std must be finite, x_std > 0")
    if not isinstance(params, dict) or len(params) != len(hidden) + 1:
        raise ValueError(f"inconsistent layers: {len(hidden)} hidden widths need {len(hidden) + 1}")
    for i in range(len(hidden) + 1):
        layer = params[f"Dense_{i}"]
        if not isinstance(layer, dict) or set(layer) != {"kernel", "bias"}:
            raise ValueError(f"inconsistent layers: Dense_{i} must hold a kernel and a bias")
        k, b = np.asarray(layer["kernel"]), np.asarray(layer["bias"])
        out = hidden[i] if i < len(hidden) else (k.shape[-1] if k.ndim else -1)
        if k.shape != lead + (width, out) or b.shape != lead + (out,):
            raise ValueError(
                f"inconsistent layers: Dense_{i} has kernel {k.shape} and bias {b.shape}, "
                f"expected {lead + (width, out)} and {lead + (out,)}"
            )
        if k.dtype.kind != "f" or b.dtype.kind != "f":
            raise ValueError(f"Dense_{i} must hold floating-point arrays, got {k.dtype}")
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(b))):
            raise ValueError(f"Dense_{i} holds NaN or inf parameters")
        width = out
    if heads not in (1, 2) or width < 1 or width % heads:
        raise ValueError(f"heads ({heads}) must be 1 or 2 and divide the {width} outputs")
