"""Fig. 4 data: the demonstrator modes' flow fields."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from levjax import sim

__all__ = ["flow_fields"]


def flow_fields(features: str = "front", grid: tuple[int, int] = (41, 15)) -> dict:
    """Fig. 4 data: each demonstrator mode's desired heading over a grid of positions
    ``(s, d)`` on a straight road with one car in the centre lane at s = 60 m."""
    track = sim.straight(200.0)
    scen = sim.make_scenario([(60.0, 1)], start_lane=1)
    s = np.linspace(0.0, 80.0, grid[0])
    d = np.linspace(-5.0, 5.0, grid[1])
    S, D = np.meshgrid(s, d)
    states = sim.State(
        jnp.asarray(S.ravel()),
        jnp.asarray(D.ravel()),
        jnp.zeros(S.size),
        jnp.zeros(S.size, bool),
        jnp.zeros(S.size, bool),
        jnp.zeros(S.size, bool),
    )
    feats = jax.vmap(lambda st: sim.features(st, scen, sim.DEFAULT_PARAMS, features))(states)
    car = [60.0, float(sim.lane_centre(1))]
    out = {"s": s.tolist(), "d": d.tolist(), "car": car, "length": float(track.length)}
    for name, m in sim.MODES.items():
        dp = sim.DriverParams.typical(m)
        act = np.asarray(jax.vmap(lambda f, dp=dp: sim.driver_policy(dp, f))(feats))
        theta = np.arctan2(act[:, 1], act[:, 0]).reshape(S.shape)
        out[name] = theta.tolist()
    return out
