"""The markdown report, the summary over seeds, and the tables of the studies
(:mod:`~levjax.experiment.studies`: contamination sweeps, learning curves) — all read
only result dicts."""

from __future__ import annotations

import numpy as np

from levjax.experiment.names import LABELS, TRACKS

__all__ = [
    "auc",
    "breakdown_points",
    "breakdown_table",
    "curve_table",
    "curve_values",
    "curves",
    "headline_tables",
    "render_curve",
    "render_report",
    "render_seed_summary",
    "render_sweep",
    "spread_text",
    "summarize_seeds",
    "summary_rows",
]


#: how the tables name the simulator's feature sets
_FEATURE_NAMES = {"front": "4-d", "front_back": "7-d"}


def auc(scores, positive) -> float:
    """Area under the ROC curve of ``scores`` for the ``positive`` labels (ties count
    half): the probability that a random positive scores above a random negative."""
    s, pos = np.ravel(scores), np.ravel(positive).astype(bool)
    a, b = s[pos], s[~pos]
    if a.size == 0 or b.size == 0:
        return float("nan")
    return float(np.mean((a[:, None] > b[None]) + 0.5 * (a[:, None] == b[None])))


def _spread(values) -> dict:
    a = np.asarray(values, np.float64)
    return {"mean": a.mean(0).tolist(), "min": a.min(0).tolist(), "max": a.max(0).tolist()}


def summarize_seeds(runs: dict) -> dict:
    """Mean / min / max over seeds of the per-seed results (``{seed: results}``)."""
    first = next(iter(runs.values()))
    out = {"seeds": list(runs), "config": first["config"], "leverage": {}, "scores": {}}
    for kind in first["leverage"]:
        levs = [r["leverage"][kind] for r in runs.values()]
        out["leverage"][kind] = {
            "per_mode": {
                mode: _spread([lv["per_mode"][mode]["mean"] for lv in levs])
                for mode in levs[0]["per_mode"]
            },
            "mode_recovered": _spread([lv["mode_recovered"] for lv in levs]),
            "good_vs_bad": _spread([lv["good_vs_bad"] for lv in levs]),
        }
        if all("ileed" in lv for lv in levs):
            il = [lv["ileed"] for lv in levs]
            out["leverage"][kind]["ileed"] = {
                "per_mode": {
                    mode: _spread([x["per_mode"][mode]["expertise"] for x in il])
                    for mode in il[0]["per_mode"]
                },
                "auc_leverage": _spread([x["auc_leverage"] for x in il]),
                "auc_expertise": _spread([x["auc_expertise"] for x in il]),
            }
    for kind, per_policy in first["scores"].items():
        for name in per_policy:
            for t_name in TRACKS:
                cells = [r["scores"][kind][name][t_name] for r in runs.values()]
                out["scores"].setdefault(kind, {}).setdefault(name, {})[t_name] = {
                    m: _spread([c[m] for c in cells]) for m in ("collision_ratio", "lane_deviation")
                }
    if all("collection" in r for r in runs.values()):
        for kind, per_track in first["collection"].items():
            for t_name, per_mode in per_track.items():
                cells = [r["collection"][kind][t_name] for r in runs.values()]
                out.setdefault("collection", {}).setdefault(kind, {})[t_name] = {
                    mode: {m: _spread([c[mode][m] for c in cells]) for m in _COLLECTION_STATS}
                    for mode in per_mode
                }
    out["total_s"] = {s: r["timings"]["total_s"] for s, r in runs.items()}
    return out


#: The collection statistics the seed summary spreads.
_COLLECTION_STATS = ("crashed", "median_progress")


def render_seed_summary(summary) -> str:
    cfg = summary["config"]

    def cell(sp, fmt="{:.2f}"):
        m, lo, hi = (np.atleast_1d(sp[k]) for k in ("mean", "min", "max"))
        return " ".join(
            (fmt + " [" + fmt + "–" + fmt + "]").format(a, b, c)
            for a, b, c in zip(m, lo, hi, strict=True)
        )

    lines = [
        f"# levjax §IV over seeds {summary['seeds']} — scale `{cfg['scale']}`",
        "",
        "Each cell: mean over seeds [min–max].",
        "",
        "## Leverages per true mode (each seed's mean over its demonstrators)",
        "",
    ]
    rows = []
    for kind, lev in summary["leverage"].items():
        for mode, sp in lev["per_mode"].items():
            rows.append([kind, mode, cell(sp)])
        rows.append([kind, "modes recovered", cell(lev["mode_recovered"])])
        rows.append([kind, "safe vs not", cell(lev["good_vs_bad"])])
    lines += [_md_table(["features", "mode", "mean γ"], rows), ""]
    rows = []
    for kind, lev in summary["leverage"].items():
        if "ileed" in lev:
            il = lev["ileed"]
            for mode, sp in il["per_mode"].items():
                rows.append([kind, f"ILEED expertise, {mode}", cell(sp)])
            rows.append([kind, "AUC safe vs not: leverage", cell(il["auc_leverage"])])
            rows.append([kind, "AUC safe vs not: ILEED", cell(il["auc_expertise"])])
    if rows:
        lines += [_md_table(["features", "statistic", "value"], rows), ""]
    rows = [
        [kind, t_name, mode, cell(v["crashed"]), cell(v["median_progress"])]
        for kind, per_track in summary.get("collection", {}).items()
        for t_name, per_mode in per_track.items()
        for mode, v in per_mode.items()
    ]
    if rows:
        lines += ["## How the collection episodes ended", ""]
        headers = ["features", "track", "mode", "share crashed", "median share of the track"]
        lines += [_md_table(headers, rows), ""]
    counts = " ".join(str(c) for c in cfg["car_counts"])
    lines += ["## Collision ratio and lane deviation", "", f"Per number of cars ({counts}).", ""]
    rows = []
    for kind, per_policy in summary["scores"].items():
        for t_name in TRACKS:
            for name, sc in per_policy.items():
                s = sc[t_name]
                rows.append(
                    [kind, t_name, LABELS[name], cell(s["collision_ratio"]),
                     cell(s["lane_deviation"])]
                )  # fmt: skip
    lines += [
        _md_table(["features", "track", "policy", "collision ratio", "lane deviation (m)"], rows),
        "",
    ]
    return "\n".join(lines)


def _params_dict(p) -> dict:
    return {
        "amplitude": float(p.amplitude),
        "lengthscale": np.asarray(p.lengthscale).tolist(),
        "noise": float(p.noise),
    }


def summary_rows(results) -> list[list[str]]:
    """One row per (kind, track, policy): collision ratio and lane deviation per car count."""
    rows = []
    for kind, per_policy in results["scores"].items():
        for t_name in TRACKS:
            for name, sc in per_policy.items():
                s = sc[t_name]
                rows.append(
                    [
                        kind,
                        t_name,
                        LABELS[name],
                        " ".join(f"{v:.2f}" for v in s["collision_ratio"]),
                        " ".join(f"{v:.2f}" for v in s["lane_deviation"]),
                    ]
                )
    return rows


def _md_table(headers, rows) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def collection_section(results) -> list[str]:
    """The report's table of how the collection episodes ended, per mode and track."""
    rows = []
    for kind, per_track in results.get("collection", {}).items():
        for track, per_mode in per_track.items():
            for mode, v in per_mode.items():
                rows.append(
                    [kind, track, mode, v["episodes"], f"{v['crashed']:.0%}",
                     f"{v['collision']:.0%}", f"{v['off_road']:.0%}",
                     f"{v['median_steps']:.0f}", f"{v['median_progress']:.2f}"]
                )  # fmt: skip
    if not rows:
        return []
    headers = ["features", "track", "mode", "episodes", "crashed", "collision", "off road"]
    headers += ["median steps", "median share of the track"]
    return [
        "## How the collection episodes ended",
        "",
        "Every demonstrator drives its episodes until a collision, leaving the road or "
        "the end of the track; its samples are drawn from the steps it drove.",
        "",
        _md_table(headers, rows),
        "",
    ]


def inits_section(results) -> list[str]:
    """The report's table of the spread over initialisations of each network policy:
    its max collision ratio over the car counts and its mean lane deviation, as mean ±
    sd over the members, the worst member, the first (the one scored elsewhere in the
    report) and the members' ensemble (mean output)."""
    rows = []
    for kind, per_policy in results["scores"].items():
        for name, per_track in per_policy.items():
            for track, v in per_track.items():
                m = v.get("members") if isinstance(v, dict) else None  # (not the timings)
                if not m:
                    continue
                cr = np.max(np.asarray(m["collision_ratio"]), axis=1)
                ld = np.mean(np.asarray(m["lane_deviation"]), axis=1)
                ens = v["ensemble"]
                rows.append(
                    [kind, name, track, len(cr), f"{cr.mean():.2f} ± {cr.std():.2f}",
                     f"{cr.max():.2f}", f"{cr[0]:.2f}", f"{max(ens['collision_ratio']):.2f}",
                     f"{ld.mean():.2f} ± {ld.std():.2f}",
                     f"{np.mean(ens['lane_deviation']):.2f}"]
                )  # fmt: skip
    if not rows:
        return []
    headers = ["features", "policy", "track", "K", "max collision ratio", "worst", "first"]
    headers += ["ensemble", "lane deviation (m)", "ensemble lane dev."]
    return [
        "## Spread over initialisations",
        "",
        "Every network policy trained K times on the same data (one vmapped call); max "
        "collision ratio over the car counts and mean lane deviation, mean ± sd over the "
        "K members, the worst member, the first member (the scores in the other tables) "
        "and the ensemble of all K (their mean output):",
        "",
        _md_table(headers, rows),
        "",
    ]


def render_report(results) -> str:
    cfg = results["config"]
    lines = [
        f"# levjax reproduction of the paper's §IV — scale `{cfg['scale']}`",
        "",
        f"Seed {cfg['seed']}; {max(cfg['gp_partitions'], cfg['dnn_partitions'])} "
        f"partitions of {sum(c for _, c in cfg['mix'])} demonstrators x "
        f"{cfg['per_demonstrator']} samples ({', '.join(f'{c} {m}' for m, c in cfg['mix'])}); "
        f"GP-family on {cfg['gp_partitions']} partitions, DNN/BC on {cfg['dnn_partitions']}; "
        f"{cfg['epochs']} epochs; {cfg['runs']} runs per car count.",
        "",
    ]
    if cfg["scale"] != "paper":
        lines += [
            f"**This is the reduced `{cfg['scale']}` scale, not the paper's setting.**",
            "",
        ]
    lines += collection_section(results)
    lines += inits_section(results)
    lines += ["## Leverages per true mode", ""]
    rows = []
    for kind, lev in results["leverage"].items():
        for mode, st in lev["per_mode"].items():
            rows.append(
                [kind, mode, st["count"], f"{st['mean']:.2f}", f"{st['std']:.2f}",
                 f"{st['min']:.2f}", f"{st['max']:.2f}"]
            )  # fmt: skip
    lines += [_md_table(["features", "mode", "n", "mean γ", "std", "min", "max"], rows), ""]
    rows = [
        [k, f"{v['mode_recovered']:.2f}", f"{v['good_vs_bad']:.2f}"]
        for k, v in results["leverage"].items()
    ]
    lines += [
        _md_table(["features", "modes recovered (thresholds 0.25 / 0.75)", "safe vs not"], rows),
        "",
    ]
    rows = []
    for kind, lev in results["leverage"].items():
        il = lev.get("ileed")
        if il is None:
            continue
        for mode, v in il["per_mode"].items():
            rows.append([kind, mode, f"{v['leverage']:.2f}", f"{v['expertise']:.2f}"])
        rows.append(
            [kind, "AUC safe vs not", f"{il['auc_leverage']:.2f}", f"{il['auc_expertise']:.2f}"]
        )
    if rows:
        lines += [
            "Leverages against ILEED's expertise (mean over each true mode, on the DNN "
            "partitions; AUC: how well each score ranks safe demonstrators above the others):",
            "",
            _md_table(["features", "mode", "mean leverage", "mean ILEED expertise"], rows),
            "",
        ]
    rows = []
    for kind, lev in results["leverage"].items():
        rule = lev.get("rule", {})
        p = lev.get("leverage_params", lev["params"])
        choice = "-"
        if rule.get("scores"):
            i, j = rule["best"]
            choice = (
                f"lengthscales x {rule['lengthscale_scales'][i]:g}, "
                f"noise x {rule['noise_scales'][j]:g}"
            )
        ls = " ".join(f"{v:.2f}" for v in np.atleast_1d(p["lengthscale"]))
        rows.append([kind, rule.get("name", "-"), choice, ls, f"{p['noise']:.4f}"])
    lines += [
        "Hyperparameters of the leverage ascent (standardised inputs, centred outputs; "
        "the rule's multipliers apply to the LML fit at γ = 1):",
        "",
        _md_table(["features", "rule", "rule's choice", "lengthscales", "noise"], rows),
        "",
    ]
    counts = " ".join(str(c) for c in cfg["car_counts"])
    lines += [
        "## Collision ratio and lane deviation",
        "",
        f"Values per number of cars ({counts}).",
        "",
        _md_table(
            ["features", "track", "policy", "collision ratio", "lane deviation (m)"],
            summary_rows(results),
        ),
        "",
        "## Timings (s)",
        "",
    ]
    rows = []
    for kind, per_policy in results["scores"].items():
        t = results["timings"][kind]
        rows.append([kind, "collect", f"{t['collect_s']:.1f}"])
        rows.append([kind, "leverages", f"{t['leverage_s']:.1f}"])
        for name, sc in per_policy.items():
            rows.append(
                [kind, f"{LABELS[name]} train / eval", f"{sc['train_s']:.1f} / {sc['eval_s']:.1f}"]
            )
    lines += [_md_table(["features", "stage", "seconds"], rows), ""]
    lines += [f"Total: {results['timings']['total_s']:.1f} s (cached stages count 0).", ""]
    return "\n".join(lines)


# -- the studies (levjax.experiment.studies): sweeps and learning curves --


def curves(study: dict, features: str, policy: str | None, metric: str):
    """``(shares, values)`` of ``metric`` along one study of a :func:`run_sweep` dict: for every
    share the list of the seeds' values. ``"max_collision"`` and ``"mean_collision"`` are
    learner ``policy``'s on its worst track, ``"lane_deviation"`` its mean over tracks;
    ``"auc"`` and ``"safe_crashed"`` the cell's own (``policy`` unused)."""
    n = len(study["counts"])
    per: list[list] = [[] for _ in range(n)]
    for cell in study["cells"]:
        f = cell["features"].get(features)
        if f is None:
            continue
        if metric in ("auc", "safe_crashed"):
            v = f[metric]
        else:
            t = f["scores"][policy]
            vals = [t[k][metric] for k in TRACKS]
            v = float(np.mean(vals) if metric == "lane_deviation" else np.max(vals))
        per[cell["index"]].append(np.nan if v is None else v)
    return study["shares"], per


def breakdown_points(result: dict) -> dict:
    """Per study, feature set and learner: the smallest share at which the seed mean of
    the worst track's max collision ratio exceeds ``result["breakdown"]`` (``None``: not
    within the study's shares), with the same point of every seed alone (``None`` for
    the seeds when some cell lacks a seed)."""
    thr = result["breakdown"]
    out: dict = {}
    for name, st in result["studies"].items():
        feats = sorted({f for c in st["cells"] for f in c["features"]})
        for f in feats:
            for p in st["cells"][0]["features"][f]["scores"]:
                shares, per = curves(st, f, p, "max_collision")
                mean = [np.mean(v) if v else np.nan for v in per]
                n = len(per[0]) if per else 0
                seeds = None
                if all(len(v) == n for v in per):
                    seeds = [_first_above(shares, [v[k] for v in per], thr) for k in range(n)]
                out.setdefault(name, {}).setdefault(f, {})[p] = {
                    "mean": _first_above(shares, mean, thr),
                    "seeds": seeds,
                }
    return out


def _first_above(shares, values, threshold):
    return next((s for s, v in zip(shares, values, strict=True) if v > threshold), None)


def _share(v) -> str:
    return "none" if v is None else f"{v:.2f}"


def spread_text(values) -> str:
    """``"mean [min–max]"`` of the finite ``values`` (one value: itself; none: ``—``).

    Examples:
        >>> from levjax.experiment.report import spread_text
        >>> spread_text([0.1, 0.3, float("nan")]), spread_text([0.5]), spread_text([])
        ('0.20 [0.10–0.30]', '0.50', '—')
    """
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return "—"
    if v.size == 1:
        return f"{v[0]:.2f}"
    return f"{v.mean():.2f} [{v.min():.2f}–{v.max():.2f}]"


def render_sweep(result: dict) -> str:
    """The markdown tables of a :func:`run_sweep` dict."""
    cfg = result["config"]
    lines = [
        f"# Contamination sweep — scale `{cfg['scale']}`, seeds {result['seeds']}",
        "",
        f"{len(result['seeds'])} seeds per mix; each cell: mean over seeds [min–max]. "
        "Max collision ratio: the worst of the car counts "
        f"{tuple(cfg['car_counts'])} and of both tracks; lane deviation: the mean over car "
        "counts and tracks (m). Breakdown point: the smallest share at which the seed mean "
        f"of the max collision ratio exceeds {result['breakdown']}.",
        "",
    ]
    for name, st in result["studies"].items():
        fixed = ", ".join(f"{k} {v}" for k, v in st["fixed"].items())
        lines += [
            f"## Study `{name}`: {st['mode']} count {st['counts']} of {st['total']}"
            + (f" ({fixed} fixed)" if fixed else ""),
            "",
        ]
        secs = [c["seconds"] for c in st["cells"] if c["cache_hits"] == 0]
        if secs:
            lines += [
                f"Seconds per cell computed in this run (one mix and seed, every feature set "
                f"and learner; in run order, the first compiles): first {secs[0]:.0f}"
                + (f", the others median {np.median(secs[1:]):.0f}" if len(secs) > 1 else "")
                + ".",
                "",
            ]
        header = "| features | learner | " + " | ".join(f"{s:.2f}" for s in st["shares"])
        rule = "|---|---|" + "---|" * len(st["shares"])
        feats = sorted({f for c in st["cells"] for f in c["features"]})
        for metric, title in (
            ("max_collision", "Max collision ratio"),
            ("mean_collision", "Mean collision ratio (over car counts; worst track)"),
            ("lane_deviation", "Lane deviation (m)"),
        ):
            lines += [f"### {title} against the {st['mode']} share", "", header + " |", rule]
            for f in feats:
                for p in st["cells"][0]["features"][f]["scores"]:
                    _, per = curves(st, f, p, metric)
                    row = " | ".join(spread_text(v) for v in per)
                    lines.append(f"| {f} | {LABELS.get(p, p)} | {row} |")
            lines.append("")
        lines += ["### Leverages", "", header.replace("learner", "statistic") + " |", rule]
        for f in feats:
            for metric, label in (
                ("auc", "leverage AUC, safe vs the rest"),
                ("safe_crashed", "safe collection episodes crashed"),
            ):
                _, per = curves(st, f, None, metric)
                lines.append(f"| {f} | {label} | " + " | ".join(spread_text(v) for v in per) + " |")
        lines += ["", "### Breakdown points (share; per seed in brackets)", ""]
        lines += [breakdown_table(result, studies=(name,)), ""]
    return "\n".join(lines)


def breakdown_table(result: dict, studies=None) -> str:
    """One markdown table of a :func:`run_sweep` dict's breakdown points: a row per
    learner, a column per study (``studies``: default all) and feature set; each cell the
    share at the seed mean and, in brackets, every seed's own."""
    names = list(result["studies"]) if studies is None else list(studies)
    cols = []
    for name in names:
        st = result["studies"][name]
        feats = sorted({f for c in st["cells"] for f in c["features"]})
        cols += [(name, f) for f in feats]
    one = len(names) == 1
    heads = [
        _FEATURE_NAMES.get(f, f) if one else f"{n} {_FEATURE_NAMES.get(f, f)}" for n, f in cols
    ]
    lines = ["| learner | " + " | ".join(heads) + " |", "|---|" + "---|" * len(cols)]
    first = result["studies"][names[0]]["cells"][0]["features"]
    for p in first[next(iter(first))]["scores"]:
        cells = []
        for name, f in cols:
            b = result["breakdown_points"][name][f][p]
            top = max(result["studies"][name]["shares"])
            text = f"none ≤ {top:.2f}" if b["mean"] is None else _share(b["mean"])
            if b["seeds"] is not None and len(b["seeds"]) > 1:
                text += f" [{', '.join(map(_share, b['seeds']))}]"
            cells.append(text)
        lines.append(f"| {LABELS.get(p, p)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def curve_values(result: dict, features: str, policy: str, metric: str):
    """``(sizes, values)`` of a :func:`run_curve` dict: for every size the list of the
    seeds' ``metric`` of ``policy`` (``"max_collision"`` / ``"mean_collision"``: the worst
    track's; ``"lane_deviation"``: the mean over tracks); empty where it was not trained."""
    sizes = result["sizes"]
    per: list[list] = [[] for _ in sizes]
    for row in result["runs"]:
        sc = row["scores"].get(policy)
        if row["features"] != features or sc is None:
            continue
        vals = [sc[t][metric] for t in TRACKS]
        v = float(np.mean(vals) if metric == "lane_deviation" else np.max(vals))
        per[sizes.index(row["size"])].append(v)
    return sizes, per


def curve_table(result: dict, metric: str = "max_collision") -> str:
    """One markdown table of a :func:`run_curve` dict: ``metric`` (see
    :func:`curve_values`) of every feature set and learner against the size, each cell
    the mean over seeds [min–max]."""
    sizes = result["sizes"]
    feats = list(dict.fromkeys(r["features"] for r in result["runs"]))
    lines = [
        "| features | learner | " + " | ".join(f"{n:,}" for n in sizes) + " |",
        "|---|---|" + "---|" * len(sizes),
    ]
    for f in feats:
        for p in result["config"]["policies"]:
            _, per = curve_values(result, f, p, metric)
            cells = " | ".join(map(spread_text, per))
            lines.append(f"| {_FEATURE_NAMES.get(f, f)} | {LABELS.get(p, p)} | {cells} |")
    return "\n".join(lines)


def render_curve(result: dict) -> str:
    """The markdown tables of a :func:`run_curve` dict."""
    cfg = result["config"]
    sizes = result["sizes"]
    lines = [
        f"# Learning curve — scale `{cfg['scale']}`, seeds {result['seeds']}",
        "",
        f"Mix {dict(cfg['mix'])} per partition of {result['partition_points']} "
        "demonstrations; the training set of size n is the first n / "
        f"{result['partition_points']} partitions (nested), with the leverages every "
        "partition got on its own. Each cell: mean over seeds [min–max]. Max collision "
        f"ratio: the worst of the car counts {tuple(cfg['car_counts'])} and of both "
        "tracks; lane deviation: the mean over car counts and tracks (m). The exact "
        f"leveraged GP stops at {result['exact_gp_max_points']:,} points (—).",
        "",
    ]
    for metric, title in (
        ("max_collision", "Max collision ratio"),
        ("mean_collision", "Mean collision ratio (over car counts; worst track)"),
        ("lane_deviation", "Lane deviation (m)"),
    ):
        lines += [f"## {title} against the training-set size", "", curve_table(result, metric), ""]
    header = "| features | learner | " + " | ".join(f"{n:,}" for n in sizes) + " |"
    rule = "|---|---|" + "---|" * len(sizes)
    lines += ["## Seconds to train (median over seeds and feature sets)", "", header, rule]
    for p in cfg["policies"]:
        row = []
        for n in sizes:
            t = [
                r["seconds"][p]["train"]
                for r in result["runs"]
                if r["size"] == n and p in r["seconds"]
            ]
            row.append(f"{np.median(t):.1f}" if t else "—")
        lines.append(f"| all | {LABELS.get(p, p)} | " + " | ".join(row) + " |")
    lines.append("")
    return "\n".join(lines)


def headline_tables(runs: dict) -> str:
    """The headline tables of several seeds' pipeline results (``{seed: results}``), each
    cell the mean over seeds [min–max]: the leverage per true mode and its AUC (safe vs
    the rest); every policy's max collision ratio over the car counts per feature set
    and track and its lane deviation (mean over car counts and tracks); and, for the
    network policies trained K times, the mean and the worst of the K members' max
    collision ratio (worst track) and their ensemble's. The README's result tables are
    this function's output for the committed runs."""
    res = list(runs.values())
    feats = list(res[0]["scores"])
    modes = list(res[0]["leverage"][feats[0]]["per_mode"])
    rows = []
    for f in feats:
        levs = [r["leverage"][f] for r in res]
        cells = [spread_text([lv["per_mode"][m]["mean"] for lv in levs]) for m in modes]
        aucs = [
            auc(np.ravel(lv["gamma"]), np.ravel(lv["mode"]) == 0)  # mode 0: safe
            for lv in levs
        ]
        rows.append([_FEATURE_NAMES.get(f, f), *cells, spread_text(aucs)])
    lines = [
        f"Seeds {list(runs)}; each cell: mean over seeds [min–max].",
        "",
        "Leverage (mean over the demonstrators of each true mode; no labels used) and its "
        "AUC, safe against the rest:",
        "",
        _md_table(["features", *modes, "AUC safe vs rest"], rows),
        "",
    ]
    counts = "/".join(str(c) for c in res[0]["config"]["car_counts"])
    headers = ["policy"]
    for f in feats:
        headers += [f"{_FEATURE_NAMES.get(f, f)} {t}" for t in TRACKS]
    headers += [f"{_FEATURE_NAMES.get(f, f)} lane dev. (m)" for f in feats]
    rows = []
    for name in res[0]["scores"][feats[0]]:
        row = [LABELS.get(name, name)]
        for f in feats:
            row += [
                spread_text([max(r["scores"][f][name][t]["collision_ratio"]) for r in res])
                for t in TRACKS
            ]
        for f in feats:
            row.append(
                spread_text(
                    [
                        np.mean([r["scores"][f][name][t]["lane_deviation"] for t in TRACKS])
                        for r in res
                    ]
                )
            )
        rows.append(row)
    lines += [
        f"Max collision ratio over {counts} cars, and the lane deviation:",
        "",
        _md_table(headers, rows),
        "",
    ]
    rows = []
    for f in feats:
        for name, sc in res[0]["scores"][f].items():
            if "members" not in sc[TRACKS[0]]:
                continue
            members: list = []
            for r in res:
                v = r["scores"][f][name]
                m = np.max([np.max(v[t]["members"]["collision_ratio"], axis=1) for t in TRACKS], 0)
                ens = max(max(v[t]["ensemble"]["collision_ratio"]) for t in TRACKS)
                members.append((m.mean(), m.max(), ens, len(m)))
            per = np.asarray(members)
            rows.append(
                [LABELS.get(name, name), _FEATURE_NAMES.get(f, f), int(per[0, 3]),
                 spread_text(per[:, 0]), spread_text(per[:, 1]), spread_text(per[:, 2])]
            )  # fmt: skip
    if rows:
        lines += [
            "Network policies over their K initialisations (same data; max collision "
            "ratio, worst track): the members' mean, the worst member, and their ensemble "
            "(mean output) as one policy:",
            "",
            _md_table(["policy", "features", "K", "mean of K", "worst of K", "ensemble"], rows),
            "",
        ]
    return "\n".join(lines)
