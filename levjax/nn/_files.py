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
    once the new one is complete."""
    if not isinstance(policy, MLPPolicy):
        raise ValueError(f"policy must be an MLPPolicy, got {type(policy).__name__}")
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
        expected = len(hidden) + 1
        if len(params) != expected or mean.shape != std.shape:
            raise ValueError("inconsistent layers")
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path} is a damaged levjax policy file: {err}") from None
    return MLPPolicy(params, Standardizer(mean, std), hidden, heads)
