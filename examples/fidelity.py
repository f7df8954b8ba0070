"""Leverage fidelity study: what the estimate depends on, measured (no labels are used).

For each condition (data collection and hyperparameter rule) and seed, collect a few
partitions of the paper's 20 demonstrators x 100 samples (14 safe, 3 inexperienced,
3 aggressive), estimate the leverages exactly as the pipeline does (standardised inputs,
centred outputs, hyperparameters by the rule, one ``optimize_partitions`` call), and
report the mean leverage per true mode. Three studies:

* ``conditions``: collection and rule variants side by side (docs/results.md, "what we tried"
  table);
* ``grid``: mean leverage per mode over the rule's own (lengthscale x, noise x) grid, the
  rule's choice marked (sensitivity figure a; on the 1,000 points of the first partition
  the rule scores);
* ``offset``: mean leverage per mode against the inexperienced drivers' offset from the
  lane centre (sensitivity figure b).

Writes ``OUT/fidelity.json`` and ``OUT/fidelity_{grid,offset}.png``. ``--quick`` runs one
seed, one kind and a smaller grid (a smoke test of the script).

    python examples/fidelity.py --out out/fidelity [--seeds 0 1 2] [--quick]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from levjax import baselines, data, experiment, gp, leverage, preprocessing, recipes, selection  # noqa: E402

MIX = {"safe": 14, "inexperienced": 3, "aggressive": 3}

#: name -> (collection options, rule); "cv" = levjax.selection's rule, "fit" = the LML fit,
#: "fit_raw" = the LML fit on raw (uncentred) outputs, the first round's recipe without
#: its x4 lengthscale factor.
CORR = dict(noise_scale=2.0, noise_time=1.0)
CONDITIONS = {
    "fit, raw outputs (first round, no x4)": (dict(num_cars=30), "fit_raw"),
    "fit, centred outputs": (dict(num_cars=30), "fit"),
    "cv rule, centred outputs": (dict(num_cars=30), "cv"),
    "cv rule + correlated DART noise (x2, 1 s)": (dict(num_cars=30, **CORR), "cv"),
    "fit + correlated DART noise": (dict(num_cars=30, **CORR), "fit"),
    "cv + correlated noise + cars 5-30 each": (
        dict(num_cars=(5, 10, 15, 20, 25, 30), **CORR),
        "cv",
    ),
    "cv + correlated noise + random starts": (
        dict(num_cars=30, start_offset=1.0, start_heading=0.1, **CORR),
        "cv",
    ),
}


def progress(items, *, desc: str, enabled: bool):
    """A tqdm bar over ``items`` when ``enabled`` and tqdm (the ``progress`` extra) is there."""
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return items
    return tqdm(items, desc=desc, leave=False, disable=not enabled)


def collection(**overrides) -> dict:
    """The pipeline's default collection options (``Config``), with ``overrides``."""
    return experiment.collect_options(experiment.Config()) | overrides


def collect(seed, kind, partitions, opts):
    tracks = experiment.make_tracks(1000.0)
    parts = [
        data.collect_partitions(
            jax.random.fold_in(jax.random.PRNGKey(seed), j),
            1,
            tracks[experiment.TRACKS[j % 2]],
            MIX,
            features=kind,
            **opts,
        )
        for j in range(partitions)
    ]
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *parts)


def prepared(demos):
    x = np.asarray(demos.x, np.float64)
    y = np.asarray(demos.y, np.float64)
    mean, std = preprocessing.input_stats(x.reshape(-1, x.shape[-1]))
    return (x - mean) / std, y, np.asarray(demos.demonstrator), np.asarray(demos.mode[:, ::100])


def leverages(z, y, groups, modes, rule, grid=None):
    """Per-mode summary of the leverages under ``rule``; also the rule's choice."""
    yc = y - y.reshape(-1, 2).mean(0)
    if rule == "fit_raw":  # the first round's recipe with the fitted lengthscales (x 1)
        params, _, best = recipes.leverage_hyperparameters(
            z[0], y[0], groups[0], rule="fit", max_points=1000, steps=200
        )
        yc = y
    else:
        params, _, best = recipes.leverage_hyperparameters(
            z[0], yc[0], groups[0], rule=rule, max_points=1000, steps=200
        )
    res = leverage.optimize_partitions(params, z, yc, groups, num_groups=20)
    return experiment.leverage_summary(res.gamma, modes), params, best


def study_conditions(seeds, kinds, partitions, log, names=tuple(CONDITIONS)):
    rows = []
    cells = [(n, k, s) for n in names for k in kinds for s in seeds]
    for name, kind, seed in progress(cells, desc="conditions", enabled=log):
        opts, rule = CONDITIONS[name]
        t0 = time.perf_counter()
        z, y, g, modes = prepared(collect(seed, kind, partitions, opts))
        summ, _, best = leverages(z, y, g, modes, rule)
        rows.append(
            {
                "condition": name,
                "kind": kind,
                "seed": seed,
                "per_mode": {m: v["mean"] for m, v in summ["per_mode"].items()},
                "mode_recovered": summ["mode_recovered"],
                "rule_choice": list(best),
                "seconds": time.perf_counter() - t0,
            }
        )
    return rows


def study_grid(seed, kind, partitions, a_s, b_s, log):
    z, y, g, modes = prepared(collect(seed, kind, partitions, collection()))
    yc = y - y.reshape(-1, 2).mean(0)
    stride = 2
    base = gp.fit_hyperparameters(z[0], yc[0], **baselines.FIT_DEFAULTS).params
    sel = selection.select_hyperparameters(
        z[0][::stride],
        yc[0][::stride],
        g[0][::stride],
        base=base,
        lengthscale_scales=a_s,
        noise_scales=b_s,
    )
    means = {m: np.zeros((len(a_s), len(b_s))) for m in MIX}
    cells = [(i, j) for i in range(len(a_s)) for j in range(len(b_s))]
    # the ascent on what the rule saw (every second point of the first partition): the
    # grid costs A x B ascents, so the study stays minutes
    zs, ys, gs = z[0][::stride], yc[0][::stride], g[0][::stride]
    for i, j in progress(cells, desc=f"grid {kind}", enabled=log):
        p = base.replace(lengthscale=base.lengthscale * a_s[i], noise=base.noise * b_s[j])
        res = leverage.optimize(p, zs, ys, gs, num_groups=20)
        summ = experiment.leverage_summary(res.gamma[None], modes[:1])["per_mode"]
        for m in MIX:
            means[m][i, j] = summ[m]["mean"]
    return {
        "kind": kind,
        "seed": seed,
        "lengthscale_scales": list(a_s),
        "noise_scales": list(b_s),
        "rule_scores": sel.scores.tolist(),
        "rule_choice": list(sel.best),
        "mean_leverage": {m: v.tolist() for m, v in means.items()},
    }


def study_offset(seeds, kind, partitions, offsets, log):
    out = {"kind": kind, "offsets": list(offsets), "mean_leverage": {m: [] for m in MIX}}
    for off in progress(offsets, desc="offset", enabled=log):
        per_seed = {m: [] for m in MIX}
        for seed in seeds:
            opts = collection(inexperienced_offset=(off, off))
            z, y, g, modes = prepared(collect(seed, kind, partitions, opts))
            summ, _, _ = leverages(z, y, g, modes, "cv")
            for m in MIX:
                per_seed[m].append(summ["per_mode"][m]["mean"])
        for m in MIX:
            out["mean_leverage"][m].append(per_seed[m])
    return out


def plot(results, out: Path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no figures")
        return []
    files = []
    grids = results["grid"]
    fig, axes = plt.subplots(len(grids), 3, figsize=(12, 3.6 * len(grids)), squeeze=False)
    for row, gr in zip(axes, grids, strict=True):
        for ax, m in zip(row, MIX, strict=True):
            v = np.asarray(gr["mean_leverage"][m])
            im = ax.imshow(v, vmin=-1, vmax=1, cmap="RdBu", origin="lower", aspect="auto")
            ax.set_xticks(range(len(gr["noise_scales"])), [f"{b:g}" for b in gr["noise_scales"]])
            ax.set_yticks(
                range(len(gr["lengthscale_scales"])),
                [f"{a:g}" for a in gr["lengthscale_scales"]],
            )
            for (i, j), val in np.ndenumerate(v):
                ax.text(j, i, f"{val:.2f}", ha="center", va="center", fontsize=7)
            i, j = gr["rule_choice"]
            ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, lw=2.5, ec="k"))
            ax.set_title(f"{gr['kind']}: mean γ, {m}", fontsize=9)
            ax.set_xlabel("noise x")
            ax.set_ylabel("lengthscales x")
    fig.suptitle("Mean leverage per true mode over the rule's grid (box: the rule's choice)")
    fig.colorbar(im, ax=axes, shrink=0.6)
    files.append(out / "fidelity_grid.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    off = results["offset"]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for m, vals in off["mean_leverage"].items():
        v = np.asarray(vals)
        ax.errorbar(off["offsets"], v.mean(1), yerr=v.std(1), marker="o", capsize=3, label=m)
    ax.axhspan(0.3, 0.7, color="0.9", zorder=0, label="target band (inexperienced)")
    ax.set_xlabel("inexperienced drivers' offset right of centre (m)")
    ax.set_ylabel("mean leverage (± sd over seeds)")
    ax.set_title(f"{off['kind']} features, cv rule")
    ax.legend(fontsize=8)
    fig.tight_layout()
    files.append(out / "fidelity_offset.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/fidelity")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--partitions", type=int, default=2)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", choices=["conditions", "grid", "offset"], nargs="+")
    ap.add_argument("--offsets", type=float, nargs="+", help="inexperienced offsets (m)")
    ap.add_argument(
        "--conditions", type=int, nargs="+", help="indices into CONDITIONS (default: all)"
    )
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    kinds = ("front",) if args.quick else ("front", "front_back")
    seeds = args.seeds[:1] if args.quick else args.seeds
    a_s = (1.0, 4.0) if args.quick else (0.5, 1.0, 2.0, 4.0, 8.0)
    b_s = (0.25, 1.0) if args.quick else (0.125, 0.25, 0.5, 1.0, 2.0)
    offsets = (0.4, 1.0) if args.quick else (0.3, 0.5, 0.7, 0.9, 1.1)
    offsets = tuple(args.offsets) if args.offsets else offsets
    only = set(args.only or ("conditions", "grid", "offset"))
    path = out / "fidelity.json"
    results = json.loads(path.read_text()) if path.exists() else {}
    if "conditions" in only:
        names = list(CONDITIONS)
        if args.conditions:
            names = [names[i] for i in args.conditions]
        rows = study_conditions(seeds, kinds, args.partitions, True, names)
        new = {(r["condition"], r["kind"], r["seed"]) for r in rows}
        old = [
            r
            for r in results.get("conditions", [])
            if (r["condition"], r["kind"], r["seed"]) not in new
        ]
        results["conditions"] = old + rows  # earlier cells of other conditions are kept
        path.write_text(json.dumps(results, indent=1))  # each study saved when done
    if "grid" in only:
        results["grid"] = [study_grid(seeds[0], k, args.partitions, a_s, b_s, True) for k in kinds]
        path.write_text(json.dumps(results, indent=1))
    if "offset" in only:
        results["offset"] = study_offset(seeds, "front", args.partitions, offsets, True)
        path.write_text(json.dumps(results, indent=1))
    files = plot(results, out) if {"grid", "offset"} <= set(results) else []
    for r in results.get("conditions", []):
        pm = " ".join(f"{m} {v:.2f}" for m, v in r["per_mode"].items())
        print(f"{r['condition']:<45} {r['kind']:<10} seed {r['seed']}: {pm}")
    print("wrote", path, *files)


if __name__ == "__main__":
    main()
