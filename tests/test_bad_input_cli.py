"""The command line, the files it reads and writes, policy files and Minari sources on
hostile input: every refusal is one line on stderr and exit status 2 (or a ValueError
naming the argument), with nothing written and no input touched."""

import json
import os

import gymnasium as gym
import numpy as np
import pytest

from levjax import baselines, cli, data, policies
from levjax.cli._paths import check_output_folder
from levjax.experiment.cache import MARKER, check_output_dir


def _one_line(capsys, *words):
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert "Traceback" not in err
    for w in words:
        assert w in err, err
    return err


def _refused(capsys, args, *words):
    assert cli.main(args) == 2
    return _one_line(capsys, *words)


def _parse_refused(capsys, args, *words):
    """An argparse refusal: SystemExit(2), still one line."""
    with pytest.raises(SystemExit) as exc:
        cli.main(args)
    assert exc.value.code == 2
    return _one_line(capsys, *words)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(24, 2))
    y = np.column_stack([np.cos(x[:, 0]), np.sin(x[:, 0])])
    who = np.repeat([5, 7, 9], 8)
    np.savez(root / "v.npz", x=x, y=y, demonstrator=who)
    lines = ["demonstrator,x0,x1,y0,y1"] + [
        f"d{g},{a:.4f},{b:.4f},{c:.4f},{d:.4f}" for g, (a, b), (c, d) in zip(who, x, y, strict=True)
    ]
    (root / "v.csv").write_text("\n".join(lines) + "\n")
    (root / "lev.json").write_text(json.dumps({"demonstrator": [5, 7, 9], "leverage": [1, 1, 0]}))
    xs = np.column_stack([rng.uniform(0, 40, (40, 3)), rng.normal(0, 1, 40)])
    ys = np.column_stack([np.cos(0.1 * xs[:, 3]), np.sin(0.1 * xs[:, 3])])
    out = {"root": root, "npz": root / "v.npz", "csv": root / "v.csv", "lev": root / "lev.json"}
    for learner, opts in (
        ("knn", {"k": 3}),
        ("bc", {"hidden": (4,), "epochs": 1}),
        ("leveraged_dnn_heads", {"hidden": (4,), "epochs": 1}),
    ):
        spec = baselines.get_learner(learner)
        gamma = np.ones(40) if spec.leverages else None
        fn, params = baselines.make_policy(learner, xs, ys, gamma, **opts)
        card = policies.make_card(learner, "front", params, x=xs, y=ys, extra={"runs": 2})
        out[learner] = policies.save(root / f"{learner}.npz", fn, params, card)
    return out


def _rewrite(src, dst, change=None, drop=None):
    """The policy file ``src`` with its header changed by ``change(meta)`` and the
    member ``drop`` removed, saved as ``dst``."""
    with np.load(src) as z:
        members = {k: z[k] for k in z.files}
    meta = json.loads(members["meta"].tobytes())
    if change is not None:
        change(meta)
    members["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    if drop is not None:
        del members[drop]
    np.savez(dst, **members)
    return dst


# ---------------------------------------------------------------------------------------
# (4) outputs: never an input, never a file the user did not name, checked first
# ---------------------------------------------------------------------------------------


def test_train_out_may_not_be_its_own_input(files, tmp_path, capsys):
    src = tmp_path / "v.npz"
    src.write_bytes(files["npz"].read_bytes())
    before = src.read_bytes()
    _refused(capsys, ["train", str(src), "--out", str(src)], "DATA", "--out")
    (tmp_path / "soft.npz").symlink_to(src)
    os.link(src, tmp_path / "hard.npz")
    for other in ("soft.npz", "hard.npz"):
        _refused(capsys, ["train", str(src), "--out", str(tmp_path / other)], "DATA")
        _refused(capsys, ["train", str(tmp_path / other), "--out", str(src)], "DATA")
    lev = tmp_path / "lev.npz"  # a leverages file (whatever its name) is an input too
    lev.write_text(files["lev"].read_text())
    args = ["train", str(src), "--leverages", str(lev), "--out", str(lev)]
    _refused(capsys, args, "--leverages")
    assert src.read_bytes() == before and (tmp_path / "hard.npz").read_bytes() == before
    assert json.loads(lev.read_text())["leverage"] == [1, 1, 0]


def test_leverages_out_may_not_be_its_input(files, tmp_path, capsys):
    src = tmp_path / "v.csv"
    src.write_text(files["csv"].read_text())
    (tmp_path / "o.json").symlink_to(src)
    _refused(capsys, ["leverages", str(src), "--out", str(tmp_path / "o.json")], "DATA")
    (tmp_path / "h.png").symlink_to(src)  # the histogram's path links to the input
    _refused(capsys, ["leverages", str(src), "--out", str(tmp_path / "h.json")], "DATA")
    assert src.read_text() == files["csv"].read_text()


def test_outputs_that_cannot_be_written_fail_before_anything_is_read(tmp_path, capsys):
    absent = str(tmp_path / "absent.npz")  # were DATA read first, this would be the error
    for target in ("/proc/levjax-test.npz", "/sys/levjax-test.npz"):
        _refused(capsys, ["train", absent, "--out", target], "not writable", target)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    _refused(capsys, ["train", absent, "--out", str(blocker / "p.npz")], "not writable")
    _refused(capsys, ["leverages", absent, "--out", "/proc/levjax-test.json"], "not writable")
    _refused(capsys, ["demo", "--out", "/proc/levjax-test"], "not writable")
    _refused(capsys, ["sweep", "--out", "/proc/levjax-test", "--scale", "huge"], "not writable")


def test_output_folders_must_be_new_empty_or_levjax_s(tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "report.md").write_text("my notes")
    for command in (["demo"], ["reproduce", "--scale", "demo"], ["sweep"], ["curve"]):
        _refused(capsys, [*command, "--out", str(mine)], "levjax did not write", MARKER)
    assert (mine / "report.md").read_text() == "my notes"
    assert sorted(p.name for p in mine.iterdir()) == ["report.md"]
    _refused(capsys, ["demo", "--out", str(mine / "report.md")], "not a folder")
    # new, empty and marked folders pass; the pipeline marks the folders it writes
    check_output_folder(tmp_path / "new")
    (tmp_path / "empty").mkdir()
    check_output_folder(tmp_path / "empty")
    ours = check_output_dir(tmp_path / "ours")
    (ours / "results.json").write_text("{}")
    assert (ours / MARKER).is_file()
    check_output_folder(ours)
    cache = check_output_dir(tmp_path / "xla", what="compile cache", marker=False)
    assert not (cache / MARKER).exists()
    # a run from before the marker: its results file records levjax's version
    old = tmp_path / "old"
    old.mkdir()
    (old / "report.md").write_text("# report")
    (old / "results.json").write_text(json.dumps({"versions": {"levjax": "0.1.0"}}))
    check_output_folder(old)
    (old / "results.json").write_text(json.dumps({"versions": {"numpy": "2"}}))
    with pytest.raises(ValueError, match="levjax did not write"):
        check_output_folder(old)


def test_the_histogram_replaces_only_its_own_earlier_figure(files, tmp_path, capsys):
    out = tmp_path / "lev.json"
    user_png = tmp_path / "lev.png"
    user_png.write_bytes(b"my own figure")
    fast = ["--rule", "fit", "--steps", "5", "--grid", "3"]
    args = ["leverages", str(files["csv"]), "--out", str(out), *fast]
    _refused(capsys, args, "lev.png", "--no-plot")
    assert user_png.read_bytes() == b"my own figure" and not out.exists()
    assert cli.main([*args, "--no-plot"]) == 0  # its own file, named by the user
    assert user_png.read_bytes() == b"my own figure"
    user_png.unlink()
    assert cli.main(args) == 0
    record = json.loads(out.read_text())["histogram"]
    assert record["file"] == "lev.png" and user_png.read_bytes()[:4] == b"\x89PNG"
    assert cli.main([*args, "--no-plot"]) == 0  # keeps the record of the figure
    assert cli.main(args) == 0  # the figure it wrote: replaced
    capsys.readouterr()


# ---------------------------------------------------------------------------------------
# (5) the card's simulator: steps per episode bounded
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("dt", 1e-9, "sim_params.dt"),
        ("dt", 1e-300, "sim_params.dt"),
        ("speed", 1e-300, "sim_params.dt"),
        ("dt", 10.0, "car_length"),  # 200 m per step: it would drive through cars
    ],
)
def test_the_cards_simulator_is_bounded(field, value, words, files, tmp_path, capsys):
    def change(meta):
        meta["card"]["sim_params"][field] = value

    bad = _rewrite(files["knn"], tmp_path / "p.npz", change)
    with pytest.raises(ValueError, match=words):
        policies.load(bad)
    _refused(capsys, ["evaluate", str(bad)], words)


def test_evaluate_bounds_the_simulator_steps_before_running(files, capsys):
    path = str(files["knn"])
    _refused(capsys, ["evaluate", path, "--length", "200000"], "--length")
    _refused(capsys, ["evaluate", path, "--runs", "100000", "--cars", "1", "2"], "--runs")


# ---------------------------------------------------------------------------------------
# (7) a policy file's card and arrays agree
# ---------------------------------------------------------------------------------------


def _fields(meta):
    return meta["params"]["fields"]


POLICY_CASES = {
    "fn of another learner": (
        "bc",
        lambda m: m.update(policy_fn="apply_knn"),
        None,
        "learner 'bc' applies 'apply_mlp'",
    ),
    "fn and learner of another": (
        "bc",
        lambda m: (m.update(policy_fn="apply_knn"), m["card"].update(learner="mine")),
        None,
        "takes a KNNPolicy, but params is a MLPPolicy",
    ),
    "hidden edited": (
        "bc",
        lambda m: _fields(m).update(hidden={"tuple": [{"value": 16}, {"value": 16}]}),
        None,
        "params.fields.hidden",
    ),
    "hidden width edited": (
        "bc",
        lambda m: _fields(m).update(hidden={"tuple": [{"value": 16}]}),
        None,
        "hidden[0] = 16",
    ),
    "heads zero": (
        "leveraged_dnn_heads",
        lambda m: _fields(m).update(heads={"value": 0}),
        None,
        "params.fields.heads",
    ),
    "heads three": (
        "leveraged_dnn_heads",
        lambda m: _fields(m).update(heads={"value": 3}),
        None,
        "params.fields.heads",
    ),
    "refs swapped": (
        "bc",
        lambda m: _fields(m)["params"]["dict"]["Dense_0"]["dict"].update(
            kernel={"array": 0}, bias={"array": 1}
        ),
        None,
        "Dense_0",
    ),
    "ref shared": (
        "bc",
        lambda m: _fields(m)["params"]["dict"]["Dense_0"]["dict"].update(bias={"array": 1}),
        None,
        "array a1 for 2 fields",
    ),
    "knn k zero": ("knn", lambda m: _fields(m).update(k={"value": 0}), None, "params.fields.k"),
    "knn k too big": (
        "knn",
        lambda m: _fields(m).update(k={"value": 999}),
        None,
        "params.fields.k",
    ),
    "knn arrays swapped": (
        "knn",
        lambda m: _fields(m).update(z=_fields(m)["y"], y=_fields(m)["z"]),
        None,
        "do not fit its policy_fn 'apply_knn'",
    ),
    "member missing": ("bc", None, "a2", "array member 'a2' is missing"),
    "first member missing": ("knn", None, "a0", "array member 'a0' is missing"),
}


def test_a_learner_without_leverages_estimates_none(files, tmp_path, capsys, monkeypatch):
    """levjax train with a learner that does not read leverages (knn) estimates none:
    the policy equals one trained with any leverages given, its card holds none."""
    from levjax import recipes

    out, given = tmp_path / "p.npz", tmp_path / "q.npz"
    lev = tmp_path / "lev.json"
    lev.write_text(json.dumps({"demonstrator": [9, 5, 7], "leverage": [0, 1, -1]}))
    base = ["train", str(files["npz"]), "--learner", "knn"]
    assert cli.main([*base, "--out", str(given), "--leverages", str(lev)]) == 0

    def never(*a, **k):
        raise AssertionError("estimated for a learner that does not read them")

    monkeypatch.setattr(recipes, "estimate_leverages", never)
    assert cli.main([*base, "--out", str(out)]) == 0
    assert "does not read leverages; none estimated" in capsys.readouterr().out
    (fn, params, card), (_, params2, _) = policies.load(out), policies.load(given)
    assert "leverages" not in card.extra
    x = np.random.default_rng(0).normal(size=(5, len(card.feature_names)))
    np.testing.assert_array_equal(np.asarray(fn(params, x)), np.asarray(fn(params2, x)))


@pytest.mark.parametrize("case", sorted(POLICY_CASES))
def test_a_policy_file_must_match_its_arrays(case, files, tmp_path, capsys):
    learner, change, drop, words = POLICY_CASES[case]
    bad = _rewrite(files[learner], tmp_path / "p.npz", change, drop)
    with pytest.raises(ValueError, match="damaged levjax policy file") as err:
        policies.load(bad)
    assert words in str(err.value) and str(bad) in str(err.value)
    _refused(capsys, ["evaluate", str(bad), "--runs", "1", "--cars", "1"], words)


def test_the_unchanged_files_still_load(files):
    for learner in ("knn", "bc", "leveraged_dnn_heads"):
        fn, params, card = policies.load(files[learner])
        assert fn(params, np.zeros((3, 4))).shape == (3, 2)


# ---------------------------------------------------------------------------------------
# (8) seeds: what a PRNG key takes
# ---------------------------------------------------------------------------------------


def test_seeds_beyond_64_bits_are_refused(files, tmp_path, capsys):
    big = str(10**23)
    _refused(capsys, ["evaluate", str(files["knn"]), "--seed", big], "--seed", "2**63")
    _refused(capsys, ["train", str(files["npz"]), "--out", str(tmp_path / "p.npz"),
                      "--seed", str(2**64)], "--seed")  # fmt: skip
    _refused(capsys, ["demo", "--seed", str(2**63), "--out", str(tmp_path / "d")], "--seed")
    _refused(capsys, ["reproduce", "--seeds", "0", big, "--out", str(tmp_path / "r")], "--seeds")
    _refused(capsys, ["sweep", "--seeds", big, "--out", str(tmp_path / "s")], "--seeds")
    assert not any(tmp_path.iterdir())

    def seed(meta):
        meta["card"]["extra"]["seed"] = 2**80

    bad = _rewrite(files["knn"], tmp_path / "p.npz", seed)
    with pytest.raises(ValueError, match="extra.seed"):
        policies.load(bad)
    _refused(capsys, ["evaluate", str(bad)], "extra.seed")


# ---------------------------------------------------------------------------------------
# (9, 10) Minari ids: strings decoded, non-integral numbers refused
# ---------------------------------------------------------------------------------------


class Infos(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Adds the infos of ``tags(episode)`` to every reset and step."""

    def __init__(self, env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        self.tags = {}

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        return obs, info | self.tags

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        return obs, r, term, trunc, info | self.tags


@pytest.fixture(scope="module")
def tagged(tmp_path_factory):
    minari = pytest.importorskip("minari")
    root = tmp_path_factory.mktemp("minari")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(root))
    wrapper = Infos(gym.make("Pendulum-v1"))
    env = minari.DataCollector(wrapper, record_infos=True)
    names, halves, whole = ["ann", "bob", "cat"], [0.5, 1.5, 0.5], [2.0, 3.0, 2.0]
    for ep in range(3):
        wrapper.tags = {"name": names[ep], "half": halves[ep], "whole": whole[ep]}
        wrapper.tags["nan"] = float("nan") if ep == 2 else float(ep)
        env.reset(seed=ep)
        for _ in range(6):
            env.step(env.action_space.sample())
    ds = env.create_dataset(
        "test/tagged-v0", algorithm_name="x", ref_min_score=0.0, ref_max_score=1.0,
        description="levjax test data",
    )  # fmt: skip
    yield ds, root
    mp.undo()


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_minari_string_ids_come_back_as_str(tagged, tmp_path, capsys):
    tagged, _ = tagged
    table = data.from_minari(tagged, demonstrator="name")
    assert table.labels.tolist() == ["ann", "bob", "cat"]
    assert all(type(v) is str for v in table.labels.tolist())
    np.testing.assert_array_equal(table.groups, np.repeat([0, 1, 2], 6))
    # a callable's bytes labels alike
    same = data.from_minari(tagged, demonstrator=lambda e: ["ann", "bob", "cat"][e.id].encode())
    assert same.labels.tolist() == ["ann", "bob", "cat"]
    out = tmp_path / "lev.json"
    args = ["leverages", "minari:test/tagged-v0", "--demonstrator", "name", "--out", str(out)]
    assert cli.main([*args, "--no-plot", "--rule", "fit", "--steps", "5", "--grid", "3"]) == 0
    assert json.loads(out.read_text())["demonstrator"] == ["ann", "bob", "cat"]
    assert "ann" in capsys.readouterr().out


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_minari_non_integral_ids_are_refused_before_any_work(tagged, tmp_path, capsys):
    tagged, _ = tagged
    for key, words in (("half", "0.5"), ("nan", "NaN")):
        with pytest.raises(ValueError, match=words):
            data.from_minari(tagged, demonstrator=key)
        out = tmp_path / "lev.json"
        args = ["leverages", "minari:test/tagged-v0", "--demonstrator", key, "--out", str(out)]
        _refused(capsys, args, words)
        assert not out.exists()
    assert data.from_minari(tagged, demonstrator="whole").labels.tolist() == [2, 3]
    with pytest.raises(ValueError, match="one kind"):
        data.from_minari(tagged, demonstrator=lambda e: "a" if e.id else 1)
    _refused(capsys, ["leverages", "minari:", "--out", str(tmp_path / "o.json")], "minari:")


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_out_may_not_be_inside_the_minari_dataset(tagged, tmp_path, capsys):
    folder = tagged[1] / "test" / "tagged-v0"
    args = ["leverages", f"minari:{folder}", "--out", str(folder / "lev.json")]
    _refused(capsys, args, "inside")
    args = ["train", "minari:test/tagged-v0", "--out", str(folder / "p.npz")]
    _refused(capsys, args, "inside")


# ---------------------------------------------------------------------------------------
# (11) --leverages files
# ---------------------------------------------------------------------------------------

LEVERAGE_FILES = {
    "a bare list": ([1, 2, 3], "'demonstrator' and 'leverage'"),
    "missing key": ({"demonstrator": [5, 7, 9]}, "'demonstrator' and 'leverage'"),
    "a list id": ({"demonstrator": [5, [7], 9], "leverage": [1, 1, 0]}, "demonstrator[1]"),
    "a bool id": ({"demonstrator": [5, True, 9], "leverage": [1, 1, 0]}, "demonstrator[1]"),
    "a blank id": ({"demonstrator": [5, " ", 9], "leverage": [1, 1, 0]}, "demonstrator[1]"),
    "too few leverages": ({"demonstrator": [5, 7, 9], "leverage": [1, 1]}, "one leverage"),
    "duplicate ids": (
        {"demonstrator": [5, 7, 9, 7], "leverage": [1, 1, 0, -1]},
        "7 appears more than once",
    ),
    "a missing id": ({"demonstrator": [5, 7], "leverage": [1, 1]}, "no leverage for"),
    "an unknown id": (
        {"demonstrator": [5, 7, 9, 11], "leverage": [1, 1, 0, 0]},
        "data does not have [11]",
    ),
    "ids of another type": ({"demonstrator": ["5", "7", "9"], "leverage": [1, 1, 0]}, "type"),
    "out of range": ({"demonstrator": [5, 7, 9], "leverage": [1, 1.5, 0]}, "leverage[1]"),
    "NaN": ({"demonstrator": [5, 7, 9], "leverage": [1, float("nan"), 0]}, "leverage[1]"),
    "a string leverage": ({"demonstrator": [5, 7, 9], "leverage": [1, "1", 0]}, "leverage[1]"),
    "not JSON": ("{demonstrator", "not JSON"),
}


@pytest.mark.parametrize("case", sorted(LEVERAGE_FILES))
def test_leverages_files_are_validated(case, files, tmp_path, capsys):
    content, words = LEVERAGE_FILES[case]
    lev = tmp_path / "lev.json"
    lev.write_text(content if isinstance(content, str) else json.dumps(content))
    out = tmp_path / "p.npz"
    args = ["train", str(files["npz"]), "--out", str(out), "--leverages", str(lev)]
    _refused(capsys, args, "--leverages", words)
    assert not out.exists()


def test_a_leverages_file_is_used_as_given(files, tmp_path, capsys, monkeypatch):
    from levjax import recipes

    def never(*a, **k):
        raise AssertionError("estimated although --leverages was given")

    monkeypatch.setattr(recipes, "estimate_leverages", never)
    lev = tmp_path / "lev.json"  # any order; integral floats are the integer ids
    lev.write_text(json.dumps({"demonstrator": [9.0, 5, 7], "leverage": [0, 1, -1]}))
    out = tmp_path / "p.npz"
    args = ["train", str(files["npz"]), "--out", str(out), "--leverages", str(lev)]
    assert cli.main([*args, "--learner", "knn"]) == 0
    assert policies.load(out)[2].extra["leverages"] == {"5": 1.0, "7": -1.0, "9": 0.0}
    # string ids are matched as the CSV reader takes them: blanks around them dropped
    lev.write_text(json.dumps({"demonstrator": [" d9", "d5 ", "d7"], "leverage": [0, 1, -1]}))
    args = ["train", str(files["csv"]), "--out", str(out), "--leverages", str(lev)]
    assert cli.main([*args, "--learner", "knn"]) == 0
    assert policies.load(out)[2].extra["leverages"] == {"d5": 1.0, "d7": -1.0, "d9": 0.0}
    capsys.readouterr()


# ---------------------------------------------------------------------------------------
# (low) clear messages for bad data files
# ---------------------------------------------------------------------------------------


def test_bad_data_files_say_what_is_wrong(tmp_path, capsys):
    rows = np.repeat(["a", "b"], 3)
    np.savez(tmp_path / "sx.npz", x=np.full((6, 2), "s"), y=np.ones((6, 1)), demonstrator=rows)
    x = np.ones((6, 2))
    x[2, 0] = np.inf
    np.savez(tmp_path / "inf.npz", x=x, y=np.ones((6, 1)), demonstrator=rows)
    (tmp_path / "noy.csv").write_text("demonstrator,x0\na,1\nb,2\n")
    (tmp_path / "gap.csv").write_text("demonstrator,x0,x2,y0\na,1,2,3\nb,2,3,4\n")
    (tmp_path / "twice.csv").write_text("demonstrator,x0,x0,y0\na,1,2,3\nb,2,3,4\n")
    (tmp_path / "nan.csv").write_text("demonstrator,x0,y0\na,1,2\n\nb,nan,2\n")
    (tmp_path / "word.csv").write_text("demonstrator,x0,y0\na,1,2\nb,1,zz\n")
    (tmp_path / "dir.csv").mkdir()
    cases = {
        "sx.npz": "x must hold numbers",
        "inf.npz": "x[2, 0] is inf",
        "noy.csv": "no output columns y0",
        "gap.csv": "(no x1)",
        "twice.csv": "'x0' appears more than once",
        "nan.csv": "line 4, column x0",
        "word.csv": "line 3, column y0: 'zz' is not a number",
        "dir.csv": "a directory",
    }
    for name, words in cases.items():
        with pytest.raises(ValueError) as err:
            data.load_table(tmp_path / name)
        assert words in str(err.value) and name in str(err.value), str(err.value)
        _refused(capsys, ["leverages", str(tmp_path / name), "--out", str(tmp_path / "o.json")])
    assert not (tmp_path / "o.json").exists()


def test_npz_ids_that_are_not_integers_are_refused(tmp_path):
    x, y = np.zeros((4, 1)), np.zeros((4, 1))
    np.savez(tmp_path / "half.npz", x=x, y=y, demonstrator=np.array([0.5, 0.5, 1.5, 1.5]))
    with pytest.raises(ValueError, match="0.5"):
        data.load_table(tmp_path / "half.npz")
    np.savez(tmp_path / "bytes.npz", x=x, y=y, demonstrator=np.array([b"a", b"a", b"b", b"b"]))
    assert data.load_table(tmp_path / "bytes.npz").labels.tolist() == ["a", "b"]


# ---------------------------------------------------------------------------------------
# sizes and counts of every command
# ---------------------------------------------------------------------------------------

SIZE_CASES = {
    "evaluate --runs 0": (["evaluate", "{knn}", "--runs", "0"], "--runs"),
    "evaluate --runs huge": (["evaluate", "{knn}", "--runs", "1000000"], "--runs"),
    "evaluate --cars negative": (["evaluate", "{knn}", "--cars", "-1"], "--cars"),
    "evaluate --length 0": (["evaluate", "{knn}", "--length", "0"], "--length"),
    "leverages --grid huge": (
        ["leverages", "{npz}", "--out", "{o}.json", "--grid", "100001"],
        "--grid",
    ),  # fmt: skip
    "leverages --steps huge": (
        ["leverages", "{npz}", "--out", "{o}.json", "--steps", "10**9"],
        "--steps",
    ),  # fmt: skip
    "leverages --max-points huge": (
        ["leverages", "{npz}", "--out", "{o}.json", "--max-points", str(10**30)],
        "--max-points",
    ),
    "leverages --random-features huge": (
        ["leverages", "{npz}", "--out", "{o}.json", "--random-features", "2000000"],
        "--random-features",
    ),
    "train --epochs huge": (
        ["train", "{npz}", "--out", "{o}.npz", "--epochs", "10**9"],
        "--epochs",
    ),  # fmt: skip
    "train --hidden 0": (
        ["train", "{npz}", "--out", "{o}.npz", "--hidden", "8", "0"],
        "--hidden",
    ),  # fmt: skip
    "train --hidden huge": (
        ["train", "{npz}", "--out", "{o}.npz", "--hidden", "10000000"],
        "--hidden",
    ),  # fmt: skip
    "train --hidden too many parameters": (
        ["train", "{npz}", "--out", "{o}.npz", "--hidden", "60000", "60000"],
        "parameters",
    ),
    "train --hidden too many layers": (
        ["train", "{npz}", "--out", "{o}.npz", "--hidden", *["2"] * 65],
        "--hidden",
    ),
    "curve --sizes huge": (["curve", "--sizes", str(10**9), "--out", "{o}"], "--sizes"),
    "sweep too many seeds": (
        ["sweep", "--seeds", *map(str, range(1001)), "--out", "{o}"],
        "--seeds",
    ),  # fmt: skip
}


@pytest.mark.parametrize("case", sorted(SIZE_CASES))
def test_sizes_out_of_range_are_refused_first(case, files, tmp_path, capsys):
    args, words = SIZE_CASES[case]
    where = {"knn": str(files["knn"]), "npz": str(files["npz"]), "o": str(tmp_path / "o")}
    args = [a.format(**where).replace("10**9", str(10**9)) for a in args]
    _refused(capsys, args, words)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("value", ["2.5", "True", "1e3", "three"])
def test_non_integer_counts_are_one_line(value, files, tmp_path, capsys):
    out = str(tmp_path / "p.npz")
    _parse_refused(capsys, ["train", str(files["npz"]), "--out", out, "--epochs", value],
                   "levjax train: error:", "--epochs")  # fmt: skip
    _parse_refused(capsys, ["evaluate", str(files["knn"]), "--runs", value], "--runs")
    _parse_refused(capsys, ["--blas-threads", value, "demo"], "--blas-threads")
    assert not any(tmp_path.iterdir())


def test_blas_threads_are_bounded(capsys):
    _parse_refused(capsys, ["--blas-threads", str(10**6), "demo"], "--blas-threads")


def test_the_exact_gp_refuses_more_points_than_fit(tmp_path, capsys):
    n = 20_001
    np.savez(tmp_path / "big.npz", x=np.zeros((n, 1)), y=np.zeros((n, 1)),
             demonstrator=np.arange(n) % 2)  # fmt: skip
    args = ["leverages", str(tmp_path / "big.npz"), "--out", str(tmp_path / "o.json")]
    _refused(capsys, [*args, "--random-features", "0"], "--random-features")
    _refused(capsys, [*args, "--random-features", "40000"], "--random-features")
    assert not (tmp_path / "o.json").exists()
    train = ["train", str(tmp_path / "big.npz"), "--out", str(tmp_path / "p.npz")]
    lev = tmp_path / "lev.json"
    lev.write_text(json.dumps({"demonstrator": [0, 1], "leverage": [1, 1]}))
    _refused(capsys, [*train, "--leverages", str(lev), "--learner", "gp"], "--learner gp")
    assert not (tmp_path / "p.npz").exists()


def test_a_folder_is_not_a_policy_file(tmp_path, capsys):
    with pytest.raises(ValueError, match="a directory"):
        policies.load(tmp_path)
    _refused(capsys, ["evaluate", str(tmp_path)], "a directory")


def test_demonstrations_files_name_the_bad_value_and_keep_their_name(tmp_path):
    z = np.zeros((2, 3), np.int32)
    demos = data.Demonstrations(np.zeros((2, 3, 4)), np.ones((2, 3, 2)), z, z)
    path = data.save(tmp_path / "d.npz", demos)
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["y"][1, 2, 0] = np.nan
    np.savez(tmp_path / "nan.npz", **arrays)
    with pytest.raises(ValueError, match=r"y\[1, 2, 0\] is nan"):
        data.load(tmp_path / "nan.npz")
    (tmp_path / "e.npz").write_text("the user's")
    with pytest.raises(ValueError, match=r"\.npz"):
        data.save(tmp_path / "e.csv", demos)  # never written to e.npz instead
    assert (tmp_path / "e.npz").read_text() == "the user's"


def test_csv_number_ids_are_integers_however_spelled(tmp_path):
    def table(*ids):
        rows = "".join(f"{d},{i},{i}\n" for i, d in enumerate(ids))
        (tmp_path / "t.csv").write_text("demonstrator,x0,y0\n" + rows)
        return data.load_table(tmp_path / "t.csv")

    assert table("1", "2.0", "1", "2.0").labels.tolist() == [1, 2]
    with pytest.raises(ValueError, match="line 3: demonstrator id '1.5'"):
        table("0", "1.5", "0")
    with pytest.raises(ValueError, match="same number"):
        table("2", "2.0", "3")
    assert table("ann", "1.5", "ann").labels.tolist() == ["1.5", "ann"]  # names


def test_train_refuses_random_features_beyond_memory(tmp_path, capsys):
    n = 500_001
    np.savez(tmp_path / "big.npz", x=np.zeros((n, 1)), y=np.zeros((n, 1)),
             demonstrator=np.arange(n) % 2)  # fmt: skip
    lev = tmp_path / "lev.json"
    lev.write_text(json.dumps({"demonstrator": [0, 1], "leverage": [1, 1]}))
    args = ["train", str(tmp_path / "big.npz"), "--out", str(tmp_path / "p.npz")]
    _refused(capsys, [*args, "--leverages", str(lev), "--learner", "leveraged_gp_rf"], "1000")
    assert not (tmp_path / "p.npz").exists()
