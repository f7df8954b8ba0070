"""Policy files: every learner round-trips exactly, the card, bad files, atomicity."""

import json

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import baselines, policies, sim


@pytest.mark.parametrize("learner", list(baselines.LEARNERS))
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
