"""A vectorised track-driving simulator (paper §IV), pure JAX.

Straight and curved 3-lane tracks in Frenet coordinates, static cars, a unicycle ego at
20 m/s with 10 Hz heading control, features of the paper (4-d front, 7-d front+back) and
highway-env's lidar (:mod:`levjax.sim.lidar`), collisions and off-road, and batched
``lax.scan`` rollouts.
"""

from levjax.sim.drivers import (
    AGGRESSIVE,
    INEXPERIENCED,
    INEXPERIENCED_OFFSET,
    MODE_NAMES,
    MODES,
    RANGES,
    SAFE,
    TIE_BREAKS,
    DriverParams,
    driver_policy,
    sample_demonstrators,
)
from levjax.sim.env import (
    DEFAULT_PARAMS,
    FEATURE_CONVENTIONS,
    FEATURE_NAMES,
    FEATURE_SETS,
    Scenario,
    SimParams,
    State,
    Trajectory,
    car_box,
    check_action,
    check_params,
    collides,
    feature_dim,
    features,
    num_steps,
    reset,
    step,
)
from levjax.sim.feature_sets import FeatureSet, Perception, get_feature_set, register_feature_set
from levjax.sim.lidar import lidar_scan
from levjax.sim.rollouts import PolicyFn, make_batched_rollout, rollout, rollout_batch
from levjax.sim.scenarios import make_scenario, max_rows, sample_scenarios
from levjax.sim.track import (
    LANE_WIDTH,
    NUM_LANES,
    Track,
    curved,
    from_segments,
    lane_centre,
    lane_lines,
    lane_of,
    straight,
    to_cartesian,
)

__all__ = [
    "AGGRESSIVE",
    "DEFAULT_PARAMS",
    "DriverParams",
    "FEATURE_CONVENTIONS",
    "FEATURE_NAMES",
    "FEATURE_SETS",
    "FeatureSet",
    "Perception",
    "INEXPERIENCED",
    "INEXPERIENCED_OFFSET",
    "LANE_WIDTH",
    "MODES",
    "PolicyFn",
    "MODE_NAMES",
    "NUM_LANES",
    "RANGES",
    "SAFE",
    "TIE_BREAKS",
    "Scenario",
    "SimParams",
    "State",
    "Track",
    "Trajectory",
    "car_box",
    "lidar_scan",
    "check_action",
    "check_params",
    "collides",
    "curved",
    "driver_policy",
    "feature_dim",
    "get_feature_set",
    "register_feature_set",
    "features",
    "from_segments",
    "lane_centre",
    "lane_lines",
    "lane_of",
    "make_batched_rollout",
    "make_scenario",
    "max_rows",
    "num_steps",
    "reset",
    "rollout",
    "rollout_batch",
    "sample_demonstrators",
    "sample_scenarios",
    "step",
    "straight",
    "to_cartesian",
]
