"""Bad input to the simulator, data collection, evaluation, networks, the expertise
learners and Gymnasium: a ValueError naming the argument, never a silently wrong result
or a crash deep inside JAX. Tiny sizes: most checks run before anything compiles."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import data, evaluate, expertise, nn, preprocessing, selection, sim
from levjax.preprocessing import Standardizer

K = jax.random.PRNGKey(0)
TRACK = sim.straight(300.0)
RNG = np.random.default_rng(0)
X4 = RNG.normal(size=(40, 4))
Y2 = RNG.normal(size=(40, 2))


def keep_lane(p, f):
    return jnp.array([1.0, 0.0])


@pytest.fixture(scope="module")
def net():
    """A 1-head network on 4 inputs (untrained: only shapes matter)."""
    params = nn.init_mlp(K, 4, 2, (8,))
    return nn.MLPPolicy(params, Standardizer(jnp.zeros(4), jnp.ones(4)), (8,), 1)


# --- policy outputs: shape-checked where they enter (defects 2 and 16) ---------------


@pytest.mark.parametrize("out", [[1.0], [1.0, 0.0, 0.0], 1.0, [[1.0, 0.0]]])
def test_evaluate_refuses_a_policy_output_that_is_not_a_heading(out):
    with pytest.raises(ValueError, match=r"policy_fn '<lambda>'.*shape \(2,\).*got .*shape"):
        evaluate.evaluate(lambda p, f: jnp.array(out), None, TRACK, num_cars=(0, 2), runs=3, key=K)


def test_a_two_head_card_on_a_one_head_network_is_refused(net):
    two = dataclasses.replace(net, heads=2)  # 2 outputs read as 2 heads: a width-1 action
    with pytest.raises(ValueError, match=r"shape \(2,\).*got .*shape \(1,\)"):
        evaluate.evaluate(nn.apply_mlp, two, TRACK, num_cars=(0,), runs=2, key=K)
    with pytest.raises(ValueError, match="heads"):
        nn.apply_mlp(dataclasses.replace(net, heads=3), jnp.zeros(4))
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 4\)"):
        nn.apply_mlp(net, jnp.zeros((5, 1)))  # would broadcast to 4 features


@pytest.mark.parametrize("out", [[1.0], 1.0])
def test_a_demonstrator_of_the_wrong_width_is_named(out):
    dm = data.Demonstrator("m", lambda p, f: jnp.array(out), jnp.zeros(2))
    with pytest.raises(ValueError, match=r"Demonstrator 'm'.*shape \(2,\).*got .*shape"):
        data.collect(K, TRACK, {}, demonstrators=[dm], per_demonstrator=5, num_cars=2)


def test_sim_step_refuses_a_bad_action():
    scen = sim.make_scenario([])
    state = sim.reset(scen)
    for bad in ([1.0], [1.0, 0.0, 0.0], [np.nan, 0.0], [np.inf, 1.0]):
        with pytest.raises(ValueError, match="action"):
            sim.step(state, jnp.array(bad), scen, TRACK)
    with pytest.raises(ValueError, match=r"feat must be .*F >= 4"):
        sim.driver_policy(sim.DriverParams.typical("safe"), jnp.zeros(3))


# --- non-finite demonstrations (defect 3) ---------------------------------------------


def test_nan_actions_of_a_demonstrator_are_refused_naming_it():
    dm = data.Demonstrator("m", lambda p, f: jnp.array([jnp.nan, 0.0]), jnp.zeros(2))
    with pytest.raises(ValueError, match=r"'m' demonstrator.*NaN or inf"):
        data.collect_partitions(K, 1, TRACK, {}, demonstrators=[dm], per_demonstrator=5, num_cars=2)


def test_save_refuses_what_load_would_refuse(tmp_path):
    """A hand-built Demonstrations with NaN (or inconsistent shapes) is refused before
    anything is written, instead of a file that :func:`data.load` then refuses."""
    x, y = np.zeros((4, 7)), np.tile([1.0, 0.0], (4, 1))
    ids, modes = np.arange(4), np.zeros(4, int)
    good = data.Demonstrations(x, y, ids, modes, mode_names=("safe",))
    bad_x = x.copy()
    bad_x[2, 3] = np.nan
    for demos, match in [
        (good.replace(x=bad_x), r"x\[2, 3\] is nan"),
        (good.replace(y=y[:3]), "y must have shape"),
        (good.replace(mode=modes + 1), "mode ids outside"),
    ]:
        path = tmp_path / "d.npz"
        with pytest.raises(ValueError, match=match):
            data.save(path, demos)
        assert not path.exists()
    data.save(tmp_path / "ok.npz", good)
    assert data.load(tmp_path / "ok.npz").x.shape == (4, 7)


def test_bad_demonstrator_arguments_are_refused_up_front():
    fn = keep_lane

    def collect(dm):
        data.collect(K, TRACK, {}, demonstrators=[dm], per_demonstrator=5, num_cars=2)

    for kw, match in [
        (dict(noise=np.nan), "'m': noise"),
        (dict(noise=np.inf), "'m': noise"),
        (dict(noise=-0.1), "'m': noise"),
        (dict(noise=[0.1]), r"noise must be a number or have shape \(2,\)"),
        (dict(noise_gate=np.inf), "noise_gate"),
    ]:
        with pytest.raises(ValueError, match=match):
            collect(data.Demonstrator("m", fn, jnp.zeros(2), **kw))
    with pytest.raises(ValueError, match="'m': params contains NaN"):
        collect(data.Demonstrator("m", fn, {"a": jnp.array([0.0, jnp.nan])}))
    with pytest.raises(ValueError, match="mode must be a non-empty string"):
        collect(data.Demonstrator(3, fn, jnp.zeros(2)))
    with pytest.raises(ValueError, match="policy_fn must be callable"):
        collect(data.Demonstrator("m", None, jnp.zeros(2)))
    with pytest.raises(ValueError, match="Demonstrator objects"):
        data.mode_names([keep_lane])


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(num_partitions=1.5), "num_partitions"),
        (dict(num_partitions=True), "num_partitions"),
        (dict(per_demonstrator=2.5), "per_demonstrator"),
        (dict(per_demonstrator=True), "per_demonstrator"),
        (dict(num_cars=2.0), "num_cars"),
        (dict(num_cars=[2, True]), "num_cars"),
        (dict(num_cars=99), r"num_cars must be in \[0, 8\]"),
        (dict(episodes=4.5), "episodes"),
        (dict(episodes=True), "episodes"),
        (dict(noise_scale=np.inf), "noise_scale"),
        (dict(noise_time=np.inf), "noise_time"),
        (dict(noise_time=np.nan), "noise_time"),
        (dict(noise_gate=np.inf), "noise_gate"),
        (dict(mix={"safe": 1.5}), r"mix\['safe'\]"),
        (dict(mix={"safe": True}), r"mix\['safe'\]"),
        (dict(mix=["safe"]), "mix must be a dict"),
        (dict(key=jnp.zeros((0, 2), jnp.uint32)), "key must be a PRNG key"),
        (dict(sim_params=sim.SimParams(dt=np.nan)), r"sim_params\.dt"),
        (dict(inexperienced_offset=(0.7,)), "inexperienced_offset"),
    ],
)
def test_collect_refuses_bad_counts_and_numbers(kw, match):
    args = dict(
        key=K, num_partitions=1, track=TRACK, mix={"safe": 1}, per_demonstrator=5, num_cars=2
    )
    with pytest.raises(ValueError, match=match):
        data.collect_partitions(**(args | kw))


# --- training hyperparameters and leverages (defects 12, 13, low) ---------------------


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(learning_rate=float("inf")), "learning_rate"),
        (dict(learning_rate=float("nan")), "learning_rate"),
        (dict(learning_rate="0.1"), "learning_rate"),
        (dict(weight_decay=float("nan")), "weight_decay"),
        (dict(weight_decay=float("inf")), "weight_decay"),
        (dict(epochs=2.5), "epochs"),
        (dict(epochs=True), "epochs"),
        (dict(hidden=(8.5,)), r"hidden\[0\]"),
        (dict(hidden=8), "hidden"),
        (dict(batch_size=True), "batch_size"),
        (dict(batch_size=4.0), "batch_size"),
        (dict(chunk=0), "chunk"),
        (dict(holdout=float("nan")), "holdout"),
        (dict(dtype=jnp.int32), "dtype must be one of"),
        (dict(dtype=jnp.float16), "dtype must be one of"),
        (dict(dtype=jnp.bfloat16), "dtype must be one of"),
        (dict(patience=1.5, holdout=0.5, groups=np.arange(40) % 4), "patience"),
        (dict(holdout=0.5, groups=np.full(40, np.nan)), "groups must be integer or string"),
        (dict(holdout=0.5, groups=np.arange(40) % 4 + 0.5), "groups must be integer or string"),
    ],
)
def test_train_refuses_bad_hyperparameters(kw, match):
    with pytest.raises(ValueError, match=match):
        nn.train(K, X4, Y2, **(dict(hidden=(8,), epochs=5) | kw))


def test_train_refuses_leverages_with_nothing_to_learn():
    with pytest.raises(ValueError, match="gamma must hold a non-zero leverage"):
        nn.train(K, X4, Y2, np.zeros(40), hidden=(8,), epochs=5)
    with pytest.raises(ValueError, match="gamma must hold a non-zero leverage"):
        nn.train(K, X4, Y2, np.zeros(40), hidden=(8,), epochs=5, objective="heads")
    with pytest.raises(ValueError, match="positive leverage for objective='weighted'"):
        nn.train(K, X4, Y2, -np.ones(40), hidden=(8,), epochs=5, objective="weighted")
    val = (X4[:8], Y2[:8], np.zeros(8))  # a validation loss of 0 at every epoch
    with pytest.raises(ValueError, match="held-out leverages"):
        nn.train(K, X4, Y2, hidden=(8,), epochs=5, validation=val)


def test_train_refuses_a_diverged_training_and_empty_keys():
    with pytest.raises(ValueError, match="training diverged.*learning_rate"):
        nn.train(K, X4, Y2, hidden=(8,), epochs=3, learning_rate=1e30)
    with pytest.raises(ValueError, match="training diverged"):  # y² overflows float32
        nn.train(K, X4, Y2 * 1e20, hidden=(8,), epochs=2)
    with pytest.raises(ValueError, match="at least one key"):
        nn.train(jnp.zeros((0, 2), jnp.uint32), X4, Y2, hidden=(8,), epochs=2)
    with pytest.raises(ValueError, match="key"):
        nn.train(np.array([0, 1]), X4, Y2, hidden=(8,), epochs=2)  # int32, not a key


def test_network_building_blocks_check_their_arguments(net):
    for kw, match in [
        (dict(d=4.0), "d must be"),
        (dict(p=True), "p must be"),
        (dict(hidden=(0,)), r"hidden\[0\]"),
        (dict(dtype=jnp.int32), "dtype"),
    ]:
        args = dict(d=4, p=2, hidden=(8,)) | kw
        with pytest.raises(ValueError, match=match):
            nn.init_mlp(K, **args)
    f = lambda p, x: jnp.zeros((3, 2))  # noqa: E731
    with pytest.raises(ValueError, match=r"apply_fn must return shape \(3, 1\)"):
        nn.leveraged_loss(f, None, None, jnp.zeros((3, 1)), jnp.ones(3))
    with pytest.raises(ValueError, match=r"gamma must have shape \(3,\)"):
        nn.weighted_bc_loss(f, None, None, jnp.zeros((3, 2)), jnp.ones(1))
    with pytest.raises(ValueError, match=r"apply_fn must return shape \(3, 4\)"):
        nn.leveraged_heads_loss(f, None, None, jnp.zeros((3, 2)), jnp.ones(3))


def test_nn_save_refuses_what_load_refuses(net, tmp_path):
    bad = dataclasses.replace(net, params=jax.tree_util.tree_map(lambda a: a * jnp.nan, net.params))
    path = tmp_path / "p.msgpack"
    with pytest.raises(ValueError, match="cannot be saved.*NaN"):
        nn.save(path, bad)
    assert not path.exists()
    wrong = dataclasses.replace(net, hidden=(16,))  # the layers do not fit hidden
    with pytest.raises(ValueError, match="inconsistent layers"):
        nn.save(path, wrong)
    assert not path.exists()
    back = nn.load(nn.save(path, net))
    np.testing.assert_array_equal(nn.apply_mlp(back, X4), nn.apply_mlp(net, X4))


def test_expertise_learners_refuse_bad_hyperparameters():
    th = np.arctan2(Y2[:, 1], Y2[:, 0]) * 0.1
    y = np.stack([np.cos(th), np.sin(th)], 1)
    g = np.arange(40) % 4
    for kw, match in [
        (dict(learning_rate=float("inf")), "learning_rate"),
        (dict(epochs=True), "epochs"),
        (dict(embed=2.5), "embed"),
        (dict(num_groups=4.0), "num_groups"),
        (dict(dtype=jnp.int32), "dtype"),
        (dict(hidden=(8.0,)), "hidden"),
        (dict(batch_size=2.5), "batch_size"),
    ]:
        with pytest.raises(ValueError, match=match):
            expertise.train_ileed(K, X4, y, g, **({"hidden": (8,), "epochs": 2} | kw))
    for kw, match in [(dict(alpha=float("inf")), "alpha"), (dict(eta=float("nan")), "eta")]:
        with pytest.raises(ValueError, match=match):
            expertise.train_dwbc(K, X4, y, g == 0, hidden=(8,), epochs=2, **kw)
    # steps of 1e38 overflow float32 parameters within a few epochs
    with pytest.raises(ValueError, match="ILEED diverged"):
        expertise.train_ileed(K, X4, y, g, hidden=(8,), epochs=5, learning_rate=1e38)
    with pytest.raises(ValueError, match="DWBC diverged"):
        expertise.train_dwbc(K, X4, y, g == 0, hidden=(8,), epochs=5, learning_rate=1e38)


# --- the simulator's own arguments -----------------------------------------------------


def test_short_tracks_say_they_hold_no_car():
    assert sim.max_rows(sim.straight(50.0)) == 0
    with pytest.raises(ValueError, match=r"too short for any car.*at least 90 m"):
        sim.sample_scenarios(K, 2, 1, sim.straight(1.0))
    scs = sim.sample_scenarios(K, 2, 0, sim.straight(50.0))  # no car: fine
    assert scs.car_s.shape == (2, 0)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(num=2.5), "num must be"),
        (dict(num=True), "num must be"),
        (dict(num=0), "num must be"),
        (dict(num_cars=2.0), "num_cars"),
        (dict(num_cars=True), "num_cars"),
        (dict(max_cars=4.0), "max_cars"),
        (dict(start_offset=float("nan")), "start_offset"),
        (dict(key=jax.random.split(K, 2)), "key must be a PRNG key"),
    ],
)
def test_sample_scenarios_refuses_bad_arguments(kw, match):
    args = dict(key=K, num=2, num_cars=2, track=TRACK) | kw
    with pytest.raises(ValueError, match=match):
        sim.sample_scenarios(**args)


def test_rollouts_refuse_bad_arguments():
    scen = sim.make_scenario([])
    for kw, match in [
        (dict(horizon=0), "horizon"),
        (dict(horizon=2.5), "horizon"),
        (dict(exec_noise=float("nan"), key=K), "exec_noise"),
        (dict(exec_noise=-1.0, key=K), "exec_noise"),
        (dict(exec_noise=0.1), "needs a key"),
        (dict(noise_corr=1.0, key=K), "noise_corr"),
        (dict(noise_gate=float("inf")), "noise_gate"),
        (dict(episode=1.5), "episode"),
        (dict(key=jnp.zeros(3, jnp.uint32)), "key must be a PRNG key"),
    ]:
        with pytest.raises(ValueError, match=match):
            sim.rollout(keep_lane, None, scen, TRACK, **kw)
    for params, match in [
        (sim.SimParams(dt=0.0), r"sim_params\.dt"),
        (sim.SimParams(speed=float("inf")), r"sim_params\.speed"),
        (sim.SimParams(car_width=float("nan")), r"sim_params\.car_width"),
    ]:
        with pytest.raises(ValueError, match=match):
            sim.rollout(keep_lane, None, scen, TRACK, params)
    scs = sim.sample_scenarios(K, 3, 2, TRACK)
    for kw, match in [
        (dict(keys=jax.random.split(K, 2)), "keys must hold 3"),
        (dict(keys=jnp.zeros((0, 2), jnp.uint32)), "at least one key"),
        (dict(exec_noise=jnp.ones(2)), r"exec_noise must be a number or have shape \(3,\)"),
        (dict(policy_axis=0), "policy_params with policy_axis=0 must hold 3"),
        (dict(episodes=jnp.arange(2)), "episodes"),
    ]:
        with pytest.raises(ValueError, match=match):
            sim.rollout_batch(keep_lane, jnp.zeros((2, 1)), scs, TRACK, **kw)
    run = sim.make_batched_rollout(keep_lane)
    with pytest.raises(ValueError, match="needs keys"):
        run(None, scs, TRACK, exec_noise=0.1)


def test_tracks_drivers_and_hand_made_scenarios_refuse_bad_numbers():
    for call, match in [
        (lambda: sim.straight(float("nan")), "length"),
        (lambda: sim.straight("300"), "length"),
        (lambda: sim.curved(1000.0, radius=float("inf")), "radius"),
        (lambda: sim.curved(float("inf")), "length"),
        (lambda: sim.DriverParams.typical(True), "mode must be"),
        (lambda: sim.DriverParams.typical(1.5), "mode must be"),
        (lambda: sim.DriverParams.typical("safe", noise=float("nan")), "noise"),
        (lambda: sim.sample_demonstrators(K, {"safe": 2.5}), r"mix\['safe'\]"),
        (lambda: sim.sample_demonstrators(K, {"safe": True}), r"mix\['safe'\]"),
        (lambda: sim.sample_demonstrators(K, {"safe": 1}, inexperienced_offset=(0.7,)), "offset"),
        (lambda: sim.make_scenario([(float("nan"), 1)]), r"cars\[0\] s"),
        (lambda: sim.make_scenario([(50.0, 1.5)]), r"cars\[0\] lane"),
        (lambda: sim.make_scenario([], start_lane=3), "start_lane"),
        (lambda: sim.make_scenario([], start_lane=True), "start_lane"),
        (lambda: sim.make_scenario([], start_d=float("inf")), "start_d"),
        (lambda: sim.make_scenario([], max_cars=2.0), "max_cars"),
        (lambda: sim.num_steps(TRACK, sim.SimParams(dt=0.0)), r"sim_params\.dt"),
        (lambda: sim.reset(sim.make_scenario([]), jnp.int32), "dtype"),
        (lambda: sim.feature_dim(["front"]), "features must be one of"),
        (lambda: sim.car_box(float("nan"), 0.0), "s must be"),
        (lambda: sim.from_segments(["a"], [0.0]), "lengths and curvatures"),
    ]:
        with pytest.raises(ValueError, match=match):
            call()


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(runs=2.5), "runs"),
        (dict(runs=True), "runs"),
        (dict(runs=0), "runs"),
        (dict(num_cars=[2.0]), "num_cars"),
        (dict(num_cars=[True]), "num_cars"),
        (dict(num_cars=[]), "num_cars"),
        (dict(key=jnp.zeros((0, 2), jnp.uint32)), "key"),
        (dict(sim_params=sim.SimParams(speed=float("inf"))), r"sim_params\.speed"),
    ],
)
def test_evaluate_refuses_bad_counts_and_numbers(kw, match):
    args = dict(num_cars=(0, 2), runs=2, key=K) | kw
    with pytest.raises(ValueError, match=match):
        evaluate.evaluate(keep_lane, None, TRACK, **args)
    with pytest.raises(ValueError, match="policy_fn must be callable"):
        evaluate.evaluate(None, None, TRACK, key=K)


def test_gym_envs_check_their_configuration():
    gym = pytest.importorskip("levjax.gym")
    with pytest.raises(ValueError, match=r"too short for any car.*at least 90 m"):
        gym.TrackDriveEnv(length=1.0)
    gym.TrackDriveEnv(length=300.0, num_cars=1)  # cached: True must not hit this entry
    for kw, match in [
        (dict(num_cars=True), "num_cars"),
        (dict(num_cars=1.0), "num_cars"),
        (dict(length=float("inf")), "length"),
        (dict(collision_penalty=float("inf")), "collision_penalty"),
        (dict(sim_params=sim.SimParams(dt=float("nan"))), r"sim_params\.dt"),
    ]:
        with pytest.raises(ValueError, match=match):
            gym.TrackDriveEnv(**({"length": 300.0, "num_cars": 1} | kw))
    for n in (True, 2.5, 0):
        with pytest.raises(ValueError, match="num_envs"):
            gym.TrackDriveVectorEnv(n, length=300.0, num_cars=1)
    env = gym.TrackDriveEnv(length=50.0, num_cars=0)  # no room for cars: none asked
    env.reset(seed=0)
    env.step(np.zeros(1, np.float32))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([np.nan], np.float32))


# --- the rest of the area ---------------------------------------------------------------


def test_preprocessing_partition_and_selection_refuse_non_integer_counts():
    for call, match in [
        (lambda: preprocessing.subsample(10, 2.5), "max_points"),
        (lambda: preprocessing.subsample(10, True), "max_points"),
        (lambda: preprocessing.subsample(-1, 3), "n must be"),
        (lambda: preprocessing.subsample(4, 2, np.zeros((2, 2))), "groups must have shape"),
        (lambda: preprocessing.standardize(X4, jnp.int32), "dtype"),
        (lambda: preprocessing.Standardizer.fit(X4, jnp.int32), "dtype"),
        (lambda: nn.train(K, X4, Y2, hidden=(8,), epochs=2, validation=3), "validation must"),
        (
            lambda: data.collect(K, TRACK, {"safe": 1}, demonstrators=3, num_cars=2),
            "demonstrators must be",
        ),
        (lambda: data.partition(X4, Y2, np.arange(40) % 4, 2.5), "size"),
        (lambda: data.partition(X4, Y2, np.arange(40) % 4, True), "size"),
        (lambda: data.partition(X4[:, 0], Y2, np.arange(40) % 4, 10), r"x must be \(n, d\)"),
        (lambda: data.partition(X4 * np.nan, Y2, np.arange(40) % 4, 10), "finite"),
        (lambda: data.partition(X4[:0], Y2[:0], np.arange(0), 10), "at least one point"),
        (lambda: data.partition(X4, Y2, np.full(40, np.nan), 10), "groups"),
        (
            lambda: selection.select_hyperparameters(X4, Y2, np.arange(40) % 4, fit_points=2.5),
            "fit_points",
        ),
    ]:
        with pytest.raises(ValueError, match=match):
            call()
    from levjax import gp

    p = gp.GPParams.create(1.0, 1.0, 0.1)
    for kw, match in [
        (dict(max_rounds=0), "max_rounds"),
        (dict(fit_steps=True), "fit_steps"),
        (dict(tol=float("nan")), "tol"),
    ]:
        with pytest.raises(ValueError, match=match):
            selection.alternate(p, X4, Y2, np.arange(40) % 4, **kw)


# --- nn.train(holdout=): the held-out demonstrators depend on the data alone ----------


def _holdout_problem():
    """5 demonstrators of 8 points; demonstrators 1 and 3 share their smallest row (a tie
    that only their other rows break)."""
    rng = np.random.default_rng(7)
    g = np.repeat(np.arange(5), 8)
    x = rng.normal(size=(40, 2))
    y = rng.normal(size=(40, 1))
    gamma = np.array([1.0, 0.5, -1.0, 0.5, 0.8])[g]
    for d in (1, 3):
        x[8 * d], y[8 * d] = -5.0, 0.25
    return x, y, gamma, g


def _spellings(x, y, gamma, g):
    """The same data under other ids and row orders: ``(x, y, gamma, groups)`` each."""
    perm = np.random.default_rng(8).permutation(40)
    odd = np.array([-7, 10**12, 3, -(2**40), 5])
    names = np.array(["e", "c", "a", "d", "b"])
    return [
        (x, y, gamma, np.array([3, 1, 4, 0, 2])[g]),
        (x, y, gamma, odd[g]),
        (x, y, gamma, names[g]),
        (x[perm], y[perm], gamma[perm], g[perm]),
        (x[perm], y[perm], gamma[perm], odd[g][perm]),
    ]


def _rows(x, y, gamma, mask):
    r = np.column_stack([x, y, gamma])[mask]
    return r[np.lexsort(r.T[::-1])]


def test_holdout_picks_the_same_demonstrators_whatever_their_ids_or_row_order():
    from levjax.nn import _train as nn_train

    x, y, gamma, g = _holdout_problem()
    for seed in range(8):
        key = jax.random.PRNGKey(seed)
        held = nn_train._holdout_split(key, g, 0.4, x, y, gamma)
        assert np.unique(g[held]).size == 2
        for xs, ys, gs, ids in _spellings(x, y, gamma, g):
            other = nn_train._holdout_split(key, ids, 0.4, xs, ys, gs)
            np.testing.assert_array_equal(_rows(xs, ys, gs, other), _rows(x, y, gamma, held))


def test_holdout_training_does_not_depend_on_ids_or_row_order():
    x, y, gamma, g = _holdout_problem()
    kw = dict(hidden=(4,), epochs=6, chunk=3, dtype=jnp.float64, holdout=0.4)
    pol, hist = nn.train(K, x, y, gamma, groups=g, **kw)
    for xs, ys, gs, ids in _spellings(x, y, gamma, g)[1::3]:
        pol2, hist2 = nn.train(K, xs, ys, gs, groups=ids, **kw)
        assert int(hist2.best_epoch) == int(hist.best_epoch)
        np.testing.assert_allclose(hist2.val_loss, hist.val_loss, rtol=1e-12)
        for a, b in zip(
            jax.tree_util.tree_leaves(pol2), jax.tree_util.tree_leaves(pol), strict=True
        ):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
