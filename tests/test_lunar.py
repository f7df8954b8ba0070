"""examples/lunar_lander.py's pieces: the demonstrators are Gymnasium's heuristic and its
bad variants, recorded through Minari; flights count non-finite actions as failures."""

import types

import jax.numpy as jnp
import numpy as np
import pytest
from _scripts import load_script

pytest.importorskip("Box2D")
pytest.importorskip("minari")
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

from gymnasium.envs.box2d.lunar_lander import heuristic  # noqa: E402

from levjax import data  # noqa: E402

lunar = load_script("examples/lunar_lander.py")  # minari finds its env wrapper by name


def test_mix_spreads_the_bad_share_over_the_bad_kinds():
    kinds = lunar.mix(0.4)
    assert len(kinds) == 20 and kinds.count("good") == 12
    bad = [k for k in kinds if k != "good"]
    assert bad == [*lunar.KINDS[1:], *lunar.KINDS[1:4]]  # dealt in turn
    assert lunar.mix(0.15).count("good") == 17


def test_recorded_actions_are_the_heuristic_and_its_bad_variants(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    ds = lunar.collect(0, ["good", "negated", "biased", "hovering"], per_demonstrator=30)
    table = data.from_minari(ds, demonstrator="demonstrator")
    assert table.labels.tolist() == [0, 1, 2, 3]
    env = types.SimpleNamespace(unwrapped=types.SimpleNamespace(continuous=True))
    h = np.stack([heuristic(env, s) for s in table.x])
    expected = np.select(
        [(table.groups == i)[:, None] for i in (1, 2, 3)],
        [h * [1.0, -1.0], h + [0.0, 0.5], np.stack([np.maximum(h[:, 0], 0.6), h[:, 1]], 1)],
        h,
    )
    np.testing.assert_allclose(table.y, np.clip(expected, -1, 1), atol=1e-6)
    assert np.bincount(table.groups).min() >= 30


def test_flights_score_returns_and_fail_non_finite_actions():
    idle = lunar.fly(lambda p, obs: jnp.zeros((obs.shape[0], 2)), None, [1, 2])
    assert idle["solved"] == 0.0 and idle["non_finite"] == 0
    assert np.all(np.isfinite(idle["returns"]))
    nan = lunar.fly(lambda p, obs: jnp.full((obs.shape[0], 2), jnp.nan), None, [1, 2])
    assert nan["non_finite"] == 2 and nan["solved"] == 0.0 and nan["mean_return"] is None


def test_without_drops_only_the_named_kinds_and_keeps_the_ids():
    """The ablation's training set: every step of the dropped kinds goes, every other step
    stays in order, and the ids keep their values (``gamma[groups]`` still indexes the
    leverages estimated on all demonstrators)."""
    groups = np.array([0, 1, 2, 2, 1, 0, 3])
    table = data.Table(
        x=np.arange(7.0)[:, None], y=np.zeros((7, 2)), groups=groups, labels=np.arange(4)
    )
    kinds = ["good", "hovering", "biased", "good"]
    out = lunar.without(table, kinds, ["hovering", "biased"])
    assert out.groups.tolist() == [0, 0, 3] and out.x[:, 0].tolist() == [0.0, 5.0, 6.0]
    assert lunar.without(table, kinds, []).groups.tolist() == groups.tolist()
