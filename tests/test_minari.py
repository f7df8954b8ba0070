"""Minari datasets in: data.from_minari and the CLI's minari: sources (datasets built
here with minari.DataCollector; nothing is downloaded)."""

import json

import gymnasium as gym
import jax
import numpy as np
import pytest

from levjax import cli, data, policies, recipes

minari = pytest.importorskip("minari")
# minari asks for an author, an e-mail and an evaluation env for every dataset it makes
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning:minari")


class Tagged(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Adds ``info["who"]`` (the demonstrator's name) to every reset and step."""

    def __init__(self, env, who):
        gym.utils.RecordConstructorArgs.__init__(self, who=who)
        gym.Wrapper.__init__(self, env)
        self.who = who

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        return obs, info | {"who": self.who}

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        return obs, r, term, trunc, info | {"who": self.who}


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory):
    """Pendulum, 6 episodes x 12 steps by 3 'demonstrators' (0, 1, 2, 0, 1, 2): two
    push the torque one way, one the other; the demonstrator is in infos["who"]."""
    root = tmp_path_factory.mktemp("minari")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(root))
    tagger = Tagged(gym.make("Pendulum-v1"), 0)
    env = minari.DataCollector(tagger, record_infos=True)
    rng = np.random.default_rng(0)
    for ep in range(6):
        tagger.who = ep % 3
        obs, _ = env.reset(seed=ep)
        for _ in range(12):
            sign = -1.0 if tagger.who == 2 else 1.0
            a = np.clip(sign * (-2.0 * obs[1]) + 0.05 * rng.normal(), -2, 2).astype(np.float32)
            obs, *_ = env.step(np.array([a]))
    ds = env.create_dataset(
        "test/pendulum-mixed-v0",
        algorithm_name="hand-made",
        ref_min_score=0.0,
        ref_max_score=1.0,
        description="levjax test data",
    )
    yield ds, root
    mp.undo()


def test_from_minari_returns_the_steps_and_their_demonstrators(pendulum):
    ds, root = pendulum
    by_episode = data.from_minari(ds)
    assert by_episode.x.shape == (72, 3) and by_episode.y.shape == (72, 1)
    assert by_episode.labels.tolist() == list(range(6))
    eps = list(ds.iterate_episodes())
    np.testing.assert_array_equal(by_episode.x[:12], eps[0].observations[:-1])
    np.testing.assert_array_equal(by_episode.y[12:24], eps[1].actions)
    by_key = data.from_minari(ds, demonstrator="who")
    assert by_key.labels.tolist() == [0, 1, 2]
    np.testing.assert_array_equal(by_key.groups, np.repeat(np.arange(6) % 3, 12))
    # a callable per episode, and the same from the dataset's id and from its folder
    odd = data.from_minari("test/pendulum-mixed-v0", demonstrator=lambda e: e.id % 2)
    assert odd.labels.tolist() == [0, 1]
    folder = data.from_minari(root / "test" / "pendulum-mixed-v0", demonstrator="who")
    np.testing.assert_array_equal(folder.x, by_key.x)


def test_from_minari_bad_input_is_one_clear_error(pendulum, tmp_path):
    ds, _ = pendulum
    with pytest.raises(ValueError, match="no such infos key"):
        data.from_minari(ds, demonstrator="nobody")
    with pytest.raises(ValueError, match=r"one per step \(12,\)"):
        data.from_minari(ds, demonstrator=lambda e: np.zeros(3))
    with pytest.raises(ValueError, match="at least two demonstrators"):
        data.from_minari(ds, demonstrator=lambda e: "same")
    with pytest.raises(ValueError, match="no local Minari dataset"):
        data.from_minari("test/absent-v0")
    with pytest.raises(ValueError, match="a MinariDataset, a dataset id or a folder"):
        data.from_minari(3)
    env = minari.DataCollector(gym.make("CartPole-v1"))
    env.reset(seed=0)
    env.step(0)
    cart = env.create_dataset(
        "test/cartpole-v0", algorithm_name="x", ref_min_score=0.0, ref_max_score=1.0,
        description="d",
    )  # fmt: skip
    with pytest.raises(ValueError, match="action space must be a gymnasium Box"):
        data.from_minari(cart)


def test_cli_leverages_and_train_on_a_minari_dataset(pendulum, tmp_path, capsys):
    """`levjax leverages minari:ID` gives recipes.estimate_leverages' numbers; `levjax
    train` saves a policy whose card names the dataset, its spaces and every
    demonstrator's leverage."""
    ds, _ = pendulum
    out = tmp_path / "lev.json"
    src = "minari:test/pendulum-mixed-v0"
    args = ["leverages", src, "--out", str(out), "--demonstrator", "who", "--no-plot"]
    assert cli.main(args) == 0
    lev = json.loads(out.read_text())
    table = data.from_minari(ds, demonstrator="who")
    jax.config.update("jax_enable_x64", True)  # (the CLI's setting; the suite's already)
    est = recipes.estimate_leverages(table.x, table.y, table.groups)
    np.testing.assert_allclose(lev["leverage"], np.ravel(est.gamma), atol=1e-12)
    assert lev["demonstrator"] == [0, 1, 2]
    pol = tmp_path / "p.npz"
    args = ["train", src, "--out", str(pol), "--demonstrator", "who", "--epochs", "20"]
    assert cli.main(args + ["--hidden", "8", "--leverages", str(out)]) == 0
    fn, params, card = policies.load(pol)
    assert card.learner == "leveraged_dnn_distilled_ensemble" and card.features == "custom"
    assert card.extra["minari"]["dataset"] == "test/pendulum-mixed-v0"
    assert "Box" in card.extra["minari"]["action_space"]
    want = {str(k): v for k, v in zip([0, 1, 2], lev["leverage"], strict=True)}
    assert card.extra["leverages"] == want
    assert fn(params, table.x[:4]).shape == (4, 1)
    capsys.readouterr()
    for bad in (["--learner", "nope"], ["--demonstrator", "nobody"], ["--epochs", "0"]):
        assert cli.main(["train", src, "--out", str(tmp_path / "q.npz"), *bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("levjax: error:"), err
    assert not (tmp_path / "q.npz").exists()
    assert cli.main(["leverages", "x.csv", "--out", str(out), "--demonstrator", "k"]) == 2
    assert "minari: data only" in capsys.readouterr().err


class _Misrecorded(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Pendulum recorded wrongly: ``kind`` "shape" declares 2-d observations and returns
    3-d ones, "nan" returns NaN observations after the first step; infos under "driver"."""

    def __init__(self, env, kind):
        gym.utils.RecordConstructorArgs.__init__(self, kind=kind)
        gym.Wrapper.__init__(self, env)
        self.kind = kind
        if kind == "shape":
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        return obs, info | {"driver": 0}

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        if self.kind == "nan":
            obs = np.full_like(obs, np.nan)
        return obs, r, term, trunc, info | {"driver": 1}


def test_cli_refuses_misrecorded_datasets_in_one_line_and_writes_nothing(
    pendulum, tmp_path, capsys
):
    """Observations of another shape than the dataset's space, NaN observations from
    the environment, a dataset recorded without ids, and ids under another key than the
    one named: each one line from `levjax leverages` and `levjax train`, exit status 2,
    nothing written."""
    made = {}
    for kind, infos in (("shape", True), ("nan", True), ("plain", False)):
        env = minari.DataCollector(_Misrecorded(gym.make("Pendulum-v1"), kind), record_infos=infos)
        for ep in range(2):
            env.reset(seed=ep)
            for _ in range(3):
                env.step(env.action_space.sample())
        made[kind] = env.create_dataset(
            f"test/misrecorded-{kind}-v0", algorithm_name="x", ref_min_score=0.0,
            ref_max_score=1.0, description="d",
        )  # fmt: skip
    cases = (
        ("shape", "driver", "does not fit the dataset's space Box"),
        ("nan", "driver", "observations hold NaN or inf (first at step 1)"),
        ("plain", "who", "has no such infos key (recorded: [])"),
        ("nan", "who", "has no such infos key (recorded: ['driver'])"),
    )
    for kind, who, message in cases:
        src = f"minari:test/misrecorded-{kind}-v0"
        for cmd, out in (("leverages", "lev.json"), ("train", "p.npz")):
            args = [cmd, src, "--out", str(tmp_path / out), "--demonstrator", who]
            assert cli.main(args) == 2, (kind, who, cmd)
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and message in err, (kind, cmd, err)
    assert list(tmp_path.iterdir()) == []
