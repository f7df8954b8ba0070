"""A bad number never scores as good: a policy output that is ever NaN or inf makes its
run a failure, and everything the project writes is strict JSON."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import baselines, cli, evaluate, policies, sim
from levjax._io import dumps_json, write_json

TRACK = sim.straight(300.0)
ARGS = dict(num_cars=(0, 4), runs=3, key=jax.random.PRNGKey(0))


def test_a_policy_that_outputs_only_nan_collides_in_every_run():
    nan = lambda params, feats: jnp.array([jnp.nan, jnp.nan])  # noqa: E731
    s = evaluate.evaluate(nan, None, TRACK, **ARGS)
    assert np.asarray(s.collision_ratio).tolist() == [1.0, 1.0]
    assert np.asarray(s.non_finite_runs).tolist() == [3, 3] and bool(np.all(s.non_finite))
    assert np.all(np.isfinite(np.asarray(s.lane_deviation)))  # no step counts: 0, not NaN
    json.loads(dumps_json(s.as_dict()))


def test_a_policy_that_turns_nan_later_fails_from_there():
    """Finite until a car is within 35 m ahead, NaN from then: the run fails, and its lane
    deviation and progress stop at the last finite step."""

    def late(params, feats):
        near = jnp.min(feats[:3]) < 35.0
        return jnp.where(near, jnp.array([jnp.nan, 0.0]), jnp.array([1.0, 0.0]))

    keep = lambda params, feats: jnp.array([1.0, 0.0])  # noqa: E731
    scen = evaluate.scenarios(ARGS["key"], TRACK, (4,), 3)
    good = evaluate.evaluate(keep, None, TRACK, num_cars=(4,), runs=3, key=ARGS["key"])
    bad, traj = evaluate.evaluate(
        late, None, TRACK, num_cars=(4,), runs=3, key=ARGS["key"], return_trajectories=True
    )
    ever = np.asarray(jnp.any(~jnp.isfinite(traj.actions).all(-1) & traj.active, -1))[0]
    assert ever.any()  # the test drives where a car comes within 35 m
    np.testing.assert_array_equal(np.asarray(bad.non_finite)[0], ever)
    np.testing.assert_array_equal(np.asarray(bad.collided)[0], ever | np.asarray(good.collided)[0])
    assert np.all(np.asarray(bad.progress)[0][ever] < np.asarray(good.progress)[0][ever])
    assert np.all(np.isfinite(np.asarray(bad.run_deviation)))
    assert scen.car_s.shape[0] == 3


def test_finite_policies_score_as_before():
    keep = lambda params, feats: jnp.array([1.0, 0.0])  # noqa: E731
    s, traj = evaluate.evaluate(keep, None, TRACK, **ARGS, return_trajectories=True)
    assert int(np.sum(s.non_finite_runs)) == 0
    crashed = np.asarray(jnp.any(traj.collision | traj.off_road, -1))
    np.testing.assert_array_equal(np.asarray(s.collided), crashed)
    active = np.asarray(traj.active)
    dev = np.abs(np.asarray(traj.lane_dev)) * active
    np.testing.assert_allclose(s.run_deviation, dev.sum(-1) / np.maximum(active.sum(-1), 1))


def test_the_command_scores_a_nan_policy_as_failed_and_writes_strict_json(
    policy_data, tmp_path, capsys
):
    x, y, _ = policy_data
    fn, params = baselines.make_policy("knn", x, y)  # no training: the suite's shared
    # policies (conftest's `trained`) would be trained again in this test process
    broken = params.replace(y=jnp.full_like(params.y, jnp.nan))
    card = policies.make_card("knn", "front", broken, x=x, y=y, extra={"runs": 2})
    path = policies.save(tmp_path / "nan.npz", fn, broken, card)
    args = ["evaluate", str(path), "--length", "300", "--cars", "0", "4", "--json"]
    assert cli.main(args) == 0
    got = json.loads(capsys.readouterr().out)  # strict: a NaN would not parse as JSON
    assert got["collision_ratio"] == [1.0, 1.0] and got["non_finite_runs"] == [2, 2]
    assert cli.main(args[:-1]) == 0
    captured = capsys.readouterr()
    assert "NaN or inf in 4 of 4 runs" in captured.err


def test_strict_json_names_the_bad_value(tmp_path):
    with pytest.raises(ValueError, match=r"\['a'\]\[1\] \(nan\)"):
        dumps_json({"a": [1.0, float("nan")]})
    target = tmp_path / "r.json"
    target.write_text("{}")
    with pytest.raises(ValueError, match="inf"):
        write_json(target, {"b": float("inf")})
    assert target.read_text() == "{}"  # the old file is untouched


def test_members_score_each_stacked_policy_on_the_same_scenarios(policy_data):
    """``members=True``: K initialisations of one network (one vmapped training call)
    scored in one call equal each member scored on its own, exactly; the ensemble of K
    equal members is that member; a ragged stack is refused."""
    x, y, gamma = policy_data
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    fn, nets = baselines.make_policy(
        "leveraged_dnn", x, y, gamma, key=keys, hidden=(8, 8), epochs=5
    )
    track, key = sim.straight(300.0), jax.random.PRNGKey(0)
    grid = dict(num_cars=(2, 4), runs=3, key=key)
    both = evaluate.evaluate(fn, nets, track, members=True, **grid)
    assert both.collided.shape == (3, 2, 3) and both.collision_ratio.shape == (3, 2)
    for i in range(3):
        member = jax.tree_util.tree_map(lambda a, i=i: a[i], nets)
        one = evaluate.evaluate(fn, member, track, **grid)
        for name in ("collided", "run_deviation", "progress"):
            np.testing.assert_array_equal(getattr(both, name)[i], getattr(one, name))
    first = jax.tree_util.tree_map(lambda a: a[:1], nets)
    same = jax.tree_util.tree_map(lambda a: jnp.concatenate([a] * 4), first)
    np.testing.assert_allclose(
        baselines.ensemble(fn)(same, x[:7]),
        fn(jax.tree_util.tree_map(lambda a: a[0], first), x[:7]),
        rtol=1e-12,
    )
    assert baselines.ensemble(fn) is baselines.ensemble(fn)  # one function: one compile
    ragged = {"a": jnp.zeros((3, 2)), "b": jnp.zeros((2,))}
    with pytest.raises(ValueError, match="members=True"):
        evaluate.evaluate(lambda p, f: jnp.array([1.0, 0.0]), ragged, track, members=True, **grid)
