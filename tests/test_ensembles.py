"""The deep-ensemble learners (levjax.baselines.ensemble_learner): an ensemble is exactly
the mean of the networks its base learner trains from the keys split off its key, a batch
of keys gives one ensemble each (vmapped == one at a time), bad options raise, and on the
planted gap of tests/test_distilled.py the ensemble of taught networks keeps away from the
low-leverage demonstrator where the ensemble of eq. 10 networks does not."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_distilled import NET, heading
from test_distilled import gap as gap  # the planted problem (a module fixture)

from levjax import baselines, nn, policies

SMALL = dict(hidden=(8,), epochs=20)


def test_an_ensemble_is_the_mean_of_its_members_trained_from_split_keys(gap):
    x, y, gamma, probe = gap
    k = jax.random.PRNGKey(4)
    fn, nets = baselines.make_policy(
        "leveraged_dnn_ensemble", x, y, gamma, key=k, members=3, **SMALL
    )
    _, each = baselines.make_policy(
        "leveraged_dnn", x, y, gamma, key=jax.random.split(k, 3), **SMALL
    )
    leaves = zip(jax.tree_util.tree_leaves(nets), jax.tree_util.tree_leaves(each), strict=True)
    assert all(np.array_equal(a, b) for a, b in leaves)  # the same program, the same bits
    assert fn is baselines.apply_mlp_ensemble
    mean = jax.vmap(nn.apply_mlp, (0, None))(each, probe).mean(0)
    # a mean of 3 float32 outputs, summed in either order: within a few ulps of them
    bound = 4 * np.finfo(np.float32).eps * np.abs(np.asarray(mean)).max()
    np.testing.assert_allclose(fn(nets, probe), mean, rtol=0, atol=bound)
    np.testing.assert_allclose(fn(nets, probe[2]), fn(nets, probe)[2], rtol=0, atol=bound)


def test_a_batch_of_keys_gives_one_ensemble_each(gap):
    """``K`` keys -> ``(K, members, ...)``; ensemble ``k`` is the one key ``k`` alone
    trains (float64: batched and single programs differ by reduction order only; the
    bound of tests/test_distilled.py)."""
    x, y, gamma, probe = gap
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    kw = dict(SMALL, dtype=jnp.float64, members=2)
    fn, both = baselines.make_policy("leveraged_dnn_ensemble", x, y, gamma, key=keys, **kw)
    _, one = baselines.make_policy("leveraged_dnn_ensemble", x, y, gamma, key=keys[1], **kw)
    assert {a.shape[:2] for a in jax.tree_util.tree_leaves(both)} == {(2, 2)}
    second = jax.tree_util.tree_map(lambda a: a[1], both)
    np.testing.assert_allclose(fn(second, probe), fn(one, probe), rtol=1e-8)


def test_an_ensemble_policy_file_round_trips_with_one_card(gap, tmp_path):
    x, y, gamma, probe = gap
    fn, nets = baselines.make_policy("leveraged_dnn_ensemble", x, y, gamma, members=2, **SMALL)
    card = policies.make_card("leveraged_dnn_ensemble", "custom", nets, x=x, y=y, gamma=gamma)
    assert card.scaler["mean"] == pytest.approx(np.asarray(x).mean(0).tolist())  # one row
    fn2, nets2, card2 = policies.load(policies.save(tmp_path / "e.npz", fn, nets, card))
    assert fn2 is fn and card2 == card
    np.testing.assert_array_equal(fn(nets, probe), fn2(nets2, probe))
    # members standardised differently cannot share one card
    odd = nets.replace(scaler=nets.scaler.replace(mean=nets.scaler.mean.at[1].add(1.0)))
    with pytest.raises(ValueError, match="differs between the stacked members"):
        policies.make_card("leveraged_dnn_ensemble", "custom", odd, x=x, y=y)


def test_bad_ensemble_options_raise(gap):
    x, y, gamma, _ = gap
    for members in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="members must be an integer >= 1"):
            baselines.make_policy("leveraged_dnn_ensemble", x, y, gamma, members=members)
    with pytest.raises(ValueError, match="unknown options"):
        baselines.make_policy("leveraged_dnn", x, y, gamma, members=2)
    with pytest.raises(ValueError, match="needs an MLP network learner"):
        baselines.ensemble_learner("knn_ensemble", baselines.get_learner("knn"))
    with pytest.raises(ValueError, match="key must hold at least one key"):
        baselines.make_policy(
            "leveraged_dnn_ensemble", x, y, gamma, key=jnp.zeros((0, 2), jnp.uint32)
        )


def test_the_taught_ensemble_keeps_away_from_a_planted_demonstrator_eq10s_does_not(gap):
    """Averaging removes what differs between initialisations, not what they share: the
    taught networks all follow the leveraged GP in the gap, so their ensemble does
    (measured: within 0.01 rad); eq. 10's all fit the bad demonstrator's shrunken action
    there, each bending its own way, and their mean is still off: at the worst probe
    0.28 / 1.02 / 1.36 rad for these three ensembles of three (0.22-1.36 over nine, keys
    0-2), where the taught ensembles are within 0.01."""
    x, y, gamma, probe = gap
    keys = jax.random.split(jax.random.PRNGKey(0), 3)  # three ensembles of three
    good = 0.3 * np.tanh(probe[:, 0])
    fn, taught = baselines.make_policy(
        "leveraged_dnn_distilled_ensemble",
        x,
        y,
        gamma,
        key=keys,
        members=3,
        teacher_steps=50,
        **NET,
    )
    off = np.abs(heading(jax.vmap(fn, (0, None))(taught, probe)) - good).max(axis=1)
    assert np.all(off < 0.05), off
    _, paper = baselines.make_policy(
        "leveraged_dnn_ensemble", x, y, gamma, key=keys, members=3, **NET
    )
    off = np.abs(heading(jax.vmap(fn, (0, None))(paper, probe)) - good).max(axis=1)
    assert np.all(off > 0.2), off
