"""The pipeline's policies as records (levjax.variants): every per-learner fact comes from
the registries, none from the experiment package, and a user's learner joins the pipeline
with one registration."""

import ast
import dataclasses
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from test_experiment import TINY

from levjax import baselines, experiment, policies, sim, variants
from levjax.experiment import figures, names

ROOT = Path(__file__).resolve().parent.parent


def _docstrings(tree) -> set:
    kinds = (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)
    return {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, kinds)
        and node.body
        and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }


def _deprecated(tree) -> set:
    """The nodes inside functions whose docstring starts with "Deprecated"."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef) and (ast.get_docstring(node) or "").startswith(
            "Deprecated"
        ):
            out |= {id(n) for n in ast.walk(node)}
    return out


def test_no_learner_is_named_in_the_experiment_package():
    """No string literal in levjax/experiment/ (docstrings aside, and the bodies of
    deprecated aliases) is a built-in learner's or variant's name. ("gp" is also the
    name of a training set, which the pipeline does name.)"""
    named = (set(baselines.BUILTIN_LEARNERS) | set(variants.BUILTIN_VARIANTS)) - {"gp"}
    found = []
    for path in sorted((ROOT / "levjax" / "experiment").glob("*.py")):
        tree = ast.parse(path.read_text())
        skip = _docstrings(tree) | _deprecated(tree)
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Constant)
                and isinstance(node.value, str)
                and id(node) not in skip
                and node.value in named
            ):
                found.append(f"{path.name}:{node.lineno} {node.value!r}")
    assert not found, found


def test_the_check_finds_a_planted_name(tmp_path):
    tree = ast.parse('"""leveraged_gp in a docstring is fine"""\nx = {"leveraged_gp": 1}\n')
    skip = _docstrings(tree)
    hits = [
        n.value
        for n in ast.walk(tree)
        if isinstance(n, ast.Constant) and id(n) not in skip and n.value == "leveraged_gp"
    ]
    assert hits == ["leveraged_gp"]


def test_the_pipeline_views_are_the_registry():
    for name, v in variants.VARIANTS.items():
        assert names.POLICIES[name] == (v.learner, v.training_set)
        assert names.LABELS[name] == v.label
        assert figures.POLICY_COLOURS[name] == v.colour
        assert v.learner in baselines.LEARNERS
    assert names.DEFAULT_POLICIES == experiment.Config().policies
    assert set(experiment.CURVE_POLICIES) == {
        n for n, v in variants.VARIANTS.items() if "curve" in v.studies
    }
    assert names.PAPER_RECIPE_POLICIES == ("leveraged_dnn_paper",)
    # the built-ins' PRNG salts are their registration positions (the pipeline's seeds
    # before the registry); a user's comes from its name alone
    salts = [variants.VARIANTS[n].seed_salt() for n in variants.BUILTIN_VARIANTS]
    assert salts == list(range(len(variants.BUILTIN_VARIANTS)))
    v = variants.Variant("anything", "knn", "Anything")
    assert v.seed_salt() == variants.Variant("anything", "bc", "Other").seed_salt() >= 10_000


def test_every_built_in_variant_takes_the_options_the_pipeline_passes():
    """What the training stage hands a built-in variant's learner (its optimiser settings,
    early stopping with the demonstrator ids, the option it requires) is a subset of that
    learner's options, and includes every network setting the learner has (BCND, not a
    levjax.nn network learner, was once trained at its own 1,000 full-batch epochs)."""
    from levjax.experiment import keys

    for name in variants.BUILTIN_VARIANTS:
        spec = keys.learner_of(name)
        passed = set(keys.policy_options(TINY, "front", name))
        if spec.network:
            passed = set(keys.net_options(TINY, "front", name))
            if keys.stopping_options(TINY, name)["holdout"]:
                passed |= {"holdout", "patience", "groups"}
        passed |= {spec.requires} - {None}
        assert passed <= set(spec.options), (name, passed - set(spec.options))
        # and a learner that trains networks is never left at its own defaults for them
        trains = set(spec.options) & set(keys.net_options(TINY, "front", name))
        assert trains <= passed, (name, trains - passed)
    assert keys.policy_options(TINY, "front", "bcnd")["epochs"] == TINY.epochs


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("name", "not an id", "identifier"),
        ("learner", "", "learner"),
        ("label", "", "label"),
        ("colour", 3, "colour"),
        ("training_set", "all", "training_set"),
        ("recipe", {"epoch": 3}, "recipe keys"),
        ("salt", True, "salt"),
        ("salt", -1, "salt"),
        ("studies", "curve", "studies"),
        ("studies", ("paper",), "studies"),
    ],
)
def test_register_variant_refuses_what_the_pipeline_cannot_use(field, value, match):
    v = variants.Variant("refused_one", "knn", "Refused")._replace(**{field: value})
    with pytest.raises(ValueError, match=match):
        variants.register_variant(v)
    assert "refused_one" not in variants.VARIANTS


def test_a_registered_name_needs_replace():
    with pytest.raises(ValueError, match="already registered"):
        variants.register_variant(variants.Variant("knn", "knn", "KNN again"))
    assert variants.VARIANTS["knn"].label == "KNN"
    with pytest.raises(ValueError, match="unknown policies"):
        variants.get_variant("nope")


def _mean_action(params, features):
    f = jnp.asarray(features)
    return jnp.broadcast_to(params["mean"], f.shape[:-1] + params["mean"].shape)


def _train_mean(x, y, gamma, *, key, groups):
    return {"mean": jnp.mean(jnp.asarray(y), axis=0), "groups": jnp.asarray(len(set(groups)))}


def _rate_mean(x, y, gamma, *, key, groups):
    """One score per demonstrator: how far its mean heading is from straight on."""
    g = np.asarray(groups)
    y = np.asarray(y)
    scores = np.stack([y[g == k, 0].mean() for k in range(g.max() + 1)])
    return _train_mean(x, y, gamma, key=key, groups=groups), jnp.asarray(scores)


@pytest.fixture
def users_policy():
    """A user's learner (the mean action; it needs demonstrator ids and rates each
    demonstrator) and its pipeline variant, unregistered afterwards."""
    learner = baselines.Learner(
        "mean_heading",
        _train_mean,
        _mean_action,
        requires="groups",
        options={"groups": None},
        expertise=_rate_mean,
    )
    baselines.register_learner(learner)
    variants.register_variant(
        variants.Variant("mean_heading", "mean_heading", "Mean heading", "navy", studies=())
    )
    yield
    del variants.VARIANTS["mean_heading"], baselines.LEARNERS["mean_heading"]


def test_a_users_learner_joins_the_pipeline(users_policy, tmp_path):
    """Registered once, it is collected for, trained with the ids the pipeline supplies,
    scored, reported under its label, its expertise set beside the leverages, saved as a
    policy file that loads and acts, and its colour is the figures'."""
    cfg = dataclasses.replace(TINY, policies=("mean_heading",))
    res = experiment.run(cfg, tmp_path, progress=False, plots=False)
    sc = res["scores"]["front"]["mean_heading"]
    for t in experiment.TRACKS:
        assert len(sc[t]["collision_ratio"]) == len(cfg.car_counts)
    report = (tmp_path / "report.md").read_text()
    assert "Mean heading" in report and "Mean heading's expertise" in report
    rated = res["leverage"]["front"]["mean_heading"]
    P, D = cfg.dnn_partitions, sum(c for _, c in cfg.mix)
    assert np.asarray(rated["expertise"]).shape == (P, D)
    assert 0.0 <= rated["auc_expertise"] <= 1.0
    fn, params, card = policies.load(tmp_path / res["policies"]["front"]["mean_heading"])
    assert fn is _mean_action and card.learner == "mean_heading"
    # the ids the pipeline supplied: every demonstrator of the training set its own
    assert int(params["groups"]) == P * D
    out = fn(params, np.zeros((3, sim.feature_dim("front"))))
    assert out.shape == (3, 2)
    assert figures.POLICY_COLOURS["mean_heading"] == "navy"
    json.dumps(res["leverage"])  # the record is JSON


def test_the_pipeline_refuses_a_variant_without_its_learner(tmp_path):
    variants.register_variant(variants.Variant("orphan", "no_such_learner", "Orphan"))
    try:
        cfg = dataclasses.replace(TINY, policies=("orphan",))
        with pytest.raises(ValueError, match="no_such_learner.*not registered"):
            experiment.run(cfg, tmp_path, progress=False)
        assert not any(tmp_path.iterdir())
    finally:
        del variants.VARIANTS["orphan"]


def test_make_policy_returns_expertise_only_for_a_rating_learner():
    x = np.linspace(0, 1, 30)[:, None]
    y = np.concatenate([np.cos(x), np.sin(x)], 1)
    with pytest.raises(ValueError, match="does not rate demonstrators"):
        baselines.make_policy("knn", x, y, return_expertise=True)
    with pytest.raises(ValueError, match="return_expertise must be a bool"):
        baselines.make_policy("knn", x, y, return_expertise=1)
