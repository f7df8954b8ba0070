import os
import subprocess
import sys
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import evaluate, sim
from levjax.sim import env, scenarios
from levjax.sim import track as trk

P = sim.SimParams()


def const_policy(angle):
    return lambda params, feat: jnp.array([jnp.cos(angle), jnp.sin(angle)])


def test_straight_heading_zero_keeps_d_and_speed():
    t = sim.straight(400.0)
    sc = sim.make_scenario([], start_lane=2, max_cars=1)
    tr = sim.rollout(const_policy(0.0), None, sc, t, P)
    act = np.asarray(tr.active)
    d = np.asarray(tr.states[:, 1])[act]
    np.testing.assert_allclose(d, trk.LANE_WIDTH, atol=1e-5)
    s = np.asarray(tr.states[:, 0])[act]
    np.testing.assert_allclose(np.diff(s), P.speed * P.dt, rtol=1e-5)


def test_curved_frenet_matches_cartesian_unicycle():
    """Integrate (s, d, ψ) on the S-curves and, independently, the Cartesian unicycle
    with the same angular velocities; the converted poses must agree."""
    jax.config.update("jax_enable_x64", True)
    try:
        t = sim.curved(800.0)
        rng = np.random.default_rng(0)
        omegas = 0.05 * np.sin(np.arange(300) / 9.0) + curv_ff(t, rng)
        state = env.reset(sim.make_scenario([], 1, max_cars=1), jnp.float64)
        # the library's step and conversion compiled once (300 eager calls of each would
        # spend seconds dispatching single operations)
        integrate = jax.jit(lambda st, w: env.integrate(st, w, t, P))
        cartesian = jax.jit(lambda s, d, psi: trk.to_cartesian(t, s, d, psi))
        x, y, th = (float(v) for v in cartesian(state.s, state.d, state.psi))
        ref = [(x, y, th)]
        poses = [(x, y, th)]
        for w in omegas:  # test-side reference integration, not library code
            nxt = integrate(state, jnp.float64(w))
            state = env.State(nxt[0], nxt[1], nxt[2], state.done, state.collided, state.off_road)
            poses.append(tuple(float(v) for v in cartesian(*nxt)))
            # exact Cartesian unicycle at constant speed and angular velocity over dt
            x, y, th = ref[-1]
            h = P.dt
            if abs(w) < 1e-12:
                x, y = x + P.speed * h * np.cos(th), y + P.speed * h * np.sin(th)
            else:
                r = P.speed / w
                x, y = (
                    x + r * (np.sin(th + w * h) - np.sin(th)),
                    y - r * (np.cos(th + w * h) - np.cos(th)),
                )
            ref.append((x, y, th + w * h))
        poses, ref = np.array(poses), np.array(ref)
        np.testing.assert_allclose(poses[:, :2], ref[:, :2], atol=1e-6)
        np.testing.assert_allclose(np.unwrap(poses[:, 2]), ref[:, 2], atol=1e-9)
        # the Frenet state itself: back and forth through the projection
        s_, d_, _ = trk.project(t, *(jnp.float64(v) for v in ref[-1]))
        np.testing.assert_allclose(
            [float(s_), float(d_)], [float(state.s), float(state.d)], atol=1e-6
        )
        # constant speed: Cartesian step lengths are all v dt (up to the arc's chord)
        steps = np.linalg.norm(np.diff(ref[:, :2], axis=0), axis=1)
        np.testing.assert_allclose(
            np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1), steps, atol=1e-4
        )
    finally:
        jax.config.update("jax_enable_x64", True)


def curv_ff(t, rng):
    s = np.arange(300) * P.speed * P.dt
    return np.asarray(trk.curvature(t, s)) * P.speed


def test_tracks_geometry():
    c = sim.curved(1000.0, radius=150.0)
    assert float(c.length) == pytest.approx(1000.0)
    k = np.asarray(trk.curvature(c, jnp.array([50.0, 150.0, 300.0])))
    np.testing.assert_allclose(k, [0.0, 1 / 150, -1 / 150], rtol=1e-6)
    x, y, th = trk.centreline(c, jnp.array(250.0))  # end of the first arc
    assert float(th) == pytest.approx(1.0, rel=1e-5)
    assert float(x) == pytest.approx(100 + 150 * np.sin(1.0), rel=1e-5)
    assert float(y) == pytest.approx(150 * (1 - np.cos(1.0)), rel=1e-5)
    with pytest.raises(ValueError, match="radius"):
        sim.curved(radius=50.0)


def feats(s, d, cars, features="front_back", psi=0.0):
    state = env.State(jnp.array(s), jnp.array(d), jnp.array(psi), False, False, False)
    sc = sim.make_scenario(cars, max_cars=max(len(cars), 1))
    return np.asarray(sim.features(state, sc, P, features))


def test_features_hand_built():
    L = P.car_length
    # ego centre lane; cars ahead left 20 m, ahead centre 30 m, behind right 15 m
    f = feats(100.0, 0.3, [(120.0, 2), (130.0, 1), (85.0, 0)])
    np.testing.assert_allclose(f[:3], [20 - L, 30 - L, 40.0], atol=1e-5)  # front L, C, R
    assert f[3] == pytest.approx(0.3)
    np.testing.assert_allclose(f[4:], [40.0, 40.0, 15 - L], atol=1e-5)  # back L, C, R
    # right lane: no lane to the right -> 0 (a wall); features relative to the ego's lane
    f = feats(100.0, -3.5 - 0.4, [(110.0, 1)])
    np.testing.assert_allclose(f[:4], [10 - L, 40.0, 0.0, -0.4], atol=1e-5)
    assert f[6] == 0.0
    # left lane: wall on the left; the range cap
    f = feats(100.0, 3.5, [(300.0, 2)], features="front")
    assert f.shape == (4,)
    np.testing.assert_allclose(f, [0.0, 40.0, 40.0, 0.0], atol=1e-5)
    # the nearest of two cars counts; invalid slots are ignored
    sc = sim.make_scenario([(150.0, 1), (120.0, 1)], max_cars=5)
    st = env.State(jnp.array(100.0), jnp.array(0.0), jnp.array(0.0), False, False, False)
    assert float(sim.features(st, sc, P)[1]) == pytest.approx(20 - L)
    with pytest.raises(ValueError, match="features"):
        sim.features(st, sc, P, "rear")
    # a scenario with no car slots at all: every existing lane reads the sensor range
    empty = sim.make_scenario([])
    np.testing.assert_allclose(
        sim.features(st, empty, P, "front_back"), [40, 40, 40, 0, 40, 40, 40]
    )


def test_collision_and_off_road_flags():
    sc = sim.make_scenario([(100.0, 1)])
    hit = env.State(jnp.array(96.0), jnp.array(1.0), jnp.array(0.0), False, False, False)
    assert bool(sim.collides(hit, sc, P))  # |Δs| 4 < 4.9, |Δd| 1 < 2.5
    side = hit.replace(d=jnp.array(2.6))
    assert not bool(sim.collides(side, sc, P))
    turned = side.replace(psi=jnp.array(0.5))  # the rotated box reaches further sideways
    assert bool(sim.collides(turned, sc, P))
    behind = hit.replace(s=jnp.array(94.0), d=jnp.array(0.0))
    assert not bool(sim.collides(behind, sc, P))
    # driving straight into the car: collision flagged once, then the episode stops
    tr = sim.rollout(
        const_policy(0.0), None, sim.make_scenario([(100.0, 1)], 1), sim.straight(300.0), P
    )
    col = np.asarray(tr.collision)
    assert col.sum() == 1 and not np.asarray(tr.off_road).any()
    k = int(np.argmax(col))
    assert np.all(np.asarray(tr.active)[: k + 1]) and not np.any(np.asarray(tr.active)[k + 1 :])
    # steering off the road: off-road flagged, no collision
    tr = sim.rollout(
        const_policy(0.3), None, sim.make_scenario([], 2, max_cars=1), sim.straight(300.0), P
    )
    assert np.asarray(tr.off_road).sum() == 1 and not np.asarray(tr.collision).any()


@pytest.fixture(scope="module")
def drivers():
    return sim.sample_demonstrators(
        jax.random.PRNGKey(1), {"safe": 4, "inexperienced": 4, "aggressive": 4}
    )


def test_batched_rollout_equals_loop(drivers):
    t = sim.curved(400.0)
    sc = sim.sample_scenarios(jax.random.PRNGKey(2), 4, 8, t)
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    dp = jax.tree_util.tree_map(lambda a: a[::3], drivers)  # one of each mode + 1
    run = sim.make_batched_rollout(sim.driver_policy, features="front_back", policy_axis=0)
    batch = run(dp, sc, t, P, keys, 0.05)
    for i in range(4):
        one = sim.rollout(
            sim.driver_policy,
            jax.tree_util.tree_map(lambda a, i=i: a[i], dp),
            jax.tree_util.tree_map(lambda a, i=i: a[i], sc),
            t,
            P,
            features="front_back",
            key=keys[i],
            exec_noise=0.05,
        )
        for name in ("states", "features", "actions", "collision", "active"):
            np.testing.assert_allclose(getattr(batch, name)[i], getattr(one, name), atol=1e-4)


def test_scenarios_follow_the_layout_rule():
    t = sim.straight(1000.0)
    sc = sim.sample_scenarios(jax.random.PRNGKey(4), 300, 30, t, max_cars=32)
    valid = np.asarray(sc.car_valid)
    assert np.all(valid.sum(1) == 30)
    s, lane = np.asarray(sc.car_s), np.asarray(sc.car_lane)
    assert (
        s[valid].min() >= scenarios.START_CLEAR - 1.5
        and s[valid].max() <= 1000 - scenarios.END_MARGIN + 1.5
    )
    for i in range(300):
        rows = np.round((s[i][valid[i]] - 0.0) / 1.0)  # cars of a row are within ±1.5 m
        order = np.argsort(s[i][valid[i]])
        ss, ll = s[i][valid[i]][order], lane[i][valid[i]][order]
        groups = np.split(np.arange(ss.size), np.flatnonzero(np.diff(ss) > 10.0) + 1)
        prev_open = {0, 1, 2}
        last = -np.inf
        for g in groups:
            assert ss[g].min() - last >= scenarios.ROW_GAP - 3.0
            last = ss[g].max()
            blocked = set(ll[g].tolist())
            assert len(blocked) == len(g) <= 2  # never three, no two cars in one lane
            opened = {0, 1, 2} - blocked
            assert all(any(abs(a - b) <= 1 for b in opened) for a in prev_open)
            prev_open = opened
        del rows
    with pytest.raises(ValueError, match="num_cars"):
        sim.sample_scenarios(jax.random.PRNGKey(0), 2, 100, t)


def _planner_plan(sc):
    """A planner with perfect knowledge of one layout: one open lane per row, each
    reachable from the previous with at most one lane change (any feasible path, by
    dynamic programming backwards). Returns the rows' positions (then ``inf``) and the
    lane to steer to before each (then the last again)."""
    s_all, lane_all, valid = (np.asarray(a) for a in (sc.car_s, sc.car_lane, sc.car_valid))
    order = np.argsort(np.where(valid, s_all, np.inf))
    ss, ll = s_all[order][valid[order]], lane_all[order][valid[order]]
    groups = np.split(np.arange(ss.size), np.flatnonzero(np.diff(ss) > 10.0) + 1) if ss.size else []
    rows = [(ss[g].mean(), {0, 1, 2} - set(ll[g].tolist())) for g in groups]
    feasible = [set(o) for _, o in rows]
    for k in range(len(rows) - 2, -1, -1):
        feasible[k] = {a for a in feasible[k] if any(abs(a - b) <= 1 for b in feasible[k + 1])}
    lanes, cur = [], int(sc.start_lane)
    for k in range(len(rows)):
        cur = min(feasible[k], key=lambda a, c=cur: (abs(a - c), a))
        lanes.append(cur)
    row_s = np.array([r[0] for r in rows] + [np.inf])
    target = np.array(lanes + [lanes[-1] if lanes else int(sc.start_lane)], float)
    return row_s, target


def _planners_pass(t, sc):
    """Every layout of the batch ``sc`` driven by its planner (:func:`_planner_plan`),
    which reads the state (so the test drives ``env.step`` itself, all layouts in one
    compiled loop) and steers to the next row's lane once it has passed the current row;
    whether each got through without a collision or leaving the road."""
    n = sc.car_s.shape[0]
    plans = [_planner_plan(jax.tree_util.tree_map(lambda a, i=i: a[i], sc)) for i in range(n)]
    width = max(len(r) for r, _ in plans)
    row_s = np.stack([np.pad(r, (0, width - len(r)), constant_values=np.inf) for r, _ in plans])
    target = np.stack([np.pad(g, (0, width - len(g)), mode="edge") for _, g in plans])

    def one(sc, row_s, target):
        def step(state, _):
            k = jnp.searchsorted(row_s + 6.0, state.s)  # the next row not yet passed
            goal = (target[k] - 1) * trk.LANE_WIDTH
            theta = jnp.clip(jnp.arctan2(goal - state.d, 10.0), -0.5, 0.5)
            nxt = env.step(state, jnp.stack([jnp.cos(theta), jnp.sin(theta)]), sc, t, P)
            # an ended episode stays as it ended
            keep = lambda a, b: jnp.where(state.done, a, b)  # noqa: E731
            return jax.tree_util.tree_map(keep, state, nxt), None

        start = env.reset(sc, jnp.float64)
        last, _ = jax.lax.scan(step, start, None, length=env.num_steps(t, P))
        return ~last.collided & ~last.off_road

    return np.asarray(jax.jit(jax.vmap(one))(sc, jnp.asarray(row_s), jnp.asarray(target)))


@pytest.mark.parametrize("make_track", [sim.straight, sim.curved])
def test_perfect_planner_passes_every_layout(make_track):
    t = make_track(1000.0)
    sc = sim.sample_scenarios(jax.random.PRNGKey(5), 30, 30, t)
    passed = _planners_pass(t, sc)
    assert passed.all(), np.flatnonzero(~passed)


@pytest.fixture(scope="module", params=["straight", "curved"])
def behaviour(request, drivers):
    """Every demonstrator mode on 120 random scenarios with 5..30 cars."""
    t = sim.straight(1000.0) if request.param == "straight" else sim.curved(1000.0)
    n = 120
    keys = jax.random.split(jax.random.PRNGKey(6), 6)
    sc = [
        sim.sample_scenarios(k, n // 6, c, t, max_cars=30)
        for k, c in zip(keys, range(5, 31, 5), strict=True)
    ]
    sc = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *sc)
    run = sim.make_batched_rollout(sim.driver_policy, policy_axis=0)
    out = {}
    for mode in range(3):
        dp = jax.tree_util.tree_map(
            lambda a, m=mode: jnp.resize(a[4 * m : 4 * m + 4], (n,) + a.shape[1:]), drivers
        )
        tr = run(dp, sc, t, P)
        act = np.asarray(tr.active)
        out[mode] = dict(
            collided=np.asarray(tr.collision.any(1) | tr.off_road.any(1)),
            dev=float((np.abs(np.asarray(tr.lane_dev)) * act).sum() / act.sum()),
        )
    return out


def test_safe_drivers_never_collide_and_keep_the_centre(behaviour):
    assert not behaviour[sim.SAFE]["collided"].any()
    assert behaviour[sim.SAFE]["dev"] < 0.3


def test_inexperienced_drivers_avoid_cars_but_ride_off_centre(behaviour):
    assert not behaviour[sim.INEXPERIENCED]["collided"].any()
    assert behaviour[sim.INEXPERIENCED]["dev"] >= 0.6


def test_aggressive_drivers_collide_in_most_runs(behaviour):
    assert behaviour[sim.AGGRESSIVE]["collided"].mean() > 0.8


def test_sample_demonstrators_mix():
    d = sim.sample_demonstrators(jax.random.PRNGKey(0), {"safe": 2, "aggressive": 1})
    np.testing.assert_array_equal(d.mode, [0, 0, 2])
    with pytest.raises(ValueError, match="unknown demonstrator modes"):
        sim.sample_demonstrators(jax.random.PRNGKey(0), {"reckless": 1})
    with pytest.raises(ValueError, match="non-negative"):
        sim.sample_demonstrators(jax.random.PRNGKey(0), {"safe": 0})


def test_start_pose_and_random_starts():
    t = sim.straight(300.0)
    sc = sim.make_scenario([], start_lane=0, max_cars=1, start_d=0.4, start_psi=0.05)
    st = env.reset(sc)
    np.testing.assert_allclose([float(st.d), float(st.psi)], [-trk.LANE_WIDTH + 0.4, 0.05])
    scen = sim.sample_scenarios(
        jax.random.PRNGKey(3), 200, 4, t, start_offset=1.0, start_heading=0.1
    )
    d0, p0 = np.asarray(scen.start_d), np.asarray(scen.start_psi)
    assert np.abs(d0).max() <= 1.0 and np.abs(p0).max() <= 0.1
    assert d0.std() > 0.4 and p0.std() > 0.04  # uniform on ±1 m / ±0.1 rad
    # the default start (and the layouts) are unchanged by the new options
    a = sim.sample_scenarios(jax.random.PRNGKey(3), 20, 4, t)
    b = sim.sample_scenarios(jax.random.PRNGKey(3), 20, 4, t, start_offset=1.0)
    np.testing.assert_array_equal(np.asarray(a.car_s), np.asarray(b.car_s))
    np.testing.assert_array_equal(np.asarray(a.start_lane), np.asarray(b.start_lane))
    assert np.all(np.asarray(a.start_d) == 0) and np.all(np.asarray(a.start_psi) == 0)
    for bad in (dict(start_offset=-0.1), dict(start_offset=1.75), dict(start_heading=2.0)):
        with pytest.raises(ValueError, match="start_"):
            sim.sample_scenarios(jax.random.PRNGKey(0), 2, 4, t, **bad)


def test_correlated_execution_noise_sways_more_with_the_same_marginal():
    """AR(1) noise: ρ = 0 is white; with ρ > 0 the perturbation keeps its standard
    deviation but the ego drifts much further from its line."""
    t = sim.straight(1000.0)
    scen = sim.sample_scenarios(jax.random.PRNGKey(0), 64, 0, t, max_cars=1)
    keys = jax.random.split(jax.random.PRNGKey(1), 64)

    def keep_lane(params, feat):  # pure pursuit of the lane centre at 10 m
        a = -jnp.arctan(feat[3] / 10.0)
        return jnp.stack([jnp.cos(a), jnp.sin(a)])

    run = jax.jit(
        lambda rho: sim.rollout_batch(
            keep_lane, None, scen, t, P, keys=keys, exec_noise=0.05, noise_corr=rho
        )
    )
    white, red = run(0.0), run(0.9)
    dev_w = np.asarray(white.lane_dev)[np.asarray(white.active)]
    dev_r = np.asarray(red.lane_dev)[np.asarray(red.active)]
    assert np.all(np.asarray(red.active[:, -2]))  # nobody left the road
    assert dev_r.std() > 2.5 * dev_w.std()


def test_noise_gate_holds_the_perturbation_near_cars_and_the_road_edge():
    """``noise_gate``: while a car stands within the gate ahead (any lane) or beside the
    ego, the ego executes its policy's action exactly (bit for bit the noiseless
    rollout); past the last car the perturbation applies; 0 is the ungated rollout; and
    the gate keeps a swaying ego's body inside the road far more often."""
    t = sim.straight(1000.0)

    def keep_lane(params, feat):  # pure pursuit of the lane centre at 10 m
        a = -jnp.arctan(feat[3] / 10.0)
        return jnp.stack([jnp.cos(a), jnp.sin(a)])

    cars = sim.make_scenario([(s, 2) for s in (100.0, 200.0, 300.0, 400.0, 500.0)])
    key = jax.random.PRNGKey(3)
    run = partial(sim.rollout, keep_lane, None, cars, t, P, key=key, noise_corr=0.9)
    quiet, plain, gated = (
        run(exec_noise=0.0),
        run(exec_noise=0.05),
        run(exec_noise=0.05, noise_gate=1e9),
    )
    np.testing.assert_array_equal(
        np.asarray(run(exec_noise=0.05, noise_gate=0.0).states), np.asarray(plain.states)
    )
    s = np.asarray(quiet.states[:, 0])
    near = s < 500.0 + P.car_length  # a car ahead (1e9 m gate) or beside
    np.testing.assert_array_equal(np.asarray(gated.states)[near], np.asarray(quiet.states)[near])
    assert not np.array_equal(np.asarray(gated.states), np.asarray(quiet.states))
    assert not np.array_equal(np.asarray(plain.states)[near], np.asarray(quiet.states)[near])
    # the road edge: an empty road, strong correlated sway
    scen = sim.sample_scenarios(jax.random.PRNGKey(0), 64, 0, t, max_cars=1)
    keys = jax.random.split(jax.random.PRNGKey(1), 64)
    sway = jax.jit(
        lambda gate: (
            sim.rollout_batch(
                keep_lane,
                None,
                scen,
                t,
                P,
                keys=keys,
                exec_noise=0.1,
                noise_corr=0.9,
                noise_gate=gate,
            )
            .off_road.any(1)
            .sum()
        )
    )
    assert int(sway(0.0)) >= 30 and int(sway(1.0)) <= 8  # measured: 46 and 3 of 64


def test_geometry_helpers_and_typical_drivers():
    edges, dividers = sim.lane_lines()
    assert edges == (-5.25, 5.25) and dividers == (-1.75, 1.75)
    # dividers sit half a lane from the neighbouring lane centres
    centres = [float(sim.lane_centre(k)) for k in range(sim.NUM_LANES)]
    np.testing.assert_allclose(np.diff(centres) / 2 + centres[:-1], dividers)
    assert sim.car_box(100.0, 0.0) == (100.0 - P.car_length / 2, -P.car_width / 2, 4.9, 2.5)
    drawn = sim.sample_demonstrators(jax.random.PRNGKey(0), {"safe": 50, "inexperienced": 50})
    typical = sim.DriverParams.typical("safe", noise=np.mean(sim.RANGES["noise"]))
    for name, (lo, hi) in sim.RANGES.items():
        vals = np.asarray(getattr(drawn, name))
        assert lo <= vals.min() and vals.max() <= hi
        assert float(getattr(typical, name)) == pytest.approx(0.5 * (lo + hi))
    inexp = sim.DriverParams.typical(sim.INEXPERIENCED)
    assert float(inexp.offset) == pytest.approx(np.mean(sim.INEXPERIENCED_OFFSET))
    assert float(sim.DriverParams.typical("aggressive").offset) == 0.0
    for bad in (7, "reckless"):
        with pytest.raises(ValueError, match="mode must be"):
            sim.DriverParams.typical(bad)


def test_tie_break_convention():
    key, mix = jax.random.PRNGKey(3), {"safe": 40}
    # a car 20 m ahead in the centre lane, both neighbours free: the tie
    feat = jnp.array([40.0, 20.0, 40.0, 0.0])
    for tie, sign in (("left", 1.0), ("right", -1.0)):
        drivers = sim.sample_demonstrators(key, mix, tie_break=tie)
        act = jax.vmap(sim.driver_policy, in_axes=(0, None))(drivers, feat)
        assert np.all(np.sign(np.asarray(act[:, 1])) == sign), tie
    coin = sim.sample_demonstrators(key, mix, tie_break="random").prefer_left
    assert 0 < int(np.sum(coin)) < 40  # bimodal: some go left, some right
    with pytest.raises(ValueError, match="tie_break must be one of"):
        sim.sample_demonstrators(key, mix, tie_break="middle")


def test_track_dtype_is_decided_where_it_is_used():
    # regression: a track built before x64 was switched on stayed float32
    code = (
        "import jax\n"
        "from levjax import sim\n"
        "from levjax.sim.track import curvature\n"
        "tr = sim.curved(400.0)\n"
        "jax.config.update('jax_enable_x64', True)\n"
        "k = curvature(tr, 150.0)\n"
        "print(k.dtype, repr(float(k)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["float64", repr(1 / 150)], out.stderr[-1000:]


def test_car_count_cap_is_exported_and_explained():
    track = sim.straight(1000.0)
    assert sim.max_rows(track) == 17
    with pytest.raises(ValueError, match=r"\[0, 34\].*max_rows"):
        evaluate.evaluate(
            sim.driver_policy,
            sim.DriverParams.typical("safe"),
            track,
            num_cars=(35,),
            key=jax.random.PRNGKey(0),
        )


def _reference_driver(params, feat):
    """driver_policy as it was (argmin over the stacked front distances)."""
    f_left, f_centre, f_right, dev = feat[0], feat[1], feat[2], feat[3]
    blocked = f_centre < params.threshold
    left_better = (f_left > f_right) | ((f_left == f_right) & params.prefer_left)
    go_left = blocked & left_better & (f_left > f_centre)
    go_right = blocked & ~left_better & (f_right > f_centre)
    careful = jnp.where(go_left, trk.LANE_WIDTH, jnp.where(go_right, -trk.LANE_WIDTH, 0.0))
    careful = careful - params.offset
    front = jnp.stack([f_left, f_centre, f_right])
    seen = (front > 0) & (front < P.sensor_range - 0.1)
    nearest = jnp.argmin(jnp.where(seen, front, jnp.inf))
    lanes = jnp.array([trk.LANE_WIDTH, 0.0, -trk.LANE_WIDTH])
    attack = jnp.where(jnp.any(seen), lanes[nearest], 0.0)
    target = jnp.where(params.mode == sim.AGGRESSIVE, attack, careful)
    theta = jnp.clip(
        jnp.arctan2(target - dev, params.lookahead), -params.max_angle, params.max_angle
    )
    return jnp.stack([jnp.cos(theta), jnp.sin(theta)])


def _odd_scenarios(track):
    """Hand-made layouts the random ones never produce: two cars of a lane within a
    metre, cars behind the start, invalid slots among valid ones, a car off the lanes."""
    cars = [(80.0, 1), (80.5, 1), (81.0, 2), (-10.0, 0), (150.0, 0), (152.0, 0), (300.0, 5)]
    scs = [
        sim.make_scenario(cars[:k], lane, max_cars=10, start_d=dd)
        for k, lane, dd in [(7, 1, 0.0), (3, 0, 1.0), (0, 2, 0.0), (5, 0, -1.0)]
    ]
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *scs)


@pytest.mark.parametrize("name", ["straight", "curved"])
def test_rollout_features_and_collisions_equal_every_car(name):
    """A rollout finds the nearest cars through per-lane sorted stations; along its own
    trajectory, every feature vector and collision flag equals env.features /
    env.collides computed from every car, bit for bit (random layouts with noise and
    all three kinds of drivers, odd hand-made layouts, and a wild policy that sways
    and turns back)."""
    track = sim.straight(500.0) if name == "straight" else sim.curved(500.0)
    rand = sim.sample_scenarios(
        jax.random.PRNGKey(3), 12, 14, track, max_cars=16, start_offset=1.0, start_heading=0.3
    )
    odd = _odd_scenarios(track)

    def widen(a, b):
        if a.ndim < 2:
            return a
        return jnp.concatenate([a, jnp.zeros((a.shape[0], b.shape[1] - a.shape[1]), a.dtype)], 1)

    scs = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([b, widen(a, b)]), odd, rand)
    n = scs.start_lane.shape[0]
    drv = sim.sample_demonstrators(
        jax.random.PRNGKey(1), {"safe": 6, "inexperienced": 5, "aggressive": 5}
    )
    keys = jax.random.split(jax.random.PRNGKey(5), n)

    def wild(p, f):
        return jnp.array([jnp.cos(2.5 * jnp.sin(f[3] + f[1])), 1.0])

    feats_of = jax.vmap(jax.vmap(env.features, (0, None, None, None)), (0, 0, None, None))
    hits_of = jax.vmap(jax.vmap(env.collides, (0, None, None)), (0, 0, None))
    seen = []
    for features in ("front", "front_back"):
        for pol in (sim.driver_policy, wild):
            tr = sim.rollout_batch(
                pol,
                drv,
                scs,
                track,
                features=features,
                keys=keys,
                exec_noise=0.1,
                noise_corr=0.8,
                policy_axis=0,
            )
            st = np.asarray(tr.states)
            z = jnp.zeros(st.shape[:2], bool)
            states = env.State(st[..., 0], st[..., 1], st[..., 2], z, z, z)
            want = feats_of(states, scs, P, features)
            np.testing.assert_array_equal(np.asarray(tr.features), np.asarray(want))
            nxt = jax.tree_util.tree_map(lambda a: a[:, 1:], states)
            act = np.asarray(tr.active)[:, :-1]
            hits = np.asarray(hits_of(nxt, scs, P))
            np.testing.assert_array_equal(np.asarray(tr.collision)[:, :-1], hits & act)
            seen.append(np.asarray(tr.collision).any(1))
    seen = np.concatenate(seen)
    assert seen.any() and not seen.all()  # collisions and clean runs both occurred


def test_driver_policy_equals_the_argmin_version():
    """The elementwise nearest-car choice equals the argmin over the stacked distances,
    ties and unseen lanes included."""
    drv = sim.sample_demonstrators(jax.random.PRNGKey(2), {"safe": 4, "aggressive": 4})
    grid = jnp.array([0.0, 5.0, 12.0, 12.0, 39.95, 40.0])
    f = jnp.stack(jnp.meshgrid(grid, grid, grid, jnp.array([-0.4, 0.0, 0.7])), -1).reshape(-1, 4)
    new = jax.vmap(jax.vmap(sim.driver_policy, (None, 0)), (0, None))(drv, f)
    ref = jax.vmap(jax.vmap(_reference_driver, (None, 0)), (0, None))(drv, f)
    np.testing.assert_array_equal(np.asarray(new), np.asarray(ref))


def test_rollouts_spread_over_devices_equal_one_device():
    """make_batched_rollout(devices=...) over 2 CPU devices (a fresh process with
    --xla_force_host_platform_device_count=2) equals the one-device batch: an odd batch
    (padded), per-rollout noise levels and one demonstrator per rollout."""
    code = """
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np
from levjax import sim
assert len(jax.devices()) == 2
for track in (sim.straight(300.0), sim.curved(300.0)):
    scs = sim.sample_scenarios(jax.random.PRNGKey(0), 7, 4, track)
    drv = sim.sample_demonstrators(jax.random.PRNGKey(1), {"safe": 3, "inexperienced": 2,
                                                           "aggressive": 2})
    keys = jax.random.split(jax.random.PRNGKey(2), 7)
    noise = jnp.linspace(0.0, 0.1, 7)
    one = sim.make_batched_rollout(sim.driver_policy, policy_axis=0)
    two = sim.make_batched_rollout(sim.driver_policy, policy_axis=0, devices=jax.devices())
    a = one(drv, scs, track, keys=keys, exec_noise=noise)
    b = two(drv, scs, track, keys=keys, exec_noise=noise)
    assert b.states.shape == a.states.shape
    np.testing.assert_allclose(np.asarray(b.states), np.asarray(a.states), rtol=0, atol=1e-9)
    for f in ("collision", "off_road", "active"):
        np.testing.assert_array_equal(np.asarray(getattr(b, f)), np.asarray(getattr(a, f)))
    assert np.asarray(a.collision).any()
print("ok")
"""
    env_vars = {
        **os.environ,
        "XLA_FLAGS": os.environ["XLA_FLAGS"] + " --xla_force_host_platform_device_count=2",
    }
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env_vars, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "ok"
    with pytest.raises(ValueError, match="policy_axis"):
        sim.make_batched_rollout(sim.driver_policy, policy_axis=1, devices=jax.devices())


def test_scenario_layouts_are_unchanged():
    """The sampler traces the car count (one compile for every count); its layouts equal,
    bit for bit, those the count-specialised sampler drew (tests/data/scenarios_v1.npz,
    written by it in float64: 400 m and 1,000 m tracks, every edge count, several slot
    numbers, random starts)."""
    gold = np.load(os.path.join(os.path.dirname(__file__), "data", "scenarios_v1.npz"))
    cases = sorted({k.rsplit("-", 1)[0] for k in gold.files})
    # two slot numbers per track (fewer and more slots than rows hold): 4 compiles
    cases = [c for c in cases if c.split("-")[2] in ("30", "14", "36")]
    assert len(cases) > 15
    for case in cases:
        length, nc, mc = (int(v) for v in case.split("-"))
        sc = sim.sample_scenarios(
            jax.random.PRNGKey(nc * 7 + length),
            6,
            nc,
            sim.straight(float(length)),
            max_cars=mc,
            start_offset=0.5,
            start_heading=0.1,
        )
        for f in ("car_lane", "car_valid", "start_lane"):
            np.testing.assert_array_equal(np.asarray(getattr(sc, f)), gold[f"{case}-{f}"], case)
        # positions and poses are uniform draws scaled to their ranges: multiply-adds,
        # whose last bit depends on whether the CPU (and XLA) fuse them (FMA): 2 ulp
        for f in ("car_s", "start_d", "start_psi"):
            want = gold[f"{case}-{f}"]
            tol = 2 * np.spacing(np.abs(want).max(initial=1.0))
            np.testing.assert_allclose(np.asarray(getattr(sc, f)), want, rtol=0, atol=tol)


@pytest.mark.parametrize("make", [sim.straight, sim.curved])
def test_padded_track_is_the_same_road(make):
    """padded() only changes shapes: every track function gives the same values, bit for
    bit, a whole rollout the same to round-off, and a straight and a curved track share
    one shape."""
    track = make(700.0)
    pad = trk.padded(track)
    assert pad.seg_start.shape == (trk.PADDED_SEGMENTS,)
    assert pad.seg_start.shape == trk.padded(sim.curved(700.0)).seg_start.shape
    rng = np.random.default_rng(0)
    s = jnp.asarray(rng.uniform(-20.0, 720.0, 64))  # beyond both ends too
    d = jnp.asarray(rng.uniform(-5.0, 5.0, 64))
    psi = jnp.asarray(rng.uniform(-0.5, 0.5, 64))
    for f in (trk.curvature, trk.centreline):
        np.testing.assert_array_equal(np.asarray(f(pad, s)), np.asarray(f(track, s)))
    xyz = trk.to_cartesian(track, s, d, psi)
    np.testing.assert_array_equal(np.asarray(trk.to_cartesian(pad, s, d, psi)), np.asarray(xyz))
    proj = jax.vmap(trk.project, (None, 0, 0, 0))
    np.testing.assert_array_equal(np.asarray(proj(pad, *xyz)), np.asarray(proj(track, *xyz)))
    sc = sim.sample_scenarios(jax.random.PRNGKey(0), 4, 8, track, start_offset=1.0)
    drv = sim.DriverParams.typical("safe")
    a = sim.rollout_batch(sim.driver_policy, drv, sc, track)
    b = sim.rollout_batch(sim.driver_policy, drv, sc, pad)
    # the same road, a program of other shapes: XLA may order a sum or fuse a product
    # otherwise (at a low optimisation level it does), so the states agree to at most one
    # rounding per step of each state's own scale, and every episode ends alike
    steps = a.states.shape[1]
    scale = np.max(np.abs(np.asarray(a.states)), axis=(0, 1))
    tol = steps * np.finfo(np.asarray(a.states).dtype).eps * scale
    assert np.all(np.abs(np.asarray(a.states) - np.asarray(b.states)) <= tol)
    for field in ("collision", "off_road", "active"):
        np.testing.assert_array_equal(np.asarray(getattr(a, field)), np.asarray(getattr(b, field)))
    with pytest.raises(ValueError, match="segments"):
        trk.padded(sim.curved(700.0), segments=2)


# --- the float32 fast path (levjax.sim._trig, windowed projection) --------------------


def test_float32_trigonometry_is_within_a_few_ulps_and_float64_is_xlas():
    from levjax.sim import _trig

    rng = np.random.default_rng(0)
    x = np.concatenate([np.linspace(-50, 50, 200_001), rng.uniform(-1e4, 1e4, 100_000)])
    x32 = x.astype(np.float32)
    ref = x32.astype(np.float64)  # the exact values at the float32 inputs
    s, c = (np.asarray(v, np.float64) for v in jax.jit(_trig.sincos)(x32))
    assert _trig.sincos(x32)[0].dtype == jnp.float32
    # |sin| <= 1: a float32 ulp there is 6e-8; the polynomials are good to about 1.3 ulp
    assert np.abs(s - np.sin(ref)).max() < 1.2e-7 and np.abs(c - np.cos(ref)).max() < 1.2e-7
    y32 = (rng.normal(size=100_000) * rng.choice([1e-3, 1.0, 1e3], 100_000)).astype(np.float32)
    xx32 = (rng.normal(size=100_000) * rng.choice([1e-3, 1.0, 1e3], 100_000)).astype(np.float32)
    y32[:4], xx32[:4] = [0.0, 0.0, -0.0, 1.0], [1.0, -1.0, -1.0, 0.0]
    a = np.asarray(jax.jit(_trig.arctan2)(y32, xx32), np.float64)
    want = np.arctan2(y32.astype(np.float64), xx32.astype(np.float64))
    assert np.abs(a - want).max() < 4e-7  # XLA's own float32 arctan2: 2.5e-7
    w = np.asarray(jax.jit(_trig.wrap)(x32), np.float64)
    dw = np.abs(w - np.arctan2(np.sin(ref), np.cos(ref)))
    assert np.minimum(dw, 2 * np.pi - dw).max() < 2e-7  # the same angle
    # in [-π, π] up to the float32 rounding of x / 2π (about 2e-7 of its turns)
    assert np.all(np.abs(w) <= np.pi + 2 * np.pi * 2e-7 * (1 + np.abs(ref) / (2 * np.pi)))
    # float64: XLA's functions themselves, bit for bit (the pipeline's rollouts)
    x64 = jnp.asarray(x[:1000])
    assert np.array_equal(_trig.sincos(x64)[0], jnp.sin(x64))
    assert np.array_equal(_trig.arctan2(x64, x64[::-1]), jnp.arctan2(x64, x64[::-1]))
    assert np.array_equal(_trig.wrap(x64), jnp.arctan2(jnp.sin(x64), jnp.cos(x64)))


@pytest.mark.parametrize("make", [sim.curved, lambda n: trk.padded(sim.curved(n))])
def test_windowed_projection_equals_the_search_over_every_segment(make):
    track = make(1000.0)
    rng = np.random.default_rng(3)
    s = rng.uniform(-5.0, 1005.0, 4000)
    d = rng.uniform(-6.0, 6.0, 4000)
    psi = rng.uniform(-1.0, 1.0, 4000)
    x, y, h = sim.to_cartesian(track, s, d, psi)
    step = rng.uniform(-2.5, 2.5, 4000)  # the arc length a rollout passes: a step before

    def both(x, y, h, hint):
        return trk.project(track, x, y, h), trk.project(track, x, y, h, near=hint)

    every, window = jax.jit(jax.vmap(both))(x, y, h, s - step)
    # the same segment's arithmetic, gathered two ways: XLA may contract it into fused
    # multiply-adds differently in each (jax 0.10: 1 ulp on 7 % of the points), so equal
    # to a few ulps of the largest value (s reaches 1,005 m)
    for a, b in zip(every, window, strict=True):
        a, b = np.asarray(a), np.asarray(b)
        ulps = 8 * np.finfo(a.dtype).eps * max(1.0, np.abs(a).max())
        np.testing.assert_allclose(a, b, rtol=0, atol=ulps)
    np.testing.assert_allclose(np.asarray(every[0]), s, atol=1e-6)


FLOAT32_ROLLOUTS = """
import json, sys
import numpy as np, jax
from levjax import sim
z = np.load(sys.argv[1])
out = {}
for name, track in (("straight", sim.straight(1000.0)), ("curved", sim.curved(1000.0))):
    sc = sim.Scenario(**{k: jax.numpy.asarray(z[f"{name}_sc_{k}"]) for k in
                         ("car_s", "car_lane", "car_valid", "start_lane", "start_d", "start_psi")})
    dp = sim.DriverParams(**{k[len(name) + 4:]: jax.numpy.asarray(z[k]) for k in z.files
                             if k.startswith(f"{name}_dp_")})
    tr = sim.make_batched_rollout(sim.driver_policy, policy_axis=0)(dp, sc, track)
    both = np.asarray(tr.active) & z[f"{name}_active"]
    diff = np.abs(np.asarray(tr.states, np.float64) - z[f"{name}_states"])[..., :2][both]
    ended = np.asarray(tr.collision).any(-1) | np.asarray(tr.off_road).any(-1)
    out[name] = {"dtype": str(tr.states.dtype), "median": float(np.median(diff)),
                 "same": float(np.mean(ended == z[f"{name}_ended"])),
                 "ended": float(np.mean(z[f"{name}_ended"]))}
print(json.dumps(out))
"""


def test_float32_rollouts_stay_within_the_float32_tolerance_of_float64(tmp_path):
    """The float32 fast path (polynomial trigonometry) against float64 rollouts (XLA's
    functions) of the same mixed drivers and layouts: the positions differ by a median
    below 1e-3 m (float32 round-off; the rollout before the fast path differed from
    float64 by 8e-4 m here on the straight track, 6e-5 m on the curved one) and the same
    episodes end in a collision or off the road (99.9 % over 1,024 episodes, measured)."""
    N = 256
    arrays = {}
    for name, track in (("straight", sim.straight(1000.0)), ("curved", sim.curved(1000.0))):
        sc = sim.sample_scenarios(jax.random.PRNGKey(7), N, 30, track)
        mix = {"safe": N // 2, "inexperienced": N // 4, "aggressive": N // 4}
        dp = sim.sample_demonstrators(jax.random.PRNGKey(8), mix)
        tr = sim.make_batched_rollout(sim.driver_policy, policy_axis=0)(dp, sc, track)
        assert tr.states.dtype == jnp.float64
        arrays |= {f"{name}_sc_{k}": np.asarray(getattr(sc, k)) for k in sc.__dataclass_fields__}
        arrays |= {f"{name}_dp_{k}": np.asarray(getattr(dp, k)) for k in dp.__dataclass_fields__}
        arrays[f"{name}_states"] = np.asarray(tr.states)
        arrays[f"{name}_active"] = np.asarray(tr.active)
        arrays[f"{name}_ended"] = np.asarray(tr.collision).any(-1) | np.asarray(tr.off_road).any(-1)
    np.savez(tmp_path / "ref.npz", **arrays)
    env32 = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    run = subprocess.run(
        [sys.executable, "-c", FLOAT32_ROLLOUTS, str(tmp_path / "ref.npz")],
        capture_output=True, text=True, env=env32, timeout=600,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    import json

    got = json.loads(run.stdout.strip().splitlines()[-1])
    for name, g in got.items():
        assert g["dtype"] == "float32" and g["ended"] > 0.1, (name, g)  # aggressive crash
        assert g["median"] < 1e-3 and g["same"] >= 0.99, (name, g)
