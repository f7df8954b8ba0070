"""The policy functions and pytree classes a policy file may name."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

__all__ = ["fn_name", "known_fns", "known_types", "register_policy_fn", "register_type"]


# The built-in policy functions and pytree types are the registered learners' own
# (levjax.baselines.LEARNERS: each Learner names its apply function and types), looked
# up on first use so that this module imports no learner; register_policy_fn and
# register_type add others.
def learner_fns() -> dict:
    from levjax import baselines

    return {spec.apply.__name__: spec.apply for spec in baselines.LEARNERS.values()}


def learner_types() -> dict:
    from levjax import baselines

    return {t.__name__: t for spec in baselines.LEARNERS.values() for t in spec.types}


_CUSTOM_FNS: dict = {}
_CUSTOM_TYPES: dict = {}


def known_fns() -> dict:
    return {**learner_fns(), **_CUSTOM_FNS}


def known_types() -> dict:
    return {**learner_types(), **_CUSTOM_TYPES}


def register_policy_fn(name: str, fn: Callable[..., Any]) -> None:
    """Make ``fn`` savable under ``name`` (a module-level pure function of
    ``(params, features)``; ``name``, a non-empty string, is what files record).
    Registering the same function twice is a no-op."""
    if not (isinstance(name, str) and name):
        raise ValueError(f"name must be a non-empty string, got {name!r:.60}")
    if not callable(fn):
        raise ValueError(f"fn must be callable, got {type(fn).__name__}")
    known = known_fns().get(name)
    if known is not None and known is not fn:
        raise ValueError(f"a different policy function is already registered as {name!r}")
    _CUSTOM_FNS[name] = fn


def register_type(cls) -> None:
    """Make instances of the ``flax.struct.dataclass`` ``cls`` savable inside ``params``."""
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise ValueError(f"cls must be a (flax.struct) dataclass class, got {cls!r}")
    known = known_types().get(cls.__name__)
    if known is not None and known is not cls:
        raise ValueError(f"a different class is already registered as {cls.__name__!r}")
    _CUSTOM_TYPES[cls.__name__] = cls


def fn_name(fn) -> str:
    for name, known in known_fns().items():
        if known is fn:
            return name
    raise ValueError(
        f"policy_fn {getattr(fn, '__name__', fn)!r} is not a registered policy function; "
        f"use one of {sorted(known_fns())} or register it with "
        "levjax.policies.register_policy_fn"
    )
