import os
import subprocess
import sys
import textwrap

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from levjax import _groups, data, gp
from levjax import leverage as lv
from levjax.leverage import _blocks, _naive, _problem

PARAMS = gp.GPParams.create(1.0, 0.8, 0.2, dtype=jnp.float64)


def random_problem(seed, G, m, p, d=2, equal=True):
    rng = np.random.default_rng(seed)
    if equal:
        groups = np.repeat(np.arange(G), m)
    else:  # unequal sizes, every group non-empty
        groups = np.concatenate([np.arange(G), rng.integers(0, G, G * (m - 1))])
    rng.shuffle(groups)
    n = groups.size
    x = rng.normal(size=(n, d))
    y = rng.normal(size=(n, p)) if p > 1 else rng.normal(size=n)
    gamma = rng.uniform(-1, 1, G)
    return x, y, groups, gamma


def slot_problem(x, y, groups, G):
    """The ascent's internal problem (slot layout) of ``x, y, groups``."""
    index, mmask = _groups.slot_layout(groups, G)
    return _problem.make_problem(
        PARAMS,
        _groups.to_slots(jnp.asarray(x), index),
        _groups.to_slots(jnp.asarray(y), index),
        jnp.asarray(mmask),
        1e-10,
    )


@pytest.mark.parametrize(
    "seed, G, m, p, equal",
    [(0, 4, 6, 2, True), (1, 5, 3, 1, False), (2, 3, 9, 3, False), (3, 12, 1, 2, True)],
)
def test_block_table_matches_naive(seed, G, m, p, equal):
    x, y, groups, gamma = random_problem(seed, G, m, p, equal=equal)
    block = lv.line_search_table(PARAMS, x, y, groups, gamma, 9)
    naive = lv.line_search_table(PARAMS, x, y, groups, gamma, 9, method="naive")
    assert block.shape == (G, 9)
    np.testing.assert_allclose(block, naive, rtol=1e-8)
    assert int(jnp.argmax(block)) == int(jnp.argmax(naive))
    # The table entry at a group's current value is the current LML.
    lml = gp.log_marginal_likelihood(PARAMS, x, y, gamma[groups])
    here = lv.line_search_table(PARAMS, x, y, groups, gamma, jnp.array([gamma[1]]))[1, 0]
    np.testing.assert_allclose(here, lml, rtol=1e-10)


def test_incremental_updates_match_rebuild():
    x, y, groups, _ = random_problem(4, 6, 5, 2, equal=False)
    G = 6
    prob = slot_problem(x, y, groups, G)
    rng = np.random.default_rng(5)
    gamma = jnp.ones(G)
    state = _blocks.block_init(prob, gamma)
    move = jax.jit(_blocks.block_move)
    for _ in range(50):  # as many moves as the float64 default makes without a rebuild
        b = int(rng.integers(G))
        new = float(rng.uniform(-1, 1))
        state = move(prob, state, gamma, b, new)
        gamma = gamma.at[b].set(new)
    rebuilt = _blocks.block_init(prob, gamma)
    for name in ("minv", "q", "t", "a", "alpha", "logdet"):
        a, r = getattr(state, name), getattr(rebuilt, name)
        np.testing.assert_allclose(a, r, rtol=1e-8, atol=1e-8 * float(jnp.abs(r).max()))
    # ... and the tables computed from the maintained state agree with a rebuild too.
    cand = jnp.broadcast_to(jnp.linspace(-1, 1, 7), (G, 7))
    t_upd = _blocks.block_candidates(_blocks.block_pre(prob, state), cand, prob.member_mask)
    t_new = _naive.naive_table(prob, gamma, cand)
    # within the default float64 move tolerance (1e-9 |LML|): a decision cannot flip
    np.testing.assert_allclose(t_upd, t_new, rtol=1e-9)


@pytest.mark.parametrize("value", [1.0, 0.3, 0.0, -1.0])
def test_uniform_start_blocks_equal_the_product(value):
    """At a common leverage the state's blocks come from M's diagonal blocks alone; they
    equal the general product's (unequal groups, so padding slots are included)."""
    x, y, groups, _ = random_problem(7, 5, 6, 2, equal=False)
    prob = slot_problem(x, y, groups, 5)
    gamma = jnp.full(5, value)
    fast = jax.jit(_blocks.block_init)(prob, gamma)
    slow = _blocks.block_init(prob, gamma, shortcut=False)
    for name in ("q", "t"):
        a, r = getattr(fast, name), getattr(slow, name)
        np.testing.assert_allclose(a, r, rtol=1e-9, atol=1e-10 * float(jnp.abs(r).max()))
    # one group off the common value: the product is used
    off = _blocks.block_init(prob, gamma.at[2].set(0.5))
    ref = _blocks.block_init(prob, gamma.at[2].set(0.5), shortcut=False)
    np.testing.assert_array_equal(off.q, ref.q)


@pytest.fixture(scope="module")
def small():
    x, y, groups, _ = random_problem(6, 5, 7, 2)
    return x, y, groups


def test_optimize_block_equals_naive_and_history(small):
    x, y, groups = small
    kw = dict(grid=11, refresh_every=3)
    rb = lv.optimize(PARAMS, x, y, groups, **kw)
    rn = lv.optimize(PARAMS, x, y, groups, method="naive", **kw)
    np.testing.assert_allclose(rb.gamma, rn.gamma)
    np.testing.assert_allclose(rb.lml, rn.lml, rtol=1e-10)
    k = int(rb.num_iters)
    assert k == int(rn.num_iters) and k >= 1 and bool(rb.converged)
    hist = np.asarray(rb.lml_history)
    assert hist.shape == (5 * 5 + 1,)
    assert np.all(np.diff(hist) >= 0)
    np.testing.assert_allclose(hist[k:], float(rb.lml), rtol=1e-9)
    np.testing.assert_allclose(
        rb.lml, gp.log_marginal_likelihood(PARAMS, x, y, rb.gamma[groups]), rtol=1e-10
    )
    np.testing.assert_allclose(rb.gamma_per_point, rb.gamma[groups])
    # Stopped at the first iteration with no improvement: no coarse candidate beats it.
    table = lv.line_search_table(PARAMS, x, y, groups, rb.gamma, 11, method="naive")
    assert float(table.max()) <= float(rb.lml) + 1e-9 * abs(float(rb.lml))
    chex.assert_tree_all_finite((rb.gamma, rb.lml))


def test_max_iters_respected(small):
    x, y, groups = small
    r = lv.optimize(PARAMS, x, y, groups, grid=11, max_iters=1)
    assert int(r.num_iters) == 1 and not bool(r.converged)
    assert r.lml_history.shape == (2,)
    r0 = lv.optimize(PARAMS, x, y, groups, grid=11, max_iters=0)
    assert int(r0.num_iters) == 0
    np.testing.assert_allclose(r0.gamma, 1.0)


def test_ascent_options_equal_keywords_and_share_one_compilation(small):
    x, y, groups = small
    opts = lv.AscentOptions(grid=11, max_iters=3)
    a = lv.optimize(PARAMS, x, y, groups, options=opts)
    b = lv.optimize(PARAMS, x, y, groups, grid=11, max_iters=3)
    c = lv.optimize(PARAMS, x, y, groups, options=opts.replace(grid=21), grid=11)
    for r in (b, c):
        np.testing.assert_array_equal(a.gamma, r.gamma)
        np.testing.assert_array_equal(a.lml_history, r.lml_history)
    # hashable and canonical: an explicit grid given as a list or an array is one key
    g1 = lv.AscentOptions(grid=[-1, 0, 1]).checked()
    g2 = lv.AscentOptions(grid=np.array([-1.0, 0.0, 1.0])).checked()
    assert g1 == g2 and hash(g1) == hash(g2) and g1.grid == (-1.0, 0.0, 1.0)
    r3 = lv.optimize(PARAMS, x, y, groups, grid=np.array([-1.0, 0.0, 1.0]), refine=False)
    assert set(np.asarray(r3.gamma).tolist()) <= {-1.0, 0.0, 1.0}
    with pytest.raises(ValueError, match=r"unknown ascent options \['gird'\]"):
        lv.optimize(PARAMS, x, y, groups, gird=11)
    with pytest.raises(ValueError, match="options must be an AscentOptions"):
        lv.optimize(PARAMS, x, y, groups, options={"grid": 11})
    with pytest.raises(ValueError, match="refresh_every must be >= 1"):
        lv.optimize(PARAMS, x, y, groups, refresh_every=0)


def planted(seed, m=15):
    """14 clean groups, 3 with a shifted function, 3 with a reversed one."""
    rng = np.random.default_rng(seed)
    G = 20
    groups = np.repeat(np.arange(G), m)
    x = rng.uniform(-3, 3, size=(G * m, 1))
    f = np.stack([np.sin(x[:, 0]), np.cos(x[:, 0])], 1)
    y = f + 0.05 * rng.normal(size=f.shape)
    shifted = (groups >= 14) & (groups < 17)
    y[shifted] = np.stack([np.sin(x[shifted, 0] + 0.9), np.cos(x[shifted, 0] + 0.9)], 1)
    y[groups >= 17] *= -1.0
    return x, y, groups


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_planted_recovery(seed):
    x, y, groups = planted(seed)
    r = lv.optimize(None, x, y, groups)  # hyperparameters fitted at gamma = 1 first
    g = np.asarray(r.gamma)
    clean, shifted, reversed_ = g[:14], g[14:17], g[17:]
    assert clean.min() >= 0.9, g
    assert reversed_.max() <= 0.2, g
    assert np.all((shifted > reversed_.max()) & (shifted < clean.min())), g
    assert bool(r.converged)


def test_per_datum_leverages():
    rng = np.random.default_rng(7)
    n = 30
    x = rng.uniform(-2, 2, size=(n, 1))
    y = np.sin(2 * x[:, 0])
    y[:4] = -y[:4]  # four flipped points
    groups = np.arange(n)
    gamma = np.ones(n)
    np.testing.assert_allclose(
        lv.line_search_table(PARAMS, x, y, groups, gamma, 5),
        lv.line_search_table(PARAMS, x, y, groups, gamma, 5, method="naive"),
        rtol=1e-8,
    )
    params = gp.GPParams.create(1.0, 0.7, 0.05, dtype=jnp.float64)
    r = lv.optimize(params, x, y, groups, grid=5)
    assert np.all(np.asarray(r.gamma[:4]) < 0.5) and np.median(np.asarray(r.gamma[4:])) > 0.9


def test_float32_runs():
    x, y, groups = planted(0, m=6)
    r = lv.optimize(
        gp.GPParams.create(1.0, 1.0, 0.1, dtype=jnp.float32),
        x.astype(np.float32),
        y.astype(np.float32),
        groups,
        grid=11,
    )
    assert r.gamma.dtype == jnp.float32
    chex.assert_tree_all_finite((r.gamma, r.lml))
    assert np.asarray(r.gamma[17:]).max() < np.asarray(r.gamma[:14]).min()


@pytest.fixture(scope="module")
def parts():
    """Three partitions of different sizes (padded with group id -1)."""
    rng = np.random.default_rng(8)
    P, G, m = 3, 4, 6
    n = G * m
    x = rng.normal(size=(P, n, 2))
    y = rng.normal(size=(P, n, 2))
    groups = np.stack([rng.permutation(np.repeat(np.arange(G), m)) for _ in range(P)])
    groups[1, groups[1] == 3] = -1  # partition 1: only 3 groups
    groups[2, :5] = -1  # partition 2: 5 padding points
    return x, y, groups


@pytest.mark.parametrize("vectorize", ["vmap", "map"])
def test_optimize_partitions_equals_loop(parts, vectorize):
    x, y, groups = parts
    out = lv.optimize_partitions(PARAMS, x, y, groups, grid=7, vectorize=vectorize)
    assert out.gamma.shape == (3, 4)
    for i in range(3):
        keep = groups[i] >= 0
        g_local = groups[i][keep]
        ids = np.unique(g_local)
        r = lv.optimize(
            PARAMS, x[i][keep], y[i][keep], np.searchsorted(ids, g_local), grid=7, max_iters=20
        )
        np.testing.assert_allclose(out.gamma[i][ids], r.gamma, atol=1e-12)
        np.testing.assert_allclose(out.lml[i], r.lml, rtol=1e-10)
        np.testing.assert_allclose(out.gamma_per_point[i][keep], r.gamma_per_point)
    np.testing.assert_allclose(out.gamma[1, 3], 1.0)  # the empty group is never moved


def test_optimize_partitions_sharded_on_two_cpu_devices(parts, tmp_path):
    x, y, groups = parts
    ref = lv.optimize_partitions(PARAMS, x, y, groups, grid=7)
    np.savez(tmp_path / "p.npz", x=x, y=y, groups=groups)
    script = textwrap.dedent(
        f"""
        import jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        assert jax.device_count() == 2, jax.devices()
        from levjax import gp, leverage as lv
        d = np.load({str(tmp_path / "p.npz")!r})
        params = gp.GPParams.create(1.0, 0.8, 0.2, dtype=np.float64)
        out = lv.optimize_partitions(params, d["x"], d["y"], d["groups"], grid=7, vectorize="vmap")
        np.save({str(tmp_path / "g.npy")!r}, np.asarray(out.gamma))
        """
    )
    env = dict(
        os.environ, XLA_FLAGS=os.environ["XLA_FLAGS"] + " --xla_force_host_platform_device_count=2"
    )
    r = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    np.testing.assert_allclose(np.load(tmp_path / "g.npy"), ref.gamma, atol=1e-12)


def test_partition_keeps_groups_whole():
    rng = np.random.default_rng(9)
    groups = np.repeat(np.arange(10), rng.integers(5, 15, 10))
    n = groups.size
    x, y = rng.normal(size=(n, 3)), rng.normal(size=(n, 2))
    xp, yp, gp_, index = data.partition(x, y, groups, size=n // 3, key=jax.random.PRNGKey(0))
    assert xp.shape[0] == 3
    seen = index[index >= 0]
    assert sorted(seen.tolist()) == list(range(n))  # every point exactly once
    for p in range(3):
        rows = index[p][index[p] >= 0]
        # a demonstrator is never split across partitions
        for g in np.unique(groups[rows]):
            assert np.all(np.isin(np.flatnonzero(groups == g), rows))
        np.testing.assert_array_equal(xp[p][: rows.size], x[rows])
        assert np.all(gp_[p][rows.size :] == -1)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(groups=np.array([0, 0, 1, 1, 2, 5])), r"empty"),
        (dict(groups=np.array([0, 0, 1, 1, 2, 2]), num_groups=2), "num_groups is 2"),
        (dict(groups=np.array([0, 0, 1, 1, -1, 2])), "group ids >= 0"),
        (dict(groups=np.zeros(6, int)), "single group"),
        (dict(groups=np.array([0, 1, 0])), r"shape \(6,\)"),
        (dict(groups=np.array([0.5, 0, 1, 1, 2, 2])), "integer group ids"),
        (dict(x=np.full((6, 2), np.nan)), "x contains NaN"),
        (dict(y=np.zeros(5)), "leading axes"),
        (dict(grid=4), "odd int"),
        (dict(grid=np.array([0.0, 2.0])), r"grid must lie in \[-1, 1\]"),
        (dict(method="fast"), "method must be"),
    ],
)
def test_bad_inputs(kwargs, match):
    args = dict(x=np.zeros((6, 2)), y=np.zeros(6), groups=np.array([0, 0, 1, 1, 2, 2]))
    args.update(kwargs)
    x, y, groups = args.pop("x"), args.pop("y"), args.pop("groups")
    with pytest.raises(ValueError, match=match):
        lv.optimize(PARAMS, x, y, groups, **args)


def test_bad_table_inputs():
    x, y, groups = np.zeros((6, 2)), np.zeros(6), np.array([0, 0, 1, 1, 2, 2])
    with pytest.raises(ValueError, match=r"gamma_groups must have shape \(3,\)"):
        lv.line_search_table(PARAMS, x, y, groups, np.ones(2))
    with pytest.raises(ValueError, match=r"gamma_groups must lie in \[-1, 1\]"):
        lv.line_search_table(PARAMS, x, y, groups, np.full(3, 1.5))
    with pytest.raises(ValueError, match="groups must have shape"):
        lv.optimize_partitions(PARAMS, np.zeros((2, 6, 2)), np.zeros((2, 6)), groups)
    with pytest.raises(ValueError, match=r"groups\[1\] has a single group"):
        g2 = np.stack([groups, np.array([0, 0, 0, -1, -1, -1])])
        lv.optimize_partitions(PARAMS, np.zeros((2, 6, 2)), np.zeros((2, 6)), g2)


WORKER = """
import sys, jax, numpy as np
pid, port, path = int(sys.argv[1]), sys.argv[2], sys.argv[3]
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=2, process_id=pid)
assert jax.process_count() == 2 and jax.device_count() == 2 and jax.local_device_count() == 1
from levjax import gp, leverage as lv
d = np.load(path + "/p.npz")
params = gp.GPParams.create(1.0, 0.8, 0.2, dtype=np.float64)
out = lv.optimize_partitions(params, d["x"], d["y"], d["groups"], grid=7)
np.savez(path + f"/out{pid}.npz", gamma=out.gamma, lml=out.lml, iters=out.num_iters)
"""


def test_optimize_partitions_across_two_processes_equals_one(parts, tmp_path):
    """jax.distributed with two local CPU processes (gloo collectives), one device each:
    every process gets the whole result, equal to the single-process one."""
    import socket

    x, y, groups = parts
    ref = lv.optimize_partitions(PARAMS, x, y, groups, grid=7)
    np.savez(tmp_path / "p.npz", x=x, y=y, groups=groups)
    (tmp_path / "worker.py").write_text(WORKER)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(
        os.environ, XLA_FLAGS=os.environ["XLA_FLAGS"] + " --xla_force_host_platform_device_count=1"
    )
    procs = [
        subprocess.Popen(
            [sys.executable, str(tmp_path / "worker.py"), str(i), str(port), str(tmp_path)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-3000:]
    for i in range(2):
        out = np.load(tmp_path / f"out{i}.npz")
        np.testing.assert_allclose(out["gamma"], ref.gamma, atol=1e-12)
        np.testing.assert_allclose(out["lml"], ref.lml, rtol=1e-12)
        np.testing.assert_array_equal(out["iters"], ref.num_iters)


def test_canonical_leverages_keep_the_lml_and_put_the_consensus_at_one():
    rng = np.random.default_rng(3)
    x, y, groups, _ = random_problem(3, 4, 5, 2, equal=False)
    counts = np.bincount(groups, minlength=4)
    for _ in range(5):
        gam = rng.uniform(-1, 1, 4)
        can = np.asarray(lv.canonical_leverages(gam, counts))
        assert can.min() >= -1 and can.max() <= 1 and np.isclose(can.max(), 1.0)
        np.testing.assert_allclose(
            gp.log_marginal_likelihood(PARAMS, x, y, can[groups]),
            gp.log_marginal_likelihood(PARAMS, x, y, gam[groups]),
            rtol=1e-10,
        )
        # idempotent, and the same whichever member of the family it starts from
        np.testing.assert_allclose(lv.canonical_leverages(can, counts), can, atol=1e-12)
        np.testing.assert_allclose(lv.canonical_leverages(-gam, counts), can, atol=1e-12)
    # the consensus (most points) at +1 when it lies at an end; empty groups stay +1
    np.testing.assert_allclose(
        lv.canonical_leverages(np.array([1.0, -1.0, 0.3, 1.0]), np.array([20, 40, 5, 0])),
        [-1.0, 1.0, -0.3, 1.0],
    )
    # rows: the convention per row
    two = lv.canonical_leverages(np.array([[1.0, -1.0], [0.2, 0.6]]), np.array([10, 30]))
    np.testing.assert_allclose(two, [[-1.0, 1.0], [0.6, 1.0]], atol=1e-12)


def _two_demonstrators(good_id):
    """20 reversed and 40 good points of sin(x), the good one labelled ``good_id``."""
    rng = np.random.default_rng(11)
    x = rng.uniform(-3, 3, (60, 1))
    good = np.arange(60) >= 20
    y = np.sin(x[:, 0]) * np.where(good, 1.0, -1.0) + 0.05 * rng.normal(size=60)
    return x, y, np.where(good, good_id, 1 - good_id)


@pytest.mark.parametrize("good_id", [0, 1])
def test_the_consensus_is_at_one_whatever_its_id(good_id):
    x, y, groups = _two_demonstrators(good_id)
    r = lv.optimize(gp.GPParams.create(1.0, 1.0, 0.1, dtype=jnp.float64), x, y, groups, grid=11)
    gamma = np.asarray(r.gamma)
    assert gamma[good_id] == pytest.approx(1.0) and gamma[1 - good_id] == pytest.approx(-1.0)
    np.testing.assert_allclose(r.gamma_per_point, gamma[groups])


@pytest.mark.parametrize("seed", [0, 1])
def test_leverages_do_not_depend_on_the_id_numbering(seed):
    """Property: permute the ids (and the rows), the same leverage per demonstrator."""
    x, y, groups = planted(seed, m=8)
    G = int(groups.max()) + 1
    params = gp.GPParams.create(1.0, 1.0, 0.1, dtype=jnp.float64)
    base = np.asarray(lv.optimize(params, x, y, groups, grid=11).gamma)
    rng = np.random.default_rng(100 + seed)
    perm = rng.permutation(G)
    rows = rng.permutation(groups.size)
    again = lv.optimize(params, x[rows], y[rows], perm[groups][rows], grid=11)
    np.testing.assert_allclose(np.asarray(again.gamma)[perm], base, atol=1e-6)


def _support_reference(ls, x, g, G):
    """For every point the largest SE correlation with another demonstrator's point,
    averaged per demonstrator (plain numpy, all pairs)."""
    z = x / ls
    d2 = ((z[:, None, :] - z[None]) ** 2).sum(-1)
    k = np.where(g[:, None] != g[None], np.exp(-0.5 * d2), 0.0)
    best = k.max(1)
    return np.array([best[g == j].mean() if np.any(g == j) else np.nan for j in range(G)])


def test_support_equals_an_all_pairs_reference_and_ignores_order_and_padding():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(700, 3))  # more than one block of rows
    x[600:] += 4.0  # demonstrator 6 drives elsewhere
    g = np.repeat(np.arange(7), 100)
    ls = np.array([0.7, 1.0, 1.3])
    got = np.asarray(lv.support(ls, x, g, num_groups=8))
    ref = _support_reference(ls, x, g, 8)
    np.testing.assert_allclose(got[:7], ref[:7], rtol=1e-10, atol=1e-12)
    assert np.isnan(got[7]) and got[6] < 0.2 < 0.8 < got[:6].min()
    perm = rng.permutation(700)  # rows in any order, ids relabelled
    relabel = np.array([3, 0, 6, 1, 5, 2, 4])
    again = np.asarray(lv.support(ls, x[perm], relabel[g[perm]], num_groups=8))
    np.testing.assert_allclose(again[relabel], got[:7], rtol=1e-12)
    padded = np.concatenate([x, np.zeros((5, 3))])
    gp_ = np.concatenate([g, -np.ones(5, int)])
    np.testing.assert_allclose(lv.support(ls, padded, gp_, num_groups=8)[:7], got[:7])
    parts = lv.support_partitions(ls, np.stack([x, x]), np.stack([g, g]), num_groups=8)
    np.testing.assert_allclose(parts[1, :7], got[:7])
    with pytest.raises(ValueError, match="lengthscale must be positive"):
        lv.support(0.0, x, g)
    with pytest.raises(ValueError, match="groups must lie"):
        lv.support(1.0, x, g, num_groups=3)
    with pytest.raises(ValueError, match="x contains NaN"):
        lv.support(1.0, np.full((4, 1), np.nan), np.arange(4))
