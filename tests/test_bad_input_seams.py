"""Hostile input at the seams between areas: the pipeline's Config and seeds, the
Gymnasium envs' seeds, the recipes, saved policies of user learners (each test fails
without its fix)."""

import dataclasses

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import experiment

TINY = experiment.config_for(
    "demo",
    feature_sets=("front",),
    policies=("knn",),
    per_demonstrator=2,
    gp_partitions=1,
    dnn_partitions=1,
    collect_cars=(2,),
    car_counts=(2,),
    trajectory_cars=2,
    runs=1,
    track_length=200.0,
)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("seed", 1.5, "seed must be an integer"),
        ("seed", True, "seed must be an integer"),
        ("seed", 2**64, "seed must be an integer in"),
        ("dnn_partitions", 2.5, "dnn_partitions must be an integer"),
        ("gp_partitions", 0, "gp_partitions must be an integer >= 1"),
        ("per_demonstrator", True, "per_demonstrator"),
        ("epochs", 0, "epochs must be an integer >= 1"),
        ("inits", 0, "inits must be an integer >= 1"),
        ("runs", 2.0, "runs must be an integer"),
        ("feature_sets", (), "feature_sets must be a non-empty"),
        ("feature_sets", ("front", "front"), "feature_sets must be a non-empty .*distinct"),
        ("policies", ("knn", "knn"), "policies must be a non-empty .*distinct"),
    ],
)
def test_run_refuses_bad_config_fields_before_any_work(tmp_path, field, value, match):
    cfg = dataclasses.replace(TINY, **{field: value})
    with pytest.raises(ValueError, match=match):
        experiment.run(cfg, tmp_path / "out", progress=False, plots=False)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("seeds", "match"),
    [([1.5], "seeds must be an integer"), ([True, 2], "seeds must be an integer"), (3, "seeds")],
)
def test_run_seeds_refuses_non_integer_seeds(tmp_path, seeds, match):
    with pytest.raises(ValueError, match=match):
        experiment.run_seeds(TINY, seeds, tmp_path / "out", progress=False, plots=False)
    assert not (tmp_path / "out").exists()


def test_gym_reset_refuses_a_negative_seed():
    lgym = pytest.importorskip("levjax.gym")
    env = lgym.TrackDriveEnv(length=200.0, num_cars=2)
    with pytest.raises(ValueError, match="seed must be >= 0"):
        env.reset(seed=-1)
    envs = lgym.TrackDriveVectorEnv(2, length=200.0, num_cars=2)
    with pytest.raises(ValueError, match="seed must be >= 0"):
        envs.reset(seed=-1)
    with pytest.raises(ValueError, match="seed must be >= 0"):
        envs.reset(seed=[0, np.int64(-3)])


def _tanh_first_two(params, x):
    return jnp.tanh(x[:, :2] + params["array"])


@flax.struct.dataclass
class _OnlyArray:
    array: jax.Array


def _only_array_fn(params, x):
    return jnp.tanh(x[:, :2] + params.array)


def _plain_fn(params, x):
    return jnp.tanh(x[:, :2] * params["w"])


@pytest.fixture(scope="module")
def user_learners():
    from levjax import policies

    policies.register_policy_fn("seams_dict_array", _tanh_first_two)
    policies.register_policy_fn("seams_only_array", _only_array_fn)
    policies.register_policy_fn("seams_plain", _plain_fn)
    policies.register_type(_OnlyArray)
    x = np.random.default_rng(0).normal(size=(12, 4))
    return policies, x, policies.make_card("seams", "front", {}, x=x, y=np.tanh(x[:, :2]))


@pytest.mark.parametrize(
    ("fn", "params"),
    [(_tanh_first_two, {"array": np.zeros(2)}), (_only_array_fn, _OnlyArray(np.zeros(2)))],
)
def test_policy_round_trip_with_a_key_or_field_named_array(tmp_path, user_learners, fn, params):
    policies, x, card = user_learners
    fn2, params2, _ = policies.load(policies.save(tmp_path / "p.npz", fn, params, card))
    np.testing.assert_array_equal(fn(params, x), fn2(params2, x))


def test_policy_save_refuses_what_load_refuses(tmp_path, user_learners):
    policies, _, card = user_learners
    params = {"w": np.ones(2), "c": np.ones(2) * 1j}
    with pytest.raises(ValueError, match="only bool, integer and float arrays.*complex128"):
        policies.save(tmp_path / "p.npz", _plain_fn, params, card)
    assert not (tmp_path / "p.npz").exists()
    for name in (7, "", None):
        with pytest.raises(ValueError, match="name must be a non-empty string"):
            policies.register_policy_fn(name, lambda p, x: x[:, :2])


@pytest.mark.parametrize(
    ("field", "value"),
    [("noise_scales", "1"), ("noise_scales", [[1.0]]), ("lengthscale_scales", [True, True])],
)
def test_select_hyperparameters_refuses_odd_scale_lists(field, value):
    from levjax import gp, selection

    x = np.random.default_rng(0).normal(size=(12, 2))
    base = gp.GPParams.create(lengthscale=np.ones(2))
    with pytest.raises(ValueError, match=field):
        selection.select_hyperparameters(
            x, np.sin(x[:, :1]), np.repeat(np.arange(3), 4), base=base, **{field: value}
        )


@pytest.mark.parametrize("flag", ["members", "return_trajectories"])
def test_evaluate_refuses_a_non_bool_flag(flag):
    from levjax import baselines, sim
    from levjax import evaluate as ev

    xs = np.random.default_rng(0).normal(size=(8, 4))
    fn, prm = baselines.make_policy("knn", xs, np.tanh(xs[:, :2]), k=2)
    with pytest.raises(ValueError, match=f"{flag} must be True or False"):
        ev.evaluate(
            fn,
            prm,
            sim.straight(200.0),
            num_cars=(2,),
            runs=1,
            key=jax.random.PRNGKey(0),
            **{flag: "yes"},
        )


def test_absurd_feature_counts_and_grids_are_refused_before_any_allocation():
    """num_features = 10**12 hung for minutes and a grid of 10**9 + 1 candidates ran out
    of memory inside XLA; both are refused by name before anything is allocated."""
    from levjax import approx, leverage

    with pytest.raises(ValueError, match="num_features must be at most 65,536"):
        approx.RandomFeatures(jax.random.key(0), num_features=10**12).checked()
    approx.RandomFeatures(jax.random.key(0), num_features=approx.MAX_NUM_FEATURES).checked()
    for grid in (10**9 + 1, np.linspace(-1.0, 1.0, leverage.MAX_GRID + 2)):
        with pytest.raises(ValueError, match="grid must be at most 10,001 candidates"):
            leverage.make_grid(grid)
    assert leverage.make_grid(leverage.MAX_GRID).shape == (leverage.MAX_GRID,)
