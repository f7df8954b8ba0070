"""A vectorised track-driving simulator (paper §IV), pure JAX.

Straight and curved 3-lane tracks in Frenet coordinates, static cars, a unicycle ego at
20 m/s with 10 Hz heading control, features of the paper (4-d front, 7-d front+back),
collisions and off-road, and batched ``lax.scan`` rollouts.
"""

from levjax.sim.drivers import (
    AGGRESSIVE,
    INEXPERIENCED,
    MODES,
    SAFE,
    DriverParams,
    driver_policy,
    sample_demonstrators,
)
from levjax.sim.env import (
    FEATURE_KINDS,
    Scenario,
    SimParams,
    State,
    Trajectory,
    collides,
    features,
    make_batched_rollout,
    make_scenario,
    num_steps,
    reset,
    rollout,
    rollout_batch,
    sample_scenarios,
    step,
)
from levjax.sim.track import Track, curved, lane_centre, lane_of, straight, to_cartesian

__all__ = [
    "AGGRESSIVE",
    "FEATURE_KINDS",
    "INEXPERIENCED",
    "MODES",
    "SAFE",
    "DriverParams",
    "Scenario",
    "SimParams",
    "State",
    "Track",
    "Trajectory",
    "collides",
    "curved",
    "driver_policy",
    "features",
    "lane_centre",
    "lane_of",
    "make_batched_rollout",
    "make_scenario",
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
