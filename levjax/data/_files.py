"""Demonstration files: the simulator's own (``save``/``load``) and a user's tables
(``load_table``: ``.npz`` or ``.csv``). No pickle anywhere."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import NamedTuple

import numpy as np

from levjax._io import atomic_write
from levjax.data._types import BUILTIN_NAMES, Demonstrations

__all__ = ["SCHEMA_VERSION", "Table", "load", "load_table", "save"]

#: Version 2 added ``mode_names``; version 1 files (built-in modes only) still load.
SCHEMA_VERSION = 2

_FIELDS = {"x": np.floating, "y": np.floating, "demonstrator": np.integer, "mode": np.integer}


def save(path: str | Path, demos: Demonstrations) -> Path:
    """Write ``demos`` to ``path`` atomically: a temporary file in the same folder, then
    a rename, so an existing file is never left half-written. ``path`` must end in
    ``.npz`` (a ``ValueError`` otherwise: another suffix is never swapped for it, which
    would write a file not named), and ``demos`` must pass :func:`load`'s checks (finite
    ``x`` and ``y``, consistent shapes and mode ids): a ``ValueError`` otherwise, and
    nothing written."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path must end in .npz, got {path.name!r}")
    arrays = {k: np.asarray(getattr(demos, k)) for k in _FIELDS}
    names = np.asarray(demos.mode_names, dtype=np.str_)
    _check_fields(f"demos (not saved to {path})", arrays | {"mode_names": names})
    return atomic_write(
        path,
        lambda f: np.savez(
            f,
            schema_version=np.int64(SCHEMA_VERSION),
            mode_names=names,
            **arrays,  # type: ignore[arg-type]  # numpy's stub: **kwds could be allow_pickle
        ),
    )


def load(path: str | Path) -> Demonstrations:
    """Read a file written by :func:`save` (no pickle); clear errors for bad files.

    The arrays come back as NumPy arrays with the dtypes they were saved in (float64
    stays float64 whether or not JAX's x64 mode is on; convert them yourself).
    """
    path = Path(path)
    data = _read_npz(path, "a readable levjax demonstrations file")
    version = data.get("schema_version")
    if (
        version is None
        or version.shape != ()
        or version.dtype.kind not in "iu"
        or int(version) not in (1, SCHEMA_VERSION)
    ):
        shown = "missing" if version is None else f"{version.dtype}{version.shape} {version!r:.40}"
        raise ValueError(
            f"{path}: schema_version must be the integer 1 or {SCHEMA_VERSION}, got {shown}"
        )
    names = _check_fields(str(path), data)
    return Demonstrations(
        data["x"], data["y"], data["demonstrator"], data["mode"], mode_names=names
    )


def _check_fields(path: str, data: dict) -> tuple[str, ...]:
    """The checks :func:`load` makes of a file's arrays (and :func:`save` of what it is
    about to write, so that it never writes a file :func:`load` refuses); the mode
    names. Messages start with ``path``."""
    for name, kind in _FIELDS.items():
        if name not in data:
            raise ValueError(f"{path}: missing field {name!r}")
        if not np.issubdtype(data[name].dtype, kind):
            raise ValueError(f"{path}: field {name!r} has dtype {data[name].dtype}")
    x, y = data["x"], data["y"]
    lead = x.shape[:-1]
    if x.ndim < 2 or y.shape != lead + (2,):
        raise ValueError(f"{path}: y must have shape {lead + (2,)}, got {y.shape}")
    for name in ("demonstrator", "mode"):
        if data[name].shape != lead:
            raise ValueError(f"{path}: {name} must have shape {lead}, got {data[name].shape}")
    for name, a in (("x", x), ("y", y)):
        bad = ~np.isfinite(a)
        if np.any(bad):
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{path}: {name}{list(where)} is {a[where]} (NaN or inf)")
    if "mode_names" in data and (
        data["mode_names"].dtype.kind != "U" or data["mode_names"].ndim != 1
    ):
        raise ValueError(f"{path}: mode_names must be a 1-d array of strings")
    names = tuple(str(n) for n in data["mode_names"]) if "mode_names" in data else BUILTIN_NAMES
    if data["mode"].size and not 0 <= int(data["mode"].min()) <= int(data["mode"].max()) < len(
        names
    ):
        raise ValueError(f"{path}: mode ids outside the {len(names)} mode_names")
    return names


class Table(NamedTuple):
    """A user's demonstrations (:func:`load_table`).

    Attributes:
        x: ``(n, d)`` float64 inputs (``(P, n, d)`` for a pipeline's partitioned file).
        y: ``(n, p)`` float64 outputs (``(P, n, p)``).
        groups: ``(n,)`` int demonstrator index in ``[0, G)`` (``(P, n)``, local to each
            partition).
        labels: ``(G,)`` the demonstrator of each index, as written in the file (sorted;
            ``(P * G,)`` labels ``"p:d"`` for a partitioned file).
    """

    x: np.ndarray
    y: np.ndarray
    groups: np.ndarray
    labels: np.ndarray


def _read_npz(path: Path, what: str) -> dict:
    """Every array of an ``.npz`` file, without pickle; ``FileNotFoundError`` for a missing
    file, a one-line ``ValueError`` for anything else that is not such a file."""
    if not path.is_file():
        if path.exists():
            raise ValueError(f"{path}: not a file")
        raise FileNotFoundError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as err:  # zipfile, format and pickle refusals: not an .npz we read
        kind = "a pickle or not a NumPy file" if "pickle" in str(err) else type(err).__name__
        raise ValueError(f"{path}: not {what} (.npz archive; this is {kind})") from None


def _columns(path, names, prefix, what):
    """The columns ``prefix0, prefix1, ...`` of a CSV header, in order: at least one,
    numbered from 0 without gaps, none twice."""
    cols = [n for n in names if n.startswith(prefix) and _number(n[len(prefix) :]) is not None]
    twice = sorted({n for n in cols if cols.count(n) > 1})
    if twice:
        raise ValueError(f"{path}: column {twice[0]!r} appears more than once in the header")
    if not cols:
        raise ValueError(
            f"{path}: no {what} columns {prefix}0, {prefix}1, ... in the header "
            f"({', '.join(names)}), so no data for the {what}s"
        )
    cols.sort(key=lambda n: _number(n[len(prefix) :]))
    want = [f"{prefix}{i}" for i in range(len(cols))]
    if cols != want:
        gap = next(w for w, c in zip(want, cols, strict=True) if w != c)
        raise ValueError(
            f"{path}: {what} columns {prefix}0, {prefix}1, ... must be numbered from 0 "
            f"without gaps, got {', '.join(cols)} (no {gap})"
        )
    return cols


def _number(text: str) -> int | None:
    return int(text) if text.isascii() and text.isdecimal() else None


def _read_csv(path: Path):
    # utf-8-sig: a byte-order mark (as spreadsheets write it) is not part of the first
    # column's name; newline="": the csv module reads CRLF and LF line endings alike
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            rows = list(csv.reader(f))
    except (UnicodeDecodeError, csv.Error) as err:
        raise ValueError(f"{path}: not a readable UTF-8 CSV file ({err})") from None
    if not rows:
        raise ValueError(f"{path}: empty file")
    header = [h.strip() for h in rows[0]]
    if "demonstrator" not in header:
        raise ValueError(f"{path}: no 'demonstrator' column (header: {', '.join(header)})")
    if header.count("demonstrator") > 1:
        raise ValueError(f"{path}: column 'demonstrator' appears more than once in the header")
    xc, yc = _columns(path, header, "x", "input"), _columns(path, header, "y", "output")
    # the data rows and their line numbers (blank lines skipped)
    kept = [(i + 2, r) for i, r in enumerate(rows[1:]) if any(c.strip() for c in r)]
    lines, body = [n for n, _ in kept], [r for _, r in kept]
    bad = [n for n, r in zip(lines, body, strict=True) if len(r) != len(header)]
    if bad:
        raise ValueError(f"{path}: line {bad[0]} has a different number of fields than the header")
    idx = {h: i for i, h in enumerate(header)}

    def floats(cols):
        out = np.empty((len(body), len(cols)), np.float64)
        for i, r in enumerate(body):
            for j, c in enumerate(cols):
                try:
                    out[i, j] = float(r[idx[c]])
                except ValueError:
                    raise ValueError(
                        f"{path}: line {lines[i]}, column {c}: {r[idx[c]]!r:.40} is not a number"
                    ) from None
                if not np.isfinite(out[i, j]):
                    raise ValueError(
                        f"{path}: line {lines[i]}, column {c}: {r[idx[c]].strip()!r:.40} is "
                        "not finite (NaN or inf)"
                    )
        return out

    raw = [r[idx["demonstrator"]].strip() for r in body]
    blank = [n for n, v in zip(lines, raw, strict=True) if not v]
    if blank:
        raise ValueError(f"{path}: line {blank[0]} has no demonstrator id")
    x, y = floats(xc), floats(yc)
    return x, y, _parse_ids(path, raw, lines)


def _parse_ids(path, raw: list[str], lines: list[int]) -> np.ndarray:
    """CSV demonstrator ids: integers when every id is a number (``"2.0"`` is 2, as an
    integral float id is in an ``.npz``; then ``"1"`` and ``"01"`` would be one
    demonstrator: an error naming both; a number that is not an integer, NaN or inf is an
    error naming its line), strings otherwise."""
    numbers = []
    for v in raw:
        try:
            numbers.append(float(v))
        except ValueError:
            return np.array(raw)
    for n, f, s in zip(lines, numbers, raw, strict=True):
        if not (np.isfinite(f) and f == int(f)):
            raise ValueError(
                f"{path}: line {n}: demonstrator id {s!r} is a number but not an integer; "
                "ids are integers or names"
            )
    values = [
        int(s) if s.lstrip("+-").isdecimal() else int(f) for s, f in zip(raw, numbers, strict=True)
    ]
    spelled: dict[int, str] = {}
    for i, s in zip(values, raw, strict=True):
        if spelled.setdefault(i, s) != s:
            raise ValueError(
                f"{path}: demonstrator ids {spelled[i]!r} and {s!r} are the same number; "
                "write each demonstrator's id one way"
            )
    big = [s for v, s in zip(values, raw, strict=True) if not -(2**63) <= v < 2**63]
    if big:
        raise ValueError(f"{path}: demonstrator id {big[0]} is out of the 64-bit integer range")
    return np.array(values, np.int64)


def check_ids(where, demo: np.ndarray) -> np.ndarray:
    """Demonstrator ids as integers (``int64``) or strings: integers and booleans as
    they are, integral floats (``2.0``) as the integer, bytes decoded as UTF-8, strings
    stripped of surrounding blanks; NaN, inf, non-integral numbers (``0.5``), blank or
    undecodable strings, a mix of numbers and strings, and other dtypes are a
    ``ValueError`` starting with ``where``."""
    demo = np.asarray(demo)
    if demo.dtype == object:
        demo = _object_ids(where, demo)
    if demo.dtype.kind in "iu":
        if demo.dtype.kind == "u" and demo.size and int(demo.max()) >= 2**63:
            raise ValueError(
                f"{where}: demonstrator id {int(demo.max())} is out of the 64-bit range"
            )
        return demo.astype(np.int64)
    if demo.dtype.kind == "b":
        return demo.astype(np.int64)
    if demo.dtype.kind == "f":
        if not np.all(np.isfinite(demo)):
            raise ValueError(f"{where}: demonstrator holds NaN or inf ids")
        frac = demo != np.round(demo)
        if np.any(frac):
            raise ValueError(
                f"{where}: demonstrator ids must be integers or strings, got the number "
                f"{demo[frac].ravel()[0]!r} (of dtype {demo.dtype})"
            )
        if np.any(np.abs(demo) >= 2**63):
            raise ValueError(f"{where}: demonstrator ids beyond the 64-bit integer range")
        return demo.astype(np.int64)
    if demo.dtype.kind == "S":
        try:
            demo = np.array([v.decode("utf-8") for v in demo.ravel().tolist()]).reshape(demo.shape)
        except UnicodeDecodeError:
            raise ValueError(f"{where}: demonstrator holds ids that are not UTF-8 text") from None
    if demo.dtype.kind == "U":
        text = np.char.strip(demo.astype(np.str_))
        if np.any(text == ""):
            raise ValueError(
                f"{where}: demonstrator holds blank ids (row {int(np.argmax(text.ravel() == ''))})"
            )
        return text
    raise ValueError(
        f"{where}: demonstrator ids must be integers or strings, got dtype {demo.dtype}"
    )


def _object_ids(where, demo: np.ndarray) -> np.ndarray:
    """An object array of ids (Python values, as a Minari dataset's ``infos`` may hold)
    as a typed array: strings, bytes, integers or numbers, never a mix of them."""
    items = demo.ravel().tolist()
    if not items:
        return np.zeros(demo.shape, np.int64)
    if all(isinstance(v, (str, bytes)) for v in items):
        try:
            text = [v.decode("utf-8") if isinstance(v, bytes) else v for v in items]
        except UnicodeDecodeError:
            raise ValueError(f"{where}: demonstrator holds ids that are not UTF-8 text") from None
        return np.array(text, dtype=np.str_).reshape(demo.shape)
    if all(isinstance(v, (bool, int, np.integer, np.bool_)) for v in items):
        big = [v for v in items if not -(2**63) <= int(v) < 2**63]
        if big:
            raise ValueError(f"{where}: demonstrator id {big[0]} is out of the 64-bit range")
        return np.array([int(v) for v in items], np.int64).reshape(demo.shape)
    if all(isinstance(v, (bool, int, float, np.number, np.bool_)) for v in items):
        return np.array([float(v) for v in items], np.float64).reshape(demo.shape)
    kinds = sorted({type(v).__name__ for v in items})
    raise ValueError(
        f"{where}: demonstrator ids must be all integers or all strings, got {', '.join(kinds)}"
    )


def load_table(path: str | Path) -> Table:
    """Read a user's demonstrations for leverage estimation (``levjax leverages``).

    * ``.npz``: arrays ``x`` ``(n, d)``, ``y`` ``(n, p)`` (or ``(n,)``) and
      ``demonstrator`` ``(n,)`` (ints or strings);
    * ``.csv``: a header row with a ``demonstrator`` column, input columns ``x0, x1, …``
      and output columns ``y0, y1, …`` (any order; other columns are ignored);
    * a demonstrations file of :func:`save` with a partition axis (the pipeline's
      ``OUT/demonstrations/<features>.npz``): partitions are kept.

    Every error (missing column or array, wrong shape, a value that is not a number,
    NaN or inf, fewer than two demonstrators) is a one-line ``ValueError`` naming the
    file and what is wrong.

    Examples:
        >>> import pathlib, tempfile
        >>> from levjax import data
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "demos.csv"
        >>> _ = path.write_text("demonstrator,x0,y0\\nann,0.0,1.0\\nann,1.0,1.5\\nbob,0.5,0.2\\n")
        >>> table = data.load_table(path)
        >>> table.x.shape, table.y.shape, table.groups.tolist(), table.labels.tolist()
        ((3, 1), (3, 1), [0, 0, 1], ['ann', 'bob'])
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path}: a directory, not a demonstrations file (.npz or .csv)")
    if not path.is_file():
        raise ValueError(f"{path}: no such file" if not path.exists() else f"{path}: not a file")
    if path.suffix == ".csv":
        x, y, demo = _read_csv(path)
    elif path.suffix == ".npz":
        arrays = _read_npz(path, "a readable .npz file")
        missing = [k for k in ("x", "y", "demonstrator") if k not in arrays]
        if missing:
            raise ValueError(f"{path}: missing arrays {missing} (have {sorted(arrays)})")
        x, y, demo = arrays["x"], arrays["y"], arrays["demonstrator"]
        if "schema_version" in arrays and x.ndim == 3:
            return _partitioned(path, load(path))
        demo = check_ids(path, demo)
        if y.ndim == 1:
            y = y[:, None]
        for name, a in (("x", x), ("y", y)):
            if a.dtype.kind not in "biuf":
                raise ValueError(f"{path}: {name} must hold numbers, got dtype {a.dtype}")
            if a.ndim != 2:
                raise ValueError(f"{path}: {name} must be a 2-d array, got shape {a.shape}")
        x, y = x.astype(np.float64), y.astype(np.float64)
    else:
        raise ValueError(f"{path}: unknown file type {path.suffix!r}; use .npz or .csv")
    n = x.shape[0]
    if demo.shape != (n,) or y.shape[0] != n:
        raise ValueError(
            f"{path}: x, y and demonstrator must have the same number of rows, "
            f"got x {x.shape}, y {y.shape}, demonstrator {demo.shape}"
        )
    if n == 0 or x.shape[1] == 0 or y.shape[1] == 0:
        raise ValueError(f"{path}: no data (x {x.shape}, y {y.shape})")
    for name, a in (("x", x), ("y", y)):
        bad = ~np.isfinite(a)
        if np.any(bad):
            row, col = (int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{path}: {name}[{row}, {col}] is {a[row, col]} (NaN or inf)")
    labels, groups = np.unique(demo, return_inverse=True)
    groups = groups.reshape(n)
    if labels.size < 2:
        raise ValueError(f"{path}: leverages need at least two demonstrators, got {labels.size}")
    return Table(x, y, groups.astype(np.int32), labels)


def _partitioned(path, demos: Demonstrations) -> Table:
    """A pipeline's demonstrations file ``(P, n, ...)``: demonstrator ``d`` of partition
    ``p`` is labelled ``"p:d"``; the partition axis stays (one ascent per partition)."""
    g = np.asarray(demos.demonstrator)
    P, G = g.shape[0], int(g.max()) + 1
    if G < 2:
        raise ValueError(f"{path}: leverages need at least two demonstrators, got {G}")
    labels = np.array([f"{p}:{d}" for p in range(P) for d in range(G)])
    x, y = np.asarray(demos.x, np.float64), np.asarray(demos.y, np.float64)
    return Table(x, y, g.astype(np.int32), labels)
