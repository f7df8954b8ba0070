"""levjax's lidar (levjax.sim.lidar) against highway-env's LidarObservation on the same
scenes (the ``highway`` extra; skipped without it), its own invariants, and the lidar
feature sets through the simulator."""

import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import data, sim
from levjax.sim import env, lidar

P = sim.SimParams()
HAVE_HIGHWAY = importlib.util.find_spec("highway_env") is not None
scan = jax.jit(lidar.lidar_scan, static_argnames=("cells", "max_range", "normalize"))


def _scene(rng, C):
    """``C`` boxes of random sizes, headings and velocities around an observer."""
    origin = rng.uniform(-5, 5, 2)
    return dict(
        origin=origin,
        velocity=rng.uniform(-30, 30, 2),
        centres=origin + rng.uniform(-70, 70, (C, 2)) * np.array([1.0, 0.4]),
        headings=rng.uniform(-np.pi, np.pi, C),
        lengths=rng.uniform(1.0, 6.0, C),
        widths=rng.uniform(1.0, 3.0, C),
        velocities=rng.uniform(-30, 30, (C, 2)),
        valid=rng.uniform(size=C) < 0.9,
    )


@pytest.mark.skipif(not HAVE_HIGHWAY, reason="needs the highway extra (highway-env)")
@pytest.mark.parametrize("cells, max_range, normalize", [(16, 60.0, True), (8, 25.0, False)])
def test_equals_highway_envs_lidar_on_the_same_scenes(cells, max_range, normalize):
    """Placed vehicles and obstacles of every size, heading and speed, some out of range
    or overlapping the observer: highway-env's own observation, to 1e-6 of the range
    (it stores float32)."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers its environments)
    from highway_env.vehicle.kinematics import Vehicle
    from highway_env.vehicle.objects import Obstacle

    obs_cfg = dict(type="LidarObservation", cells=cells, maximum_range=max_range)
    e = gym.make("highway-v0", config={"observation": obs_cfg | {"normalize": normalize}})
    e.reset(seed=0)
    u = e.unwrapped
    rng = np.random.default_rng(0)
    worst = 0.0
    for C in list(range(8)) * 8:
        sc = _scene(rng, C)
        ego = u.vehicle
        ego.position = sc["origin"]
        ego.speed = float(np.linalg.norm(sc["velocity"]))
        ego.heading = float(np.arctan2(sc["velocity"][1], sc["velocity"][0]))
        others = []
        for j in np.flatnonzero(sc["valid"]):
            half = j % 3 == 2  # every third one a static obstacle
            o = (Obstacle if half else Vehicle)(u.road, sc["centres"][j], sc["headings"][j])
            o.LENGTH, o.WIDTH = sc["lengths"][j], sc["widths"][j]
            if not half:
                v = sc["velocities"][j]
                o.speed, o.heading = float(np.linalg.norm(v)), float(np.arctan2(v[1], v[0]))
            others.append(o)
        u.road.vehicles = [ego] + [o for o in others if isinstance(o, Vehicle)]
        u.road.objects = [o for o in others if not isinstance(o, Vehicle)]
        want = u.observation_type.observe()
        seen = [*u.road.vehicles[1:], *u.road.objects]
        n, pad = len(seen), 8  # padded to one shape (one compilation)

        def col(f, seen=seen, n=n, pad=pad, ego=ego):
            a = np.array([f(o) for o in seen], float).reshape((n, *np.shape(f(ego))))
            return np.concatenate([a, np.ones((pad - n, *a.shape[1:]))])

        got = scan(
            ego.position,
            ego.velocity,
            col(lambda o: o.position),
            col(lambda o: o.heading),
            col(lambda o: o.LENGTH),
            col(lambda o: o.WIDTH),
            col(lambda o: o.velocity),
            np.arange(pad) < n,
            cells=cells,
            max_range=max_range,
            normalize=normalize,
        )
        assert got.shape == want.shape == (cells, 2)
        worst = max(worst, float(np.abs(np.asarray(got) - want).max()))
    scale = 1.0 if normalize else max_range
    assert worst <= 1e-6 * scale, worst


def test_an_empty_scene_holds_the_range_everywhere():
    out = scan(jnp.zeros(2), jnp.ones(2), jnp.zeros((0, 2)), *(jnp.zeros(0),) * 3,
               jnp.zeros((0, 2)), jnp.zeros(0, bool))  # fmt: skip
    np.testing.assert_array_equal(out, np.ones((lidar.CELLS, 2)))


def test_rotating_the_scene_by_one_cell_shifts_the_scan_by_one_cell():
    """Equivariance: the whole scene turned by 2π / cells about the observer moves every
    cell's reading to the next cell (to round-off)."""
    rng = np.random.default_rng(3)
    step = 2 * np.pi / lidar.CELLS
    rot = np.array([[np.cos(step), -np.sin(step)], [np.sin(step), np.cos(step)]])
    for C in (1, 3, 6):
        sc = _scene(rng, C)
        sc["origin"] = np.zeros(2)
        sc["valid"] = np.ones(C, bool)
        base = np.asarray(scan(**sc))
        turned = dict(
            sc,
            velocity=rot @ sc["velocity"],
            centres=sc["centres"] @ rot.T,
            headings=sc["headings"] + step,
            velocities=sc["velocities"] @ rot.T,
        )
        got = np.asarray(scan(**turned))
        np.testing.assert_allclose(got, np.roll(base, 1, axis=0), atol=1e-9)


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("centres", np.zeros((3, 3)), "centres must have shape"),
        ("headings", np.zeros(2), "headings must have shape"),
        ("origin", np.zeros(3), "origin must have shape"),
        ("lengths", np.array([1.0, np.nan, 1.0]), "lengths contains NaN"),
        ("velocity", np.array([np.inf, 0.0]), "velocity contains NaN"),
    ],
)
def test_bad_scenes_are_clear_errors(field, value, match):
    sc = _scene(np.random.default_rng(0), 3)
    with pytest.raises(ValueError, match=match):
        lidar.lidar_scan(**(sc | {field: value}))
    for kw, match in (({"cells": 0}, "cells"), ({"max_range": -1.0}, "max_range"),
                      ({"edges": np.zeros((2, 2))}, "edges")):  # fmt: skip
        with pytest.raises(ValueError, match=match):
            lidar.lidar_scan(**sc, **kw)


def test_vmapped_scenes_equal_one_at_a_time():
    rng = np.random.default_rng(4)
    scenes = [_scene(rng, 5) for _ in range(4)]
    stacked = {k: np.stack([s[k] for s in scenes]) for k in scenes[0]}
    batched = jax.jit(jax.vmap(lidar.lidar_scan))(**stacked)
    for i, s in enumerate(scenes):
        np.testing.assert_allclose(batched[i], scan(**s), rtol=1e-12, atol=1e-12)


def test_the_road_edges_are_walls_at_their_distance():
    """The ego in the centre lane of an empty straight road, heading along it: the cells
    to the right (4) and left (12) read the edge's 5.25 m, a diagonal cell that over the
    sine of its angle, and the cells along the road (0, 8) nothing."""
    sc = sim.make_scenario([], start_lane=1, max_cars=2)
    features = jax.jit(env.features, static_argnums=3)
    f = np.asarray(features(env.reset(sc, jnp.float64), sc, P, "lidar")).reshape(16, 2)
    half = sim.NUM_LANES * sim.LANE_WIDTH / 2
    R = lidar.MAX_RANGE
    np.testing.assert_allclose(f[[4, 12], 0], half / R, rtol=1e-12)
    np.testing.assert_allclose(f[2, 0], half / np.sin(2 * np.pi / 16 * 2) / R, rtol=1e-12)
    np.testing.assert_array_equal(f[[0, 8]], np.ones((2, 2)))
    # a wall's velocity is the ego's own, reversed, on the ray: -v cos(angle)
    np.testing.assert_allclose(f[2, 1], -P.speed * np.cos(2 * np.pi / 16 * 2) / R, atol=1e-12)


@pytest.mark.parametrize("make", [sim.straight, sim.curved])
def test_rollout_lidar_equals_the_lidar_of_every_car(make):
    """Along rollouts of every kind of driver (and noise), the lidar the rollout computes
    equals env.features' from the whole scenario, to round-off of its [0, 1]-scaled
    values (the two are programs of other shapes)."""
    track = make(500.0)
    scs = sim.sample_scenarios(jax.random.PRNGKey(3), 9, 14, track, max_cars=16, start_offset=1.0)
    drv = sim.sample_demonstrators(
        jax.random.PRNGKey(1), {"safe": 3, "inexperienced": 3, "aggressive": 3}
    )
    keys = jax.random.split(jax.random.PRNGKey(5), 9)
    tr = sim.rollout_batch(
        sim.driver_policy, drv, scs, track, features="front_lidar", keys=keys,
        exec_noise=0.1, noise_corr=0.8, policy_axis=0,
    )  # fmt: skip
    st = np.asarray(tr.states)
    z = jnp.zeros(st.shape[:2], bool)
    states = env.State(st[..., 0], st[..., 1], st[..., 2], z, z, z)
    feats_of = jax.jit(
        jax.vmap(jax.vmap(env.features, (0, None, None, None)), (0, 0, None, None)),
        static_argnums=3,
    )
    want = np.asarray(feats_of(states, scs, P, "front_lidar"))
    got = np.asarray(tr.features)
    assert got.shape == want.shape == (9, st.shape[1], 36)
    act = np.asarray(tr.active)
    eps = np.finfo(got.dtype).eps
    np.testing.assert_allclose(got[act], want[act], rtol=0, atol=64 * eps * P.speed)
    lid = got[act][:, 4:].reshape(-1, 16, 2)
    assert (lid[..., 0] < 1).any() and (lid[..., 0] == 1).any()  # hits and empty cells


def test_demonstrations_on_the_lidar_sets():
    """The built-in demonstrators drive on "front_lidar" (its first four features are
    theirs) and on the pure "lidar" set too, reading the front four beside it: for the
    same key "lidar"'s data are "front_lidar"'s last 32 columns, bit for bit, with the
    same actions, ids and modes. A set holding the front features out of place is
    refused, naming it."""
    t = sim.straight(400.0)
    kw = dict(per_demonstrator=10, num_cars=6)
    mix = {"safe": 2, "inexperienced": 1, "aggressive": 1}
    both = data.collect(jax.random.PRNGKey(0), t, mix, features="front_lidar", **kw)
    assert both.x.shape == (40, 36) and np.all(np.isfinite(both.x))
    assert np.all((both.x[:, 4::2] >= 0) & (both.x[:, 4::2] <= 1))
    assert not sim.get_feature_set("lidar").drivable
    lidar = data.collect(jax.random.PRNGKey(0), t, mix, features="lidar", **kw)
    np.testing.assert_array_equal(lidar.x, both.x[:, 4:])
    for field in ("y", "demonstrator", "mode"):
        np.testing.assert_array_equal(getattr(lidar, field), getattr(both, field))
    assert (lidar.x[:, ::2] < 1).any()  # the cars are in the scans
    odd = sim.FeatureSet(
        "test_dev_last", ("heading_dev_last_test", "d_dev"), lambda p: jnp.stack([p.psi, p.dev]),
        conventions={"heading_dev_last_test": "rad; heading relative to the lane"},
    )  # fmt: skip
    sim.register_feature_set(odd)
    with pytest.raises(ValueError, match="test_dev_last"):
        data.collect(jax.random.PRNGKey(0), t, {"safe": 2}, features="test_dev_last", **kw)


def test_the_lidar_study_runs_the_paper_pipeline_it_names(monkeypatch, tmp_path):
    """examples/lidar_study.py: the paper scale on the chosen lidar set, the leverages
    from the set it names, a configuration the pipeline accepts."""
    from _scripts import load_script

    from levjax import experiment
    from levjax.experiment.pipeline import check_config

    script = load_script("examples/lidar_study.py")
    seen = {}
    monkeypatch.setattr(experiment, "run_seeds", lambda cfg, seeds, out: seen.update(cfg=cfg))
    argv = ["--features", "lidar", "--leverages-from", "front", "--seeds", "4", "5",
            "--kernel", "matern32", "--isotropic"]  # fmt: skip
    script.main([*argv, "--out", str(tmp_path)])
    cfg = seen["cfg"]
    assert cfg.scale == "paper" and cfg.feature_sets == ("lidar",)
    assert cfg.leverages_from == "front" and cfg.policies == script.POLICIES
    assert cfg.kernel == "matern32" and cfg.ard is False
    assert "leveraged_dnn_distilled_ensemble" in cfg.policies  # levjax's default
    check_config(cfg)  # the suite runs in float64, as the script does


def test_observability_tells_an_observation_that_decides_from_one_that_does_not():
    """examples/lidar_observability.py on a planted problem: the action is a step in
    the own lane's free distance, which the "front" features hold and the "lidar" ones
    (noise) do not; the front's neighbours predict every turn and never mix a blocked
    lane with a free one, the noise's miss most turns and mix them as often as chance."""
    from _scripts import load_script

    obs = load_script("examples/lidar_observability.py")
    rng = np.random.default_rng(0)
    n = 600
    d_c = rng.uniform(10.0, 40.0, n)
    front = np.stack([np.zeros(n), d_c, np.full(n, 40.0), np.zeros(n)], axis=1)
    theta = np.where(d_c < 13.0, 0.3, 0.0)  # a turn in a tenth of the states
    y = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    lidar = np.concatenate([np.ones((n, 1)), rng.normal(size=(n, 31))], axis=1)
    r = obs.observability(front, lidar, y, k=5)
    assert r["points"] == n and r["turning"] == int((d_c < 13.0).sum())
    assert r["front"]["turning_missed"] < 0.02 and r["front"]["median"] < 1e-9
    assert r["front"]["blocked_neighbours_free"] == 0.0
    assert r["lidar"]["turning_missed"] > 0.1
    chance = np.mean(d_c > 36.0)  # ~0.13
    assert abs(r["lidar"]["blocked_neighbours_free"] - chance) < 0.05
    assert r["free_lane"]["forward_cell_sees_a_car"] == 0.0  # cell 0 holds 1: nothing
    assert "| lidar |" in obs.render({"seeds": [0], "k": 5, "per_seed": {"0": r}})
    near = obs.neighbours(np.array([[0.0], [1.0], [3.0], [10.0]]), k=2)  # its docstring's
    assert near.tolist() == [[1, 2], [0, 2], [1, 0], [2, 1]]
