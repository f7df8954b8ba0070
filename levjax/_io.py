"""Atomic file writes shared by everything that saves: a temporary file in the target's
folder, then a rename, so an existing file is never left half-written or lost."""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

__all__ = ["atomic_write", "dumps_json", "progress", "write_json"]


def progress(iterable=None, *, total=None, desc="", enabled=True, **kwargs):
    """A tqdm bar when ``enabled`` and tqdm (the ``progress`` extra) is installed;
    otherwise ``iterable`` itself (or None when there is no iterable to wrap)."""
    if enabled:
        try:
            from tqdm.auto import tqdm
        except ImportError:
            pass
        else:
            return tqdm(iterable, total=total, desc=desc, leave=False, **kwargs)
    return iterable


def atomic_write(path, write: Callable[[BinaryIO], object]) -> Path:
    """Call ``write(f)`` on a temporary binary file next to ``path``, then rename it onto
    ``path``; on any failure the temporary file is removed and ``path`` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would hide results from others
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def dumps_json(obj, **kwargs) -> str:
    """Strict JSON text of ``obj`` (RFC 8259: no ``NaN`` or ``Infinity``, which Python's
    ``json`` writes by default and most other readers refuse); a ``ValueError`` naming
    the first non-finite value's place when there is one."""
    try:
        return json.dumps(obj, allow_nan=False, **kwargs)
    except ValueError:
        raise ValueError(
            f"cannot write strict JSON: {_non_finite_path(obj)} is not finite"
        ) from None


def write_json(path, obj, *, indent: int | None = 1) -> Path:
    """``obj`` as strict JSON (:func:`dumps_json`) written atomically to ``path``; nothing
    is written when it cannot be encoded."""
    text = dumps_json(obj, indent=indent).encode()
    return atomic_write(path, lambda f: f.write(text))


def _non_finite_path(obj, where: str = "the value") -> str:
    if isinstance(obj, float) and not math.isfinite(obj):
        return f"{where} ({obj})"
    items = (
        obj.items()
        if isinstance(obj, dict)
        else enumerate(obj)
        if isinstance(obj, (list, tuple))
        else ()
    )
    for k, v in items:
        found = _non_finite_path(v, f"{where}[{k!r}]")
        if found:
            return found
    return ""
