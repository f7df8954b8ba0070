"""What the pipeline measures beyond the scores: how well leverages recover the modes."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from levjax import data, sim

if TYPE_CHECKING:
    from jax.typing import ArrayLike

__all__ = ["leverage_summary"]


def leverage_summary(
    gamma: ArrayLike, modes: ArrayLike, mode_names: Sequence[str] | None = None
) -> dict:
    """Per-mode leverage statistics and how well thresholds recover the modes.

    ``gamma``, ``modes``: ``(P, D)``; ``mode_names`` the name of every mode id (default
    the built-in three; user-defined demonstrator types follow them, see
    :class:`levjax.data.Demonstrator`). Every mode present gets its statistics. A
    built-in demonstrator is classified *safe* if ``γ > 0.75``, *inexperienced* if
    ``0.25 < γ <= 0.75`` and *aggressive* otherwise (the midpoints between the paper's
    1, 0.5 and 0); ``mode_recovered`` is the fraction of built-in demonstrators so
    classified correctly (a user-defined type has no expected leverage), and
    ``good_vs_bad`` the fraction of all demonstrators classified correctly as safe / not
    safe at ``γ > 0.75``.
    """
    gamma, modes = np.asarray(gamma, np.float64), np.asarray(modes)
    names = tuple(data.BUILTIN_NAMES if mode_names is None else mode_names)
    if modes.size and (modes.min() < 0 or modes.max() >= len(names)):
        raise ValueError(f"modes must be ids into mode_names {names}, got {np.unique(modes)}")
    per_mode = {}
    for m, name in enumerate(names):
        g = gamma[modes == m]
        if g.size:
            per_mode[name] = {
                "mean": float(g.mean()),
                "std": float(g.std()),
                "min": float(g.min()),
                "max": float(g.max()),
                "count": int(g.size),
            }
    pred = np.where(gamma > 0.75, 0, np.where(gamma > 0.25, 1, 2))
    builtin = modes < len(data.BUILTIN_NAMES)
    return {
        "per_mode": per_mode,
        "mode_recovered": float(np.mean(pred[builtin] == modes[builtin]))
        if builtin.any()
        else None,
        "good_vs_bad": float(np.mean((gamma > 0.75) == (modes == sim.SAFE))),
    }
