"""Demonstrator policies: safe, inexperienced and aggressive drivers (paper §IV).

Every demonstrator is the same pure policy :func:`driver_policy` with its own
:class:`DriverParams`, so a batch of demonstrators is a pytree with a leading axis and
rollouts ``vmap`` over it. All three see only the features (front distances in the
left / current / right lane and the lane deviation), like the learnt policies.

* **safe** (mode 0): drives the lane centre; when the car ahead in its lane is closer
  than its ``threshold``, changes to the adjacent lane with more free space.
* **inexperienced** (mode 1): the same decisions, but aims ``offset`` metres to the right
  of the lane centre (0.65-0.8 m: with 2.5 m-wide cars in 3.5 m lanes, riding about
  1 m off centre already grazes cars in the next lane, which the paper's inexperienced
  drivers do not do).
* **aggressive** (mode 2): steers at the nearest car it can see ahead, in any lane, and
  hits it; with no car in sight it keeps its lane.

The desired heading is pure pursuit of the target lateral position at ``lookahead``
metres, clipped to ``±max_angle``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import flax.struct
import jax
import jax.numpy as jnp

import levjax.sim._trig as _trig
from levjax import _checks
from levjax.sim.env import DEFAULT_PARAMS
from levjax.sim.track import LANE_WIDTH

if TYPE_CHECKING:
    from jax import Array
    from jax.typing import ArrayLike

__all__ = [
    "AGGRESSIVE",
    "INEXPERIENCED",
    "INEXPERIENCED_OFFSET",
    "MODES",
    "MODE_NAMES",
    "RANGES",
    "SAFE",
    "TIE_BREAKS",
    "DriverParams",
    "driver_policy",
    "sample_demonstrators",
]

SAFE, INEXPERIENCED, AGGRESSIVE = 0, 1, 2
MODES = {"safe": SAFE, "inexperienced": INEXPERIENCED, "aggressive": AGGRESSIVE}
MODE_NAMES = {v: k for k, v in MODES.items()}


@flax.struct.dataclass
class DriverParams:
    """One demonstrator (or, with a leading axis, many).

    Attributes:
        mode: 0 safe, 1 inexperienced, 2 aggressive.
        threshold: front distance (m) below which a lane change starts.
        lookahead: pure-pursuit distance (m).
        offset: aimed offset to the right of the lane centre (m; 0 unless inexperienced).
        max_angle: largest desired heading (rad).
        noise: standard deviation (rad) of execution noise used when collecting data.
        prefer_left: tie-break when both adjacent lanes are equally free.
    """

    mode: jax.Array
    threshold: jax.Array
    lookahead: jax.Array
    offset: jax.Array
    max_angle: jax.Array
    noise: jax.Array
    prefer_left: jax.Array

    @classmethod
    def typical(cls, mode: str | int, *, noise: float = 0.0) -> DriverParams:
        """The middle of every range :func:`sample_demonstrators` draws from, for one
        mode (``"safe"``, ``"inexperienced"``, ``"aggressive"`` or its int).

        Examples:
            >>> from levjax.sim import DriverParams
            >>> p = DriverParams.typical("inexperienced")
            >>> float(p.threshold), round(float(p.offset), 3), float(p.noise)
            (33.0, 0.725, 0.0)
        """
        if isinstance(mode, str):
            m = MODES.get(mode, -1)
        else:
            try:
                m = _checks.check_count("mode", mode, 0)
            except ValueError:
                m = -1
        if m not in MODE_NAMES:
            raise ValueError(f"mode must be one of {sorted(MODES)} or 0, 1, 2, got {mode!r}")
        noise = _checks.check_real("noise", noise, 0.0)

        def mid(r):
            return jnp.asarray(0.5 * (r[0] + r[1]))

        return cls(
            mode=jnp.asarray(m, jnp.int32),
            threshold=mid(RANGES["threshold"]),
            lookahead=mid(RANGES["lookahead"]),
            offset=mid(INEXPERIENCED_OFFSET) if m == INEXPERIENCED else jnp.asarray(0.0),
            max_angle=mid(RANGES["max_angle"]),
            noise=jnp.asarray(float(noise)),
            prefer_left=jnp.asarray(True),
        )


#: A car ahead counts as seen when its free distance is below the sensor range (a
#: reading of exactly the range means nothing is there); 0.1 m of margin.
_SEEN_BELOW = DEFAULT_PARAMS.sensor_range - 0.1


def driver_policy(
    params: DriverParams,
    feat: ArrayLike,
    key: ArrayLike | None = None,
    step: ArrayLike | None = None,
) -> Array:
    """Desired heading ``(cos θ, sin θ)`` of a demonstrator from features ``(F >= 4,)``
    (deterministic: ``key`` and ``step`` are accepted and ignored; other shapes of
    ``feat`` are a ``ValueError``)."""
    if jnp.ndim(feat) != 1 or jnp.shape(feat)[0] < 4:
        raise ValueError(
            f"feat must be one feature vector of shape (F,) with F >= 4 (a simulator "
            f"feature set), got shape {jnp.shape(feat)}"
        )
    f_left, f_centre, f_right, dev = feat[0], feat[1], feat[2], feat[3]
    # Safe / inexperienced decision: stay, or move to the freer adjacent lane.
    blocked = f_centre < params.threshold
    left_better = (f_left > f_right) | ((f_left == f_right) & params.prefer_left)
    go_left = blocked & left_better & (f_left > f_centre)
    go_right = blocked & ~left_better & (f_right > f_centre)
    careful = jnp.where(go_left, LANE_WIDTH, jnp.where(go_right, -LANE_WIDTH, 0.0))
    careful = careful - params.offset

    # Aggressive: towards the lane of the nearest visible car ahead (the first of equals
    # on ties, left before centre before right; elementwise, no argmin over a stack:
    # that reduction was a large part of a rollout step's time on CPU).
    def seen(f):
        return jnp.where((f > 0) & (f < _SEEN_BELOW), f, jnp.inf)

    s_left, s_centre, s_right = seen(f_left), seen(f_centre), seen(f_right)
    pick_left = (s_left <= s_centre) & (s_left <= s_right)
    pick_centre = s_centre <= s_right
    attack = jnp.where(pick_left, LANE_WIDTH, jnp.where(pick_centre, 0.0, -LANE_WIDTH))
    attack = jnp.where(jnp.isinf(jnp.minimum(jnp.minimum(s_left, s_centre), s_right)), 0.0, attack)
    target = jnp.where(params.mode == AGGRESSIVE, attack, careful)
    theta = jnp.clip(
        _trig.arctan2(target - dev, params.lookahead), -params.max_angle, params.max_angle
    )
    sin, cos = _trig.sincos(theta)
    return jnp.stack([cos, sin])


#: Default range (m) of the inexperienced drivers' offset to the right of the centre.
INEXPERIENCED_OFFSET = (0.65, 0.8)

#: The uniform ranges each demonstrator's own parameters are drawn from.
RANGES = {
    "threshold": (30.0, 36.0),  # m
    "lookahead": (10.0, 13.0),  # m
    "max_angle": (0.4, 0.5),  # rad
    "noise": (0.02, 0.06),  # rad
}


#: How demonstrators choose between two equally free adjacent lanes.
TIE_BREAKS = ("left", "right", "random")


def sample_demonstrators(
    key: ArrayLike,
    mix: dict[str, int],
    *,
    inexperienced_offset: Sequence[float] = INEXPERIENCED_OFFSET,
    tie_break: str = "left",
) -> DriverParams:
    """Draw demonstrators with individual parameters, e.g. ``{"safe": 14,
    "inexperienced": 3, "aggressive": 3}``; ordered safe, inexperienced, aggressive.

    Args:
        key: PRNG key.
        mix: demonstrator counts per mode.
        inexperienced_offset: ``(lo, hi)``: each inexperienced driver aims a uniform
            ``[lo, hi]`` metres right of its lane centre (``0 <= lo <= hi < 1.75``).
        tie_break: which lane every demonstrator takes when a car blocks its lane and
            both neighbours are equally free: ``"left"`` (default: overtake on the left,
            one convention for all), ``"right"``, or ``"random"`` (each demonstrator
            its own, a fair coin). With ``"random"`` the demonstrations are bimodal in
            exactly those states — half swerve left, half right — and any regression
            policy (GP mean, network under squared loss) averages the two into driving
            straight on: measured at paper scale, that was the cause of most collisions
            of the learned policies (docs/leverage-fidelity.md).

    Returns a :class:`DriverParams` with leading axis ``sum(mix.values())``. Counts must
    be integers (no bools or floats), ``key`` one PRNG key.
    """
    key = _checks.check_key("key", key)
    try:
        lo, hi = inexperienced_offset
        lo = _checks.check_real("inexperienced_offset", lo)
        hi = _checks.check_real("inexperienced_offset", hi)
    except (TypeError, ValueError):
        lo = hi = float("nan")
    if not 0.0 <= lo <= hi < LANE_WIDTH / 2:
        raise ValueError(
            f"inexperienced_offset must be (lo, hi) with 0 <= lo <= hi < {LANE_WIDTH / 2}, "
            f"got {inexperienced_offset}"
        )
    if tie_break not in TIE_BREAKS:
        raise ValueError(f"tie_break must be one of {TIE_BREAKS}, got {tie_break!r}")
    if not isinstance(mix, Mapping):
        raise ValueError(f"mix must be a dict of counts per mode, got {type(mix).__name__}")
    unknown = set(mix) - set(MODES)
    if unknown:
        raise ValueError(
            f"unknown demonstrator modes {sorted(map(str, unknown))}; use {sorted(MODES)}"
        )
    counts = [
        _checks.check_count(f"mix[{name!r}]", mix.get(name, 0), 0)
        for name in ("safe", "inexperienced", "aggressive")
    ]
    if sum(counts) == 0:
        raise ValueError(f"mix must hold non-negative counts, not all zero, got {mix}")
    mode = jnp.concatenate([jnp.full((c,), i, jnp.int32) for i, c in enumerate(counts)])
    n = mode.shape[0]
    ks = jax.random.split(key, 6)
    dtype = jnp.result_type(float)

    def u(k, lo, hi):
        return jax.random.uniform(k, (n,), dtype, lo, hi)

    return DriverParams(
        mode=mode,
        threshold=u(ks[0], *RANGES["threshold"]),
        lookahead=u(ks[1], *RANGES["lookahead"]),
        offset=jnp.where(mode == INEXPERIENCED, u(ks[2], lo, hi), 0.0),
        max_angle=u(ks[3], *RANGES["max_angle"]),
        noise=u(ks[4], *RANGES["noise"]),
        prefer_left=(
            jax.random.bernoulli(ks[5], 0.5, (n,))
            if tie_break == "random"
            else jnp.full((n,), tie_break == "left")
        ),
    )
