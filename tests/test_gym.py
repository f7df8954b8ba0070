"""The Gymnasium interface: env_checker, the documented contract, vector == loop."""

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from levjax import gym as lgym  # noqa: E402
from levjax import sim  # noqa: E402

OPTS = dict(length=300.0, num_cars=4)


@pytest.fixture(scope="module")
def env():
    return lgym.TrackDriveEnv(**OPTS)


def test_check_env_passes(env):
    check_env(env, skip_render_check=True)
    check_env(
        lgym.TrackDriveEnv("curved", length=300.0, num_cars=2, features="front_back"),
        skip_render_check=True,
    )


def test_registered_and_made():
    env = gymnasium.make(lgym.ENV_ID, **OPTS)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    envs = gymnasium.make_vec(
        lgym.ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", **OPTS
    )
    assert (
        envs.num_envs == 2
        and envs.metadata["autoreset_mode"] is gymnasium.vector.AutoresetMode.NEXT_STEP
    )


def test_contract_reward_termination_truncation(env):
    # an empty road: straight along the lane earns 1 per step and is truncated at the end
    empty = lgym.TrackDriveEnv(length=100.0, num_cars=0)
    empty.reset(seed=0)
    rewards, steps = [], 0
    while True:
        _, r, term, trunc, _ = empty.step(np.zeros(1, np.float32))
        rewards.append(r)
        steps += 1
        if term or trunc:
            break
    assert trunc and not term and steps == 50
    np.testing.assert_allclose(rewards, 1.0, atol=1e-6)
    # hard left: leaves the road, terminated with the penalty
    env.reset(seed=1)
    for _ in range(200):
        _, r, term, trunc, _ = env.step(np.array([lgym.MAX_HEADING], np.float32))
        if term or trunc:
            break
    assert term and not trunc and r < -5.0
    with pytest.raises(ValueError, match="num_cars"):
        lgym.TrackDriveEnv(length=300.0, num_cars=100)
    with pytest.raises(ValueError, match="features"):
        lgym.TrackDriveEnv(features="side")


def _loop_of_singles(seed, actions, n):
    """What the vector env must equal: n single envs, seeds seed + i, NEXT_STEP autoreset."""
    envs = [lgym.TrackDriveEnv(**OPTS) for _ in range(n)]
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)])
    ended = np.zeros(n, bool)
    out = [(obs, None, None, None)]
    for a in actions:
        step = []
        for i, e in enumerate(envs):
            if ended[i]:
                step.append((e.reset()[0], 0.0, False, False))
            else:
                o, r, te, tr, _ = e.step(a[i])
                step.append((o, r, te, tr))
        o, r, te, tr = (np.array(v) for v in zip(*step, strict=True))
        ended = te | tr
        out.append((o, r, te, tr))
    return out


def test_vector_env_equals_a_loop_of_single_envs():
    n, T = 3, 80
    rng = np.random.default_rng(0)
    # wild steering so that episodes end (and autoreset) at different times
    actions = rng.uniform(-1.2, 1.2, (T, n, 1)).astype(np.float32)
    venv = lgym.TrackDriveVectorEnv(n, **OPTS)
    check = _loop_of_singles(5, actions, n)
    obs, _ = venv.reset(seed=5)
    np.testing.assert_allclose(obs, check[0][0], rtol=1e-6, atol=1e-6)
    resets = 0
    for t, a in enumerate(actions):
        o, r, te, tr, _ = venv.step(a)
        eo, er, ete, etr = check[t + 1]
        np.testing.assert_allclose(o, eo, rtol=1e-5, atol=1e-5, err_msg=f"step {t}")
        np.testing.assert_allclose(r, er, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(te, ete)
        np.testing.assert_array_equal(tr, etr)
        resets += int(np.sum(te | tr))
    assert resets >= 2  # the autoreset path ran
    assert venv.observation_space.contains(o)


def test_observation_is_the_simulator_features(env):
    obs, _ = env.reset(seed=7)
    c = env.unwrapped._core
    want = sim.features(env.unwrapped._state, env.unwrapped._scen, c.params, "front")
    np.testing.assert_allclose(obs, np.asarray(want, np.float32))


@pytest.mark.parametrize(
    "action",
    [np.array([np.nan]), np.array([np.inf], np.float32), np.zeros(2), np.zeros((1, 1)), ["a"]],
)
def test_bad_actions_raise_naming_the_action_and_shape(env, action):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action") as err:
        env.step(action)
    assert "shape" in str(err.value) or "numeric" in str(err.value)
    # the episode is unharmed: a good action still steps normally
    _, r, term, trunc, _ = env.step(np.zeros(1, np.float32))
    assert np.isfinite(r) and not term and not trunc


def test_vector_env_bad_actions_and_numpy_seeds():
    venv = lgym.TrackDriveVectorEnv(2, **OPTS)
    obs_np, _ = venv.reset(seed=np.int64(4))
    obs_int, _ = lgym.TrackDriveVectorEnv(2, **OPTS).reset(seed=4)
    np.testing.assert_array_equal(obs_np, obs_int)
    venv.reset(seed=[np.int32(1), 2])
    for bad in (np.zeros((4, 1)), np.zeros(4), np.array([[0.0], [np.nan]]), np.zeros((2, 2))):
        with pytest.raises(ValueError, match="actions.*shape|shape.*actions"):
            venv.step(bad)
    o, r, *_ = venv.step(np.zeros(2))  # (N,) is accepted
    assert o.shape == (2, 4) and np.all(np.isfinite(r))
    with pytest.raises(ValueError, match="seed"):
        venv.reset(seed=1.5)
    single = lgym.TrackDriveEnv(**OPTS)
    a, _ = single.reset(seed=np.uint8(3))
    b, _ = single.reset(seed=3)
    np.testing.assert_array_equal(a, b)
    single.step(np.float32(0.1))  # a scalar heading is accepted
