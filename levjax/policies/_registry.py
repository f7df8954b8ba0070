"""The policy functions and pytree classes a policy file may name: read from the one
registry, :mod:`levjax.baselines` (each learner's own, and those registered with
:func:`register_policy_fn` / :func:`register_type`), looked up on first use so that this
module imports no learner."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["fn_name", "known_fns", "known_types", "register_policy_fn", "register_type"]


def known_fns() -> dict:
    from levjax import baselines

    return baselines.policy_fns()


def known_types() -> dict:
    from levjax import baselines

    return baselines.policy_types()


def register_policy_fn(name: str, fn: Callable[..., Any]) -> None:
    """Make ``fn`` savable under ``name``: :func:`levjax.baselines.register_policy_fn`."""
    from levjax import baselines

    baselines.register_policy_fn(name, fn)


def register_type(cls) -> None:
    """Make ``cls`` savable inside ``params``: :func:`levjax.baselines.register_type`."""
    from levjax import baselines

    baselines.register_type(cls)


def fn_name(fn) -> str:
    for name, known in known_fns().items():
        if known is fn:
            return name
    raise ValueError(
        f"policy_fn {getattr(fn, '__name__', fn)!r} is not a registered policy function; "
        f"use one of {sorted(known_fns())} or register it with "
        "levjax.policies.register_policy_fn"
    )
