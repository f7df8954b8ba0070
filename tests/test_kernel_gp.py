"""Kernel values through the whole GP stack: the exact GP, its fit, the leverage ascent
(exact line searches, partitions), random features, the baselines and policy files."""

import json
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scripts import load_script

from levjax import approx, baselines, gp, kernels, leverage, policies, recipes

EPS64 = np.finfo(np.float64).eps
MATERN = kernels.Matern32(amplitude=1.3, lengthscale=0.7)


@flax.struct.dataclass
class Laplace(kernels.Kernel):
    """A kernel levjax does not have: ``a² exp(-Σ|x - x'| / l)`` (L1 distance)."""

    amplitude: Any = 1.0
    lengthscale: Any = 1.0

    def gram(self, x1, x2):
        d = jnp.sum(jnp.abs(x1[:, None, :] - x2[None, :, :]), axis=-1)
        return jnp.asarray(self.amplitude, x1.dtype) ** 2 * jnp.exp(-d / self.lengthscale)

    def variance(self):
        return jnp.asarray(self.amplitude) ** 2


def laplace_np(x1, x2, a, l):
    return a**2 * np.exp(-np.abs(x1[:, None, :] - x2[None, :, :]).sum(-1) / l)


def matern_np(x1, x2, a, l):
    r = np.sqrt(3.0) * np.sqrt(((x1[:, None, :] - x2[None, :, :]) ** 2).sum(-1)) / l
    return a**2 * (1.0 + r) * np.exp(-r)


def reference_gp(kfun, x, y, g, xs, noise, jitter_var):
    """The leveraged GP written out in NumPy (an independent implementation)."""
    cos = lambda a, b: np.cos(np.pi / 2 * (a[:, None] - b[None, :]))  # noqa: E731
    k = kfun(x, x) * cos(g, g) + (noise**2 + jitter_var) * np.eye(len(x))
    ks = kfun(xs, x) * cos(np.ones(len(xs)), g)
    alpha = np.linalg.solve(k, y)
    mean = ks @ alpha
    var = np.diag(kfun(xs, xs)) - np.einsum("ij,ji->i", ks, np.linalg.solve(k, ks.T))
    _, logdet = np.linalg.slogdet(k)
    lml = -0.5 * y @ alpha - 0.5 * logdet - 0.5 * len(x) * np.log(2 * np.pi)
    return mean, var, lml


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    x = rng.uniform(-2, 2, (40, 2))
    g = np.where(np.arange(40) < 30, 1.0, -0.5)
    y = np.sin(x[:, 0]) * np.cos(np.pi / 2 * (1 - g)) + 0.05 * rng.normal(size=40)
    return x, y, g, rng.uniform(-2, 2, (7, 2))


@pytest.mark.parametrize(
    "kernel, kfun",
    [
        (MATERN, lambda a, b: matern_np(a, b, 1.3, 0.7)),
        (Laplace(0.9, 1.1), lambda a, b: laplace_np(a, b, 0.9, 1.1)),
    ],
    ids=["matern32", "users-laplace"],
)
def test_the_leveraged_gp_with_a_kernel_value_is_the_written_out_gp(data, kernel, kfun):
    if not jax.config.jax_enable_x64:
        pytest.skip("the reference comparison is in float64")
    x, y, g, xs = data
    params = gp.GPParams(kernel=kernel, noise=0.1)
    jit_var = gp.default_jitter(jnp.float64) * float(kernel.variance())
    mean, var, lml = reference_gp(kfun, x, y, g, xs, 0.1, jit_var)
    post = gp.posterior(params, x, y, g)
    m, v = gp.predict(post, xs)
    # the Gram's condition number (<= 1 + n a² / σ²) bounds the solves' relative error
    tol = 1e3 * EPS64 * (1 + len(x) * float(kernel.variance()) / 0.01)
    np.testing.assert_allclose(np.asarray(m), mean, rtol=tol, atol=tol)
    np.testing.assert_allclose(np.asarray(v), var, rtol=tol, atol=tol)
    np.testing.assert_allclose(float(gp.log_marginal_likelihood(params, x, y, g)), lml, rtol=tol)


def test_the_lml_gradient_of_a_kernel_value_matches_finite_differences(data):
    """Through the closed-form dLML/dK and the kernel's autodiff, for every field."""
    if not jax.config.jax_enable_x64:
        pytest.skip("central differences need float64")
    x, y, g, _ = data

    def lml(raw):
        return gp.log_marginal_likelihood(gp.GPParams.from_unconstrained(raw), x, y, g)

    raw = gp.GPParams(kernel=kernels.RationalQuadratic(1.2, 0.8, 2.0), noise=0.2)
    raw = raw.to_unconstrained()
    grad = jax.grad(lml)(raw)
    leaves, tree = jax.tree_util.tree_flatten(raw)
    for i in range(len(leaves)):
        h = 1e-5
        up = [v + h if j == i else v for j, v in enumerate(leaves)]
        dn = [v - h if j == i else v for j, v in enumerate(leaves)]
        fd = (lml(tree.unflatten(up)) - lml(tree.unflatten(dn))) / (2 * h)
        np.testing.assert_allclose(
            float(jax.tree_util.tree_leaves(grad)[i]), float(fd), rtol=1e-5, atol=1e-6
        )


def test_the_fit_moves_every_field_of_the_chosen_kernel_and_refuses_what_it_cannot():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 4, (60, 1))
    y = np.sin(2 * x[:, 0]) + 0.1 * rng.normal(size=60)
    fit = gp.fit_hyperparameters(x, y, kernel=kernels.Matern52(), steps=60)
    assert isinstance(fit.params.kernel, kernels.Matern52)
    assert float(fit.lml_history[-1]) > float(fit.lml_history[0])
    with pytest.raises(ValueError, match="not both"):
        gp.fit_hyperparameters(x, y, init=fit.params, kernel=kernels.Matern52())
    bad = kernels.FeatureMap(kernels.SquaredExponential(), lambda w, v: v * w, -jnp.ones(1))
    with pytest.raises(ValueError, match=r"init.kernel.*must be positive"):
        gp.fit_hyperparameters(x, y, init=gp.GPParams(kernel=bad, noise=0.1), steps=2)
    with pytest.raises(ValueError, match="params.lengthscale is a stationary kernel's"):
        gp.fit_hyperparameters(
            x, y, init=gp.GPParams(kernel=MATERN + MATERN, noise=0.1), ard=True, steps=2
        )
    with pytest.raises(ValueError, match="kernel must be a levjax.kernels.Kernel"):
        gp.fit_hyperparameters(x, y, kernel="matern32")


def _two_kinds(rng, n=30, G=4):
    """``G`` demonstrators of ``sin``; the last reports ``-sin``."""
    x = rng.uniform(-3, 3, (G * n, 1))
    groups = np.repeat(np.arange(G), n)
    y = np.sin(x) * np.where(groups == G - 1, -1.0, 1.0)[:, None]
    return x, y + 0.05 * rng.normal(size=y.shape), groups


@pytest.mark.parametrize("kernel", [MATERN, Laplace(1.0, 1.5)], ids=["matern32", "users-laplace"])
def test_leverage_estimation_takes_any_kernel_value(kernel):
    """The block ascent's exact line searches agree with the naive ascent (every
    candidate's LML from a fresh Cholesky) for a non-default kernel, and the estimate
    finds the reversed demonstrator."""
    x, y, groups = _two_kinds(np.random.default_rng(3))
    params = gp.GPParams(kernel=kernel, noise=0.1)
    block = leverage.optimize(params, x, y, groups, method="block")
    naive = leverage.optimize(params, x, y, groups, method="naive")
    np.testing.assert_allclose(np.asarray(block.gamma), np.asarray(naive.gamma), atol=1e-6)
    assert float(block.gamma[-1]) < -0.5 and np.all(np.asarray(block.gamma[:-1]) > 0.9)
    est = recipes.estimate_leverages(x, y, groups, rule="fit", steps=30, kernel=kernel)
    assert est.gamma[-1] < -0.5 and np.all(est.gamma[:-1] > 0.9)
    assert isinstance(est.params.kernel, type(kernel))
    # the random-feature ascent samples the kernel's own spectral density
    rf = approx.RandomFeatures(jax.random.key(2), num_features=400)
    if isinstance(kernel, kernels.Stationary):
        res = leverage.optimize(params, x, y, groups, approx=rf)
        assert float(res.gamma[-1]) < -0.5 and np.all(np.asarray(res.gamma[:-1]) > 0.9)
    else:
        with pytest.raises(ValueError, match="random features need a stationary"):
            leverage.optimize(params, x, y, groups, approx=rf)


def test_partitions_jit_and_vmap_with_a_matern_kernel_equal_one_at_a_time():
    rng = np.random.default_rng(4)
    parts = [_two_kinds(rng, n=20, G=3) for _ in range(3)]
    x, y, g = (np.stack([p[i] for p in parts]) for i in range(3))
    params = gp.GPParams(kernel=MATERN, noise=0.1)
    batch = leverage.optimize_partitions(params, x, y, g, num_groups=3)
    for i in range(3):
        one = leverage.optimize(params, x[i], y[i], g[i], num_groups=3)
        np.testing.assert_allclose(np.asarray(batch.gamma[i]), np.asarray(one.gamma), atol=1e-6)
    lml = jax.jit(jax.vmap(gp.log_marginal_likelihood, in_axes=(None, 0, 0)))(params, x, y)
    for i in range(3):
        want = gp.log_marginal_likelihood(params, x[i], y[i])
        np.testing.assert_allclose(float(lml[i]), float(want), rtol=1e-5)


def test_the_random_feature_gp_of_a_matern_kernel_is_near_its_exact_gp(data):
    """Its frequencies are drawn from the Matérn spectral density (the kernel's own
    convergence in D is tests/test_kernels.py's): at D = 2,000 the posterior means agree
    to the Monte Carlo error (measured 0.05-0.08 over keys; 0.23-0.31 at D = 100)."""
    x, y, g, xs = data
    params = gp.GPParams(kernel=MATERN, noise=0.1)
    mean = np.asarray(gp.predict(gp.posterior(params, x, y, g), xs)[0])
    rf = approx.RandomFeatures(jax.random.key(1), num_features=2000)
    m = np.asarray(approx.predict(approx.posterior(params, x, y, g, approx=rf), xs)[0])
    assert np.abs(m - mean).max() < 0.12
    with pytest.raises(ValueError, match="random features need a stationary"):
        approx.log_marginal_likelihood(gp.GPParams(kernel=Laplace(), noise=0.1), x, y, g, approx=rf)


def test_gp_learners_take_a_kernel_and_their_files_keep_it(tmp_path):
    rng = np.random.default_rng(5)
    x = rng.uniform(-1, 1, (50, 2))
    y = np.column_stack([np.cos(x[:, 0]), np.sin(x[:, 1])])
    gamma = np.ones(50)
    for learner in ("gp", "leveraged_gp", "robust_gp", "leveraged_gp_rf"):
        opts = {"kernel": kernels.Matern32(), "steps": 20}
        if learner != "gp" and learner != "robust_gp":
            args = (x, y, gamma)
        else:
            args = (x, y)
        fn, pol = baselines.make_policy(learner, *args, **opts)
        params = pol.posterior.params
        assert isinstance(params.kernel, kernels.Matern32), learner
        card = policies.make_card(learner, "custom", pol, x=x, y=y)
        path = policies.save(tmp_path / f"{learner}.npz", fn, pol, card)
        fn2, pol2, _ = policies.load(path)
        assert isinstance(pol2.posterior.params.kernel, kernels.Matern32)
        np.testing.assert_array_equal(np.asarray(fn2(pol2, x[:5])), np.asarray(fn(pol, x[:5])))


def test_a_users_kernel_saves_in_a_policy_file_once_registered(tmp_path):
    rng = np.random.default_rng(7)
    x, y = rng.uniform(-1, 1, (30, 2)), rng.normal(size=(30, 2))
    params = gp.GPParams(kernel=Laplace(1.0, 0.8), noise=0.2)
    fn, pol = baselines.make_policy("leveraged_gp", x, y, np.ones(30), params=params)
    card = policies.make_card("leveraged_gp", "custom", pol, x=x, y=y)
    with pytest.raises(ValueError, match="Laplace, which is not a registered type"):
        policies.save(tmp_path / "p.npz", fn, pol, card)
    policies.register_type(Laplace)
    fn2, pol2, _ = policies.load(policies.save(tmp_path / "p.npz", fn, pol, card))
    assert isinstance(pol2.posterior.params.kernel, Laplace)
    np.testing.assert_array_equal(np.asarray(fn2(pol2, x[:4])), np.asarray(fn(pol, x[:4])))


def test_a_policy_file_written_before_kernel_values_still_loads(tmp_path):
    """GPParams' fields were ``amplitude, lengthscale, noise``: such files load as the
    squared exponential they were."""
    rng = np.random.default_rng(6)
    x, y = rng.uniform(-1, 1, (30, 2)), rng.normal(size=(30, 2))
    fn, pol = baselines.make_policy("gp", x, y, steps=5)
    card = policies.make_card("gp", "custom", pol, x=x, y=y)
    path = policies.save(tmp_path / "new.npz", fn, pol, card)
    with np.load(path) as z:
        members = {k: z[k] for k in z.files}
    meta = json.loads(members["meta"].tobytes())

    def flatten(node):
        if isinstance(node, dict) and node.get("type") == "GPParams":
            kern = node["fields"]["kernel"]["fields"]
            node["fields"] = {**kern, "noise": node["fields"]["noise"]}
        elif isinstance(node, dict):
            for v in node.values():
                flatten(v)
        elif isinstance(node, list):
            for v in node:
                flatten(v)

    flatten(meta)
    assert "kernel" not in json.dumps(meta).replace("SquaredExponential", "")
    members["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(tmp_path / "old.npz", **members)
    fn2, pol2, _ = policies.load(tmp_path / "old.npz")
    assert isinstance(pol2.posterior.params.kernel, kernels.SquaredExponential)
    np.testing.assert_array_equal(np.asarray(fn2(pol2, x[:4])), np.asarray(fn(pol, x[:4])))


def test_gp_params_keep_their_old_constructor_and_name_misuse():
    p = gp.GPParams(1.0, 2.0, 0.1)
    assert p == gp.GPParams(kernel=kernels.SquaredExponential(1.0, 2.0), noise=0.1)
    assert float(p.replace(lengthscale=3.0).lengthscale) == 3.0
    with pytest.raises(ValueError, match="not both"):
        gp.GPParams(amplitude=1.0, kernel=MATERN)
    with pytest.raises(TypeError, match=r"missing \['noise'\]"):
        gp.GPParams(1.0, 1.0)
    masks = jax.tree_util.tree_map(lambda _: None, p)  # a tree of Nones stays one
    assert jax.tree_util.tree_leaves(masks) == [] and masks.noise is None
    with pytest.raises(ValueError, match="no field 'width'"):
        p.replace(width=1.0)
    with pytest.raises(ValueError, match="params.amplitude is a stationary kernel's"):
        _ = gp.GPParams(kernel=Laplace() + MATERN).amplitude
    with pytest.raises(ValueError, match="params.kernel must be a levjax.kernels.Kernel"):
        gp.log_marginal_likelihood(
            gp.GPParams(kernel="se", noise=0.1), np.zeros((3, 1)), np.zeros(3)
        )


def test_the_kernel_study_table_reads_every_variant_and_seed():
    """examples/kernel_study.py's table from a hand-made study: AUC, aggressive
    leverage, worst collision ratio, lane deviation, seconds, each over seeds."""

    from levjax.experiment import tables

    study_mod = load_script("examples/kernel_study.py")

    def run(g_bad, cr, seconds):
        score = {"collision_ratio": [0.0, cr], "lane_deviation": [0.1, 0.3]}
        lev = {"gamma": [[1.0, 0.9, g_bad]], "mode": [[0, 0, 2]], "mode_names": ["safe"]}
        lev |= {"params": {}, "leverage_params": {}}
        results = {
            "leverage": {"front": lev},
            "scores": {"front": {"leveraged_gp": {"straight": score, "curved": score}}},
            "timings": {"front": {"leverage_s": seconds}},
        }
        return study_mod.trimmed(results | {"config": {}})

    study = {
        "seeds": [0, 1],
        "labels": {"se_ard": "SE"},
        "variants": {"se_ard": {"0": run(-0.45, 0.1, 10.0), "1": run(0.95, 0.3, 20.0)}},
    }
    text = tables.kernel_table(study)
    row = next(line for line in text.splitlines() if line.startswith("| SE"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    # seed 0 ranks the aggressive one last (AUC 1), seed 1 between the safe ones (0.5)
    assert cells == [
        "SE", "4-d", "0.75 [0.50–1.00]", "0.25 [-0.45–0.95]", "0.20 [0.10–0.30]",
        "0.20 [0.20–0.20]", "15.00 [10.00–20.00]",
    ]  # fmt: skip
