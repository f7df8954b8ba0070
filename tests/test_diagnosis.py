"""examples/diagnose_networks.py's pieces: the nearest training points equal a brute-force
search, the failing window ends at the collision, the safe states are those of episodes
that drove the whole track; examples/network_inits.py's extension of K initialisations."""

from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest
from _scripts import load_script

diag = load_script("examples/diagnose_networks.py")


def test_nearest_points_equal_a_brute_force_search():
    rng = np.random.default_rng(0)
    train, query = rng.normal(size=(300, 3)), rng.normal(size=(600, 3))  # 600: a padded chunk
    d, i = (np.asarray(v) for v in diag._nearest(jnp.asarray(query), jnp.asarray(train)))
    full = np.linalg.norm(query[:, None] - train[None], axis=-1)
    want = np.argsort(full, axis=1)[:, : diag.K_NEAR]
    np.testing.assert_array_equal(i, want)
    # |a|² - 2ab + |b|² loses ~eps·|a|² of a squared distance: compare the squares
    np.testing.assert_allclose(d**2, np.take_along_axis(full, want, 1) ** 2, atol=1e-4)


def test_spacing_ignores_the_points_own_demonstrator():
    z = np.array([[0.0], [0.1], [5.0], [5.3]])
    ids = np.array([0, 0, 1, 1])  # a demonstrator's own neighbours do not count
    assert diag.spacing(z, ids, np.random.default_rng(0)) == np.median([5.0, 4.9, 4.9, 5.0])


def test_failing_window_and_safe_episodes():
    T = 8
    active = np.ones((1, 3, T), bool)
    collision = np.zeros((1, 3, T), bool)
    off_road = np.zeros((1, 3, T), bool)
    collision[0, 0, 5] = True  # run 0 collides at step 5 (and stops)
    active[0, 0, 6:] = False
    off_road[0, 1, 2] = True  # run 1 leaves the road: neither failing nor safe
    active[0, 1, 3:] = False
    traj = SimpleNamespace(active=active, collision=collision, off_road=off_road)
    act, failing, safe = diag.episode_masks(traj, window_steps=2)
    assert failing[0, 0].tolist() == [False] * 3 + [True] * 3 + [False] * 2
    assert not failing[0, 1:].any() and not safe[0, :2].any()
    assert safe[0, 2].all() and (act == active).all()


def test_every_failing_state_is_kept_and_the_safe_ones_sampled():
    failing = np.array([True, False, False, False, True, False])
    safe = ~failing
    keep = diag.sample_states(failing, safe, np.random.default_rng(0), most=2)
    assert keep[failing].all() and keep.sum() == 4


def test_extending_k_initialisations_merges_them_with_the_first_ones():
    """examples/network_inits.py --start S: the rows of initialisations S..K-1 joined to
    an earlier run's first S are one row of K: every score kept in order, the worst and
    median over all K, the lane deviation their mean; no ensemble of all K is claimed."""
    inits = load_script("examples/network_inits.py")

    def row(each, lane, inits_=None):
        track = {"member_max": each, "worst": max(each), "ensemble": 0.0, "lane": lane}
        out = {"train_s": 10.0 * len(each), "straight": track, "curved": dict(track)}
        return out | ({"inits": inits_} if inits_ else {})

    merged = inits.merge(row([0.0, 0.2, 0.0], 0.1), row([0.5, 0.0], 0.2, [3, 5]))
    for t in ("straight", "curved"):
        assert merged[t]["member_max"] == [0.0, 0.2, 0.0, 0.5, 0.0]
        assert merged[t]["worst"] == 0.5 and merged[t]["median"] == 0.0
        assert merged[t]["ensemble"] is None
        assert np.isclose(merged[t]["lane"], (3 * 0.1 + 2 * 0.2) / 5)
    assert merged["inits"] == [0, 5] and merged["train_s"] == 50.0
    with pytest.raises(ValueError, match="3 initialisations"):
        inits.merge(row([0.0, 0.2, 0.0], 0.1), row([0.5], 0.2, [4, 5]))
