"""Read-only views of a registry: a mapping from every registered name to something read
off its record, always current (a record registered later shows up)."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import Any

__all__ = ["RegistryView"]


class RegistryView(Mapping):
    """``registry``'s names mapped to ``read(record)`` (read-only, never a copy)."""

    def __init__(self, registry: Mapping[str, Any], read: Callable[[Any], Any]):
        self._registry = registry
        self._read = read

    def __getitem__(self, name: str) -> Any:
        return self._read(self._registry[name])

    def __iter__(self) -> Iterator[str]:
        return iter(self._registry)

    def __len__(self) -> int:
        return len(self._registry)

    def __repr__(self) -> str:
        return repr(dict(self))
