"""ILEED, DWBC and BCND: planted expertise is recovered, the discriminator separates
planted expert and noisy data, BCND's weights fall on a planted minority, vmap over
seeds == one seed at a time, bad input raises."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import baselines, expertise, nn, sim

OPTS = dict(hidden=(16,), epochs=300)


def planted(n_per=100, seed=0):
    """Three demonstrators follow θ = 0.3 tanh(x0 - x1); a fourth replaces its actions by
    noise uniform over the steering range."""
    rng = np.random.default_rng(seed)
    g = np.repeat(np.arange(4), n_per)
    x = rng.uniform(-2, 2, (g.size, 2))
    good = 0.3 * np.tanh(x[:, 0] - x[:, 1])
    th = np.where(g == 3, rng.uniform(-1.5, 1.5, g.size), good)
    return x, np.stack([np.cos(th), np.sin(th)], 1), g, good


@pytest.fixture(scope="module")
def ileed_fit():
    x, y, g, good = planted()
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    return x, y, g, good, expertise.train_ileed(keys, x, y, g, **OPTS)


def test_ileed_recovers_planted_expertise(ileed_fit):
    x, y, g, good, res = ileed_fit
    e = np.asarray(res.expertise)  # (2 seeds, 4 demonstrators)
    assert e.shape == (2, 4)
    for s in range(2):
        assert e[s, :3].min() > e[s, 3] + 0.3, e[s]
    # its policy learned the good demonstrators' heading, not the noise
    pol = jax.tree_util.tree_map(lambda a: a[0], res.policy)
    out = np.asarray(nn.apply_mlp(pol, x))
    err = np.abs(np.arctan2(out[:, 1], out[:, 0]) - good)
    assert np.median(err) < 0.05


def test_ileed_vmapped_equals_one_seed_at_a_time():
    """In float64 and 30 epochs: the batched and the single program differ by reduction
    order only (~1e-16 relative per operation, amplified by training to at most 6e-14
    here, measured with the CPU's own and with SSE4.2-only code); in float32 over 300
    epochs the same comparison differed by 18 % on another CPU (vector width), so
    equality is checked where it can hold, with a bound far above the measurement."""
    x, y, g, _ = planted(40)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    kw = dict(hidden=(16,), epochs=30, dtype=jnp.float64)
    both = expertise.train_ileed(keys, x, y, g, **kw)
    one = expertise.train_ileed(keys[1], x, y, g, **kw)
    np.testing.assert_allclose(one.expertise, both.expertise[1], rtol=1e-8)
    np.testing.assert_allclose(one.loss, both.loss[1], rtol=1e-8)


def test_dwbc_discriminator_separates_expert_from_noise():
    x, y, g, good = planted()
    expert = g == 0  # one labelled demonstrator; 1, 2 good but unlabelled; 3 noise
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    res = expertise.train_dwbc(keys, x, y, expert, **OPTS)
    d = np.asarray(res.expert_score)
    for s in range(2):
        assert d[s, g == 0].mean() > d[s, g == 3].mean() + 0.2
        assert d[s, (g == 1) | (g == 2)].mean() > d[s, g == 3].mean() + 0.2
    pol = jax.tree_util.tree_map(lambda a: a[0], res.policy)
    out = np.asarray(nn.apply_mlp(pol, x))
    assert np.median(np.abs(np.arctan2(out[:, 1], out[:, 0]) - good)) < 0.05


def test_bcnd_weights_fall_on_the_minority_and_its_policy_follows_the_majority():
    """Three demonstrators follow θ = 0.3 tanh(x0 - x1), a fourth steers 0.8 rad off it
    everywhere. Plain behaviour cloning (one round) fits the mixture's mean, pulled
    about a quarter of the way towards the bad one; BCND's later rounds weight the bad
    demonstrator's actions by the previous ensemble's likelihood of them, which falls
    well below the good ones', and its policy follows the good heading."""
    x, _, g, good = planted()
    th = np.where(g == 3, good + 0.8, good)
    y = np.stack([np.cos(th), np.sin(th)], 1)
    res = expertise.train_bcnd(jax.random.PRNGKey(0), x, y, members=3, rounds=3, **OPTS)
    w = np.asarray(res.weights)
    assert w.shape == (3, 400) and np.all(w[0] == 1.0) and np.isnan(res.sigma[0])
    assert w[-1, g == 3].mean() < 0.1 * w[-1, g < 3].mean(), w[-1].reshape(4, -1).mean(1)

    def err(policy_fn, policy):
        out = np.asarray(policy_fn(policy, x[g < 3]))
        return np.median(np.abs(np.arctan2(out[:, 1], out[:, 0]) - good[g < 3]))

    bc = expertise.train_bcnd(jax.random.PRNGKey(0), x, y, members=3, rounds=1, **OPTS)
    assert err(expertise.apply_bcnd, bc.policy) > 0.1  # the mixture's mean: ~0.2 off
    assert err(expertise.apply_bcnd, res.policy) < 0.05
    # the registry trains the same ensemble; the policy is the members' mean output
    fn, pol = baselines.make_policy("bcnd", x, y, key=jax.random.PRNGKey(0), members=3, **OPTS)
    np.testing.assert_allclose(fn(pol, x[:5]), expertise.apply_bcnd(res.policy, x[:5]), rtol=1e-6)
    each = jax.vmap(nn.apply_mlp, (0, None))(res.policy.nets, x[:5])
    np.testing.assert_allclose(fn(pol, x[:5]), each.mean(0), rtol=1e-6)
    for bad, match in (({"members": 0}, "members"), ({"rounds": 1.5}, "rounds")):
        with pytest.raises(ValueError, match=match):
            expertise.train_bcnd(jax.random.PRNGKey(0), x, y, **OPTS, **bad)
    with pytest.raises(ValueError, match="key"):
        expertise.train_bcnd(jax.random.split(jax.random.PRNGKey(0), 2), x, y, **OPTS)


@pytest.mark.parametrize("learner", ["ileed", "dwbc_oracle", "bcnd"])
def test_learners_jit_and_drive(learner, trained):
    fn, params = trained[learner]
    scen = sim.make_scenario([(80.0, 1)], start_lane=1)
    traj = jax.jit(lambda p: sim.rollout(fn, p, scen, sim.straight(200.0), horizon=30))(params)
    assert np.all(np.isfinite(np.asarray(traj.states)))


def test_bad_inputs():
    x, y, g, _ = planted(10)
    k = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="groups must lie"):
        expertise.train_ileed(k, x, y, g, num_groups=2, **OPTS)
    with pytest.raises(ValueError, match="groups must be"):
        expertise.train_ileed(k, x, y, g[:5], **OPTS)
    with pytest.raises(ValueError, match="2 columns"):
        expertise.train_ileed(k, x, y[:, :1], g, **OPTS)
    with pytest.raises(ValueError, match="NaN"):
        expertise.train_dwbc(k, np.full_like(x, np.nan), y, g == 0, **OPTS)
    with pytest.raises(ValueError, match="bool mask"):
        expertise.train_dwbc(k, x, y, g, **OPTS)
    with pytest.raises(ValueError, match="at least one"):
        expertise.train_dwbc(k, x, y, g > 10, **OPTS)
    with pytest.raises(ValueError, match="needs groups="):
        baselines.make_policy("ileed", x, y)
    with pytest.raises(ValueError, match="unknown options"):
        baselines.make_policy("dwbc_oracle", x, y, expert=g == 0, k=3)


def test_box_actions_rate_a_random_demonstrator_low_and_fit_the_good_ones():
    """actions="box" (Gymnasium-style throttles in [-1, 1]^2): two demonstrators follow
    a = 0.5 tanh(x), a third acts uniformly at random. ILEED's expertise ranks it last and
    its policy fits the good action; the DWBC oracle's discriminator scores the good
    unlabelled points above the random ones; both refuse actions outside the box."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-2, 2, (300, 2))
    g = np.repeat([0, 1, 2], 100)
    good = 0.5 * np.tanh(x)
    y = np.where((g == 2)[:, None], rng.uniform(-1, 1, (300, 2)), good)
    kw = dict(hidden=(16,), epochs=300, actions="box")
    res = expertise.train_ileed(jax.random.PRNGKey(0), x, y, g, **kw)
    e = np.asarray(res.expertise)
    assert min(e[0], e[1]) > e[2] + 0.3, e
    out = np.asarray(nn.apply_mlp(res.policy, x[:100]))
    assert out.shape == (100, 2) and np.abs(out - good[:100]).max() < 0.15
    dw = expertise.train_dwbc(jax.random.PRNGKey(0), x, y, g == 0, **kw)
    d = np.asarray(dw.expert_score)
    assert d[100:200].mean() > d[200:].mean()
    with pytest.raises(ValueError, match=r"in \[-1, 1\]"):
        expertise.train_ileed(jax.random.PRNGKey(0), x, 2 * y, g, **kw)
    with pytest.raises(ValueError, match="actions must be one of"):
        expertise.train_dwbc(jax.random.PRNGKey(0), x, y, g == 0, hidden=(4,), actions="grid")
