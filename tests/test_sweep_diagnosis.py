"""examples/sweep_diagnosis.py on a tiny sweep: it reads the sweep's own cells (its
scores of the pipeline's learners are the sweep's), the leverage AUCs agree with the
sweep's, the teacher is the default's own rule, and bad arguments are refused."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
from _scripts import load_script
from test_experiment import TINY as EXPERIMENT_TINY

from levjax import baselines, experiment, gp
from levjax.experiment.studies import Study

sd = load_script("examples/sweep_diagnosis.py")

# the pipeline tests' tiny configuration, with three partitions for the networks (so
# the per-partition AUCs differ from the GP's two), one initialisation and two learners
TINY = dataclasses.replace(
    EXPERIMENT_TINY, dnn_partitions=3, inits=1, policies=("leveraged_gp", sd.DEFAULT)
)
STUDY = {"aggressive": Study("aggressive", (1,), (("inexperienced", 1),), total=5)}


@pytest.fixture(scope="module")
def diagnosed(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    sweep = experiment.run_sweep(
        TINY, root / "sw", studies=STUDY, seeds=[0], progress=False, plots=False
    )
    args = ["--sweep", str(root / "sw"), "--shares", "0.2", "--features", "front"]
    report = sd.main([*args, "--pupils", "--out", str(root / "diag")])
    return root, sweep, report


def test_it_reads_the_sweeps_own_cells(diagnosed):
    root, sweep, report = diagnosed
    (cell,) = report["cells"]
    assert cell["mix"] == {"safe": 3, "inexperienced": 1, "aggressive": 1}
    swept = sweep["studies"]["aggressive"]["cells"][0]["features"]["front"]
    got = cell["features"]["front"]
    for name in ("leveraged_gp", sd.DEFAULT):  # re-scored from the cache: the sweep's
        for t, s in got["learners"][name].items():
            assert s["max_collision"] == swept["scores"][name][t]["max_collision"]
            np.testing.assert_allclose(
                s["lane_deviation"], swept["scores"][name][t]["lane_deviation"], rtol=1e-12
            )
    assert got["leverage_auc"]["all"] == pytest.approx(swept["auc"], abs=1e-12)
    assert len(got["leverage_auc"]["per_partition"]) == TINY.dnn_partitions
    assert set(got["learners"]) == {
        "leveraged_gp",
        sd.DEFAULT,
        "teacher",
        "rf_gp_all_partitions",
        "taught_by_rf_gp",
    }
    for h in got["hyperparameters"].values():
        assert len(h["lengthscale"]) == 4 and h["noise"] > 0
        assert np.isfinite(h["lml_on_teacher_points"])
    for by in got["default_states"].values():
        assert by["safe"]["states"] + by["failing"]["states"] > 0
        for s in by.values():
            if s["states"]:
                assert 0 <= s["departure_median"] <= np.pi and s["distance_median"] >= 0
    on_disk = json.loads((root / "diag" / "sweep-diagnosis.json").read_text())
    assert on_disk["cells"][0]["features"]["front"]["learners"] == got["learners"]
    assert "Leverage AUC per partition" in (root / "diag" / "sweep-diagnosis.md").read_text()


def test_it_reads_a_pipeline_run_too(diagnosed, tmp_path):
    """--run: one pipeline run's own cell, its scores the run's (the run is the sweep's
    cell again, from a copy of its cache)."""
    root, _, _ = diagnosed
    cfg = dataclasses.replace(TINY, mix=(("safe", 3), ("inexperienced", 1), ("aggressive", 1)))
    shutil.copytree(root / "sw" / "cache", tmp_path / "run" / "cache")
    res = experiment.run(cfg, tmp_path / "run", progress=False, plots=False)
    report = sd.main(
        ["--run", str(tmp_path / "run"), "--features", "front", "--out", str(tmp_path / "d")]
    )
    (cell,) = report["cells"]
    assert cell["study"] is None and cell["seed"] == cfg.seed
    for t, s in cell["features"]["front"]["learners"][sd.DEFAULT].items():
        assert s["max_collision"] == float(
            np.max(res["scores"]["front"][sd.DEFAULT][t]["collision_ratio"])
        )
    assert "taught_by_rf_gp" not in cell["features"]["front"]["learners"]


def test_a_gp_policys_points_come_back_from_its_factor():
    """The LML of the hyperparameters is read on the teacher's own points: its outputs,
    recovered as L Lᵀ alpha, are the ones it was trained on (to the solve's rounding)."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 3))
    y = np.stack([np.cos(x[:, 0]), np.sin(x[:, 1])], 1)
    gamma = rng.uniform(-1, 1, 50)
    params = gp.GPParams.create(0.7, 1.2, 0.05, dtype=np.float64)
    _, pol = baselines.make_policy("leveraged_gp", x, y, gamma, params=params)
    z, yy, g = sd.gp_points(pol)
    np.testing.assert_allclose(z, np.asarray(pol.scaler(x)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(yy, y, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(g, gamma)
    lml = gp.log_marginal_likelihood(params, z, yy, g)
    np.testing.assert_allclose(lml, gp.log_marginal_likelihood(params, z, y, gamma), rtol=1e-9)


def test_bad_arguments_are_refused(diagnosed, tmp_path):
    root, _, _ = diagnosed
    base = ["--out", str(tmp_path / "o"), "--features", "front"]
    with pytest.raises(SystemExit, match="the aggressive study has"):
        sd.main(["--sweep", str(root / "sw"), "--shares", "0.0", *base])
    with pytest.raises(SystemExit, match="no sweep.json"):
        sd.main(["--sweep", str(tmp_path), "--shares", "0.2", *base])
    with pytest.raises(SystemExit, match="no results.json"):
        sd.main(["--run", str(tmp_path), *base])
    with pytest.raises(SystemExit, match="the sweep has"):
        sd.main(["--sweep", str(root / "sw"), "--study", "nope", "--shares", "0.2", *base])
    # a sweep without the default in its cache: named, nothing trained in its place
    other = dataclasses.replace(TINY, policies=("leveraged_gp",))
    experiment.run_sweep(
        other, tmp_path / "sw2", studies=STUDY, seeds=[0], progress=False, plots=False
    )
    with pytest.raises(SystemExit, match="holds no 'leveraged_dnn_distilled_ensemble'"):
        sd.main(["--sweep", str(tmp_path / "sw2"), "--shares", "0.2", *base])
