"""Policy files: every learner round-trips exactly, the card, bad files, atomicity."""

import json

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import baselines, policies, sim


@pytest.mark.parametrize("learner", baselines.BUILTIN_LEARNERS)
def test_every_learner_round_trips_exactly(learner, trained, policy_data, tmp_path):
    x, y, gamma = policy_data
    fn, params = trained[learner]
    card = policies.make_card(learner, "front", params, x=x, y=y)
    path = policies.save(tmp_path / f"{learner}.npz", fn, params, card)
    fn2, params2, card2 = policies.load(path)
    assert fn2 is fn and card2 == card
    assert jax.tree_util.tree_structure(params2) == jax.tree_util.tree_structure(params)
    leaves = zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(params2), strict=True)
    for a, b in leaves:
        assert np.asarray(a).dtype == b.dtype and np.array_equal(np.asarray(a), b)
    np.testing.assert_array_equal(fn(params, x[:7]), fn2(params2, x[:7]))


def test_card_records_the_contract(trained, policy_data):
    x, y, gamma = policy_data
    fn, params = trained["leveraged_gp"]
    card = policies.make_card("leveraged_gp", "front", params, x=x, y=y, gamma=gamma)
    assert card.feature_names == sim.FEATURE_NAMES["front"]
    assert set(card.conventions) >= set(card.feature_names) | {"output"}
    assert card.sim_params["speed"] == sim.DEFAULT_PARAMS.speed
    assert card.scaler["mean"] == pytest.approx(x.mean(0).tolist())
    assert card.dtype == "float64"
    assert json.loads(json.dumps(card.as_dict())) == card.as_dict()
    # the data hash depends on the values, not on the dtype they were held in
    assert policies.data_hash(x, y, gamma) == card.data_hash
    assert policies.data_hash(x.astype(np.float32), y) != card.data_hash  # rounded values
    assert policies.data_hash(x, y) != card.data_hash
    with pytest.raises(ValueError, match="4 features"):
        policies.make_card("gp", "front_back", params, x=x, y=y)


def test_bad_files_are_clear_errors(trained, policy_data, tmp_path):
    x, y, _ = policy_data
    fn, params = trained["knn"]
    card = policies.make_card("knn", "front", params, x=x, y=y)
    good = policies.save(tmp_path / "p.npz", fn, params, card)
    with pytest.raises(FileNotFoundError):
        policies.load(tmp_path / "missing.npz")
    (tmp_path / "trunc.npz").write_bytes(good.read_bytes()[:100])
    with pytest.raises(ValueError, match="not a levjax policy file"):
        policies.load(tmp_path / "trunc.npz")
    np.savez(tmp_path / "foreign.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="not a levjax policy file"):
        policies.load(tmp_path / "foreign.npz")
    with np.load(good) as z:
        members = {k: z[k] for k in z.files}
    meta = json.loads(members["meta"].tobytes())
    meta["version"] = policies.VERSION + 1
    members["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(tmp_path / "newer.npz", **members)
    with pytest.raises(ValueError, match="newer levjax"):
        policies.load(tmp_path / "newer.npz")
    with pytest.raises(ValueError, match=r"\.npz"):
        policies.save(tmp_path / "p.msgpack", fn, params, card)
    with pytest.raises(ValueError, match="not a registered policy function"):
        policies.save(tmp_path / "q.npz", lambda p, f: f, params, card)


def test_failed_save_keeps_the_old_file(trained, policy_data, tmp_path):
    x, y, _ = policy_data
    fn, params = trained["knn"]
    card = policies.make_card("knn", "front", params, x=x, y=y)
    path = policies.save(tmp_path / "p.npz", fn, params, card)
    before = path.read_bytes()
    with pytest.raises(ValueError, match="cannot be saved"):
        policies.save(path, fn, {"bad": object()}, card)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.npz"]  # no temporary left


@flax.struct.dataclass
class Linear:
    w: jax.Array
    b: jax.Array


def apply_linear(p, f, key=None, step=None):
    return f @ p.w + p.b


def test_a_users_learner_registers(tmp_path, policy_data):
    x, y, _ = policy_data
    params = Linear(jnp.zeros((4, 2)), jnp.array([1.0, 0.0]))
    card = policies.make_card("linear", "front", params, x=x, y=y)
    with pytest.raises(ValueError, match="not a registered type"):
        policies.register_policy_fn("linear", apply_linear)
        policies.save(tmp_path / "lin.npz", apply_linear, params, card)
    policies.register_type(Linear)
    path = policies.save(tmp_path / "lin.npz", apply_linear, params, card)
    fn, p2, _ = policies.load(path)
    assert fn is apply_linear and isinstance(p2, Linear)
    np.testing.assert_array_equal(fn(p2, x[:2]), apply_linear(params, x[:2]))
    with pytest.raises(ValueError, match="already registered"):
        policies.register_policy_fn("linear", lambda p, f: f)
    # an instance is not a class (found by the type check: it used to be accepted)
    with pytest.raises(ValueError, match="dataclass class, got Linear"):
        policies.register_type(params)


def test_gp_policy_without_factor_predicts_the_same(trained, policy_data, tmp_path):
    x, y, _ = policy_data
    fn, params = trained["leveraged_gp"]
    small = params.without_factor()
    assert small.posterior.chol.shape == (0, 0)
    np.testing.assert_array_equal(fn(params, x[:9]), fn(small, x[:9]))
    card = policies.make_card("leveraged_gp", "front", small, x=x, y=y)
    path = policies.save(tmp_path / "gp.npz", fn, small, card)
    full = policies.save(tmp_path / "gp-full.npz", fn, params, card)
    assert path.stat().st_size < full.stat().st_size
    fn2, p2, _ = policies.load(path)
    np.testing.assert_array_equal(fn2(p2, x[:9]), fn(params, x[:9]))


def _rewrite(good, tmp_path, name, change):
    """``good`` with its header JSON changed by ``change(meta)``."""
    with np.load(good) as z:
        members = {k: z[k] for k in z.files}
    meta = json.loads(members["meta"].tobytes())
    change(meta)
    members["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(tmp_path / name, **members)
    return tmp_path / name


def _set(path, value):
    def change(meta):
        *head, last = path
        node = meta
        for k in head:
            node = node[k]
        if value is KeyError:
            del node[last]
        else:
            node[last] = value

    return change


CARD_CASES = {
    "sim_params extra field": (("card", "sim_params", "wheelbase"), 2.0, "sim_params"),
    "sim_params mistyped": (("card", "sim_params", "speed"), "fast", "sim_params.speed"),
    "sim_params missing": (("card", "sim_params", "dt"), KeyError, "sim_params"),
    "sim_params negative": (("card", "sim_params", "dt"), -0.1, "sim_params.dt"),
    "params a list": (("params",), [1, 2], "params"),
    "params a string": (("params",), "x", "params"),
    "params bad index": (("params",), {"array": 99}, "array index"),
    "extra a list": (("card", "extra"), [], "extra"),
    "seed a list": (("card", "extra", "seed"), [1], "extra.seed"),
    "runs zero": (("card", "extra", "runs"), 0, "extra.runs"),
    "car_counts strings": (("card", "extra", "car_counts"), ["5"], "extra.car_counts"),
    "track_length null": (("card", "extra", "track_length"), None, "extra.track_length"),
    "version null": (("version",), None, "version"),
    "version a string": (("version",), "1", "version"),
    "unknown card field": (("card", "future"), 1, "unknown"),
    "unknown header field": (("compression",), "zstd", "unknown"),
    "card missing field": (("card", "dtype"), KeyError, "missing"),
    "dtype unknown": (("card", "dtype"), "int8", "dtype"),
    "feature_names a string": (("card", "feature_names"), "d_front", "feature_names"),
    "features unknown": (("card", "features"), "lidar", "features"),
    "feature count": (
        ("card", "feature_names"),
        list(sim.FEATURE_NAMES["front_back"]),
        "4 features but feature_names has 7",
    ),
    "scaler length": (("card", "scaler", "mean"), [0.0] * 7, "scaler.mean has 7"),
    "policy_fn a list": (("policy_fn",), ["apply_mlp"], "policy function"),
    "learner empty": (("card", "learner"), "", "learner"),
}


@pytest.mark.parametrize("case", sorted(CARD_CASES))
def test_every_card_field_is_validated_on_load(case, trained, policy_data, tmp_path):
    x, y, _ = policy_data
    fn, params = trained["bc"]
    card = policies.make_card("bc", "front", params, x=x, y=y, extra={"seed": 0, "runs": 3})
    good = policies.save(tmp_path / "p.npz", fn, params, card)
    path, value, words = CARD_CASES[case]
    bad = _rewrite(good, tmp_path, "bad.npz", _set(path, value))
    with pytest.raises(ValueError, match=words):
        policies.load(bad)


def test_params_and_card_feature_counts_must_agree(trained, policy_data, tmp_path):
    x, y, _ = policy_data
    fn, params = trained["bc"]  # trained on 4 features
    card = policies.make_card("bc", "front", params, x=x, y=y)
    good = policies.save(tmp_path / "p.npz", fn, params, card)

    def seven(meta):
        meta["card"]["features"] = "front_back"
        meta["card"]["feature_names"] = list(sim.FEATURE_NAMES["front_back"])
        meta["card"]["scaler"] = {"mean": [0.0] * 7, "std": [1.0] * 7}

    with pytest.raises(ValueError, match="take 4 features but its card lists 7"):
        policies.load(_rewrite(good, tmp_path, "bad.npz", seven))
