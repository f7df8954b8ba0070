"""Feature sets as records: what a policy sees of the simulator, one value per set.

A :class:`FeatureSet` holds everything levjax needs to know about an observation type:
its name, the name of every feature (their number is its dimension), a traceable
function from the ego's :class:`Perception` to the feature vector, the units and sign
conventions of its features (saved with every policy file) and the name tables and
figures show. :func:`register_feature_set` adds one; from then on every function that
takes ``features=`` — rollouts, :func:`levjax.data.collect_partitions`, the Gymnasium
environments, :func:`levjax.evaluate.evaluate`, policy cards and the pipeline — accepts
its name. The built-in sets are the paper's, ``"front"`` (4-d) and ``"front_back"`` (7-d),
and highway-env's lidar (:mod:`levjax.sim.lidar`): ``"lidar"`` (32-d: 16 cells of
distance and closing speed) and ``"front_lidar"`` (36-d: the front distances and the
deviation, then the lidar), which the built-in demonstrators can drive with.

The built-in demonstrators (:func:`levjax.sim.driver_policy`) read the first four
features as the front distances and the lane deviation: a feature set they drive with
directly starts with ``d_L^F, d_C^F, d_R^F, d_dev`` (:attr:`FeatureSet.drivable`); for
any other, :func:`levjax.data.collect_partitions` computes those four beside it for them
and records only the set's own features.
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import TYPE_CHECKING, NamedTuple

import jax.numpy as jnp

from levjax._views import RegistryView
from levjax.sim.lidar import CELLS, MAX_RANGE, lidar_scan
from levjax.sim.track import LANE_WIDTH, NUM_LANES, lane_centre

if TYPE_CHECKING:
    from jax import Array

__all__ = [
    "FEATURE_CONVENTIONS",
    "FEATURE_NAMES",
    "FEATURE_SETS",
    "FeatureSet",
    "Perception",
    "feature_dim",
    "feature_vector",
    "get_feature_set",
    "lidar_features",
    "register_feature_set",
]


class Perception(NamedTuple):
    """What the ego perceives at one step (every field traced; the feature functions'
    only input).

    Attributes:
        front: ``(3,)`` free distance (bumper to bumper) to the nearest car ahead in the
            lane to the left of the ego's, its own and the one to the right, capped at
            the sensor range; 0 where that lane does not exist.
        back: ``(3,)`` the same behind.
        dev: signed lateral deviation of the ego's centre from its lane's centre (m,
            positive to the left).
        psi: the ego's heading relative to the lane direction (rad, positive to the left).
        lane: the ego's lane (0 right, 1 centre, 2 left; int).
        cars: ``(C, 2)`` every car's centre relative to the ego's, ``(Δs, Δd)`` (arc
            length ahead, lateral offset to the left), and car_valid ``(C,)`` which of
            them exist: given only to a feature set with ``cars=True`` (else ``None``).
        car_size: ``(2,)`` a car's length and width (m); speed: the ego's speed (m/s);
            with ``cars`` only.
    """

    front: Array
    back: Array
    dev: Array
    psi: Array
    lane: Array
    cars: Array | None = None
    car_valid: Array | None = None
    car_size: Array | None = None
    speed: Array | None = None


@dataclasses.dataclass(frozen=True)
class FeatureSet:
    """One observation type (the docs of :mod:`levjax.sim.feature_sets`).

    Attributes:
        name: the name every ``features=`` argument takes.
        names: the features' names, in the order ``fn`` returns them.
        fn: ``fn(p: Perception) -> (len(names),)``, traceable.
        conventions: units and signs of every feature whose name the registry does not
            know yet (saved with every policy file).
        label: what tables and figures call it (default ``"<dimension>-d"``).
        salt: the integer the pipeline folds into its PRNG key for this set's
            demonstrations (default: a checksum of ``name``).
        cars: whether ``fn`` reads every car (:attr:`Perception.cars`; the rollouts then
            pass all of the scenario's cars, not only the nearest per lane).
    """

    name: str
    names: tuple[str, ...]
    fn: Callable[[Perception], Array]
    conventions: Mapping[str, str] = dataclasses.field(default_factory=dict)
    label: str | None = None
    salt: int | None = None
    cars: bool = False

    @property
    def dim(self) -> int:
        return len(self.names)

    @property
    def display(self) -> str:
        return self.label or f"{self.dim}-d"

    @property
    def key_salt(self) -> int:
        return zlib.crc32(self.name.encode()) if self.salt is None else int(self.salt)

    @property
    def drivable(self) -> bool:
        """Whether the built-in demonstrators drive on its own features (its first four
        are the front distances and the deviation; for another set the collection
        computes those four beside it)."""
        return self.names[:4] == _FRONT


_FRONT = ("d_L^F", "d_C^F", "d_R^F", "d_dev")
_BACK = ("d_L^B", "d_C^B", "d_R^B")

#: Units and sign conventions of every registered feature, and of a policy's output.
_CONVENTIONS = {
    "d_L^F": "m; free distance (bumper to bumper) to the nearest car ahead in the lane to "
    "the left of the ego's lane, capped at sensor_range; 0 where that lane does not exist",
    "d_C^F": "m; the same in the ego's own lane",
    "d_R^F": "m; the same in the lane to the right",
    "d_dev": "m; signed lateral deviation of the ego's centre from its lane's centre, "
    "positive to the left",
    "d_L^B": "m; free distance to the nearest car behind in the left lane (capped; 0 where "
    "the lane does not exist)",
    "d_C^B": "m; the same behind in the ego's own lane",
    "d_R^B": "m; the same behind in the lane to the right",
    "output": "(cos θ, sin θ) of the desired heading θ relative to the lane direction, "
    "θ > 0 to the left; only the angle is used",
    "distances": "'ahead' = larger arc length s along the centreline; lanes 0 (right), "
    "1 (centre), 2 (left), lateral offset d positive to the left",
}
_REGISTRY: dict[str, FeatureSet] = {}


#: name -> dimension of every registered feature set (read-only view).
FEATURE_SETS: Mapping[str, int] = RegistryView(_REGISTRY, lambda fs: fs.dim)
#: name -> the feature names of every registered set, in order (read-only view).
FEATURE_NAMES: Mapping[str, tuple[str, ...]] = RegistryView(_REGISTRY, lambda fs: fs.names)
#: feature name -> its units and signs; also ``"output"`` and ``"distances"`` (read-only).
FEATURE_CONVENTIONS: Mapping[str, str] = MappingProxyType(_CONVENTIONS)


def register_feature_set(fs: FeatureSet) -> FeatureSet:
    """Add ``fs`` to the registry (registering the same record again is a no-op).

    Refused (``ValueError``): not a :class:`FeatureSet`; an empty or non-string name, a
    name taken by another record; feature names that are not distinct non-empty
    strings; a feature whose convention is neither known nor given; a ``fn`` that is
    not callable.

    Examples:
        >>> import jax.numpy as jnp
        >>> from levjax import sim
        >>> heading = sim.FeatureSet(
        ...     "front_psi", ("d_L^F", "d_C^F", "d_R^F", "d_dev", "psi"),
        ...     lambda p: jnp.concatenate([p.front, p.dev[None], p.psi[None]]),
        ...     conventions={"psi": "rad; heading relative to the lane, positive left"},
        ... )
        >>> sim.register_feature_set(heading).dim, sim.feature_dim("front_psi")
        (5, 5)
    """
    if not isinstance(fs, FeatureSet):
        raise ValueError(f"fs must be a levjax.sim.FeatureSet, got {type(fs).__name__}")
    if not (isinstance(fs.name, str) and fs.name):
        raise ValueError(f"a feature set's name must be a non-empty string, got {fs.name!r:.40}")
    known = _REGISTRY.get(fs.name)
    if known is not None:
        if known == fs:
            return known
        raise ValueError(f"a different feature set is already registered as {fs.name!r}")
    names = fs.names
    if not (
        isinstance(names, tuple)
        and names
        and all(isinstance(n, str) and n for n in names)
        and len(set(names)) == len(names)
    ):
        raise ValueError(
            f"feature set {fs.name!r}: names must be a tuple of distinct non-empty strings, "
            f"got {names!r:.80}"
        )
    if not callable(fs.fn):
        raise ValueError(f"feature set {fs.name!r}: fn must be callable")
    if not isinstance(fs.cars, bool):
        raise ValueError(f"feature set {fs.name!r}: cars must be True or False")
    conv = dict(fs.conventions)
    missing = [n for n in names if n not in _CONVENTIONS and n not in conv]
    if missing:
        raise ValueError(
            f"feature set {fs.name!r}: give the conventions (units, signs) of {missing}"
        )
    clash = [n for n, c in conv.items() if n in _CONVENTIONS and _CONVENTIONS[n] != c]
    if clash:
        raise ValueError(
            f"feature set {fs.name!r}: features {clash} are registered with other conventions"
        )
    _CONVENTIONS.update(conv)
    _REGISTRY[fs.name] = fs
    return fs


def get_feature_set(features: str) -> FeatureSet:
    """The registered record named ``features`` (``ValueError`` naming the known ones)."""
    if not isinstance(features, str) or features not in _REGISTRY:
        raise ValueError(f"features must be one of {sorted(_REGISTRY)}, got {features!r:.60}")
    return _REGISTRY[features]


def feature_dim(features: str) -> int:
    """Length of the feature vector of the feature set ``features`` (4 or 7 built in)."""
    return get_feature_set(features).dim


def feature_vector(features: str, p: Perception) -> Array:
    """The feature vector of ``features`` from ``p`` (traceable; its shape is checked
    against the record's names)."""
    fs = get_feature_set(features)
    out = jnp.asarray(fs.fn(p))
    if out.shape != (fs.dim,):
        raise ValueError(
            f"feature set {fs.name!r}: fn returned shape {out.shape}, expected ({fs.dim},) "
            f"for its names {list(fs.names)}"
        )
    return out.astype(p.dev.dtype)


def lidar_features(p: Perception) -> Array:
    """highway-env's ``LidarObservation`` (16 cells, 60 m, normalised) of the ego in the
    road's frame, with the road's edges as walls (:mod:`levjax.sim.lidar`), flattened
    cell by cell: ``(distance_0, velocity_0, distance_1, ...)``."""
    if p.cars is None or p.car_valid is None or p.car_size is None or p.speed is None:
        raise ValueError("a lidar feature set needs Perception.cars (register it with cars=True)")
    dtype = p.dev.dtype
    ego_d = lane_centre(p.lane).astype(dtype) + p.dev  # from the road's centre, left
    half = NUM_LANES * LANE_WIDTH / 2
    # the lidar frame: x along the road, y to the right of it (highway-env's y)
    centres = jnp.stack([p.cars[:, 0], -p.cars[:, 1]], -1)
    velocity = p.speed * jnp.stack([jnp.cos(p.psi), -jnp.sin(p.psi)])
    C = centres.shape[0]
    scan = lidar_scan(
        jnp.zeros(2, dtype),
        velocity,
        centres,
        jnp.zeros(C, dtype),
        jnp.full(C, p.car_size[0], dtype),
        jnp.full(C, p.car_size[1], dtype),
        jnp.zeros((C, 2), dtype),
        p.car_valid,
        edges=jnp.stack([ego_d - half, ego_d + half]),  # y of the left and right edges
    )
    return scan.reshape(-1)


_LIDAR = tuple(f"lidar_{k}_{c}" for k in range(CELLS) for c in ("dist", "vel"))
_LIDAR_CONVENTIONS = {
    f"lidar_{k}_dist": (
        f"distance / {MAX_RANGE:g} m along the ray at {k} x 22.5 deg clockwise from the lane "
        "direction (highway-env's cell order: y to the right) to the nearest car box or road "
        "edge; 1 where nothing is in range"
        if k == 0
        else "the same for the next cell clockwise"
    )
    for k in range(CELLS)
}
_LIDAR_CONVENTIONS |= {
    f"lidar_{k}_vel": (
        f"velocity of what the ray hits relative to the ego, projected on the ray, / "
        f"{MAX_RANGE:g} m (negative: closing); 1 where nothing is in range"
    )
    for k in range(CELLS)
}

register_feature_set(
    FeatureSet(
        "front", _FRONT, lambda p: jnp.concatenate([p.front, p.dev[None]]), label="4-d", salt=1
    )
)
register_feature_set(
    FeatureSet(
        "front_back",
        _FRONT + _BACK,
        lambda p: jnp.concatenate([p.front, p.dev[None], p.back]),
        label="7-d",
        salt=2,
    )
)
register_feature_set(
    FeatureSet(
        "lidar",
        _LIDAR,
        lidar_features,
        conventions=_LIDAR_CONVENTIONS,
        label="lidar (32-d)",
        salt=3,
        cars=True,
    )
)
register_feature_set(
    FeatureSet(
        "front_lidar",
        _FRONT + _LIDAR,
        lambda p: jnp.concatenate([p.front, p.dev[None], lidar_features(p)]),
        label="front + lidar (36-d)",
        salt=4,
        cars=True,
    )
)
