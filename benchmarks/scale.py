"""Leverages of 20,000 to 1,000,000 simulated demonstrations in one random-feature model.

    python benchmarks/scale.py            # accuracy table; n = 20,000, 100,000, 1,000,000
    python benchmarks/scale.py --quick    # the 20,000 row only (a few minutes)
    python benchmarks/scale.py --sizes 1000000 --max-iters 2   # time per iteration at 10^6
    python benchmarks/scale.py --sizes --keys 3   # the accuracy table only, 3 draws per D

First, on one 2,000-point partition, the random-feature leverages, LML and posterior
against the exact GP's for D = 128 ... 2,048.

Every row is the paper's demonstrator mix (14 safe, 3 inexperienced, 3 aggressive per
2,000 points, 100 samples each, 7-d features, straight and curved tracks alternating) with
``n / 2,000`` times as many demonstrators: 10,000 demonstrators at 10^6. Each size runs in
its own process (so that its peak memory is its own) and reports:

* collection seconds, hyperparameter seconds (the pipeline's ``"cv"`` rule on 1,000
  points of the first 2,000), random-feature ascent seconds (compile included; all
  demonstrators in one model, ``D`` features, float64) and the process's peak RSS;
* mode recovery (mean leverage per true mode, AUC safe vs not) of the one model, and,
  on the same data, of the paper's partitioned exact estimate: every 2,000-point
  partition for n <= 100,000, the first ``--exact-partitions`` partitions at 10^6
  (the one model's figures are then given on those partitions' demonstrators too).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _util import table  # noqa: E402

MIX = {"safe": 14, "inexperienced": 3, "aggressive": 3}
PER_PARTITION = 2000


def collect(n, seed=0):
    """``(P, 2000, 7)`` demonstrations, ``P = n / 2000``, collected in batches."""
    from levjax import data
    from levjax.experiment import TRACKS, config_for, keys, stages

    cfg = config_for("paper", seed=seed)
    tracks = stages.make_tracks(cfg.track_length)
    P = n // PER_PARTITION
    key = jax.random.PRNGKey(seed)
    out = []
    batch = 50
    for i, start in enumerate(range(0, P, batch)):
        size = min(batch, P - start)
        track = tracks[TRACKS[i % 2]]
        part = data.collect_partitions(
            jax.random.fold_in(key, i),
            size,
            track,
            MIX,
            per_demonstrator=100,
            features="front_back",
            **keys.collect_options(cfg),
        )
        out.append(jax.tree_util.tree_map(np.asarray, part))
    cat = [np.concatenate([getattr(o, f) for o in out]) for f in ("x", "y", "demonstrator", "mode")]
    return cat


def mode_summary(gamma, mode, auc):
    names = ("safe", "inexperienced", "aggressive")
    out = {name: float(np.mean(gamma[mode == k])) for k, name in enumerate(names)}
    out["auc"] = auc(gamma, mode == 0)
    return out


def run_one(n, features, exact_partitions, seed, max_iters=None):
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from levjax import approx, preprocessing, recipes
    from levjax import leverage as lv
    from levjax.experiment.report import auc

    t0 = time.perf_counter()
    x, y, g, mode = collect(n, seed)
    t_collect = time.perf_counter() - t0
    P, m, d = x.shape
    G = g.max() + 1
    mode_g = mode[:, ::100]  # (P, 20): every demonstrator's 100 samples share a mode
    mean, std = preprocessing.input_stats(x.reshape(-1, d))
    z = (x - mean) / std
    yc = y - y.reshape(-1, 2).mean(0)
    t0 = time.perf_counter()
    params, _, _ = recipes.leverage_hyperparameters(
        z[0], yc[0], g[0], rule="cv", max_points=1000, steps=200
    )
    t_hyper = time.perf_counter() - t0
    ids = (np.arange(P)[:, None] * G + g).reshape(-1)
    rf = approx.RandomFeatures(jax.random.PRNGKey(seed + 15), num_features=features)
    t0 = time.perf_counter()
    res = lv.optimize(
        params, z.reshape(-1, d), yc.reshape(-1, 2), ids, approx=rf, grid=21, max_iters=max_iters
    )
    gamma = np.asarray(res.gamma).reshape(P, G)
    t_rf = time.perf_counter() - t0
    print(
        f"n={n}: collect {t_collect:.0f} s, hyperparameters {t_hyper:.0f} s, "
        f"random-feature ascent {t_rf:.0f} s",
        file=sys.stderr,
        flush=True,
    )
    K = P if n <= 100_000 else min(P, exact_partitions)
    t0 = time.perf_counter()
    ex = lv.optimize_partitions(params, z[:K], yc[:K], g[:K], num_groups=G, grid=21)
    t_exact = time.perf_counter() - t0
    hist = np.asarray(res.lml_history)
    return dict(
        n=int(P * m),
        demonstrators=int(P * G),
        features=features,
        seconds_collect=t_collect,
        seconds_hyperparameters=t_hyper,
        seconds_rf=t_rf,
        seconds_per_iteration=t_rf / max(int(res.num_iters), 1),
        iterations=int(res.num_iters),
        moves=int(res.num_moves),
        converged=bool(res.converged),
        lml_monotone=bool(np.all(np.diff(hist) >= 0)),
        peak_rss_gb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6,
        rf=mode_summary(gamma.ravel(), mode_g.ravel(), auc),
        exact_partitions=int(K),
        seconds_exact=t_exact,
        exact=mode_summary(np.asarray(ex.gamma).ravel(), mode_g[:K].ravel(), auc),
        rf_on_exact_partitions=mode_summary(gamma[:K].ravel(), mode_g[:K].ravel(), auc),
        params={k: np.asarray(getattr(params, k)).tolist() for k in ("amplitude", "noise")},
        dtype=str(jnp.asarray(z).dtype),
    )


def accuracy(features_list, seed, keys=1):
    """Exact vs random-feature leverages, LML and posterior mean on one 2,000-point
    partition (the first of the n = 20,000 data), for each ``D`` and each of ``keys``
    independent draws of the frequencies (one row per pair)."""
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from levjax import approx, gp, preprocessing, recipes
    from levjax import leverage as lv

    x, y, g, _ = collect(PER_PARTITION, seed)
    x, y, g = x[0], y[0], g[0]
    mean, std = preprocessing.input_stats(x)
    z = (x - mean) / std
    yc = y - y.mean(0)
    params, _, _ = recipes.leverage_hyperparameters(z, yc, g, rule="cv", max_points=1000, steps=200)
    exact = lv.optimize(params, z, yc, g, grid=21)
    post = gp.posterior(params, z, yc, exact.gamma_per_point)
    test = z[::7]
    m_exact = np.asarray(gp.predict(post, test)[0])
    rows = []
    for D, k in ((D, k) for D in features_list for k in range(keys)):
        base = jax.random.PRNGKey(seed + 15)  # draw 0 is the one earlier tables used
        rf = approx.RandomFeatures(base if k == 0 else jax.random.fold_in(base, k), num_features=D)
        res = lv.optimize(params, z, yc, g, approx=rf, grid=21)
        lml_exact_at_rf = float(gp.log_marginal_likelihood(params, z, yc, res.gamma_per_point))
        # the exact ascent started from the random-feature leverages: the exact optimum
        # next to them (the exact ascent from γ = 1 can stop at a worse local optimum)
        polish = lv.optimize(params, z, yc, g, grid=21, init_gamma=np.asarray(res.gamma))
        rf_at_exact = approx.log_marginal_likelihood(
            params, z, yc, exact.gamma_per_point, approx=rf
        )
        p_rf = approx.posterior(params, z, yc, exact.gamma_per_point, approx=rf)
        m_rf = np.asarray(approx.predict(p_rf, test)[0])
        rows.append(
            dict(
                features=D,
                key=k,
                max_abs_gamma_diff=float(np.abs(np.asarray(res.gamma - exact.gamma)).max()),
                max_abs_gamma_diff_polished=float(
                    np.abs(np.asarray(res.gamma - polish.gamma)).max()
                ),
                lml_exact_polished=float(polish.lml),
                lml_exact=float(exact.lml),
                lml_rf_at_exact_gamma=float(rf_at_exact),
                lml_exact_at_rf_gamma=lml_exact_at_rf,
                posterior_mean_max_abs_diff=float(np.abs(m_rf - m_exact).max()),
                posterior_mean_rms_exact=float(np.sqrt(np.mean(m_exact**2))),
            )
        )
    del jnp
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the 20,000 row only")
    ap.add_argument(
        "--sizes", nargs="*", type=int, default=None, help="n of each row; none: no rows"
    )
    ap.add_argument("--features", type=int, default=512, help="D (default 512)")
    ap.add_argument("--exact-partitions", type=int, default=10)
    ap.add_argument(
        "--max-iters", type=int, default=None, help="cap on ascent iterations (default 100)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write the rows to this JSON file")
    ap.add_argument(
        "--accuracy-features",
        nargs="*",
        type=int,
        default=None,
        help="D values of the accuracy table on 2,000 points (default 128 ... 2048; "
        "none with --quick)",
    )
    ap.add_argument(
        "--keys",
        type=int,
        default=1,
        help="independent draws of the frequencies per D in the accuracy table (default 1)",
    )
    ap.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--accuracy-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one is not None:
        one = run_one(args.one, args.features, args.exact_partitions, args.seed, args.max_iters)
        print(json.dumps(one))
        return
    if args.accuracy_only:
        print(json.dumps(accuracy(args.accuracy_features or [512], args.seed, args.keys)))
        return
    if args.accuracy_features is None:
        args.accuracy_features = [] if args.quick else [128, 256, 512, 1024, 2048]
    acc = []
    if args.accuracy_features:
        cmd = [sys.executable, __file__, "--accuracy-only", "--seed", str(args.seed)]
        cmd += ["--keys", str(args.keys)]
        cmd += ["--accuracy-features", *map(str, args.accuracy_features)]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode:
            sys.stderr.write(out.stderr)
            raise SystemExit("accuracy table failed")
        acc = json.loads(out.stdout.strip().splitlines()[-1])
        # each column: its value from one row of ``accuracy`` and its printed digits
        metrics = [
            (lambda a: a["max_abs_gamma_diff"], 3),
            (lambda a: a["max_abs_gamma_diff_polished"], 3),
            (lambda a: a["lml_exact_polished"] - a["lml_exact"], 1),
            (lambda a: a["lml_exact"] - a["lml_rf_at_exact_gamma"], 1),
            (lambda a: a["lml_exact"] - a["lml_exact_at_rf_gamma"], 2),
            (lambda a: a["posterior_mean_max_abs_diff"], 4),
        ]

        def cell(rows_d, value, digits):
            v = np.array([value(a) for a in rows_d])
            f = f".{digits}f"
            if len(v) == 1:
                return format(v[0], f)
            return f"{v.mean():{f}} ({v.min():{f}} to {v.max():{f}})"

        arows = []
        for D in args.accuracy_features:
            rows_d = [a for a in acc if a["features"] == D]
            arows.append([D] + [cell(rows_d, value, dg) for value, dg in metrics])
        spread = f"; mean (min to max) over {args.keys} draws of frequencies" * (args.keys > 1)
        print(f"exact vs random features, one 2,000-point partition (7-d), float64{spread}")
        head = [
            "D",
            "max |γ_RF - γ_exact|",
            "max |γ_RF - γ_exact from γ_RF|",
            "exact LML gained from γ_RF",
            "LML gap at exact γ (exact - RF model)",
            "exact LML lost at RF γ",
            "max |posterior mean diff|",
        ]
        print(table(head, arows), flush=True)
    if args.sizes is not None:
        sizes = args.sizes
    else:
        sizes = [20_000] if args.quick else [20_000, 100_000, 1_000_000]
    rows, records = [], []
    for n in sizes:
        cmd = [sys.executable, __file__, "--one", str(n), "--features", str(args.features)]
        cmd += ["--exact-partitions", str(args.exact_partitions), "--seed", str(args.seed)]
        if args.max_iters is not None:
            cmd += ["--max-iters", str(args.max_iters)]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode:
            sys.stderr.write(out.stderr)
            raise SystemExit(f"size {n} failed")
        r = json.loads(out.stdout.strip().splitlines()[-1])
        records.append(r)
        rf, ex, rfk = r["rf"], r["exact"], r["rf_on_exact_partitions"]

        def modes(s):
            return f"{s['safe']:.2f} / {s['inexperienced']:.2f} / {s['aggressive']:.2f}"

        rows.append(
            [
                f"{r['n']:,}",
                f"{r['demonstrators']:,}",
                f"{r['seconds_rf']:.0f}",
                f"{r['iterations']} / {r['moves']:,}",
                f"{r['peak_rss_gb']:.1f}",
                f"{modes(rf)}, AUC {rf['auc']:.3f}",
                f"{r['exact_partitions']} x 2,000: AUC {ex['auc']:.3f} vs {rfk['auc']:.3f}",
                f"{r['seconds_exact']:.0f}",
            ]
        )
    if rows:
        print(
            f"random-feature leverages, D = {args.features}, float64, jax {jax.__version__}, "
            f"{os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}"
        )
        head = [
            "n",
            "demonstrators",
            "RF ascent s",
            "iterations / moves",
            "peak GB",
            "RF mean γ safe / inexp. / aggr.",
            "exact partitioned vs RF (same demonstrators)",
            "exact s",
        ]
        print(table(head, rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"accuracy": acc, "scale": records}, f, indent=1)


if __name__ == "__main__":
    main()
