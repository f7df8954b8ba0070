"""Where the commands may write: never onto one of their own inputs, never over a file
the user did not name, and only where writing works (checked before any computation).

The rules (``levjax <command> --help`` states them):

* an output file (``--out`` of ``leverages`` and ``train``) may not be an input of the
  same command: not the same path, not a symbolic or hard link to it, not inside a
  Minari dataset folder being read;
* a file the command names itself (the histogram ``OUT.png`` of ``leverages``) is
  replaced only when it is the one an earlier run with the same ``--out`` wrote (its
  JSON records the figure's SHA-256);
* an output folder (``--out`` of ``demo``, ``reproduce``, ``sweep``, ``curve``) must be
  new, empty, or one levjax wrote before: it holds the marker file
  :data:`levjax.experiment.cache.MARKER` (written when levjax creates or first uses it)
  or, from a run before the marker existed, a results file of :data:`RESULTS_FILES` that
  records the levjax version that wrote it.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

from levjax.experiment.cache import MARKER

__all__ = [
    "check_output_file",
    "RESULTS_FILES",
    "check_output_folder",
    "file_digest",
    "may_replace_histogram",
    "minari_folder",
]


def _same(a: Path, b: Path) -> bool:
    """``a`` and ``b`` are one file: the same inode (links of either kind) or, where one
    does not exist yet, the same resolved path."""
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def _inside(path: Path, folder: Path) -> bool:
    p, f = path.resolve(), folder.resolve()
    return p == f or f in p.parents


def _writable_parent(path: Path, what: str) -> None:
    """A file can be created beside ``path``: its nearest existing parent is a folder in
    which a probe file can be made (``os.access`` is not enough: root passes it on
    read-only and pseudo file systems such as /proc and /sys)."""
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{what} {path} is not writable ({parent} is not a folder)")
    try:
        fd, probe = tempfile.mkstemp(dir=parent, prefix=".levjax-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        reason = err.strerror or type(err).__name__
        raise ValueError(f"{what} {path} is not writable ({parent}: {reason})") from None


def check_output_file(path: Path, what: str, inputs: dict[str, Path | None]) -> None:
    """``path`` may be written by a command reading ``inputs`` (``{option: path}``):
    none of them, not inside an input folder, not a folder or a special file, and in a
    folder where a file can be created. ``ValueError`` naming ``what`` otherwise."""
    for name, src in inputs.items():
        if src is None:
            continue
        if _same(path, src):
            raise ValueError(
                f"{what} {path} is the command's {name} ({src}): writing it would destroy "
                "the input; choose another file"
            )
        if src.is_dir() and _inside(path, src):
            raise ValueError(f"{what} {path} lies inside the {name} folder {src}; write elsewhere")
    if path.is_dir():
        raise ValueError(f"{what} {path} is a directory")
    if path.exists() and not path.is_file():
        raise ValueError(f"{what} {path} exists and is not a regular file")
    _writable_parent(path, what)


def check_output_folder(out: Path, what: str = "--out") -> None:
    """``out`` may receive a pipeline's results: it does not exist, is an empty folder,
    or was written by levjax (its marker file, or an earlier run's results file);
    nothing is created here: the pipeline creates the folder and the marker once its own
    arguments are checked."""
    if not out.exists():
        if out.is_symlink():
            raise ValueError(f"{what} {out} is a broken symbolic link")
        _writable_parent(out, what)
        return
    if not out.is_dir():
        raise ValueError(f"{what} {out} exists and is not a folder")
    if (out / MARKER).is_file() or _earlier_results(out):
        return
    try:
        entries = sorted(p.name for p in out.iterdir())
    except OSError as err:
        raise ValueError(f"{what} {out} cannot be read ({err.strerror})") from None
    if entries:
        shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
        raise ValueError(
            f"{what} {out} already holds files levjax did not write ({shown}); levjax "
            f"writes only into a new or empty folder, or one it wrote before (holding "
            f"{MARKER}): choose another {what}"
        )


#: the results files of the pipeline commands (each records ``versions.levjax``)
RESULTS_FILES = ("results.json", "summary.json", "sweep.json", "curve.json")


def _earlier_results(out: Path) -> bool:
    """``out`` holds the results of a levjax run from before the marker file: one of
    :data:`RESULTS_FILES` that parses and records the levjax version that wrote it."""
    for name in RESULTS_FILES:
        try:
            record = json.loads((out / name).read_text())
        except (OSError, ValueError, RecursionError):
            continue
        versions = record.get("versions") if isinstance(record, dict) else None
        if isinstance(versions, dict) and "levjax" in versions:
            return True
    return False


def minari_folder(source: str) -> Path | None:
    """The folder a ``minari:`` source reads: the folder given, or the local dataset's
    folder of an id (``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``)."""
    if not source.strip():
        return None
    path = Path(source)
    if path.is_dir():
        return path
    root = os.environ.get("MINARI_DATASETS_PATH")
    try:
        base = Path(root) if root else Path.home() / ".minari" / "datasets"
    except RuntimeError:  # no home folder
        return None
    return base / source


def file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def may_replace_histogram(out: Path, png: Path) -> bool:
    """Whether ``png`` (the histogram beside ``out``) may be written: it does not exist,
    or the JSON at ``out`` records it as the figure an earlier run wrote (same name,
    same SHA-256)."""
    if not png.exists():
        return True
    try:
        record = json.loads(out.read_text())
        figure = record.get("histogram") if isinstance(record, dict) else None
        return (
            isinstance(figure, dict)
            and figure.get("file") == png.name
            and figure.get("sha256") == file_digest(png)
        )
    except (OSError, ValueError, RecursionError):
        return False
