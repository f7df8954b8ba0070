"""The leveraged network taught by the leveraged GP (levjax.baselines.distilled_dnn_policy,
levjax.nn.distill): it keeps away from a planted low-leverage demonstrator's actions where
eq. 10 does not, its initialisations vmapped equal one at a time, and bad options raise."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import baselines, gp, nn

NET = dict(hidden=(16, 16), epochs=300)


def heading(a):
    a = np.asarray(a)
    return np.arctan2(a[..., 1], a[..., 0])


@pytest.fixture(scope="module")
def gap():
    """Good demonstrators steer θ = 0.3 tanh(x) on [-2, -0.4] and [0.4, 2]; the gap
    between them holds only a bad demonstrator (θ = -0.8) at leverage 0.15 — as the
    aggressive drivers' estimates are at paper scale."""
    rng = np.random.default_rng(0)
    xg = np.concatenate([rng.uniform(-2, -0.4, 100), rng.uniform(0.4, 2, 100)])
    x = np.concatenate([xg, rng.uniform(-0.4, 0.4, 60)])[:, None]
    th = np.concatenate([0.3 * np.tanh(xg), np.full(60, -0.8)])
    y = np.stack([np.cos(th), np.sin(th)], 1)
    gamma = np.concatenate([np.ones(200), np.full(60, 0.15)])
    return x, y, gamma, np.linspace(-0.3, 0.3, 7)[:, None]


def test_it_keeps_away_from_a_planted_low_leverage_demonstrator(gap):
    """In the gap the leveraged GP follows the good demonstrators (its kernel barely
    correlates a point of leverage 0.15 with a γ* = 1 prediction), and so does the
    network it teaches, every initialisation (measured: within 0.01 rad). Eq. 10 fits the
    bad one's shrunken action 0.15 y there: a short vector whose direction each
    initialisation gets wrong its own way (measured: 0.9-1.8 rad off at the worst probe;
    a smaller network, one layer of 16, stays within 0.2 rad: the failure needs the
    capacity to bend into the gap). Behaviour cloning weighted by the leverages follows
    the bad demonstrator, the only one there."""
    x, y, gamma, probe = gap
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    good = 0.3 * np.tanh(probe[:, 0])
    fn, gp_policy = baselines.make_policy("leveraged_gp", x, y, gamma)
    assert np.abs(heading(fn(gp_policy, probe)) - good).max() < 0.05
    _, pupils = baselines.make_policy(
        "leveraged_dnn_distilled", x, y, gamma, key=keys, teacher_steps=50, **NET
    )
    taught = heading(jax.vmap(nn.apply_mlp, (0, None))(pupils, probe))
    assert np.abs(taught - good).max() < 0.1, taught
    _, eq10 = baselines.make_policy("leveraged_dnn", x, y, gamma, key=keys, **NET)
    paper = heading(jax.vmap(nn.apply_mlp, (0, None))(eq10, probe))
    assert np.all(np.abs(paper - good).max(axis=1) > 0.5), paper
    # weighting by max(γ, 0) instead of shrinking keeps the bad heading: in the middle of
    # the gap, the only data there, every initialisation steers towards -0.8 rad
    _, wbc = baselines.make_policy("weighted_bc", x, y, gamma, key=keys, **NET)
    weighted = heading(jax.vmap(nn.apply_mlp, (0, None))(wbc, probe[3:4]))
    assert np.all(weighted < -0.5), weighted


def test_initialisations_vmapped_equal_one_at_a_time(gap):
    """The teacher and the cloud do not depend on the networks' keys: each network of a
    batch is the one its key alone trains (float64, where batched and single programs
    differ by reduction order only; bound as in tests/test_expertise.py)."""
    x, y, gamma, probe = gap
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    kw = dict(hidden=(8,), epochs=20, dtype=jnp.float64, teacher_steps=20)
    both = baselines.distilled_dnn_policy(x, y, gamma, key=keys, **kw)
    one = baselines.distilled_dnn_policy(x, y, gamma, key=keys[1], **kw)
    second = jax.tree_util.tree_map(lambda a: a[1], both)
    np.testing.assert_allclose(nn.apply_mlp(second, probe), nn.apply_mlp(one, probe), rtol=1e-8)


def test_distill_follows_its_teacher_in_chunks_and_refuses_bad_options(gap):
    x, y, gamma, _ = gap
    fn, gp_policy = baselines.make_policy("leveraged_gp", x, y, gamma)
    xs = np.linspace(-3, 3, 2 * nn._distill.CHUNK + 5)[:, None]  # three chunks, padded
    # the same GP mean k*ᵀα from programs of other shapes: a sum of n terms, each at most
    # amplitude² |α_j|, so the two differ by at most n ε amplitude² Σ|α_j| (summation bound)
    post = gp_policy.posterior
    n, eps = post.x.shape[0], np.finfo(post.x.dtype).eps
    bound = n * eps * float(post.params.amplitude) ** 2 * np.abs(np.asarray(post.alpha)).sum(0)
    got = np.asarray(nn.teacher_targets(fn, gp_policy, xs))
    assert np.all(np.abs(got - np.asarray(fn(gp_policy, xs))) <= bound)
    k = jax.random.PRNGKey(0)
    for bad, match in (
        (dict(scale=-1.0), "scale must be finite and >= 0"),
        (dict(scale=np.array([0.1, 0.2])), r"scale must be a scalar or \(1,\)"),
        (dict(scale=0.1, copies=-1), "copies"),
        (dict(scale=0.1, copies=1.5), "copies"),
        (dict(scale=0.1, objective="eq10"), "not taken"),
        (dict(scale=0.1, groups=np.zeros(3)), r"groups must be \(260,\)"),
    ):
        with pytest.raises(ValueError, match=match):
            nn.distill(k, fn, gp_policy, x, epochs=1, **bad)
    with pytest.raises(ValueError, match=r"must answer \(B, p\)"):
        nn.distill(k, lambda p, s: s[:, 0], None, x, 0.1, epochs=1)  # (B,), not (B, p)
    with pytest.raises(ValueError, match="not all finite"):
        nn.distill(k, lambda p, s: jnp.full((s.shape[0], 2), jnp.nan), None, x, 0.1, epochs=1)
    with pytest.raises(ValueError, match="teacher_points"):
        baselines.make_policy("leveraged_dnn_distilled", x, y, gamma, teacher_points=0)
    for radius in (0.0, -1.0, float("nan"), True, "1"):
        with pytest.raises(ValueError, match="radius must be a finite number > 0"):
            baselines.make_policy("leveraged_dnn_distilled", x, y, gamma, radius=radius)
    with pytest.raises(ValueError, match="gamma is required"):
        baselines.make_policy("leveraged_dnn_distilled", x, y)
    with pytest.raises(ValueError, match="unknown options"):
        baselines.make_policy("leveraged_dnn_distilled", x, y, gamma, validation=(x, y, None))


def test_the_cloud_lies_radius_lengthscales_away_in_any_dimension(monkeypatch):
    """The perturbations' scale is the teacher's raw lengthscale x radius / sqrt(d), so
    their root-mean-square distance from the state, in lengthscales, is ``radius`` (here
    in 3-d, ARD lengthscales)."""
    from levjax.baselines import _distilled

    seen = {}

    def spy(key, fn, teacher, x, scale, **options):
        seen.update(teacher=teacher, scale=np.asarray(scale), x=np.asarray(x))
        raise StopIteration  # the scale is all this test needs

    monkeypatch.setattr(_distilled.nn, "distill", spy)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 3)) * np.array([1.0, 5.0, 0.2])
    th = 0.3 * np.tanh(x[:, 0])
    y, gamma = np.stack([np.cos(th), np.sin(th)], 1), np.ones(40)
    params = gp.GPParams.create(1.0, np.array([0.5, 1.0, 2.0]), 0.1, dtype=jnp.float64)
    with pytest.raises(StopIteration):  # the default: one lengthscale per feature
        baselines.distilled_dnn_policy(
            x, y, gamma, key=jax.random.PRNGKey(0), teacher_params=params
        )
    t = seen["teacher"]
    ell = np.asarray(t.posterior.params.lengthscale) * np.asarray(t.scaler.std)
    np.testing.assert_array_equal(seen["scale"], ell)
    for radius in (1.0, 2.5):
        with pytest.raises(StopIteration):
            baselines.distilled_dnn_policy(
                x, y, gamma, key=jax.random.PRNGKey(0), radius=radius, teacher_params=params
            )
        t = seen["teacher"]
        ell = np.asarray(t.posterior.params.lengthscale) * np.asarray(t.scaler.std)
        np.testing.assert_allclose(seen["scale"], ell * radius / np.sqrt(3), rtol=1e-12)
        # the mean squared distance in lengthscales, E Σ_k (s_k ε_k / ell_k)², is radius²
        np.testing.assert_allclose(np.sum((seen["scale"] / ell) ** 2), radius**2, rtol=1e-12)


def test_a_given_teacher_teaches_as_the_same_teacher_fitted_inside(gap):
    """teacher= takes a trained leveraged GP policy: the network equals, bit for bit, the
    one taught by the same GP fitted inside (all points, the same hyperparameters)."""
    x, y, gamma, _ = gap
    params = gp.GPParams.create(0.8, 0.5, 0.05, dtype=jnp.float64)
    _, teacher = baselines.make_policy("leveraged_gp", x, y, gamma, params=params)
    opts = dict(key=jax.random.PRNGKey(1), hidden=(8,), epochs=20)
    a = baselines.distilled_dnn_policy(x, y, gamma, teacher=teacher, **opts)
    b = baselines.distilled_dnn_policy(x, y, gamma, teacher_params=params, **opts)
    for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    with pytest.raises(ValueError, match="teacher must be a leveraged GP policy"):
        baselines.distilled_dnn_policy(x, y, gamma, teacher=a, **opts)
    _, wide = baselines.make_policy("leveraged_gp", np.hstack([x, x]), y, gamma, params=params)
    with pytest.raises(ValueError, match="teacher takes 2 features, the data has 1"):
        baselines.distilled_dnn_policy(x, y, gamma, teacher=wide, **opts)


def test_a_random_feature_teacher_teaches_its_own_actions(gap, monkeypatch):
    """teacher= takes the random-feature leveraged GP too: in the planted gap the network
    follows the good heading as that teacher does; the teacher answers through
    apply_feature_gp, the cloud's scale is its raw lengthscale, and a teacher of other
    features is refused."""
    from levjax.baselines import _distilled

    x, y, gamma, probe = gap
    params = gp.GPParams.create(0.8, 0.5, 0.05, dtype=jnp.float64)
    fn, rf = baselines.make_policy(
        "leveraged_gp_rf", x, y, gamma, key=jax.random.PRNGKey(3), num_features=300, params=params
    )
    good = 0.3 * np.tanh(probe[:, 0])
    assert np.abs(heading(fn(rf, probe)) - good).max() < 0.05
    net = baselines.distilled_dnn_policy(x, y, gamma, teacher=rf, key=jax.random.PRNGKey(1), **NET)
    assert np.abs(heading(nn.apply_mlp(net, probe)) - good).max() < 0.1
    _, wide = baselines.make_policy(
        "leveraged_gp_rf", np.hstack([x, x]), y, gamma, num_features=50, params=params
    )
    with pytest.raises(ValueError, match="teacher takes 2 features, the data has 1"):
        baselines.distilled_dnn_policy(x, y, gamma, teacher=wide, key=jax.random.PRNGKey(1))
    seen = {}

    def spy(key, policy_fn, teacher, xs, scale, **options):
        seen.update(fn=policy_fn, scale=np.asarray(scale))
        raise StopIteration

    monkeypatch.setattr(_distilled.nn, "distill", spy)
    with pytest.raises(StopIteration):
        baselines.distilled_dnn_policy(x, y, gamma, teacher=rf, key=jax.random.PRNGKey(1))
    assert seen["fn"] is baselines.apply_feature_gp
    ell = np.asarray(rf.posterior.params.lengthscale) * np.asarray(rf.scaler.std)
    np.testing.assert_array_equal(seen["scale"], ell)
