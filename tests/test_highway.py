"""examples/highway_demos.py end to end on short episodes: highway-env's drivers recorded
into a Minari dataset with their ids, read back by levjax, and flown (the ``highway`` and
``minari`` extras; skipped without them)."""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(
    not (importlib.util.find_spec("highway_env") and importlib.util.find_spec("minari")),
    reason="needs the highway and minari extras",
)
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def demos():
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import highway_demos
    finally:
        sys.path.pop(0)
    return highway_demos


def test_record_then_read_and_fly(demos, tmp_path, capsys, monkeypatch):
    from levjax import data

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))  # record sets it; restored after
    demos.main(["record", "--out", str(tmp_path), "--good", "2", "--reckless", "1",
                "--sloppy", "1", "--episodes", "1", "--duration", "3"])  # fmt: skip
    plan = json.loads((tmp_path / "plan-kinematics.json").read_text())
    assert plan["kinds"] == ["good", "good", "reckless", "sloppy"]
    table = data.from_minari(plan["dataset"], demonstrator="who")
    assert table.labels.tolist() == [0, 1, 2, 3]
    assert table.x.shape[1] == 25 and table.y.shape[1] == 2
    assert np.all(np.abs(table.y) <= 1.0)  # the continuous action's scale
    # the two good drivers act alike where they are; the sloppy one's steering is noisy
    steer = {k: table.y[table.groups == k, 1].std() for k in range(4)}
    assert steer[3] > 2 * max(steer[0], steer[1])
    capsys.readouterr()
    demos.main(["fly", "--expert", "--episodes", "2", "--duration", "3"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["episodes"] == 2 and out["crash_share"] == 0.0 and out["mean_speed"] > 15


def test_the_study_writes_one_table_over_seeds(demos, tmp_path, monkeypatch):
    """``study`` on a tiny recording: its leverages, AUC and every driver's flights in one
    JSON and one markdown table (the levjax commands called in this process, with fewer
    fit steps and a smaller network: the plumbing is under test here, not the numbers)."""
    from levjax.cli import main

    def levjax(*argv):
        quick = {"leverages": ["--steps", "10"], "train": ["--epochs", "2", "--hidden", "8"]}
        assert main([*argv, *quick[argv[0]]]) == 0
        return 0.0

    assert demos._levjax("--help") > 0  # the real one runs the command (a subprocess)
    monkeypatch.setattr(demos, "_levjax", levjax)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    demos.main(["study", "--out", str(tmp_path), "--seeds", "3", "--good", "2", "--reckless",
                "1", "--sloppy", "1", "--episodes", "1", "--duration", "2", "--flights", "1",
                "--learners", "bc"])  # fmt: skip
    out = json.loads((tmp_path / "study-kinematics.json").read_text())
    (run,) = out["runs"]
    assert run["seed"] == 3 and run["kinds"] == ["good", "good", "reckless", "sloppy"]
    assert 0.0 <= run["auc"] <= 1.0 and set(run["leverage_by_kind"]) == set(demos.KINDS)
    assert set(run["flights"]) == {"bc", "bc-good"}
    assert all(0.0 <= f["crash_share"] <= 1.0 for f in run["flights"].values())
    table = (tmp_path / "study-kinematics.md").read_text()
    for row in ("| leverages |", "| bc |", "| bc-good |", "| highway-env's IDM/MOBIL |"):
        assert row in table
    demos.main(["overlap", "--out", str(tmp_path), "--seeds", "3"])
    (got,) = json.loads((tmp_path / "overlap-kinematics.json").read_text())
    for metric in (got, got["kernel"]):  # standardised, and the leverage GP's lengthscales
        assert metric["good"]["steps"] + metric["reckless"]["steps"] + metric["sloppy"][
            "steps"
        ] == len(data_table(demos, tmp_path))
        assert all(0.0 <= metric[k]["unseen"] <= 1.0 for k in demos.KINDS)
    assert (
        "| sloppy (leverage GP's lengthscales) |"
        in (tmp_path / "overlap-kinematics.md").read_text()
    )


def data_table(demos, root):
    from levjax import data

    plan = json.loads((root / "seed-3" / "plan-kinematics.json").read_text())
    return data.from_minari(plan["dataset"], demonstrator="who").x


def test_overlap_finds_states_no_good_driver_showed(demos):
    """Two good drivers side by side and a third kind far away: the third's steps are all
    unseen, the good ones' own share is the 5 % the radius leaves out at most, and the
    action gap is measured between different drivers (never a step and itself)."""
    from types import SimpleNamespace

    rng = np.random.default_rng(0)
    x = np.r_[rng.normal(0, 1, (40, 2)), rng.normal(0, 1, (40, 2)), rng.normal([8, 0], 1, (10, 2))]
    y = np.r_[np.zeros((80, 1)), np.ones((10, 1))]
    who = np.repeat([0, 1, 2], [40, 40, 10])
    t = SimpleNamespace(x=x, y=y, labels=np.arange(3), groups=who)
    o = demos.overlap(t, ["good", "good", "reckless"], chunk=16)
    assert o["reckless"]["unseen"] == 1.0 and o["good"]["unseen"] <= 0.05 + 1 / 80
    assert o["good"]["action_gap"] == 0.0 and o["reckless"]["action_gap_unseen"] == 1.0
    # the kernel's metric: a huge lengthscale on the axis that separates them hides the kind
    far = demos.overlap(t, ["good", "good", "reckless"], lengthscale=[1e6, 1.0])
    assert far["reckless"]["unseen"] <= 0.3
