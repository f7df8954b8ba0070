import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import data, sim

MIX = {"safe": 3, "inexperienced": 1, "aggressive": 1}


@pytest.fixture(scope="module")
def demos():
    return data.collect(
        jax.random.PRNGKey(0), sim.straight(400.0), MIX, per_demonstrator=20, num_cars=6
    )


def test_collect_shapes_and_labels(demos):
    assert demos.x.shape == (100, 4) and demos.y.shape == (100, 2)
    np.testing.assert_array_equal(np.bincount(np.asarray(demos.demonstrator)), [20] * 5)
    np.testing.assert_array_equal(np.asarray(demos.mode), np.repeat([0, 0, 0, 1, 2], 20))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(demos.y), axis=1), 1.0, rtol=1e-5)
    assert np.all(np.isfinite(np.asarray(demos.x)))
    # recovery states: execution noise moves the drivers off their line
    safe_dev = np.abs(np.asarray(demos.x[:60, 3]))
    assert safe_dev.max() > 0.02


def test_episodes_say_how_every_collection_episode_ended(demos):
    """``return_episodes``: the same data, and per demonstrator-episode its outcome,
    steps and share of the track, checked against the drivers' known behaviour (without
    noise a safe driver never crashes, an aggressive one always hits a car) and against
    the error raised when episodes end too early."""
    quiet = dict(per_demonstrator=20, num_cars=6, noise_scale=0.0)
    same, ep = data.collect(
        jax.random.PRNGKey(0), sim.straight(400.0), MIX, return_episodes=True, **quiet
    )
    E = ep.outcome.shape[1]
    assert ep.outcome.shape == ep.steps.shape == ep.progress.shape == (5, E)
    np.testing.assert_array_equal(np.asarray(ep.mode), [0, 0, 0, 1, 2])
    T = sim.num_steps(sim.straight(400.0))
    outcome, steps = np.asarray(ep.outcome), np.asarray(ep.steps)
    # a driver that reaches the end of the track stops there (at T or a step before it)
    assert np.all(outcome[:3] == 0) and np.all(steps[:3] >= T - 1)
    assert [data.OUTCOMES[o] for o in outcome[4]] == ["collision"] * E
    assert np.all(steps[4] < T)
    np.testing.assert_allclose(np.asarray(ep.progress), steps / T, rtol=1e-6)
    s = ep.summary()
    assert s["safe"] == {
        "episodes": 3 * E, "collision": 0.0, "off_road": 0.0, "crashed": 0.0,
        "median_steps": float(np.median(steps[:3])), "median_progress": 1.0,
    }  # fmt: skip
    assert s["aggressive"]["collision"] == s["aggressive"]["crashed"] == 1.0
    # with the default noise the data are those collect() returns without episodes
    noisy, _ = data.collect(
        jax.random.PRNGKey(0), sim.straight(400.0), MIX, per_demonstrator=20, num_cars=6,
        return_episodes=True,
    )  # fmt: skip
    np.testing.assert_array_equal(np.asarray(noisy.x), np.asarray(demos.x))
    # too few steps: the error says how the episodes ended, per mode
    with pytest.raises(RuntimeError, match=r"aggressive: 100% crashed, median \d+ steps"):
        data.collect(
            jax.random.PRNGKey(0), sim.straight(400.0), MIX, per_demonstrator=150,
            num_cars=6, episodes=1,
        )  # fmt: skip


def test_the_noise_gate_lets_safe_drivers_drive_the_whole_track():
    """The paper's correlated noise (x 2, 1 s) on a 1,000 m track with 30 cars: perturbed
    at every step most safe episodes crash early; gated by each driver's own threshold
    (the default) they drive the track, while the aggressive drivers still hit cars. A
    user-defined demonstrator's own ``noise_gate`` is honoured the same way."""
    t = sim.straight(1000.0)
    kw = dict(per_demonstrator=20, num_cars=30, noise_scale=2.0, noise_time=1.0)
    mix = {"safe": 4, "aggressive": 1}
    _, always = data.collect(
        jax.random.PRNGKey(0), t, mix, noise_gate=0.0, return_episodes=True, **kw
    )
    _, gated = data.collect(jax.random.PRNGKey(0), t, mix, return_episodes=True, **kw)
    a, g = always.summary(), gated.summary()
    assert a["safe"]["crashed"] >= 0.5 and a["safe"]["median_progress"] < 0.5
    assert g["safe"]["crashed"] <= 0.1 and g["safe"]["median_progress"] == 1.0
    assert g["aggressive"]["collision"] == 1.0
    # a user-defined demonstrator: safe drivers under strong noise, gated at 1e9 m (a car
    # is always ahead until the last row, so they pass every car as without noise) or
    # not at all
    safe2 = sim.sample_demonstrators(jax.random.PRNGKey(1), {"safe": 2})
    for gate, ok in ((1e9, lambda s: s["collision"] == 0.0), (0.0, lambda s: s["crashed"] >= 0.5)):
        dm = data.Demonstrator("careful", sim.driver_policy, safe2, noise=0.2, noise_gate=gate)
        _, ep = data.collect(
            jax.random.PRNGKey(2), t, {}, demonstrators=[dm], return_episodes=True, **kw
        )
        assert ok(ep.summary()["careful"]), (gate, ep.summary())
    for bad in ("threshold", -1.0, float("nan")):
        with pytest.raises(ValueError, match="noise_gate"):
            data.collect(jax.random.PRNGKey(0), t, mix, noise_gate=bad, **kw)
    bad_dm = data.Demonstrator("careful", sim.driver_policy, safe2, noise_gate=[0.0, -1.0])
    with pytest.raises(ValueError, match="careful.*noise_gate"):
        data.collect(jax.random.PRNGKey(0), t, {}, demonstrators=[bad_dm], **kw)


def test_collect_partitions_and_front_back():
    parts = data.collect_partitions(
        jax.random.PRNGKey(1),
        2,
        sim.curved(400.0),
        MIX,
        per_demonstrator=10,
        features="front_back",
        num_cars=4,
    )
    assert parts.x.shape == (2, 50, 7) and parts.demonstrator.shape == (2, 50)
    assert not np.allclose(np.asarray(parts.x[0]), np.asarray(parts.x[1]))
    with pytest.raises(ValueError, match="features"):
        data.collect(jax.random.PRNGKey(0), sim.straight(), MIX, features="side")


def test_save_load_round_trip(demos, tmp_path):
    path = data.save(tmp_path / "d.npz", demos)
    back = data.load(path)
    for name in ("x", "y", "demonstrator", "mode"):
        np.testing.assert_array_equal(
            np.asarray(getattr(back, name)), np.asarray(getattr(demos, name))
        )
    assert not list(tmp_path.glob(".*.tmp"))  # no temporary file left behind


def test_load_rejects_bad_files(demos, tmp_path):
    path = data.save(tmp_path / "d.npz", demos)
    raw = path.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="not a readable"):
        data.load(tmp_path / "trunc.npz")
    arrays = {k: np.asarray(getattr(demos, k)) for k in ("x", "y", "demonstrator", "mode")}
    np.savez(tmp_path / "nover.npz", **arrays)
    with pytest.raises(ValueError, match="schema_version"):
        data.load(tmp_path / "nover.npz")
    bad = dict(arrays, schema_version=np.int64(1))
    del bad["mode"]
    np.savez(tmp_path / "missing.npz", **bad)
    with pytest.raises(ValueError, match="missing field 'mode'"):
        data.load(tmp_path / "missing.npz")
    np.savez(
        tmp_path / "dtype.npz",
        **dict(arrays, schema_version=np.int64(1), mode=arrays["mode"] * 1.0),
    )
    with pytest.raises(ValueError, match="dtype"):
        data.load(tmp_path / "dtype.npz")
    np.savez(tmp_path / "shape.npz", **dict(arrays, schema_version=np.int64(1), y=arrays["y"][:5]))
    with pytest.raises(ValueError, match="y must have shape"):
        data.load(tmp_path / "shape.npz")
    with pytest.raises(FileNotFoundError):
        data.load(tmp_path / "nope.npz")


def test_save_failure_keeps_existing_file(demos, tmp_path):
    path = data.save(tmp_path / "d.npz", demos)
    before = path.read_bytes()

    class Broken:
        x = y = demonstrator = mode = property(lambda self: 1 / 0)

    with pytest.raises(ZeroDivisionError):
        data.save(path, Broken())
    assert path.read_bytes() == before


def test_collect_over_car_counts_random_starts_and_noise():
    t = sim.straight(400.0)
    kw = dict(per_demonstrator=20, num_cars=(0, 6), start_offset=1.0, start_heading=0.1)
    a = data.collect(jax.random.PRNGKey(2), t, MIX, **kw)
    assert a.x.shape == (100, 4)
    # at 0 cars every front distance reads the sensor range or a wall, at 6 cars not
    free = np.asarray(a.x[:, 1]) >= 39.9
    assert 0.05 < free.mean() < 0.999
    # correlated, stronger DART noise spreads the safe drivers' lane deviation
    b = data.collect(jax.random.PRNGKey(2), t, MIX, **kw, noise_scale=2.0, noise_time=1.0)
    safe = np.asarray(a.mode) == 0
    assert np.asarray(b.x[safe, 3]).std() > 1.3 * np.asarray(a.x[safe, 3]).std()
    # the inexperienced offset range is honoured: they ride further right when asked
    c = data.collect(jax.random.PRNGKey(2), t, MIX, **kw, inexperienced_offset=(1.2, 1.2))
    inexp = np.asarray(a.mode) == 1
    assert np.asarray(c.x[inexp, 3]).mean() < np.asarray(a.x[inexp, 3]).mean() - 0.2
    for bad, what in (
        (dict(num_cars=()), "num_cars"),
        (dict(num_cars=(2, -1)), "num_cars"),
        (dict(noise_scale=-1.0), "noise_scale"),
        (dict(inexperienced_offset=(0.5, 0.2)), "inexperienced_offset"),
    ):
        with pytest.raises(ValueError, match=what):
            data.collect(jax.random.PRNGKey(0), t, MIX, per_demonstrator=5, **bad)


# user-defined demonstrators --------------------------------------------------------


def weaver(params, features, key=None, step=None):
    """A time-dependent and random driver: sways with the step index, jitters by key."""
    theta = params["amp"] * jnp.sin(0.3 * step) + 0.01 * jax.random.normal(key)
    return jnp.stack([jnp.cos(theta), jnp.sin(theta)])


def test_a_fourth_demonstrator_type_joins_the_built_in_ones(demos):
    dm = data.Demonstrator("weaver", weaver, {"amp": jnp.array([0.1, 0.2])}, step_info=True)
    both = data.collect(
        jax.random.PRNGKey(0),
        sim.straight(400.0),
        MIX,
        per_demonstrator=20,
        num_cars=6,
        demonstrators=[dm],
    )
    assert both.mode_names == ("safe", "inexperienced", "aggressive", "weaver")
    np.testing.assert_array_equal(np.asarray(both.demonstrator)[::20], np.arange(7))
    np.testing.assert_array_equal(np.asarray(both.mode)[::20], [0, 0, 0, 1, 2, 3, 3])
    # the built-in drivers' data do not change when a user's type is added
    np.testing.assert_array_equal(np.asarray(both.x[:100]), np.asarray(demos.x))
    np.testing.assert_array_equal(np.asarray(both.y[:100]), np.asarray(demos.y))
    # the policy saw its step index and key: headings sway and differ between weavers
    th = np.arctan2(np.asarray(both.y[100:, 1]), np.asarray(both.y[100:, 0]))
    assert np.ptp(th[:20]) > 0.05 and np.abs(th[20:]).max() > np.abs(th[:20]).max()
    # only user-defined ones, with a file round trip keeping the mode names
    alone = data.collect(
        jax.random.PRNGKey(0),
        sim.straight(400.0),
        {},
        per_demonstrator=20,
        num_cars=6,
        demonstrators=[dm],
    )
    np.testing.assert_array_equal(np.asarray(alone.x), np.asarray(both.x[100:]))


def test_demonstrator_validation():
    with pytest.raises(ValueError, match="leading axis"):
        data.collect(
            jax.random.PRNGKey(0),
            sim.straight(400.0),
            MIX,
            per_demonstrator=5,
            demonstrators=[data.Demonstrator("w", weaver, {"amp": jnp.float32(0.1)})],
        )
    with pytest.raises(ValueError, match="Demonstrator objects"):
        data.collect(jax.random.PRNGKey(0), sim.straight(400.0), MIX, demonstrators=[weaver])


def test_mode_names_survive_save_and_load(tmp_path):
    dm = data.Demonstrator("weaver", weaver, {"amp": jnp.array([0.1])}, step_info=True)
    d = data.collect(
        jax.random.PRNGKey(2),
        sim.straight(400.0),
        {"safe": 1},
        per_demonstrator=10,
        num_cars=4,
        demonstrators=[dm],
    )
    back = data.load(data.save(tmp_path / "d.npz", d))
    assert back.mode_names == d.mode_names
    np.testing.assert_array_equal(back.mode, np.asarray(d.mode))


# a user's own tables ------------------------------------------------------------------


def test_load_table_csv_and_npz(tmp_path):
    csv = tmp_path / "d.csv"
    csv.write_text(
        "y1,x0,demonstrator,note,y0,x1\n1,2,ann,a,3,4\n5,6,bob,b,7,8\n9,10,ann,c,11,12\n"
    )
    t = data.load_table(csv)
    np.testing.assert_array_equal(t.x, [[2, 4], [6, 8], [10, 12]])
    np.testing.assert_array_equal(t.y, [[3, 1], [7, 5], [11, 9]])
    assert t.groups.tolist() == [0, 1, 0] and t.labels.tolist() == ["ann", "bob"]
    np.savez(tmp_path / "d.npz", x=t.x, y=t.y[:, 0], demonstrator=np.array([4, 9, 4]))
    t2 = data.load_table(tmp_path / "d.npz")
    assert t2.y.shape == (3, 1) and t2.groups.tolist() == [0, 1, 0]
    assert t2.labels.tolist() == [4, 9]


@pytest.mark.parametrize(
    "text, match",
    [
        ("x0,y0\n1,2\n", "no 'demonstrator' column"),
        ("demonstrator,x0,y0\na,1,2\nb,nan,3\n", "NaN or inf"),
        ("demonstrator,x0,y0\na,1,2\na,2,3\n", "at least two demonstrators"),
        ("demonstrator,x0,x2,y0\na,1,2,3\nb,1,2,3\n", "without gaps"),
        ("demonstrator,x0,y0\na,1,2\nb,1\n", "number of fields"),
        ("demonstrator,x0,y0\na,1,oops\nb,1,2\n", "not a number"),
        ("demonstrator,x0\na,1\nb,2\n", "no data"),
    ],
)
def test_load_table_rejects_bad_csv(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        data.load_table(path)


def test_load_table_rejects_bad_npz(tmp_path):
    np.savez(tmp_path / "a.npz", x=np.zeros((3, 2)), y=np.zeros((3, 1)))
    with pytest.raises(ValueError, match="missing arrays"):
        data.load_table(tmp_path / "a.npz")
    np.savez(tmp_path / "b.npz", x=np.zeros((3, 2)), y=np.zeros((4, 1)), demonstrator=np.arange(3))
    with pytest.raises(ValueError, match="same number of rows"):
        data.load_table(tmp_path / "b.npz")
    (tmp_path / "c.txt").write_text("demonstrator,x0,y0\n")
    with pytest.raises(ValueError, match="unknown file type"):
        data.load_table(tmp_path / "c.txt")


def marker(params, features, key=None, step=None, episode_key=None, episode=None):
    """Steers by its episode: 0.01 rad per episode index plus a per-episode draw."""
    theta = 0.01 * episode + 0.001 * jax.random.uniform(episode_key)
    return jnp.stack([jnp.cos(theta), jnp.sin(theta)])


def test_step_info_passes_the_episode_key_and_index():
    scen = sim.sample_scenarios(jax.random.PRNGKey(0), 3, 0, sim.straight(200.0))
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    traj = sim.rollout_batch(
        marker, None, scen, sim.straight(200.0), keys=keys, horizon=20, step_info=True
    )
    th = np.arctan2(np.asarray(traj.actions[..., 1]), np.asarray(traj.actions[..., 0]))
    assert np.ptp(th, axis=1).max() < 1e-12  # one value for the whole episode
    np.testing.assert_array_equal(np.floor(th[:, 0] / 0.01 + 1e-9), [0, 1, 2])
    frac = th[:, 0] - 0.01 * np.arange(3)
    assert np.unique(np.round(frac, 9)).size == 3  # each episode its own key
    # the old two-keyword signature still works beside it
    sim.rollout_batch(
        weaver, {"amp": 0.1}, scen, sim.straight(200.0), keys=keys, horizon=5, step_info=True
    )
    # collect: the index runs over each demonstrator's own episodes; episodes= sets them
    dm = data.Demonstrator("marker", marker, {"unused": jnp.zeros(2)}, step_info=True)
    d = data.collect(
        jax.random.PRNGKey(2),
        sim.straight(300.0),
        {},
        per_demonstrator=60,
        num_cars=0,
        demonstrators=[dm],
        episodes=3,
    )
    th = np.arctan2(np.asarray(d.y[:, 1]), np.asarray(d.y[:, 0])).reshape(2, 60)
    assert [sorted(set(np.floor(t / 0.01 + 1e-9).astype(int).tolist())) for t in th] == [
        [0, 1, 2],
        [0, 1, 2],
    ]
    with pytest.raises(ValueError, match="episodes"):
        data.collect(
            jax.random.PRNGKey(2),
            sim.straight(300.0),
            MIX,
            per_demonstrator=5,
            num_cars=(2, 4),
            episodes=1,
        )
