"""The stage cache: files named by a hash of exactly what they depend on, written
atomically, loaded without pickle."""

from __future__ import annotations

import hashlib
import json
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from jax.typing import ArrayLike

import numpy as np

from levjax._io import atomic_write, write_json

__all__ = ["MARKER", "Cache", "CacheError", "check_output_dir", "damaged_message", "digest"]

#: The file that marks a folder as a levjax output folder (written by
#: :func:`check_output_dir`): the ``levjax`` pipeline commands write only into a new or
#: empty folder or one holding it, so they never replace files levjax did not write.
MARKER = ".levjax-output"


class CacheError(RuntimeError):
    """A cache file exists but cannot be read."""


def digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


class Cache:
    """A folder of stage results, each file named ``<stage>-<key><suffix>``.

    ``key`` is a hash of exactly what the stage depends on; ``enabled=False`` makes
    every ``load`` miss (the files are still written). The stage functions of
    :mod:`levjax.experiment.stages` take one, so a user can run or reuse one stage.
    """

    def __init__(self, root: Path, enabled: bool = True):
        self.root, self.enabled = root, enabled
        root.mkdir(parents=True, exist_ok=True)
        self.hits: list[str] = []  # files read that an earlier run wrote
        self._written: set[str] = set()

    def path(self, stage: str, key: str, suffix: str) -> Path:
        return self.root / f"{stage}-{key}{suffix}"

    def load(self, stage: str, key: str, suffix: str, loader: Callable[[Path], Any]) -> Any:
        """``loader(path)`` of a cached file, or None when absent (or the cache is off);
        any failure to read it is a :class:`CacheError`."""
        path = self.path(stage, key, suffix)
        if not (self.enabled and path.exists()):
            return None
        try:
            out = loader(path)
        except Exception as err:
            raise CacheError(damaged_message(path, err)) from None
        if path.name not in self._written:
            self.hits.append(path.name)
        return out

    def load_npz(self, stage: str, key: str) -> dict[str, np.ndarray] | None:
        return self.load(stage, key, ".npz", _read_npz)

    def save_npz(self, stage: str, key: str, **arrays: ArrayLike) -> None:
        self._written.add(self.path(stage, key, ".npz").name)
        atomic_write(self.path(stage, key, ".npz"), lambda f: np.savez(f, **arrays))

    def load_json(self, stage: str, key: str) -> Any:
        return self.load(stage, key, ".json", lambda p: json.loads(p.read_text()))

    def save_json(self, stage: str, key: str, obj: Any) -> None:
        self._written.add(self.path(stage, key, ".json").name)
        write_json(self.path(stage, key, ".json"), obj, indent=None)


def _read_npz(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def damaged_message(path: str | Path, err: BaseException) -> str:
    return (
        f"cache file {path} is damaged ({type(err).__name__}); delete it "
        "(or the whole cache folder) or re-run with --fresh"
    )


def check_output_dir(
    out: str | Path, what: str = "output directory", *, marker: bool = True
) -> Path:
    """Create ``out`` if needed and make sure it is writable (``OSError`` otherwise,
    naming it as ``what``); with ``marker``, mark it as levjax's output folder
    (:data:`MARKER`)."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".probe"):
            pass
        if marker and not (out / MARKER).is_file():
            note = "levjax writes its results into this folder (levjax demo, reproduce, ...)\n"
            atomic_write(out / MARKER, lambda f: f.write(note.encode()))
    except OSError as err:
        raise OSError(f"{what} {out} is not writable: {err.strerror or err}") from None
    return out
