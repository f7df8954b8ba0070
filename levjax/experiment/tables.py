"""The tables of the studies (:mod:`~levjax.experiment.studies`: contamination sweeps,
learning curves) and of README's headline results — all read only result dicts."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from levjax.experiment.names import LABELS, TRACKS
from levjax.experiment.report import auc, feature_label, md_table, spread_text

__all__ = [
    "breakdown_points",
    "breakdown_table",
    "cost_tables",
    "curve_table",
    "curve_values",
    "curves",
    "headline_tables",
    "kernel_table",
    "render_curve",
    "render_sweep",
]


def curves(
    study: dict, features: str, policy: str | None, metric: str
) -> tuple[list, list[list[float]]]:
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


def breakdown_table(result: dict, studies: Sequence[str] | None = None) -> str:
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
    heads = [feature_label(f) if one else f"{n} {feature_label(f)}" for n, f in cols]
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


def curve_values(result: dict, features: str, policy: str, metric: str) -> tuple[list, list]:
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
            lines.append(f"| {feature_label(f)} | {LABELS.get(p, p)} | {cells} |")
    return "\n".join(lines)


def render_curve(result: dict) -> str:
    """The markdown tables of a :func:`run_curve` dict."""
    cfg = result["config"]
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
    lines.append(cost_tables(result))
    return "\n".join(lines)


def cost_tables(result: dict) -> str:
    """The markdown tables of what every policy of a :func:`run_curve` dict costs against
    the size (medians over seeds and feature sets): seconds to train, microseconds per
    action for one state, milliseconds per batch of 8,192 and the policy's megabytes
    (the last three absent from curves measured before costs were)."""
    cfg, sizes = result["config"], result["sizes"]
    lines: list[str] = []
    header = "| features | learner | " + " | ".join(f"{n:,}" for n in sizes) + " |"
    rule = "|---|---|" + "---|" * len(sizes)
    costs = (
        ("Seconds to train", "seconds", "train", 1.0, ".1f"),
        ("Microseconds per action, one state", "costs", "predict_one_s", 1e6, ".0f"),
        ("Milliseconds per batch of 8,192 states", "costs", "predict_batch_s", 1e3, ".1f"),
        ("Policy size (MB of arrays)", "costs", "bytes", 1e-6, ".2f"),
    )
    for title, record, field, unit, fmt in costs:
        if not any(record in r for r in result["runs"]):
            continue  # a curve cached before its costs were measured
        lines += [f"## {title} (median over seeds and feature sets)", "", header, rule]
        for p in cfg["policies"]:
            row = []
            for n in sizes:
                t = [
                    r[record][p][field]
                    for r in result["runs"]
                    if r["size"] == n and p in r.get(record, {})
                ]
                row.append(f"{np.median(t) * unit:{fmt}}" if t else "—")
            lines.append(f"| all | {LABELS.get(p, p)} | " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


def _only(per_policy: dict) -> dict:
    """The one entry of ``per_policy`` (a ``ValueError`` for more or none)."""
    if len(per_policy) != 1:
        raise ValueError(f"expected the scores of one policy, got {sorted(per_policy)}")
    return next(iter(per_policy.values()))


def kernel_table(study: dict) -> str:
    """The kernel study's table (examples/kernel_study.py): per base-kernel variant and
    feature set, over seeds (mean [min–max]), the leverage AUC (safe against the rest),
    the aggressive demonstrators' mean leverage, the leveraged GP's max collision ratio
    (worst car count and track), its lane deviation (mean over car counts and tracks)
    and the leverage stage's seconds."""
    rows = []
    for name, per_seed in study["variants"].items():
        runs = list(per_seed.values())
        for f in runs[0]["leverage"]:
            levs = [r["leverage"][f] for r in runs]
            aucs = [auc(np.ravel(lv["gamma"]), np.ravel(lv["mode"]) == 0) for lv in levs]
            agg = [float(np.mean(np.ravel(lv["gamma"])[np.ravel(lv["mode"]) == 2])) for lv in levs]
            # the study's one policy (each variant of it trains only that one)
            sc = [_only(r["scores"][f]) for r in runs]
            cr = [max(max(s[t]["collision_ratio"]) for t in TRACKS) for s in sc]
            lane = [float(np.mean([s[t]["lane_deviation"] for t in TRACKS])) for s in sc]
            secs = [r["timings"][f]["leverage_s"] for r in runs]
            rows.append(
                [
                    study["labels"][name],
                    feature_label(f),
                    spread_text(aucs),
                    spread_text(agg),
                    spread_text(cr),
                    spread_text(lane),
                    spread_text(np.round(secs)),
                ]
            )
    head = [
        "base kernel",
        "features",
        "leverage AUC, safe vs rest",
        "aggressive: mean leverage",
        "leveraged GP: max collision ratio",
        "lane deviation (m)",
        "leverage stage (s)",
    ]
    return f"Seeds {study['seeds']}; each cell: mean over seeds [min–max].\n\n" + md_table(
        head, rows
    )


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
        rows.append([feature_label(f), *cells, spread_text(aucs)])
    lines = [
        f"Seeds {list(runs)}; each cell: mean over seeds [min–max].",
        "",
        "Leverage (mean over the demonstrators of each true mode; no labels used) and its "
        "AUC, safe against the rest:",
        "",
        md_table(["features", *modes, "AUC safe vs rest"], rows),
        "",
    ]
    counts = "/".join(str(c) for c in res[0]["config"]["car_counts"])
    headers = ["policy"]
    for f in feats:
        headers += [f"{feature_label(f)} {t}" for t in TRACKS]
    headers += [f"{feature_label(f)} lane dev. (m)" for f in feats]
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
        md_table(headers, rows),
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
                [LABELS.get(name, name), feature_label(f), str(int(per[0, 3])),
                 spread_text(per[:, 0]), spread_text(per[:, 1]), spread_text(per[:, 2])]
            )  # fmt: skip
    if rows:
        lines += [
            "Network policies over their K initialisations (same data; max collision "
            "ratio, worst track): the members' mean, the worst member, and their ensemble "
            "(mean output) as one policy:",
            "",
            md_table(["policy", "features", "K", "mean of K", "worst of K", "ensemble"], rows),
            "",
        ]
    return "\n".join(lines)
