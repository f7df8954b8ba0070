"""Fig. 4 data: the demonstrator modes' flow fields."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from levjax.sim import drivers as drv
from levjax.sim import env
from levjax.sim import track as trk

__all__ = ["flow_fields"]


def flow_fields(kind: str = "front", grid=(41, 15)) -> dict:
    """Fig. 4 data: each demonstrator mode's desired heading over a grid of positions
    ``(s, d)`` on a straight road with one car in the centre lane at s = 60 m."""
    track = trk.straight(200.0)
    scen = env.make_scenario([(60.0, 1)], start_lane=1)
    s = np.linspace(0.0, 80.0, grid[0])
    d = np.linspace(-5.0, 5.0, grid[1])
    S, D = np.meshgrid(s, d)
    states = env.State(
        jnp.asarray(S.ravel()),
        jnp.asarray(D.ravel()),
        jnp.zeros(S.size),
        jnp.zeros(S.size, bool),
        jnp.zeros(S.size, bool),
        jnp.zeros(S.size, bool),
    )
    feats = jax.vmap(lambda st: env.features(st, scen, env.DEFAULT_PARAMS, kind))(states)
    out = {"s": s.tolist(), "d": d.tolist(), "car": [60.0, 0.0], "length": float(track.length)}
    for name, m in drv.MODES.items():
        dp = drv.DriverParams(
            mode=jnp.asarray(m),
            threshold=jnp.asarray(33.0),
            lookahead=jnp.asarray(11.5),
            offset=jnp.asarray(0.7 if m == drv.INEXPERIENCED else 0.0),
            max_angle=jnp.asarray(0.45),
            noise=jnp.asarray(0.0),
            prefer_left=jnp.asarray(True),
        )
        act = np.asarray(jax.vmap(lambda f, dp=dp: drv.driver_policy(dp, f))(feats))
        theta = np.arctan2(act[:, 1], act[:, 0]).reshape(S.shape)
        out[name] = theta.tolist()
    return out
