r"""A lidar with highway-env's conventions (``LidarObservation``), vectorised.

:func:`lidar_scan` is highway-env's ``LidarObservation.trace`` (highway-env 1.12) written
over arrays: ``cells`` angular sectors of ``2π / cells`` around the observer, cell ``k``
centred on the direction at angle ``k · 2π / cells`` from the frame's ``x`` axis
(counter-clockwise in ``(x, y)``); each cell holds the distance along its ray to the
nearest obstacle box and that obstacle's velocity relative to the observer projected on
the ray; a cell with nothing within ``max_range`` holds ``(max_range, max_range)``; with
``normalize`` both channels are divided by ``max_range`` (so an empty cell is
``(1, 1)``). It keeps highway-env's own rules exactly, so that the same scene gives the
same numbers: an obstacle whose centre lies beyond ``max_range`` is not seen at all; the
cell of an obstacle's centre also gets the estimate ``centre distance - width / 2``; the
rays tried for an obstacle are the cells between the angles of its corners; and of equal
distances the later obstacle wins.

In levjax's simulator (the ``"lidar"`` and ``"front_lidar"`` feature sets) the frame is
the road's: ``x`` along the lane direction, ``y`` to the *right* of it (highway-env's
``y``, which points to the right of the travel direction), at the ego's station; cars are
boxes aligned with the road, static, and the road's edges are walls the rays also hit
(``edges``; highway-env's lidar does not see its road's edges). On a straight road this is
a physical lidar; on a curve the rays are straight in arc length and lateral offset, so
they bend with the road.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax.numpy as jnp

from levjax import _checks

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__ = ["CELLS", "MAX_RANGE", "lidar_scan"]

#: highway-env's defaults: 16 cells, 60 m
CELLS, MAX_RANGE = 16, 60.0


def _interval_distance(min_a, max_a, min_b, max_b):
    """highway-env's ``utils.interval_distance`` (negative where the intervals overlap)."""
    return jnp.where(min_a < min_b, min_b - max_a, min_a - max_b)


def _ray_box(origin, ray, corners):
    """highway-env's ``utils.distance_to_rect``: the distance from ``origin`` along the
    segment ``ray`` ``(..., 2)`` (origin to its end) to the box ``corners`` ``(..., 4, 2)``
    (``inf`` where it misses)."""
    a, b, d = corners[..., 0, :], corners[..., 1, :], corners[..., 3, :]
    u = (b - a) / jnp.linalg.norm(b - a, axis=-1, keepdims=True)
    v = (d - a) / jnp.linalg.norm(d - a, axis=-1, keepdims=True)
    rqu = jnp.sum(ray * u, -1)
    rqv = jnp.sum(ray * v, -1)
    i1 = (jnp.sum((a - origin) * u, -1) / rqu, jnp.sum((b - origin) * u, -1) / rqu)
    i2 = (jnp.sum((a - origin) * v, -1) / rqv, jnp.sum((d - origin) * v, -1) / rqv)
    lo1, hi1 = jnp.where(rqu >= 0, i1[0], i1[1]), jnp.where(rqu >= 0, i1[1], i1[0])
    lo2, hi2 = jnp.where(rqv >= 0, i2[0], i2[1]), jnp.where(rqv >= 0, i2[1], i2[0])
    hit = (
        (_interval_distance(lo1, hi1, lo2, hi2) <= 0)
        & (_interval_distance(0.0, 1.0, lo1, hi1) <= 0)
        & (_interval_distance(0.0, 1.0, lo2, hi2) <= 0)
    )
    return jnp.where(hit, jnp.maximum(lo1, lo2) * jnp.linalg.norm(ray, axis=-1), jnp.inf)


def lidar_scan(
    origin: ArrayLike,
    velocity: ArrayLike,
    centres: ArrayLike,
    headings: ArrayLike,
    lengths: ArrayLike,
    widths: ArrayLike,
    velocities: ArrayLike,
    valid: ArrayLike,
    *,
    edges: ArrayLike | None = None,
    cells: int = CELLS,
    max_range: float = MAX_RANGE,
    normalize: bool = True,
) -> Array:
    """The lidar of an observer at ``origin`` (module docs): ``(cells, 2)``, distance
    and relative velocity per cell.

    Args:
        origin, velocity: ``(2,)`` the observer's position and velocity.
        centres: ``(C, 2)`` the obstacles' centres; headings ``(C,)`` (rad, from ``x``);
            lengths, widths ``(C,)`` their boxes; velocities ``(C, 2)``.
        valid: ``(C,)`` which obstacles exist (padding is ``False``).
        edges: ``(E,)`` walls along the ``x`` axis at these ``y`` (the road's edges), or
            ``None``; a wall is static and seen after every obstacle.
        cells, max_range, normalize: as highway-env's ``LidarObservation``.

    Traceable; ``jax.vmap`` it over observers or scenes.

    Examples:
        One car 20 m straight ahead (along ``x``), the observer at 20 m/s:

        >>> import jax.numpy as jnp
        >>> from levjax.sim import lidar
        >>> scan = lidar.lidar_scan(
        ...     jnp.zeros(2), jnp.array([20.0, 0.0]), jnp.array([[20.0, 0.0]]), jnp.zeros(1),
        ...     jnp.array([5.0]), jnp.array([2.0]), jnp.zeros((1, 2)), jnp.array([True]),
        ...     normalize=False)
        >>> scan.shape, [round(float(v), 3) for v in scan[0]]  # cell 0 looks along x
        ((16, 2), [17.5, -20.0])
        >>> [float(v) for v in scan[8]]  # nothing behind: (range, range)
        [60.0, 60.0]
    """
    cells = _checks.check_count("cells", cells, 1)
    if not (isinstance(max_range, (int, float)) and 0 < max_range < float("inf")):
        raise ValueError(f"max_range must be a positive finite number, got {max_range!r:.40}")
    origin, velocity = jnp.asarray(origin), jnp.asarray(velocity)
    C = jnp.shape(centres)[0] if jnp.ndim(centres) else -1
    shapes = {"origin": (origin, (2,)), "velocity": (velocity, (2,)),
              "centres": (centres, (C, 2)), "velocities": (velocities, (C, 2)),
              "headings": (headings, (C,)), "lengths": (lengths, (C,)),
              "widths": (widths, (C,)), "valid": (valid, (C,))}  # fmt: skip
    for name, (a, want) in shapes.items():
        if jnp.shape(a) != want:
            raise ValueError(
                f"{name} must have shape {want} (C = len(centres)), got {jnp.shape(a)}"
            )
        if name != "valid":
            _checks.check_finite(name, a)
    if edges is not None:
        if jnp.ndim(edges) != 1:
            raise ValueError(f"edges must be a 1-d array of y values, got shape {jnp.shape(edges)}")
        _checks.check_finite("edges", edges)
    dtype = jnp.result_type(origin, velocity, centres, float)
    origin, velocity = origin.astype(dtype), velocity.astype(dtype)
    centres = jnp.asarray(centres, dtype)
    headings = jnp.asarray(headings, dtype)
    lengths, widths = jnp.asarray(lengths, dtype), jnp.asarray(widths, dtype)
    velocities = jnp.asarray(velocities, dtype)
    R = jnp.asarray(max_range, dtype)
    step = 2 * jnp.pi / cells
    k = jnp.arange(cells)
    direction = jnp.stack([jnp.cos(k * step), jnp.sin(k * step)], -1).astype(dtype)  # (K, 2)

    def index(angle):
        return jnp.floor(angle / step).astype(jnp.int32) % cells

    def angle_of(p):
        return jnp.arctan2(p[..., 1] - origin[1], p[..., 0] - origin[0]) + step / 2

    rel = centres - origin
    centre_distance = jnp.linalg.norm(rel, axis=-1)
    seen = jnp.asarray(valid, bool) & (centre_distance <= R)
    centre_cell = index(angle_of(centres))
    # highway-env's rect_corners: -hl-hw, -hl+hw, +hl+hw, +hl-hw, rotated and shifted
    hl, hw = 0.5 * lengths, 0.5 * widths
    local = jnp.stack(
        [jnp.stack([-hl, -hw], -1), jnp.stack([-hl, hw], -1)]
        + [jnp.stack([hl, hw], -1), jnp.stack([hl, -hw], -1)],
        axis=1,
    )  # (C, 4, 2)
    c, s = jnp.cos(headings)[:, None], jnp.sin(headings)[:, None]
    corners = jnp.stack(
        [c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]], -1
    )
    corners = corners + centres[:, None, :]
    angles = angle_of(corners)  # (C, 4)
    lo, hi = angles.min(-1), angles.max(-1)
    wraps = (lo < -jnp.pi / 2) & (hi > jnp.pi / 2)  # corners around +pi
    lo, hi = jnp.where(wraps, hi, lo), jnp.where(wraps, lo + 2 * jnp.pi, hi)
    start, end = index(lo)[:, None], index(hi)[:, None]
    tried = jnp.where(start < end, (k >= start) & (k <= end), (k >= start) | (k <= end))
    ray = _ray_box(origin, R * direction[None], corners[:, None])  # (C, K)
    ray = jnp.where(tried & seen[:, None], ray, jnp.inf)
    centre = jnp.where(
        (k == centre_cell[:, None]) & seen[:, None], (centre_distance - hw)[:, None], jnp.inf
    )
    # per cell the candidates in highway-env's order (obstacle by obstacle, its centre
    # estimate before its ray); a candidate replaces the cell's value when <= it, so the
    # cell ends with the smallest, the latest of equals
    cand = jnp.stack([centre, ray], 1).reshape(-1, cells)  # (2C, K)
    closing = jnp.einsum("cj,kj->ck", velocities - velocity, direction)
    owner = jnp.repeat(closing, 2, axis=0)  # (2C, K)
    # (and one candidate that is never taken, so that no obstacle at all is a scene too)
    cand = jnp.concatenate([cand, jnp.full((1, cells), jnp.inf, dtype)])
    owner = jnp.concatenate([owner, jnp.zeros((1, cells), dtype)])
    if edges is not None:
        wall = jnp.asarray(edges, dtype)[:, None]  # (E, 1)
        dy = direction[None, :, 1]
        safe = jnp.where(dy == 0, 1.0, dy)
        t = jnp.where(dy == 0, jnp.inf, (wall - origin[1]) / safe)
        cand = jnp.concatenate([cand, jnp.where((t >= 0) & (t <= R), t, jnp.inf)])
        owner = jnp.concatenate([owner, jnp.broadcast_to(-direction @ velocity, t.shape)])
    best = jnp.min(cand, axis=0)
    taken = (cand == best) & (cand <= R)
    last = cand.shape[0] - 1 - jnp.argmax(taken[::-1], axis=0)
    any_taken = jnp.any(taken, axis=0)
    dist = jnp.where(any_taken, best, R)
    vel = jnp.where(any_taken, jnp.take_along_axis(owner, last[None], 0)[0], R)
    out = jnp.stack([dist, vel], -1)
    return out / R if normalize else out
