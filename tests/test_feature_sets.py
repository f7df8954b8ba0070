"""Feature sets as records: one defined here runs through collection, leverages, a
policy, its file and an evaluation; the registry refuses what it cannot use."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import baselines, data, evaluate, policies, recipes, sim

HEADING = sim.FeatureSet(
    "front_heading_test",
    ("d_L^F", "d_C^F", "d_R^F", "d_dev", "psi_test"),
    lambda p: jnp.concatenate([p.front, p.dev[None], p.psi[None]]),
    conventions={"psi_test": "rad; the ego's heading relative to the lane, positive left"},
    label="5-d with heading",
)
MIX = {"safe": 3, "aggressive": 2}


@pytest.fixture(scope="module")
def registered():
    return sim.register_feature_set(HEADING)


def test_a_feature_set_defined_here_runs_from_collection_to_evaluation(registered, tmp_path):
    track = sim.straight(400.0)
    key = jax.random.PRNGKey(0)
    opts = dict(per_demonstrator=30, num_cars=6, noise_scale=1.0)
    demos = data.collect_partitions(key, 1, track, MIX, features=HEADING.name, **opts)
    front = data.collect_partitions(key, 1, track, MIX, features="front", **opts)
    # the drivers read the first four features only: the same episodes, the same points
    np.testing.assert_array_equal(np.asarray(demos.x)[..., :4], np.asarray(front.x))
    np.testing.assert_array_equal(np.asarray(demos.y), np.asarray(front.y))
    assert demos.x.shape[-1] == 5 and np.ptp(np.asarray(demos.x)[..., 4]) > 0
    est = recipes.estimate_leverages(demos.x, demos.y, demos.demonstrator, rule="fit", steps=20)
    assert est.gamma.shape == (1, 5) and np.all(np.abs(est.gamma) <= 1)
    x, y = np.asarray(demos.x[0]), np.asarray(demos.y[0])
    gamma = est.gamma[0][np.asarray(demos.demonstrator[0])]
    fn, pol = baselines.make_policy("leveraged_gp", x, y, gamma, steps=20)
    card = policies.make_card("leveraged_gp", HEADING.name, pol, x=x, y=y, gamma=gamma)
    assert card.feature_names == HEADING.names
    assert card.conventions["psi_test"] == HEADING.conventions["psi_test"]
    fn2, pol2, card2 = policies.load(policies.save(tmp_path / "p.npz", fn, pol, card))
    assert card2.features == HEADING.name
    scores = evaluate.evaluate(
        fn2, pol2, track, num_cars=(2,), runs=2, key=jax.random.PRNGKey(1), features=HEADING.name
    )
    assert np.all(np.isfinite(np.asarray(scores.lane_deviation)))
    # the feature function sees the ego's own heading
    scen = sim.make_scenario([], start_psi=0.05)
    feat = sim.features(sim.reset(scen), scen, features=HEADING.name)
    assert float(feat[4]) == pytest.approx(0.05) and sim.feature_dim(HEADING.name) == 5
    assert sim.get_feature_set(HEADING.name).display == "5-d with heading"


def test_the_registry_refuses_what_it_cannot_use(registered):
    assert sim.register_feature_set(HEADING) is registered  # the same record: a no-op
    lam = lambda p: p.front  # noqa: E731
    for bad, match in (
        (sim.FeatureSet("front", ("d_L^F",), lam), "already registered as 'front'"),
        (sim.FeatureSet("", ("d_L^F",), lam), "non-empty string"),
        (sim.FeatureSet("t1", ("a", "a"), lam, {"a": "m"}), "distinct"),
        (sim.FeatureSet("t2", ("unknown_feature",), lam), r"conventions .* \['unknown_feature'\]"),
        (sim.FeatureSet("t3", ("d_dev",), lam, {"d_dev": "km"}), "other conventions"),
        (sim.FeatureSet("t4", ("d_L^F",), 3), "fn must be callable"),
        ("front", "must be a levjax.sim.FeatureSet"),
    ):
        with pytest.raises(ValueError, match=match):
            sim.register_feature_set(bad)
    with pytest.raises(ValueError, match="features must be one of"):
        sim.feature_dim("t1")  # nothing refused was registered
    back = sim.register_feature_set(
        sim.FeatureSet("back_only_test", ("d_L^B", "d_C^B", "d_R^B"), lambda p: p.back)
    )
    # a set without the front four: the demonstrators read them beside it, unrecorded
    kw = dict(num_cars=6, per_demonstrator=5)
    only = data.collect_partitions(jax.random.PRNGKey(0), 1, sim.straight(400.0), MIX,
                                   features=back.name, **kw)  # fmt: skip
    full = data.collect_partitions(jax.random.PRNGKey(0), 1, sim.straight(400.0), MIX,
                                   features="front_back", **kw)  # fmt: skip
    np.testing.assert_array_equal(only.x, full.x[..., 4:])
    wrong = sim.register_feature_set(
        sim.FeatureSet("wrong_shape_test", ("d_dev", "d_C^F"), lambda p: p.front)
    )
    scen = sim.make_scenario([])
    with pytest.raises(ValueError, match=r"fn returned shape \(3,\), expected \(2,\)"):
        sim.features(sim.reset(scen), scen, features=wrong.name)


def test_tables_name_a_feature_set_by_its_record():
    from levjax.experiment import report

    assert report.feature_label("front_back") == "7-d" and report.feature_label("raw") == "raw"
    with pytest.warns(DeprecationWarning, match="feature_label"):
        assert report.FEATURE_LABELS["front"] == "4-d"
