import dataclasses
import json
import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest
from _scripts import load_script

from levjax import cli, evaluate, experiment, policies, sim

TINY = experiment.Config(
    scale="tiny",
    feature_sets=("front",),
    mix=(("safe", 3), ("inexperienced", 1), ("aggressive", 1)),
    per_demonstrator=20,
    collect_cars=(6, 3),
    gp_partitions=2,
    dnn_partitions=2,
    track_length=400.0,
    fit_points=60,
    fit_steps=5,
    hidden_front=(8, 8),
    epochs=5,
    batch_size=32,
    robust_iters=2,
    inits=2,
    car_counts=(2, 4),
    runs=2,
    trajectory_cars=4,
)

FILES = ("results.json", "report.md", "fig4_flow.png", "fig5_leverages.png")
FILES += ("fig6_metrics.png", "fig7_trajectories.png")


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    return out, experiment.run(TINY, out, progress=False)


def test_pipeline_writes_every_output(first_run):
    out, res = first_run
    for name in FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["config"]["scale"] == "tiny"
    assert set(on_disk["versions"]) >= {"jax", "flax", "optax", "levjax"}
    assert set(on_disk["scores"]["front"]) == set(TINY.policies)
    for sc in on_disk["scores"]["front"].values():
        for t in experiment.TRACKS:
            assert len(sc[t]["collision_ratio"]) == 2
            assert all(0.0 <= v <= 1.0 for v in sc[t]["collision_ratio"])
    lev = on_disk["leverage"]["front"]
    assert np.asarray(lev["gamma"]).shape == (2, 5)
    assert np.all(np.abs(lev["gamma"]) <= 1.0)
    # the hyperparameter rule's grid and choice are recorded, and its choice was used
    rule = lev["rule"]
    scores = np.asarray(rule["scores"])
    assert rule["name"] == "cv" and scores.shape == (6, 5)
    i, j = rule["best"]
    assert scores[i, j] == np.nanmax(scores)
    assert lev["leverage_params"]["noise"] > 0
    report = (out / "report.md").read_text()
    assert "Leveraged DNN" in report and "rule's choice" in report
    assert res["cache_hits"] == []
    # how the collection episodes ended, per track and mode: every episode counted once
    ended = on_disk["collection"]["front"]
    assert set(ended) == set(experiment.collection_plan(TINY))
    for per_mode in ended.values():
        assert set(per_mode) == {"safe", "inexperienced", "aggressive"}
        for v in per_mode.values():
            assert 0.0 <= v["collision"] <= v["crashed"] <= 1.0
            assert v["crashed"] == pytest.approx(v["collision"] + v["off_road"])
            assert 0.0 < v["median_progress"] <= 1.0
        assert per_mode["aggressive"]["collision"] > 0.5  # it drives at cars
    assert "How the collection episodes ended" in report
    # every network policy: K = 2 initialisations, the scores the first one's, and the
    # ensemble of both
    nets = {n for n in experiment.POLICIES if experiment.keys.num_inits(TINY, n) == 2}
    assert {"leveraged_dnn", "bc", "ileed", "dwbc_oracle"} <= nets
    assert "knn" not in nets and "leveraged_gp" not in nets
    for name, sc in on_disk["scores"]["front"].items():
        for t in experiment.TRACKS:
            if name not in nets:
                assert "members" not in sc[t]
                continue
            m = sc[t]["members"]
            assert np.asarray(m["collision_ratio"]).shape == (2, 2)
            assert m["collision_ratio"][0] == sc[t]["collision_ratio"]
            assert m["lane_deviation"][0] == sc[t]["lane_deviation"]
            assert len(sc[t]["ensemble"]["collision_ratio"]) == 2
    assert "Spread over initialisations" in report


def _same_scores(got, want, where, params):
    """A policy's scores from its file equal the pipeline's: the same collisions and car
    counts exactly; lane deviations (means over every step) to round-off. The pipeline
    scores an initialisation stacked with the others, the replay alone: programs of
    other shapes, whose sums XLA may order otherwise. A sum of ``k`` terms carries at most
    ``k`` roundings, and no sum in a policy is longer than its longest parameter axis
    (a layer's fan-in, a GP's training points); the closed loop adds the step's error to
    the next, so over ``num_steps`` steps the relative difference stays below
    ``steps * k * eps``."""
    assert got["collision_ratio"] == want["collision_ratio"], where
    assert got["num_cars"] == want["num_cars"], where
    steps = max(sim.num_steps(t) for t in experiment.make_tracks(TINY.track_length).values())
    k = max(max(np.shape(a), default=1) for a in jax.tree_util.tree_leaves(params))
    rtol = steps * k * np.finfo(float).eps
    np.testing.assert_allclose(
        got["lane_deviation"], want["lane_deviation"], rtol=rtol, err_msg=str(where)
    )


def _replay(root):
    """Every saved policy of the run in ``root`` scored from its file alone."""
    res = json.loads((root / "results.json").read_text())
    cfg = experiment.Config.from_dict(res["config"])
    tracks = experiment.make_tracks(cfg.track_length)
    out = {}
    for name, rel in res["policies"]["front"].items():
        fn, params, card = policies.load(root / rel)
        out[name] = {"params": params} | {
            t: evaluate.evaluate(
                fn,
                params,
                tracks[t],
                num_cars=cfg.car_counts,
                runs=cfg.runs,
                key=experiment.evaluation_key(cfg.seed, t),
                features=card.features,
            ).as_dict()
            for t in experiment.TRACKS
        }
    return out


def test_saved_policies_reproduce_the_scores_without_the_cache(first_run, tmp_path, capsys):
    out, _ = first_run
    res = json.loads((out / "results.json").read_text())
    assert experiment.Config.from_dict(res["config"]) == TINY
    copy = tmp_path / "run"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("cache"))
    assert set(res["policies"]["front"]) == set(TINY.policies)
    got = _replay(copy)  # the files alone: the copy has no cache
    for name, per_track in res["scores"]["front"].items():
        for t in experiment.TRACKS:
            _same_scores(got[name][t], per_track[t], (name, t), got[name]["params"])
    # the command gives the same numbers from the card's defaults
    path = copy / res["policies"]["front"]["leveraged_gp"]
    assert cli.main(["evaluate", str(path), "--track", "curved", "--json"]) == 0
    line = json.loads(capsys.readouterr().out)
    want = res["scores"]["front"]["leveraged_gp"]["curved"]
    _same_scores(line, want, "levjax evaluate", got["leveraged_gp"]["params"])
    assert cli.main(["evaluate", str(path), "--json", "--cars", "1", "--runs", "3"]) == 0
    assert json.loads(capsys.readouterr().out)["num_cars"] == [1]


def test_cli_leverages_on_the_pipelines_demonstrations(first_run, tmp_path, capsys):
    out, _ = first_run
    res = json.loads((out / "results.json").read_text())
    target = tmp_path / "lev.json"
    args = ["leverages", str(out / "demonstrations" / "front.npz"), "--out", str(target)]
    opts = ["--steps", str(TINY.fit_steps), "--max-points", str(TINY.fit_points)]
    assert cli.main(args + opts + ["--grid", str(TINY.grid)]) == 0
    got = json.loads(target.read_text())
    assert got["demonstrator"][:2] == ["0:0", "0:1"] and len(got["leverage"]) == 10
    assert (tmp_path / "lev.png").is_file()
    # the command is the pipeline's recipe: the same leverages, number for number
    want = np.ravel(res["leverage"]["front"]["gamma"])
    np.testing.assert_array_equal(got["leverage"], want)
    capsys.readouterr()


def _separable_csv(path, flip=True):
    rng = np.random.default_rng(0)
    rows = ["demonstrator,x0,y0,y1"]
    for d in ("ann", "bob", "cat", "dan"):
        for x in rng.uniform(-3, 3, 30):
            s = -1.0 if (flip and d == "dan") else 1.0
            rows.append(f"{d},{x:.6f},{s * np.sin(x):.6f},{np.cos(x):.6f}")
    path.write_text("\n".join(rows) + "\n")
    return path


def test_cli_leverages_on_a_hand_written_csv(tmp_path, capsys):
    src = _separable_csv(tmp_path / "mine.csv")
    target = tmp_path / "out" / "lev.json"
    args = ["leverages", str(src), "--out", str(target), "--rule", "fit", "--steps", "30"]
    assert cli.main(args + ["--grid", "11", "--no-plot"]) == 0
    got = json.loads(target.read_text())
    assert got["demonstrator"] == ["ann", "bob", "cat", "dan"]
    g = dict(zip(got["demonstrator"], got["leverage"], strict=True))
    assert min(g["ann"], g["bob"], g["cat"]) > 0.9 and g["dan"] < 0.1
    assert got["points"] == [30, 30, 30, 30]
    assert "ann" in capsys.readouterr().out
    assert got["hyperparameters"]["kernel"] == "squared_exponential"
    # the same with one random-feature model of a Matérn 3/2 kernel
    rf = tmp_path / "out" / "rf.json"
    more = ["--grid", "11", "--no-plot", "--random-features", "300"]
    more += ["--kernel", "matern32", "--isotropic"]
    assert cli.main(args[:3] + [str(rf)] + args[4:] + more) == 0
    got = json.loads(rf.read_text())
    assert got["model"] == "random features, D = 300"
    assert got["hyperparameters"]["kernel"] == "matern32"
    g = dict(zip(got["demonstrator"], got["leverage"], strict=True))
    assert min(g["ann"], g["bob"], g["cat"]) > 0.5 and g["dan"] < min(g["ann"], g["bob"], g["cat"])
    assert cli.main(args + ["--random-features", "7", "--no-plot"]) == 2


def test_cli_leverages_deals_a_large_table_into_partitions(tmp_path, capsys, monkeypatch):
    """Without --random-features the exact GP estimates a small table as it is and a
    larger one dealt into partitions (the command says so; a demonstrator's leverage is
    its mean over them); --random-features 0 forces one exact GP of every step."""
    from levjax.cli import _commands

    src = _separable_csv(tmp_path / "mine.csv")  # 4 demonstrators x 30 steps
    args = ["leverages", str(src), "--rule", "fit", "--steps", "30", "--grid", "11", "--no-plot"]
    monkeypatch.setattr(_commands, "PARTITION_POINTS", 40)
    for limit, flag, model in ((200, [], "exact GP"), (100, [], "exact GP on 3 dealt partitions"),
                               (100, ["--random-features", "0"], "exact GP")):  # fmt: skip
        monkeypatch.setattr(_commands, "AUTO_EXACT_POINTS", limit)
        out = tmp_path / f"lev-{limit}-{len(flag)}.json"
        assert cli.main([*args[:2], "--out", str(out), *args[2:], *flag]) == 0
        got = json.loads(out.read_text())
        assert got["model"].startswith(model)
        assert ("dealt" in got["model"]) == ("3 partitions" in capsys.readouterr().err)
        g = dict(zip(got["demonstrator"], got["leverage"], strict=True))
        good = min(g["ann"], g["bob"], g["cat"])
        # (10 steps of each per dealt partition rate the reversed one less sharply)
        assert good > 0.9 and g["dan"] < (0.1 if limit == 200 or flag else good - 0.3), g


def test_cli_train_reuses_the_leverages_it_estimated_for_the_same_data(
    tmp_path, capsys, monkeypatch
):
    """A second `levjax train` of the same data reads the leverages the first estimated
    (the same card); a damaged entry is not read, and other data have another entry."""
    from levjax import data
    from levjax.cli import _commands

    monkeypatch.setenv("LEVJAX_LEVERAGE_CACHE", str(tmp_path / "cache"))
    src = _separable_csv(tmp_path / "mine.csv")
    args = ["train", str(src), "--learner", "leveraged_gp"]  # a learner that reads them
    cards = []
    for i in range(2):
        out = tmp_path / f"p{i}.npz"
        assert cli.main([*args, "--out", str(out)]) == 0
        assert ("reusing the leverages" in capsys.readouterr().out) == (i == 1)
        cards.append(policies.load(out)[2].extra["leverages"])
    assert cards[0] == cards[1]
    (entry,) = (tmp_path / "cache").iterdir()
    assert _commands.read_cached_leverages(entry, 4).tolist() == list(cards[0].values())
    for damaged in ('{"leverage": [2.0, 1, 1, 1]}', '{"leverage": [1, 1]}', "not json"):
        entry.write_text(damaged)
        assert _commands.read_cached_leverages(entry, 4) is None
    table = data.load_table(str(src))
    other = table._replace(y=table.y[::-1].copy())
    model = "rf=0, parts=1"
    assert _commands.leverage_cache(table, model) == entry
    assert _commands.leverage_cache(other, model) != entry


def test_dealt_partitions_hold_every_demonstrator_in_recorded_order():
    from levjax import data
    from levjax.cli._commands import dealt

    rng = np.random.default_rng(0)
    groups = rng.permutation(np.repeat(np.arange(4), [7, 9, 12, 5]))
    x = np.arange(groups.size, dtype=float)[:, None]  # a step's index
    t = data.Table(x, x.copy(), groups, np.array(["a", "b", "c", "d"]))
    parts = dealt(t, 3)
    assert parts.x.shape == (3, 7 // 3 + 9 // 3 + 12 // 3 + 5 // 3, 1)
    for j, n in enumerate((7, 9, 12, 5)):
        mine = np.flatnonzero(groups == j)[: n // 3 * 3]  # its first n_j // 3 * 3 steps
        got = [parts.x[p, parts.groups[p] == j, 0] for p in range(3)]
        assert all(len(s) == n // 3 for s in got)
        np.testing.assert_array_equal(np.sort(np.concatenate(got)), mine)
        for p in range(3):  # dealt in turn: partition p takes its steps p, p + 3, ...
            np.testing.assert_array_equal(got[p], mine[p::3])
    assert dealt(t, 1) is t


@pytest.mark.parametrize(
    "text, match",
    [
        ("x0,y0\n1,2\n", "demonstrator"),
        ("demonstrator,x0,y0\na,1,2\nb,nan,2\n", "NaN"),
        ("demonstrator,x0,y0\na,1,2\na,3,4\n", "two demonstrators"),
        ("demonstrator,x0,y0\na,1,2\nb,3\n", "fields"),
    ],
)
def test_cli_bad_files_are_one_line_and_status_2(tmp_path, capsys, text, match):
    bad = tmp_path / "bad.csv"
    bad.write_text(text)
    assert cli.main(["leverages", str(bad), "--out", str(tmp_path / "o.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and match in err and not (tmp_path / "o.json").exists()
    np.savez(
        tmp_path / "shape.npz", x=np.zeros((4, 2)), y=np.zeros((3, 1)), demonstrator=np.arange(4)
    )
    assert (
        cli.main(["leverages", str(tmp_path / "shape.npz"), "--out", str(tmp_path / "o.json")]) == 2
    )
    assert capsys.readouterr().err.count("\n") == 1
    assert cli.main(["evaluate", str(bad), "--json"]) == 2
    assert "not a levjax policy file" in capsys.readouterr().err


def test_second_run_reuses_cache(first_run):
    out, res = first_run
    again = experiment.run(TINY, out, progress=False, plots=False)
    stages = {h.split("-")[0] for h in again["cache_hits"]}
    assert stages == {"demos", "collection", "leverage", "eval", "expertise"}
    assert len(again["cache_hits"]) == 4 + len(TINY.policies)
    assert again["collection"] == json.loads(json.dumps(res["collection"]))
    assert again["scores"] == json.loads(json.dumps(res["scores"]))
    # a changed evaluation setting re-evaluates but reuses data, leverages and networks
    changed = dataclasses.replace(TINY, runs=3)
    third = experiment.run(changed, out, progress=False, plots=False)
    stages = [h.split("-")[0] for h in third["cache_hits"]]
    assert stages.count("eval") == 0 and "demos" in stages and "leverage" in stages
    nets = [n for n in TINY.policies if experiment.keys.num_inits(TINY, n) == 2]
    assert stages.count("policy") == len(nets)  # every network, none retrained
    assert len(third["scores"]["front"]["knn"]["straight"]["run_deviation"][0]) == 3


def test_damaged_cache_is_one_clear_error(first_run, tmp_path):
    out, _ = first_run
    copy = tmp_path / "copy"
    (copy / "cache").mkdir(parents=True)
    for f in (out / "cache").iterdir():
        (copy / "cache" / f.name).write_bytes(f.read_bytes())
    victim = next((copy / "cache").glob("leverage-*.npz"))
    victim.write_bytes(b"garbage")
    with pytest.raises(experiment.CacheError, match="damaged"):
        experiment.run(TINY, copy, progress=False, plots=False)
    assert victim.read_bytes() == b"garbage"  # nothing the user has is deleted


def test_cli_errors_are_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert cli.main(["reproduce", "--scale", "huge", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown scale" in err[0]
    assert cli.main(["demo", "--out", str(blocker / "sub")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not writable" in err[0]
    assert cli.main(["demo", "--policies", "bc", "nope", "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown policies ['nope']" in err[0]
    assert not (tmp_path / "p").exists()
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    assert "reproduce" in capsys.readouterr().out


def test_collection_plan_mixes_tracks():
    cfg = dataclasses.replace(TINY, gp_partitions=2, dnn_partitions=6)
    plan = experiment.collection_plan(cfg)
    assert plan[:2] == ["straight", "curved"] and len(plan) == 6
    # every demonstrator of every partition drives each car count of collect_cars
    opts = experiment.collect_options(cfg)
    assert opts["num_cars"] == (6, 3)


def test_leverage_summary():
    gamma = np.array([[1.0, 0.9, 0.5, -0.2], [0.8, 0.3, 0.6, 0.1]])
    modes = np.array([[0, 0, 1, 2], [0, 2, 1, 2]])
    s = experiment.leverage_summary(gamma, modes)
    assert s["mode_recovered"] == pytest.approx(7 / 8)
    assert s["good_vs_bad"] == 1.0
    assert s["per_mode"]["safe"]["mean"] == pytest.approx(0.9)
    assert s["per_mode"]["aggressive"]["count"] == 3
    # a fourth, user-defined mode gets its statistics and stays out of mode recovery
    # (regression: it used to be ignored)
    names = ("safe", "inexperienced", "aggressive", "drowsy")
    s4 = experiment.leverage_summary(np.c_[gamma, [0.4, 0.45]], np.c_[modes, [3, 3]], names)
    assert s4["per_mode"]["drowsy"] == {
        "mean": pytest.approx(0.425),
        "std": pytest.approx(0.025),
        "min": 0.4,
        "max": 0.45,
        "count": 2,
    }
    assert s4["mode_recovered"] == pytest.approx(7 / 8)
    assert s4["good_vs_bad"] == 1.0
    with pytest.raises(ValueError, match="mode_names"):
        experiment.leverage_summary(gamma, modes + 1)


def test_tracks_share_a_layout_and_straight_is_straight():
    tr = experiment.make_tracks(1000.0)
    assert tr["straight"].seg_start.shape == tr["curved"].seg_start.shape
    s = np.linspace(0, 999, 50)
    x, y, th = sim.to_cartesian(tr["straight"], s, np.full(50, 1.0), np.zeros(50))
    np.testing.assert_allclose(x, s, atol=1e-9)
    np.testing.assert_allclose(y, 1.0, atol=1e-9)


@pytest.fixture(scope="module")
def drivers():
    d = sim.sample_demonstrators(jax.random.PRNGKey(0), {"safe": 1, "aggressive": 1})
    return [jax.tree_util.tree_map(lambda a, i=i: a[i], d) for i in range(2)]


def test_evaluate_scores_demonstrators(drivers):
    track = sim.straight(400.0)
    safe, aggressive = drivers
    key = jax.random.PRNGKey(3)
    s = evaluate.evaluate(sim.driver_policy, safe, track, num_cars=(2, 6), runs=4, key=key)
    a = evaluate.evaluate(sim.driver_policy, aggressive, track, num_cars=(2, 6), runs=4, key=key)
    np.testing.assert_array_equal(s.collision_ratio, [0.0, 0.0])
    np.testing.assert_array_equal(a.collision_ratio, [1.0, 1.0])
    assert np.all(s.lane_deviation < 0.3)
    assert s.collided.shape == (2, 4)


def test_evaluate_batched_equals_single_rollouts(drivers):
    track = sim.straight(400.0)
    safe = drivers[0]
    key = jax.random.PRNGKey(5)
    scores = evaluate.evaluate(sim.driver_policy, safe, track, num_cars=(1, 5), runs=3, key=key)
    scen = evaluate.scenarios(key, track, (1, 5), 3)
    for i in range(6):
        one = jax.tree_util.tree_map(lambda a, i=i: a[i], scen)
        traj = sim.rollout(sim.driver_policy, safe, one, track)
        act = np.asarray(traj.active)
        dev = np.abs(np.asarray(traj.lane_dev))[act].mean()
        np.testing.assert_allclose(scores.run_deviation[i // 3, i % 3], dev, rtol=1e-5)
        hit = bool(np.any(np.asarray(traj.collision) | np.asarray(traj.off_road)))
        assert bool(scores.collided[i // 3, i % 3]) == hit


def test_evaluate_bad_input(drivers):
    track = sim.straight(400.0)
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="num_cars"):
        evaluate.evaluate(sim.driver_policy, drivers[0], track, num_cars=(500,), key=key)
    with pytest.raises(ValueError, match="runs"):
        evaluate.evaluate(sim.driver_policy, drivers[0], track, num_cars=(2,), runs=0, key=key)
    with pytest.raises(ValueError, match="features"):
        evaluate.evaluate(
            sim.driver_policy, drivers[0], track, num_cars=(2,), key=key, features="side"
        )


def test_example_trajectory_is_the_first_grid_run(first_run, tmp_path):
    out, _ = first_run
    res = json.loads((out / "results.json").read_text())
    c, R = TINY.car_counts.index(TINY.trajectory_cars), TINY.runs
    for per_track in res["scores"]["front"].values():
        for t in experiment.TRACKS:
            assert per_track[t]["example"]["collided"] == per_track[t]["collided"][c][0]
    # the layout and the path against one rollout of that grid scenario on its own
    tracks = experiment.make_tracks(TINY.track_length)
    fn, params, card = policies.load(out / res["policies"]["front"]["leveraged_gp"])
    for t in experiment.TRACKS:
        ex = res["scores"]["front"]["leveraged_gp"][t]["example"]
        key = experiment.evaluation_key(TINY.seed, t)
        scen = evaluate.scenarios(key, tracks[t], TINY.car_counts, R)
        one = jax.tree_util.tree_map(lambda a: a[c * R], scen)
        valid = np.asarray(one.car_valid)
        assert ex["car_s"] == np.asarray(one.car_s)[valid].tolist()
        assert ex["car_lane"] == np.asarray(one.car_lane)[valid].tolist()
        traj = sim.rollout(fn, params, one, tracks[t], features=card.features)
        act = np.asarray(traj.active)
        np.testing.assert_allclose(ex["s"], np.asarray(traj.states)[act, 0], atol=1e-6)
        np.testing.assert_allclose(ex["d"], np.asarray(traj.states)[act, 1], atol=1e-6)
    with pytest.raises(ValueError, match="trajectory_cars"):
        experiment.run(dataclasses.replace(TINY, trajectory_cars=3), tmp_path, progress=False)


def test_leverage_rule_fit_and_bad_rule(tmp_path):
    cfg = dataclasses.replace(TINY, leverage_rule="fit", policies=("leveraged_gp",))
    res = experiment.run(cfg, tmp_path, progress=False, plots=False)
    assert res["leverage"]["front"]["rule"]["name"] == "fit"
    with pytest.raises(ValueError, match="leverage_rule"):
        experiment.run(dataclasses.replace(TINY, leverage_rule="x4"), tmp_path, progress=False)


def test_seed_summary_spreads(first_run):
    """summary over seeds: mean / min / max per cell, from per-seed results."""
    _, res = first_run
    other = json.loads(json.dumps(res))
    cr = other["scores"]["front"]["leveraged_gp"]["curved"]["collision_ratio"]
    other["scores"]["front"]["leveraged_gp"]["curved"]["collision_ratio"] = [v + 0.5 for v in cr]
    other["leverage"]["front"]["per_mode"]["safe"]["mean"] -= 0.2
    summary = experiment.summarize_seeds({0: res, 1: other})
    cell = summary["scores"]["front"]["leveraged_gp"]["curved"]["collision_ratio"]
    np.testing.assert_allclose(cell["mean"], np.asarray(cr) + 0.25)
    np.testing.assert_allclose(cell["min"], cr)
    np.testing.assert_allclose(cell["max"], np.asarray(cr) + 0.5)
    safe = summary["leverage"]["front"]["per_mode"]["safe"]
    assert safe["max"] - safe["min"] == pytest.approx(0.2)
    text = experiment.render_seed_summary(summary)
    assert "seeds [0, 1]" in text and "Leveraged GP" in text
    with pytest.raises(ValueError, match="seeds"):
        experiment.run_seeds(TINY, [1, 1], "unused")


def test_run_seeds_writes_each_seed_and_the_summary(tmp_path, capsys):
    cfg = dataclasses.replace(TINY, policies=("knn",), car_counts=(2,), runs=1, trajectory_cars=2)
    summary = experiment.run_seeds(cfg, [3, 4], tmp_path, progress=False, plots=False)
    for s in (3, 4):
        res = json.loads((tmp_path / f"seed-{s}" / "results.json").read_text())
        assert res["seed"] == s
    assert summary["seeds"] == [3, 4]
    assert json.loads((tmp_path / "summary.json").read_text())["seeds"] == [3, 4]
    assert "KNN" in (tmp_path / "summary.md").read_text()
    crashed = summary["collection"]["front"]["straight"]["aggressive"]["crashed"]
    assert crashed["min"] <= crashed["mean"] <= crashed["max"]
    assert "How the collection episodes ended" in (tmp_path / "summary.md").read_text()
    # the CLI's --seeds path reports a bad scale as one line (exit status 2)
    assert (
        cli.main(["reproduce", "--scale", "nope", "--seeds", "0", "1", "--out", str(tmp_path)]) == 2
    )
    assert "unknown scale" in capsys.readouterr().err


def test_leverage_stage_one_random_feature_model(first_run, tmp_path):
    """``leverage_features = D``: all partitions' demonstrators in one random-feature
    model; its own cache entry, the exact estimate's key unchanged."""
    from levjax.experiment import stages
    from levjax.experiment.cache import Cache

    out, res = first_run
    cache = Cache(out / "cache")
    tracks = stages.make_tracks(TINY.track_length)
    demos, ended, dkey = stages.collect_stage(TINY, "front", tracks, cache, False)
    assert ended == res["collection"]["front"]  # read back with the demonstrations
    exact, ekey = stages.leverage_stage(TINY, "front", demos, dkey, cache)
    cfg = dataclasses.replace(TINY, leverage_features=200)
    rf, rkey = stages.leverage_stage(cfg, "front", demos, dkey, Cache(tmp_path))
    assert rkey != ekey and exact["gamma"].shape == rf["gamma"].shape == (2, 5)
    assert np.all(np.abs(rf["gamma"]) <= 1) and np.ptp(rf["gamma"]) > 0
    np.testing.assert_allclose(rf["lml"], rf["lml"][0])  # one model: one LML
    again, _ = stages.leverage_stage(cfg, "front", demos, dkey, Cache(tmp_path))
    np.testing.assert_array_equal(again["gamma"], rf["gamma"])  # read back from its cache
    with pytest.raises(ValueError, match="leverage_features"):
        experiment.run(dataclasses.replace(TINY, leverage_features=3), tmp_path, progress=False)


def test_leverage_stage_with_another_kernel_keeps_it_through_the_cache(first_run, tmp_path):
    """``kernel``/``ard``: the leverage stage fits that kernel family (one lengthscale for
    all features when ``ard`` is off), writes it to its own cache entry and reads the
    same hyperparameters back; a kernel levjax does not name is refused before work."""
    from levjax import kernels
    from levjax.experiment import stages
    from levjax.experiment.cache import Cache
    from levjax.experiment.report import params_dict

    out, _ = first_run
    tracks = stages.make_tracks(TINY.track_length)
    demos, _, dkey = stages.collect_stage(TINY, "front", tracks, Cache(out / "cache"), False)
    cfg = dataclasses.replace(TINY, kernel="rational_quadratic", ard=False)
    lev, key = stages.leverage_stage(cfg, "front", demos, dkey, Cache(tmp_path))
    assert key != experiment.keys.leverage_key(TINY, dkey)
    for p in (lev["params"], lev["leverage_params"]):
        assert isinstance(p.kernel, kernels.RationalQuadratic) and np.ndim(p.lengthscale) == 0
    again, _ = stages.leverage_stage(cfg, "front", demos, dkey, Cache(tmp_path))
    for name in ("params", "leverage_params"):
        got, want = (jax.tree_util.tree_leaves(d[name]) for d in (again, lev))
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(again["gamma"], lev["gamma"])
    assert params_dict(lev["params"])["kernel"] == "RationalQuadratic"
    with pytest.raises(ValueError, match="kernel must be one of"):
        experiment.run(dataclasses.replace(TINY, kernel="cosine"), tmp_path, progress=False)


def test_cli_kernel_names_are_the_kernels_package_names():
    from levjax import kernels
    from levjax.cli._parser import KERNEL_NAMES

    assert set(KERNEL_NAMES) == set(kernels.STATIONARY_KERNELS)


def test_cli_rejects_negative_blas_threads(capsys):
    with pytest.raises(SystemExit) as err:
        cli.main(["--blas-threads", "-1", "demo"])
    assert err.value.code == 2
    assert "--blas-threads must be >= 0" in capsys.readouterr().err


def test_compile_cache_folder_rules(monkeypatch, tmp_path):
    for off in ("none", "off", "NONE"):
        assert cli._compile_cache_dir(off) is None
    assert cli._compile_cache_dir(str(tmp_path)) == tmp_path
    monkeypatch.setenv("LEVJAX_COMPILE_CACHE", str(tmp_path / "env"))
    assert cli._compile_cache_dir(None) == tmp_path / "env"
    assert cli._compile_cache_dir(str(tmp_path)) == tmp_path  # the option wins
    monkeypatch.delenv("LEVJAX_COMPILE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cli._compile_cache_dir(None) == tmp_path / "xdg" / "levjax" / "xla"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cli._compile_cache_dir(None) == tmp_path / "home" / ".cache" / "levjax" / "xla"


def test_processor_tag_names_the_instruction_sets():
    """One cache folder per processor: the same flags give the same tag, in any order of
    the other lines and on every core; another flag, model or ARM feature, another tag."""
    x86 = "processor : 0\nmodel name : EPYC\nflags : fpu sse avx2\n\nprocessor : 1\n"
    same = "model name : EPYC\nprocessor : 7\nflags : fpu  sse avx2\nflags : other\n"
    assert cli._processor_tag(x86) == cli._processor_tag(same)
    others = [
        x86.replace("avx2", "avx2 avx512f"),
        x86.replace("EPYC", "Xeon"),
        "CPU part : 0xd0c\nFeatures : fp asimd\n",
        "CPU part : 0xd0c\nFeatures : fp asimd sve\n",
    ]
    tags = {cli._processor_tag(t) for t in [x86, *others]}
    assert len(tags) == 5
    assert all(t.count("-") >= 1 and "/" not in t for t in tags)
    assert cli._processor_tag() == cli._processor_tag()  # this machine's, stable


def test_unwritable_compile_cache_is_one_line_and_no_setting(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    before = jax.config.jax_compilation_cache_dir
    cli._use_compile_cache(blocker / "xla")
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not writable" in err and "running without it" in err
    assert jax.config.jax_compilation_cache_dir == before


def test_compile_cache_is_filled_then_read_with_the_same_result(tmp_path):
    """Two processes with one cache folder: the first writes the programs (into this
    processor's folder), the second reads them back (JAX logs each cache hit) and writes
    the same leverages; neither prints XLA's C++ log lines (on AVX-512 machines jaxlib
    logs two false SIGILL warnings for every program read back)."""
    src = _separable_csv(tmp_path / "mine.csv")
    cache = tmp_path / "xla"
    outs, logs = [], []
    for i in range(2):
        target = tmp_path / f"lev{i}.json"
        args = ["--compile-cache", str(cache), "leverages", str(src), "--out", str(target)]
        args += ["--rule", "fit", "--steps", "20", "--grid", "7", "--no-plot"]
        env = dict(os.environ, JAX_LOG_COMPILES="1")  # logs every cache hit
        env.pop("TF_CPP_MIN_LOG_LEVEL", None)  # jax's import here set it; a shell has not
        run = subprocess.run(
            [sys.executable, "-m", "levjax.cli", *args],
            capture_output=True,
            text=True,
            timeout=300,
            env=env,
        )
        assert run.returncode == 0, run.stderr
        outs.append(json.loads(target.read_text()))
        logs.append(run.stderr)
        if i == 0:
            assert [p.name for p in cache.iterdir()] == [cli._processor_tag()]
            assert any((cache / cli._processor_tag()).iterdir())
    assert outs[0]["leverage"] == outs[1]["leverage"]
    assert not any("cpu_aot_loader" in log or "pjrt_executable" in log for log in logs)
    hit = "Persistent compilation cache hit"
    assert hit not in logs[0] and hit in logs[1]


def _keys_touched(names, features=None):
    """Predicate: the policy and eval stages of ``names`` (on ``features``, default all)."""
    return lambda k: (
        k[0] in ("policy", "eval") and k[2] in names and (features is None or k[1] in features)
    )


def _key_changes():
    """Config field -> (another valid value, which stage keys must change)."""
    from levjax import baselines
    from levjax.experiment import names

    learner = {n: names.POLICIES[n][0] for n in names.POLICIES}
    spec = {n: baselines.get_learner(m) for n, m in learner.items()}
    nets = {n for n, s in spec.items() if s.network and s.requires is None}
    trained = {n for n, s in spec.items() if s.network}  # ILEED and DWBC too
    paper = set(names.PAPER_RECIPE_POLICIES)
    gp_set = {n for n in names.POLICIES if names.POLICIES[n][1] == "gp"}
    every, none = (lambda k: True), (lambda k: False)
    after_collect = lambda k: k[0] != "collect"  # noqa: E731
    evals = lambda k: k[0] == "eval"  # noqa: E731
    return {
        "scale": ("other", none),
        "seed": (7, every),
        "feature_sets": (("front",), none),
        "policies": (("knn", "bc"), none),
        "mix": ((("safe", 13), ("inexperienced", 4), ("aggressive", 3)), every),
        "per_demonstrator": (90, every),
        "collect_cars": ((20,), every),
        "noise_scale": (1.0, every),
        "noise_time": (0.5, every),
        "noise_gate": (0.0, every),
        "start_offset": (0.3, every),
        "start_heading": (0.05, every),
        "inexperienced_offset": ((0.5, 1.0), every),
        "tie_break": ("random", every),
        "gp_partitions": (3, _keys_touched(gp_set)),
        "dnn_partitions": (11, every),  # the number of partitions collected
        "track_length": (900.0, every),
        "grid": (11, after_collect),
        "fit_points": (900, after_collect),
        "fit_steps": (150, after_collect),
        "leverage_rule": ("fit", after_collect),
        "leverage_features": (100, after_collect),
        "kernel": ("matern32", after_collect),
        "ard": (False, after_collect),
        # front's own are still front's; front_back's policies read front's of its drives
        "leverages_from": ("front", lambda k: k[0] != "collect" and k[1] == "front_back"),
        "hidden_front": ((128, 128), _keys_touched(trained, {"front"})),
        "hidden_front_back": ((128, 128), _keys_touched(trained, {"front_back"})),
        "epochs": (50, _keys_touched(trained - paper)),
        "learning_rate": (1e-3, _keys_touched(trained - paper)),
        "batch_size": (256, _keys_touched(trained - paper)),
        "schedule": ("constant", _keys_touched(trained - paper)),
        "holdout": (0.3, _keys_touched(nets - paper)),
        "patience": (5, _keys_touched(nets - paper)),
        "inits": (3, _keys_touched(trained)),
        "knn_k": (7, _keys_touched({"knn"})),
        "robust_iters": (3, _keys_touched({"robust_gp"})),
        "car_counts": ((10, 20, 30), evals),
        "runs": (20, evals),
        "trajectory_cars": (30, evals),
    }


def test_every_config_field_changes_exactly_the_stages_that_read_it():
    from levjax.experiment import keys

    base = experiment.config_for("paper")
    changes = _key_changes()
    assert set(changes) == {f.name for f in dataclasses.fields(base)}, "a field has no case"
    before = keys.stage_keys(base)
    assert len(set(before.values())) == len(before)  # no two stages share a key
    for field, (value, touched) in changes.items():
        assert getattr(base, field) != value, field
        after = keys.stage_keys(dataclasses.replace(base, **{field: value}))
        common = set(before) & set(after)
        assert common, field
        changed = {k for k in common if before[k] != after[k]}
        want = {k for k in common if touched(k)}
        assert changed == want, (field, sorted(changed ^ want))


def test_a_changed_learner_default_changes_exactly_that_learners_keys(monkeypatch):
    """The keys hash the learner's own defaults too: a new default (here the taught
    network's cloud radius) recomputes that policy and its scores, and nothing else."""
    from levjax.experiment import keys

    base = experiment.config_for("paper")
    before = keys.stage_keys(base)
    real = keys.baselines.get_learner

    def changed(name):
        spec = real(name)
        if name != "leveraged_dnn_distilled_ensemble":
            return spec
        return spec._replace(options=spec.options | {"radius": 2.0})

    monkeypatch.setattr(keys.baselines, "get_learner", changed)
    after = keys.stage_keys(base)
    diff = {k for k in before if before[k] != after[k]}
    assert diff and diff == {k for k in before if k[2:3] == ("leveraged_dnn_distilled_ensemble",)}


def test_leverages_from_another_feature_set_of_the_same_drives(tmp_path, monkeypatch):
    """With ``leverages_from``, a feature set's policies train with the leverages
    estimated on another set's features of the very same drives: the source is
    collected with the target's salt (its front four are the target's first four
    columns, its actions the same), its leverage estimate is the one used and recorded,
    and the target's own estimate is kept beside it; drives that differ are refused."""
    from levjax.experiment import stages

    cfg = dataclasses.replace(
        TINY, feature_sets=("front_back",), policies=("knn",), leverages_from="front"
    )
    res = experiment.run(cfg, tmp_path, progress=False, plots=False)
    rec = res["leverage"]["front_back"]
    assert rec["from"] == "front"
    cache, tracks = experiment.Cache(tmp_path / "cache"), experiment.make_tracks(400.0)
    target, _, tkey = stages.collect_stage(cfg, "front_back", tracks, cache, False)
    salt = sim.get_feature_set("front_back").key_salt
    source, _, skey = stages.collect_stage(cfg, "front", tracks, cache, False, salt=salt)
    assert len(cache.hits) == 4  # both collections (demos, episodes) from the run's cache
    np.testing.assert_array_equal(source.x, target.x[..., :4])
    np.testing.assert_array_equal(source.y, target.y)
    borrowed = stages.leverage_stage(cfg, "front", source, skey, cache)[0]["gamma"]
    own = stages.leverage_stage(cfg, "front_back", target, tkey, cache)[0]["gamma"]
    np.testing.assert_array_equal(rec["gamma"], borrowed)
    np.testing.assert_array_equal(rec["own"]["gamma"], own)
    assert not np.array_equal(borrowed, own)  # 4 features rate them otherwise than 7
    assert "front_back (leverages from front)" in (tmp_path / "report.md").read_text()

    real = stages.collect_stage

    def other_drives(c, features, *args, **kw):
        demos, ended, key = real(c, features, *args, **kw)
        if features == "front":
            demos = demos.replace(y=demos.y[:, ::-1])
        return demos, ended, key

    monkeypatch.setattr(stages, "collect_stage", other_drives)
    with pytest.raises(ValueError, match="leverages_from='front'.*same simulator states"):
        stages.policy_leverages(cfg, "front_back", target, tkey, tracks, cache, False)
    with pytest.raises(ValueError, match="leverages_from"):
        experiment.run(dataclasses.replace(cfg, leverages_from="nope"), tmp_path / "x")


SWEEP_STUDY = experiment.Study("aggressive", (1, 2), (("inexperienced", 1),), total=5)


def test_sweep_cells_are_pipeline_runs_and_come_back_from_the_cache(first_run, tmp_path, capsys):
    """Every cell of a sweep is the pipeline's run of its mix and seed (the first cell's
    mix and seed are TINY's, so its scores are first_run's); a second sweep loads every
    cell from the shared cache and writes the same tables; the CLI rejects bad studies."""
    _, res = first_run
    pols = ("original_gp", "leveraged_gp")
    cfg = dataclasses.replace(TINY, policies=pols)
    assert SWEEP_STUDY.mixes()[0] == TINY.mix
    kw = dict(studies={"agg": SWEEP_STUDY}, seeds=(0, 1), progress=False)
    sw = experiment.run_sweep(cfg, tmp_path, **kw)
    for name in ("sweep.json", "sweep.md", "sweep_agg.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    cells = sw["studies"]["agg"]["cells"]
    assert [(c["index"], c["seed"]) for c in cells] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert cells[2]["mix"] == {"safe": 2, "inexperienced": 1, "aggressive": 2}
    assert not (tmp_path / "results.json").exists()  # a sweep writes only its own files
    first = cells[0]["features"]["front"]
    for p in pols:
        for t in experiment.TRACKS:
            cr = res["scores"]["front"][p][t]["collision_ratio"]
            assert first["scores"][p][t]["max_collision"] == max(cr)
            assert first["scores"][p][t]["mean_collision"] == pytest.approx(np.mean(cr))
    g, m = np.ravel(res["leverage"]["front"]["gamma"]), np.ravel(res["leverage"]["front"]["mode"])
    assert first["auc"] == experiment.auc(g, m == sim.SAFE)
    again = experiment.run_sweep(cfg, tmp_path, **kw, plots=False)
    assert all(c["cache_hits"] > 0 for c in again["studies"]["agg"]["cells"])
    assert again["breakdown_points"] == sw["breakdown_points"]
    assert [c["features"] for c in again["studies"]["agg"]["cells"]] == [
        c["features"] for c in cells
    ]
    text = (tmp_path / "sweep.md").read_text()
    assert "Breakdown points" in text and "| Leveraged GP |" in text
    for bad in (
        ["--studies", "nope"],
        ["--seeds", "1", "1"],
        ["--scale", "huge"],
        ["--policies", "leveraged_gp", "nope"],
    ):
        assert cli.main(["sweep", "--out", str(tmp_path / "x"), *bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("levjax: error:"), err
    assert not (tmp_path / "x").exists()


def _fake_sweep(values):
    """A sweep dict of one study whose learner ``"a"`` has max collision ratios
    ``values[mix][seed]`` on both tracks (everything else zero)."""
    cells = [
        {
            "index": i,
            "seed": s,
            "cache_hits": 0,
            "seconds": 1.0,
            "features": {
                "front": {
                    "auc": 1.0,
                    "safe_crashed": 0.0,
                    "scores": {
                        "a": {
                            t: {"max_collision": v, "mean_collision": v, "lane_deviation": 0.1}
                            for t in experiment.TRACKS
                        }
                    },
                }
            },
        }
        for i, row in enumerate(values)
        for s, v in enumerate(row)
    ]
    st = {"mode": "aggressive", "counts": [0, 2, 4], "fixed": {}, "total": 20}
    return {
        "breakdown": 0.1,
        "seeds": [0, 1],
        "config": {"scale": "x", "car_counts": [5]},
        "studies": {"s": st | {"shares": [0.0, 0.1, 0.2], "cells": cells}},
    }


def test_breakdown_point_is_the_first_share_above_the_threshold():
    bp = experiment.breakdown_points(_fake_sweep([[0.0, 0.1], [0.0, 0.3], [0.5, 0.5]]))
    # seed means 0.05, 0.15, 0.5: above 0.1 first at 0.1; seed 0 first at 0.2, seed 1 at 0.1
    assert bp["s"]["front"]["a"] == {"mean": 0.1, "seeds": [0.2, 0.1]}
    never = experiment.breakdown_points(_fake_sweep([[0.0, 0.0]] * 3))
    assert never["s"]["front"]["a"] == {"mean": None, "seeds": [None, None]}
    sw = _fake_sweep([[0.0, 0.1], [0.0, 0.3], [0.5, 0.5]])
    sw["breakdown_points"] = bp
    assert "| a | 0.10 [0.20, 0.10] |" in experiment.render_sweep(sw)


def test_study_mixes_fill_with_safe_drivers_and_refuse_none_left():
    mixes = experiment.STUDIES["inexperienced"].mixes()
    assert mixes[-1] == (("safe", 5), ("inexperienced", 12), ("aggressive", 3))
    assert all(sum(c for _, c in m) == 20 for m in mixes)
    with pytest.raises(ValueError, match="no safe demonstrator"):
        experiment.Study("aggressive", (20,)).mixes()
    with pytest.raises(ValueError, match="unknown studies"):
        experiment.run_sweep(TINY, "unused", studies=["nope"])


def test_learning_curve_cells_are_the_pipelines_at_equal_size(first_run, tmp_path, capsys):
    """At the size of all TINY's partitions a learning-curve cell is the pipeline's own
    training set, leverages and scenarios, so its scores are first_run's; smaller sizes
    train on a prefix; the exact GP stops at ``exact_gp_max``; bad sizes are refused."""
    _, res = first_run
    # the curve's learners but the taught networks (trained by the same train_policy as
    # every network, which first_run's pipeline runs for them)
    curve = tuple(
        p for p in experiment.CURVE_POLICIES if not p.startswith("leveraged_dnn_distilled")
    )
    cfg = dataclasses.replace(TINY, policies=curve)
    cu = experiment.run_curve(cfg, tmp_path, sizes=(200, 100), seeds=(0,), exact_gp_max=100)
    for name in ("curve.json", "curve.md", "curve.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert cu["sizes"] == [100, 200] and cu["partition_points"] == 100
    rows = {r["size"]: r for r in cu["runs"]}
    assert set(rows[100]["scores"]) == set(curve)
    assert "leveraged_gp" not in rows[200]["scores"]  # above exact_gp_max
    for p in ("leveraged_dnn", "bc"):  # the networks' 2 partitions
        for t in experiment.TRACKS:
            cr = res["scores"]["front"][p][t]["collision_ratio"]
            assert rows[200]["scores"][p][t]["max_collision"] == max(cr), (p, t)
    sizes, per = experiment.tables.curve_values(cu, "front", "leveraged_gp", "lane_deviation")
    assert sizes == [100, 200] and len(per[0]) == 1 and per[1] == []
    md = (tmp_path / "curve.md").read_text()
    assert "| 4-d | Leveraged GP | " in md and "Microseconds per action" in md
    for row in rows.values():  # what each policy costs to use, measured with the cell
        for c in row["costs"].values():
            assert c["predict_one_s"] > 0 and c["predict_batch_s"] > 0 and c["bytes"] > 0
    for p in ("leveraged_gp_rf", "leveraged_dnn", "bc"):
        # D features or a network: the policy's size does not grow with the data
        assert rows[100]["costs"][p]["bytes"] == rows[200]["costs"][p]["bytes"], p
    with pytest.raises(ValueError, match="multiples of the partition's 100"):
        experiment.run_curve(cfg, tmp_path, sizes=(150,), seeds=(0,))
    assert cli.main(["curve", "--sizes", "1500", "--out", str(tmp_path / "x")]) == 2
    assert "multiples" in capsys.readouterr().err
    for bad in (["--policies", "nope"], ["--features", "lidar9"]):
        assert cli.main(["curve", *bad, "--out", str(tmp_path / "x")]) == 2, bad
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and bad[1] in err, err
    assert not (tmp_path / "x").exists()


def test_readme_tables_are_generated_from_the_committed_results():
    """Every result table in README.md and the docs is examples/results/tables.py's
    output for the committed results: a typed number or a stale table fails here."""
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    tables = load_script("examples/results/tables.py")
    for name in tables.FILES:
        _, changed = tables.update((root / name).read_text())
        assert changed == [], f"stale tables {changed} in {name}: run make tables"
    text = (root / "README.md").read_text()
    assert "<!-- table: paper-policies -->" in text
    # the blocks are really regenerated: a changed number is found
    mark = "<!-- table: paper-policies -->\n"
    assert tables.update(text.replace(mark, mark + "stale\n", 1))[1] == ["paper-policies"]


def test_feature_sets_in_threads_give_the_serial_results(tmp_path, monkeypatch):
    """``workers``: the feature sets run one thread each (``workers=2``) or one
    after the other, with the same results, assembled in ``feature_sets`` order; threads
    are refused under CPU async dispatch (JAX's default, where concurrent ascents
    corrupt or hang)."""
    cfg = dataclasses.replace(
        TINY,
        feature_sets=("front_back", "front"),
        policies=("knn",),
        car_counts=(2,),
        runs=1,
        trajectory_cars=2,
    )
    opts = dict(progress=False, plots=False, save=False)
    from levjax.experiment import pipeline

    assert pipeline._cpu_async_dispatch()  # this suite runs JAX's default
    with pytest.raises(ValueError, match="workers=2: .*async dispatch"):
        experiment.run(cfg, tmp_path / "refused", workers=2, **opts)
    assert not (tmp_path / "refused").exists()
    # the threads' assembly, where they are allowed (a small run never showed the race)
    monkeypatch.setattr(pipeline, "_cpu_async_dispatch", lambda: False)
    both = experiment.run(cfg, tmp_path / "both", workers=2, **opts)
    serial = experiment.run(cfg, tmp_path / "serial", **opts)  # the default: serial

    def untimed(tree):  # the wall times (train_s, eval_s, ...) aside
        if isinstance(tree, dict):
            return {k: untimed(v) for k, v in tree.items() if not k.endswith("_s")}
        return tree

    for field in ("collection", "leverage", "scores"):
        assert list(both[field]) == ["front_back", "front"]
        assert json.dumps(untimed(both[field])) == json.dumps(untimed(serial[field]))
    assert both["cache_hits"] == serial["cache_hits"] == []
    assert (both["timings"]["workers"], serial["timings"]["workers"]) == (2, 1)
    # leverages estimated beside another feature set are cached apart: a serial run never
    # reads them (two ascents at once can corrupt one, docs/diagnosis.md)
    from levjax.experiment.keys import leverage_key

    assert leverage_key(cfg, "demos", threads=2) != leverage_key(cfg, "demos")
    assert "ran 2 at a time" in experiment.render_report(both)  # the rows overlap
    assert "at a time" not in experiment.render_report(serial)
    with pytest.raises(ValueError, match="workers must be a positive int"):
        experiment.run(cfg, tmp_path / "bad", workers=0, **opts)
    assert not (tmp_path / "bad").exists()  # refused before anything is written
