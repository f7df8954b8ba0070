"""The markdown report of a run, the summary over seeds, and the formatting every table
shares (:mod:`~levjax.experiment.tables` builds the studies' and README's tables) — all
read only result dicts."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from levjax import sim
from levjax.experiment.names import LABELS, TRACKS
from levjax.kernels import SquaredExponential
from levjax.variants import VARIANTS

if TYPE_CHECKING:
    from jax.typing import ArrayLike

    from levjax.gp import GPParams

__all__ = [
    "feature_label",
    "auc",
    "expertise_records",
    "leverage_rows",
    "md_table",
    "params_dict",
    "render_report",
    "render_seed_summary",
    "spread_text",
    "summarize_seeds",
    "summary_rows",
]


def feature_label(features: str) -> str:
    """What the tables call the feature set ``features``: its record's display name
    (``"4-d"``, ``"7-d"``), or ``features`` itself for a name no record has."""
    known = features in sim.FEATURE_SETS
    return sim.get_feature_set(features).display if known else features


def __getattr__(name: str):
    if name == "FEATURE_LABELS":  # before the feature-set records
        import warnings

        warnings.warn(
            "levjax.experiment.report.FEATURE_LABELS is deprecated: use feature_label(name) "
            "(or levjax.sim.get_feature_set(name).display)",
            DeprecationWarning,
            stacklevel=2,
        )
        return {f: feature_label(f) for f in sim.FEATURE_SETS}
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def auc(scores: ArrayLike, positive: ArrayLike) -> float:
    """Area under the ROC curve of ``scores`` for the ``positive`` labels (ties count
    half): the probability that a random positive scores above a random negative."""
    s, pos = np.ravel(scores), np.ravel(positive).astype(bool)
    a, b = s[pos], s[~pos]
    if a.size == 0 or b.size == 0:
        return float("nan")
    return float(np.mean((a[:, None] > b[None]) + 0.5 * (a[:, None] == b[None])))


def expertise_records(lev: dict) -> dict:
    """The records in a feature set's ``results["leverage"]`` entry of the policies whose
    learners rate every demonstrator themselves (``{policy: record}``)."""
    return {k: v for k, v in lev.items() if isinstance(v, dict) and "auc_expertise" in v}


def leverage_rows(leverage: dict) -> list[tuple[str, dict]]:
    """``(label, record)`` of every leverage estimate of ``results["leverage"]`` (or a
    seed summary's): one per feature set, labelled with the set its leverages were
    estimated on when borrowed (``Config.leverages_from``), then that set's own."""
    rows = []
    for kind, lev in leverage.items():
        source = lev.get("from")
        rows.append((f"{kind} (leverages from {source})" if source else kind, lev))
        if "own" in lev:
            rows.append((f"{kind} (its own leverages)", lev["own"]))
    return rows


def _spread(values) -> dict:
    a = np.asarray(values, np.float64)
    return {"mean": a.mean(0).tolist(), "min": a.min(0).tolist(), "max": a.max(0).tolist()}


def summarize_seeds(runs: dict) -> dict:
    """Mean / min / max over seeds of the per-seed results (``{seed: results}``)."""
    first = next(iter(runs.values()))
    out = {"seeds": list(runs), "config": first["config"], "leverage": {}, "scores": {}}
    for kind in first["leverage"]:
        levs = [r["leverage"][kind] for r in runs.values()]
        out["leverage"][kind] = _leverage_spread(levs)
        if all("own" in lv for lv in levs):
            out["leverage"][kind] |= {
                "from": levs[0]["from"],
                "own": _leverage_spread([lv["own"] for lv in levs]),
            }
        for name in expertise_records(levs[0]):
            if not all(name in lv for lv in levs):
                continue
            il = [lv[name] for lv in levs]
            out["leverage"][kind][name] = {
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


def _leverage_spread(levs: list) -> dict:
    """Mean / min / max over seeds of the leverage summaries ``levs``."""
    return {
        "per_mode": {
            mode: _spread([lv["per_mode"][mode]["mean"] for lv in levs])
            for mode in levs[0]["per_mode"]
        },
        "mode_recovered": _spread([lv["mode_recovered"] for lv in levs]),
        "good_vs_bad": _spread([lv["good_vs_bad"] for lv in levs]),
    }


#: The collection statistics the seed summary spreads.
_COLLECTION_STATS = ("crashed", "median_progress")


def render_seed_summary(summary: dict) -> str:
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
    for kind, lev in leverage_rows(summary["leverage"]):
        for mode, sp in lev["per_mode"].items():
            rows.append([kind, mode, cell(sp)])
        rows.append([kind, "modes recovered", cell(lev["mode_recovered"])])
        rows.append([kind, "safe vs not", cell(lev["good_vs_bad"])])
    lines += [md_table(["features", "mode", "mean γ"], rows), ""]
    rows = []
    for kind, lev in summary["leverage"].items():
        for name, il in expertise_records(lev).items():
            label = LABELS.get(name, name)
            for mode, sp in il["per_mode"].items():
                rows.append([kind, f"{label} expertise, {mode}", cell(sp)])
            rows.append([kind, "AUC safe vs not: leverage", cell(il["auc_leverage"])])
            rows.append([kind, f"AUC safe vs not: {label}", cell(il["auc_expertise"])])
    if rows:
        lines += [md_table(["features", "statistic", "value"], rows), ""]
    rows = [
        [kind, t_name, mode, cell(v["crashed"]), cell(v["median_progress"])]
        for kind, per_track in summary.get("collection", {}).items()
        for t_name, per_mode in per_track.items()
        for mode, v in per_mode.items()
    ]
    if rows:
        lines += ["## How the collection episodes ended", ""]
        headers = ["features", "track", "mode", "share crashed", "median share of the track"]
        lines += [md_table(headers, rows), ""]
    counts = " ".join(str(c) for c in cfg["car_counts"])
    lines += ["## Collision ratio and lane deviation", "", f"Per number of cars ({counts}).", ""]
    rows = summary_rows(summary, cell)
    lines += [
        md_table(["features", "track", "policy", "collision ratio", "lane deviation (m)"], rows),
        "",
    ]
    return "\n".join(lines)


def params_dict(p: GPParams) -> dict:
    """A stationary kernel's hyperparameters as JSON (``kernel``: its class, and its
    other fields, only when it is not the squared exponential)."""
    out = {
        "amplitude": float(p.amplitude),
        "lengthscale": np.asarray(p.lengthscale).tolist(),
        "noise": float(p.noise),
    }
    if not isinstance(p.kernel, SquaredExponential):
        out["kernel"] = type(p.kernel).__name__
        for name, value in p.kernel.fields().items():
            out.setdefault(name, np.asarray(value).tolist())
    return out


def _per_car_count(values) -> str:
    return " ".join(f"{v:.2f}" for v in values)


def summary_rows(results: dict, cell: Callable[[Any], str] = _per_car_count) -> list[list[str]]:
    """One row per (kind, track, policy): ``cell`` of its collision ratio and of its lane
    deviation (default: the values per car count, as a run's results hold them)."""
    return [
        [kind, t_name, LABELS[name], cell(sc[t_name]["collision_ratio"]),
         cell(sc[t_name]["lane_deviation"])]
        for kind, per_policy in results["scores"].items()
        for t_name in TRACKS
        for name, sc in per_policy.items()
    ]  # fmt: skip


def md_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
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
        md_table(headers, rows),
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
        md_table(headers, rows),
        "",
    ]


def leverage_section(results) -> list[str]:
    """The report's leverages: per true mode, the modes recovered, against the expertise
    of every learner that rates demonstrators, and the hyperparameters of the ascent."""
    lines = ["## Leverages per true mode", ""]
    rows = []
    for kind, lev in leverage_rows(results["leverage"]):
        for mode, st in lev["per_mode"].items():
            rows.append(
                [kind, mode, st["count"], f"{st['mean']:.2f}", f"{st['std']:.2f}",
                 f"{st['min']:.2f}", f"{st['max']:.2f}"]
            )  # fmt: skip
    lines += [md_table(["features", "mode", "n", "mean γ", "std", "min", "max"], rows), ""]
    rows = [
        [k, f"{v['mode_recovered']:.2f}", f"{v['good_vs_bad']:.2f}"]
        for k, v in leverage_rows(results["leverage"])
    ]
    lines += [
        md_table(["features", "modes recovered (thresholds 0.25 / 0.75)", "safe vs not"], rows),
        "",
    ]
    names = dict.fromkeys(n for lev in results["leverage"].values() for n in expertise_records(lev))
    for name in names:
        label = LABELS.get(name, name)
        rows = []
        for kind, lev in results["leverage"].items():
            il = lev.get(name)
            if il is None:
                continue
            for mode, v in il["per_mode"].items():
                rows.append([kind, mode, f"{v['leverage']:.2f}", f"{v['expertise']:.2f}"])
            rows.append(
                [kind, "AUC safe vs not", f"{il['auc_leverage']:.2f}", f"{il['auc_expertise']:.2f}"]
            )
        v = VARIANTS.get(name)
        part = "GP" if v is not None and v.training_set == "gp" else "DNN"
        lines += [
            f"Leverages against {label}'s expertise (mean over each true mode, on the {part} "
            "partitions; AUC: how well each score ranks safe demonstrators above the others):",
            "",
            md_table(["features", "mode", "mean leverage", f"mean {label} expertise"], rows),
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
        label = f"{kind} (on {lev['from']})" if lev.get("from") else kind
        rows.append([label, rule.get("name", "-"), choice, ls, f"{p['noise']:.4f}"])
    lines += [
        "Hyperparameters of the leverage ascent (standardised inputs, centred outputs; "
        "the rule's multipliers apply to the LML fit at γ = 1):",
        "",
        md_table(["features", "rule", "rule's choice", "lengthscales", "noise"], rows),
        "",
    ]
    return lines


def render_report(results: dict) -> str:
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
    lines += leverage_section(results)
    counts = " ".join(str(c) for c in cfg["car_counts"])
    lines += [
        "## Collision ratio and lane deviation",
        "",
        f"Values per number of cars ({counts}).",
        "",
        md_table(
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
    lines += [md_table(["features", "stage", "seconds"], rows), ""]
    total = f"Total: {results['timings']['total_s']:.1f} s (cached stages count 0"
    threads = results["timings"].get("workers", 1)  # older results: one at a time
    if threads > 1:
        total += f"; the feature sets ran {threads} at a time, so their rows overlap"
    lines += [total + ").", ""]
    return "\n".join(lines)


def spread_text(values: ArrayLike) -> str:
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
