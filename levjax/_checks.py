"""Input validation shared by the public functions.

Every check on *shapes* runs always (shapes are static under ``jit``/``vmap``). Checks on
*values* (NaN/inf, ranges, positivity) run only when the array is concrete, i.e. when the
public function is called eagerly; inside a user's ``jit`` the numerical guards documented
on each function (flags, ``-inf``) take over, so that no check ever forces a device sync
under tracing or raises a ``ConcretizationTypeError``.
"""

from __future__ import annotations

import operator
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "as_array",
    "check_count",
    "check_finite",
    "check_float_dtype",
    "check_key",
    "check_leverage",
    "check_positive",
    "check_real",
    "check_same_length",
    "check_values",
    "check_widths",
    "float_dtype",
    "is_concrete",
    "stack_size",
    "training_data",
    "training_xy",
    "TrainingData",
]


def is_concrete(*xs) -> bool:
    """True when none of ``xs`` (arrays or pytrees of arrays) is a JAX tracer."""
    leaves = jax.tree_util.tree_leaves(xs)
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)


def stack_size(what: str, tree) -> int:
    """``K``, the leading axis every leaf of the stacked pytree ``tree`` shares (one entry
    per member); ``ValueError`` starting with ``what`` if there is none."""
    sizes = {int(np.shape(a)[0]) if np.ndim(a) else -1 for a in jax.tree_util.tree_leaves(tree)}
    if len(sizes) != 1 or -1 in sizes or 0 in sizes:
        raise ValueError(
            f"{what}: every leaf needs the same leading axis K >= 1 (one entry per member), "
            f"got leading sizes {sorted(sizes)}"
        )
    return sizes.pop()


def float_dtype(*xs):
    """The floating dtype the inputs promote to (float32 unless a float64 input asks for it)."""
    dtypes = []
    for x in xs:
        if x is None:
            continue
        dt = jnp.result_type(x)
        dtypes.append(dt if jnp.issubdtype(dt, jnp.floating) else jnp.float32)
    if not dtypes:
        return jnp.dtype(jnp.float32)
    dt = jnp.result_type(*dtypes)
    return dt if jnp.issubdtype(dt, jnp.floating) else jnp.dtype(jnp.float32)


def as_array(name: str, x, ndim: tuple[int, ...], dtype=None):
    """Convert ``x`` to a JAX array with one of the allowed ranks, or raise naming ``name``.

    Refused: None, what NumPy cannot make a numeric array of (strings, ragged lists,
    Python ints beyond int64), complex numbers, and finite values that the conversion
    to JAX's dtype (float32 unless x64 is on) or to ``dtype`` would turn into inf.
    """
    if x is None:
        raise ValueError(f"{name} must be an array, got None")
    src = None
    try:
        if isinstance(x, jax.Array):
            arr = x
        elif not is_concrete(x):  # e.g. a list of traced values: JAX stacks them
            arr = jnp.asarray(x)
        else:
            src = np.asarray(x)
            if src.dtype.kind not in "biuf":
                raise TypeError(f"dtype {src.dtype} is not a real number type")
            with np.errstate(over="ignore"):  # an overflow is reported below, by name
                arr = jnp.asarray(src)
    except (TypeError, ValueError, OverflowError) as err:
        raise ValueError(f"{name} must be an array of real numbers: {err}") from None
    if jnp.issubdtype(arr.dtype, jnp.complexfloating):
        raise ValueError(f"{name} must hold real numbers, got dtype {arr.dtype}")
    if arr.ndim not in ndim:
        allowed = " or ".join(str(d) for d in ndim)
        raise ValueError(f"{name} must have {allowed} dimensions, got shape {tuple(arr.shape)}")
    if dtype is not None:
        arr = arr.astype(dtype)
    _check_overflow(name, x if src is None else src, arr)
    return arr


def _check_overflow(name: str, src, arr) -> None:
    """Raise if a concrete conversion ``src -> arr`` turned finite values into inf (values
    beyond the range of a narrower floating dtype), so that this is not reported later as
    "NaN or inf" the caller never passed."""
    if not (is_concrete(src, arr) and jnp.issubdtype(arr.dtype, jnp.floating)):
        return
    src_dtype = np.dtype(getattr(src, "dtype", np.float64))
    if src_dtype.kind != "f" or src_dtype.itemsize <= np.dtype(arr.dtype).itemsize:
        return
    s = np.asarray(src)
    lost = np.isfinite(s) & ~np.isfinite(np.asarray(arr))
    if np.any(lost):
        big = float(np.max(np.abs(s[lost])))
        raise ValueError(
            f"{name} has values too large for {np.dtype(arr.dtype).name} (largest "
            f"magnitude {big:.3g}, the dtype's limit {float(jnp.finfo(arr.dtype).max):.3g}): "
            "rescale it or enable float64 (jax.config.update('jax_enable_x64', True))"
        )


def check_finite(name: str, x) -> None:
    """Raise if a concrete ``x`` holds NaN or inf."""
    if is_concrete(x) and not bool(np.all(np.isfinite(np.asarray(x)))):
        raise ValueError(f"{name} contains NaN or inf values")


def check_leverage(name: str, gamma) -> None:
    """Raise if a concrete leverage array has values outside [-1, 1] (or NaN)."""
    if not is_concrete(gamma):
        return
    g = np.asarray(gamma)
    if not np.all(np.isfinite(g)):
        raise ValueError(f"{name} contains NaN or inf values")
    if g.size and (g.min() < -1.0 or g.max() > 1.0):
        raise ValueError(
            f"{name} must lie in [-1, 1], got values in [{g.min():.4g}, {g.max():.4g}]"
        )


def check_positive(name: str, x) -> None:
    """Raise if a concrete ``x`` has a non-positive (or non-finite) entry."""
    if not is_concrete(x):
        return
    v = np.asarray(x)
    if not np.all(np.isfinite(v)) or not np.all(v > 0):
        raise ValueError(f"{name} must be positive and finite, got {v.tolist()}")


def check_same_length(**arrays) -> None:
    """Raise if the leading dimensions of the named arrays differ."""
    lengths = {k: int(v.shape[0]) for k, v in arrays.items() if v is not None}
    if len(set(lengths.values())) > 1:
        desc = ", ".join(f"{k} has {n}" for k, n in lengths.items())
        raise ValueError(f"inputs must have the same number of points (leading axes): {desc}")


class TrainingData(NamedTuple):
    """Validated learner inputs (see :func:`training_data`)."""

    x: jax.Array
    y: jax.Array | None
    gamma: jax.Array | None
    vector_output: bool


def training_data(x, y=None, gamma=None, *, lead: int = 0, vectors: bool = False):
    """The one validation of a learner's inputs: every learner, GP and leverage function
    calls it.

    ``x`` ``(*L, n, d)``, ``y`` ``(*L, n, p)`` (optional) and leverages ``gamma``
    ``(*L, n)`` (optional), with ``lead`` leading batch axes ``L`` (e.g. partitions).
    With ``vectors=True`` a 1-d ``x`` or ``y`` per batch entry is a single column
    (``vector_output`` then says whether ``y`` was one). The leading axes and ``n`` must
    agree, ``n >= 1``, values finite, leverages in ``[-1, 1]``. ``x`` and ``y`` are
    converted to the floating dtype they promote to and ``gamma`` to the same; absent
    ones stay None.
    """
    ranks = (lead + 1, lead + 2) if vectors else (lead + 2,)
    x = as_array("x", x, ranks)
    if x.ndim == lead + 1:
        x = x[..., None]
    vector_output = False
    if y is not None:
        y = as_array("y", y, ranks)
        vector_output = y.ndim == lead + 1
        if vector_output:
            y = y[..., None]
    if gamma is not None:
        gamma = as_array("gamma", gamma, (lead + 1,))
    named = {k: v for k, v in (("x", x), ("y", y), ("gamma", gamma)) if v is not None}
    shapes = {k: tuple(v.shape[: lead + 1]) for k, v in named.items()}
    if len(set(shapes.values())) > 1:
        desc = ", ".join(f"{k} {tuple(v.shape)}" for k, v in named.items())
        if lead:
            raise ValueError(f"x and y must agree in their leading axes, got {desc}")
        raise ValueError(f"inputs must have the same number of points (leading axes): {desc}")
    if x.shape[lead] == 0:
        raise ValueError("x must hold at least one point, got 0")
    for k, v in (("x", x), ("y", y)):
        if v is not None and v.shape[-1] == 0:
            raise ValueError(f"{k} must have at least one column, got shape {tuple(v.shape)}")
    if lead and x.shape[0] == 0:
        raise ValueError(f"x must hold at least one partition, got shape {tuple(x.shape)}")
    dtype = float_dtype(x, y)
    x = x.astype(dtype)
    check_finite("x", x)
    if y is not None:
        y = y.astype(dtype)
        check_finite("y", y)
    if gamma is not None:
        gamma = gamma.astype(dtype)
        check_leverage("gamma", gamma)
    return TrainingData(x, y, gamma, vector_output)


def training_xy(x, y, *, lead: int = 0):
    """``x``, ``y`` of a grouped problem validated and converted: :func:`training_data`
    with ``vectors=True`` (a 1-d ``x`` or ``y`` is one column), without leverages."""
    x, y, _, _ = training_data(x, y, lead=lead, vectors=True)
    return x, y


def check_count(name: str, value, minimum: int = 1, maximum: int | None = None) -> int:
    """``value`` as a Python int: an integer (Python, NumPy, or a 0-d integer array) that
    is at least ``minimum`` (and at most ``maximum``, when given). A bool, a float (even
    ``3.0``), a string or a value out of range is a ``ValueError`` naming ``name``."""
    bad = isinstance(value, (bool, np.bool_)) or np.dtype(getattr(value, "dtype", int)).kind == "b"
    try:
        n = None if bad else operator.index(value)
    except TypeError:
        n = None
    if n is None or n < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r:.80}")
    if maximum is not None and n > maximum:
        raise ValueError(f"{name} must be at most {maximum:,}, got {n:,}")
    return n


def _range_text(lo, hi, lo_open, hi_open) -> str:
    parts = []
    if lo is not None:
        parts.append(f"{'>' if lo_open else '>='} {lo:g}")
    if hi is not None:
        parts.append(f"{'<' if hi_open else '<='} {hi:g}")
    return " and ".join(parts)


def check_values(
    name: str, x, lo=None, hi=None, *, lo_open: bool = False, hi_open: bool = False
) -> None:
    """Raise unless a concrete ``x`` (a number or an array of any shape) holds real
    numbers (not bools, strings or complex), all finite and inside the range (``lo`` /
    ``hi``, open or closed; None: unbounded). A traced ``x`` is not checked."""
    if not is_concrete(x):
        return
    want = " ".join(w for w in ("a finite number", _range_text(lo, hi, lo_open, hi_open)) if w)
    try:
        v = np.asarray(x)
    except (TypeError, ValueError):
        v = np.asarray(None, dtype=object)
    if v.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be {want}, got {x!r:.80}")
    v = v.astype(np.float64)
    ok = np.isfinite(v)
    if lo is not None:
        ok &= (v > lo) if lo_open else (v >= lo)
    if hi is not None:
        ok &= (v < hi) if hi_open else (v <= hi)
    if not np.all(ok):
        shown = v.tolist() if v.size <= 8 else f"{v[~ok].tolist()[:4]}... among {v.size} values"
        raise ValueError(f"{name} must be {want}, got {shown}")


def check_real(name: str, value, lo=None, hi=None, **bounds) -> Any:
    """:func:`check_values` for one number; ``float(value)`` (a traced one comes back as
    it is)."""
    if not is_concrete(value):
        return value
    if np.ndim(value) != 0:
        raise ValueError(f"{name} must be a single number, got shape {np.shape(value)}")
    check_values(name, value, lo, hi, **bounds)
    return float(value)


def check_key(name: str, key, *, batch: bool = False):
    """A PRNG key (``batch=False``) or a non-empty batch of them (leading axis ``S >= 1``)
    as a JAX array: a typed key (``jax.random.key``) or raw ``uint32`` key data
    (``jax.random.PRNGKey``); anything else is a ``ValueError`` naming ``name``."""
    try:
        k = key if isinstance(key, jax.Array) else jnp.asarray(key)
    except TypeError:
        raise ValueError(f"{name} must be a PRNG key, got {type(key).__name__}") from None
    typed = jnp.issubdtype(k.dtype, jax.dtypes.prng_key)
    raw = tuple(jax.random.key_data(jax.random.key(0)).shape)
    one = () if typed else raw
    what = "a batch of PRNG keys" if batch else "a PRNG key"
    ok = typed or k.dtype == jnp.uint32
    if batch:
        ok = ok and k.ndim == len(one) + 1 and tuple(k.shape[1:]) == one
    else:
        ok = ok and tuple(k.shape) == one
    if not ok:
        shape = "(S" + "".join(f", {d}" for d in one) + ("" if one else ",") + ")" if batch else one
        raise ValueError(
            f"{name} must be {what} (jax.random.PRNGKey: uint32 of shape {shape}, or "
            f"jax.random.key), got {k.dtype} of shape {tuple(k.shape)}"
        )
    if batch and k.shape[0] == 0:
        raise ValueError(f"{name} must hold at least one key, got an empty batch {k.shape}")
    return k


def check_widths(name: str, widths) -> tuple[int, ...]:
    """A non-empty sequence of layer widths, each an integer >= 1, as a tuple of ints."""
    if isinstance(widths, (str, bytes)) or not hasattr(widths, "__iter__"):
        raise ValueError(
            f"{name} must be a non-empty sequence of positive widths, got {widths!r:.80}"
        )
    out = tuple(check_count(f"{name}[{i}]", w) for i, w in enumerate(widths))
    if not out:
        raise ValueError(f"{name} must be a non-empty sequence of positive widths, got {widths!r}")
    return out


def check_float_dtype(name: str, dtype, allowed=("float32", "float64")):
    """``jnp.dtype(dtype)`` if it is one of ``allowed`` (the floating dtypes a learner
    computes in), else a ``ValueError`` naming ``name``."""
    try:
        dt = jnp.dtype(dtype)
    except TypeError:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {dtype!r:.60}") from None
    if dt.name not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {dt.name}")
    return dt
