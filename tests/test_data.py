import jax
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


def test_collect_partitions_and_front_back():
    parts = data.collect_partitions(
        jax.random.PRNGKey(1),
        2,
        sim.curved(400.0),
        MIX,
        per_demonstrator=10,
        kind="front_back",
        num_cars=4,
    )
    assert parts.x.shape == (2, 50, 7) and parts.demonstrator.shape == (2, 50)
    assert not np.allclose(np.asarray(parts.x[0]), np.asarray(parts.x[1]))
    with pytest.raises(ValueError, match="kind"):
        data.collect(jax.random.PRNGKey(0), sim.straight(), MIX, kind="side")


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
