"""The result tables of README.md and the docs, generated from the committed results.

Each table sits between ``<!-- table: NAME -->`` and ``<!-- end table -->`` in one of
:data:`FILES`; this script rewrites every such block from the files named in
:data:`TABLES` (``make tables``), and ``--check`` only reports blocks that differ (the
test suite checks every file, so a typed number or a stale table fails CI).

    python examples/results/tables.py [--root REPO] [--check]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from levjax.experiment import report, tables

HERE = Path(__file__).resolve().parent


def _load(path: str) -> dict:
    return json.loads((HERE / path).read_text())


def _runs(paths: dict) -> dict:
    return {seed: _load(p) for seed, p in paths.items()}


def _demo() -> str:
    return tables.headline_tables(
        _runs(
            {
                0: "demo/results.json",
                1: "demo-seeds/seed-1/results.json",
                2: "demo-seeds/seed-2/results.json",
            }
        )
    )


def _paper() -> str:
    return tables.headline_tables(_runs({s: f"paper/seed-{s}/results.json" for s in (0, 1, 2)}))


def _paper_policies() -> str:
    """The paper-scale scores alone (the README's one table): the block of
    :func:`_paper` from its collision table to the blank line after it."""
    text = _paper()
    start = text.index("Max collision ratio")
    end = text.find("\n\n", text.index("\n|", start))
    return text[start : end if end >= 0 else len(text)]


def _sweep(folder: str = "sweep-demo") -> str:
    return tables.breakdown_table(_load(f"{folder}/sweep.json"))


def _curve(path: str = "curve/curve.json", costs: bool = False) -> str:
    """A learning curve's collision and lane tables, and with ``costs`` what each policy
    costs (the cost study: examples/results/cost/)."""
    result = _load(path)
    parts = [
        "Max collision ratio (worst car count and track):",
        tables.curve_table(result, "max_collision"),
        "Lane deviation (m, mean over car counts and tracks):",
        tables.curve_table(result, "lane_deviation"),
    ]
    if costs:
        parts.append(tables.cost_tables(result).replace("## ", "").strip())
    return "\n\n".join(parts)


def _lunar() -> str:
    """Solved ratio of every learner at each bad share (examples/lunar_lander.py)."""
    result = _load("lunar/lunar.json")
    cells = result["cells"]
    shares = sorted({c["bad_share"] for c in cells})
    names = list(cells[0]["scores"])
    labels = result["labels"]  # written by examples/lunar_lander.py
    head = " | ".join(f"solved, {s:.0%} bad" for s in shares)
    lines = [f"| learner | {head} |", "|---|" + "---|" * len(shares)]
    rows = [("leverage AUC, good vs the rest", lambda c: c["auc_good_vs_rest"])]
    rows += [(labels[n], lambda c, n=n: c["scores"][n]["solved"]) for n in names]
    for label, get in rows:
        per = [[get(c) for c in cells if c["bad_share"] == s] for s in shares]
        lines.append(f"| {label} | " + " | ".join(report.spread_text(v) for v in per) + " |")
    return f"Seeds {result['seeds']}, {result['episodes']} held-out episodes each:\n\n" + "\n".join(
        lines
    )


def _diagnosis() -> str:
    """Failing vs safe states of the networks at paper scale (examples/diagnose_networks.py)."""
    result = _load("diagnosis/diagnosis.json")
    names = {"leveraged_dnn": "eq. 10", "dwbc_oracle": "DWBC oracle"}

    def cell(stat, digits=2):
        if stat is None:
            return "—"
        return f"{stat['median']:.{digits}f} [{stat['p10']:.{digits}f}–{stat['p90']:.{digits}f}]"

    head = (
        "| seed | learner | track | max CR (GP) | failing states | distance, failing | "
        "distance, safe | leverage of the 10 nearest, failing | aggressive share of the 10 "
        "nearest, failing | departure from the GP, failing (rad) | departure from a safe "
        "driver, failing (rad) | GP's action length, failing |"
    )
    lines = [head, "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    front = []
    for seed, per_features in result["seeds"].items():
        gp = per_features["front_back"]["learners"]["leveraged_gp"]["tracks"]
        for name, label in names.items():
            for track, rec in per_features["front_back"]["learners"][name]["tracks"].items():
                fail, safe = rec["states"]["failing"], rec["states"]["safe"]
                n = 0 if fail["distance"] is None else fail["distance"]["n"]
                cr = f"{max(rec['collision_ratio']):.2f} ({max(gp[track]['collision_ratio']):.2f})"
                cells = [cell(fail[k]) for k in ("distance",)] + [cell(safe["distance"])]
                cells += [cell(fail[k]) for k in ("near_gamma", "near_aggressive")]
                cells += [cell(fail[k]) for k in ("departure_gp", "departure_safe", "gp_norm")]
                lines.append(
                    f"| {seed} | {label} | {track} | {cr} | {n} | " + " | ".join(cells) + " |"
                )
            for rec in per_features["front"]["learners"][name]["tracks"].values():
                front.append(max(rec["collision_ratio"]))
    text = (
        f"4-d (`front`), every network, seed and track: max collision ratio at most "
        f"{max(front):.2f}. 7-d (`front_back`), medians [10th–90th percentile]; distances in "
        "data spacings:\n\n" + "\n".join(lines)
    )
    return text + "\n\n" + _diagnosis_control(result)


def _diagnosis_control(result) -> str:
    """The leverages the two training sets carry, and the control's scores."""
    lines = [
        "7-d, per seed: aggressive demonstrators given a leverage >= 0.5, in the GP's "
        "partitions and in the networks' other partitions; and the max collision ratio "
        "(straight / curved) of eq. 10's network and the random-feature leveraged GP, each "
        "trained by the pipeline's recipe on either training set:",
        "",
        "| seed | aggressive at γ ≥ 0.5, GP's partitions | the other partitions | "
        "eq. 10, GP's partitions | eq. 10, all partitions | random-feature GP, GP's "
        "partitions | random-feature GP, all partitions |",
        "|---|---|---|---|---|---|---|",
    ]
    for seed, per_features in result["seeds"].items():
        rec = per_features["front_back"]
        lev = rec["leverage"]
        P = lev["gp_partitions"]
        agg = lev["per_partition"]["aggressive"]
        high = [sum(v >= 0.5 for v in part) for part in agg]
        total = [len(part) for part in agg]
        cells = [f"{sum(high[:P])} of {sum(total[:P])}", f"{sum(high[P:])} of {sum(total[P:])}"]
        ctl = rec.get("control")
        if ctl is None:
            cells += ["—"] * 4
        else:
            small, full = sorted(ctl, key=int)
            for name in ("leveraged_dnn", "leveraged_gp_rf"):
                for parts in (small, full):
                    tr = ctl[parts][name]
                    cells.append(" / ".join(f"{max(tr[t]):.2f}" for t in ("straight", "curved")))
        lines.append(f"| {seed} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _inits() -> str:
    """K initialisations of each network learner on the diagnosis runs' data
    (examples/network_inits.py)."""
    names = {
        "eq10": "eq. 10",
        "weighted": "weighted BC",
        "distilled": "taught by the GP",
        "distilled-r1": "taught by the GP, cloud radius 1",
        "distilled-gp": "taught by the run's leveraged GP",
        "distilled_ensemble-m5": "ensembles of 5 taught by the GP",
        "ensemble-m5": "ensembles of 5 eq. 10 networks",
    }
    lines = [
        "| features | seed | learner | max CR of each initialisation (straight / curved) | "
        "worst of K | ensemble | lane deviation (m), mean of K | leveraged GP: max CR, lane "
        "deviation |",
        "|---|---|---|---|---|---|---|---|",
    ]
    # a learner's row with the most initialisations (a run extended by --start holds
    # the earlier run's initialisations too)
    found: dict = {}
    for path in (HERE / "diagnosis" / "inits").glob("k*-s*-*.json"):
        seed, features = path.stem.split("-", 2)[1:]
        for name, row in json.loads(path.read_text()).items():
            K = len(row["straight"]["member_max"])
            at = (features, int(seed[1:]), list(names).index(name))
            if at not in found or found[at][0] < K:
                found[at] = (K, seed, name, row)
    for (features, _, _), (_, seed, name, row) in sorted(found.items()):
        st, cu = row["straight"], row["curved"]
        each = ", ".join(
            f"{a:.2f}/{b:.2f}" for a, b in zip(st["member_max"], cu["member_max"], strict=True)
        )
        both = (st["ensemble"], cu["ensemble"])
        lines.append(
            f"| {features} | {seed[1:]} | {names[name]} | {each} | "
            f"{max(st['worst'], cu['worst']):.2f} | "
            f"{'—' if None in both else f'{max(both):.2f}'} | "
            f"{st['lane']:.3f} / {cu['lane']:.3f} | "
            f"{max(st['gp_max'], cu['gp_max']):.2f}, "
            f"{st['gp_lane']:.3f} / {cu['gp_lane']:.3f} |"
        )
    return "\n".join(lines)


#: table name -> the function that renders it from the committed files
def _sweep_diagnosis() -> str:
    """levjax's default, its teacher and the GPs on the 7-d cells looked at by
    examples/sweep_diagnosis.py (the paper sweep's and the paper runs')."""
    cells = list(_load("sweep-diagnosis/sweep-paper/sweep-diagnosis.json")["cells"])
    for s in (0, 1, 2):
        cells += _load(f"sweep-diagnosis/paper-seed-{s}/sweep-diagnosis.json")["cells"]
    names = {
        "leveraged_gp": "Leveraged GP (the pipeline's: first 2 partitions)",
        "rf_gp_all_partitions": "Random-feature leveraged GP, all 10 partitions",
        "teacher": "The default's teacher alone",
        "leveraged_dnn_distilled_ensemble": "levjax's default (taught ensemble of 5)",
        "taught_by_rf_gp": "The default taught by the random-feature GP instead",
    }
    head = [
        f"{c['mix']['aggressive'] / sum(c['mix'].values()):.0%} aggr., "
        + ("sweep" if c["study"] else "paper run")
        + f" seed {c['seed']}"
        for c in cells
    ]
    rows = ["| 7-d, max collision (straight / curved) | " + " | ".join(head) + " |"]
    rows.append("|---" * (len(cells) + 1) + "|")
    feats = [c["features"]["front_back"] for c in cells]
    for key, label in names.items():
        vals = [
            " / ".join(f"{v['max_collision']:.2f}" for v in f["learners"][key].values())
            for f in feats
        ]
        rows.append(f"| {label} | " + " | ".join(vals) + " |")
    for key, label in (("gp_partitions", "the GP's 2 partitions"), ("all", "all 10")):
        vals = [f"{f['leverage_auc'][key]:.2f}" for f in feats]
        rows.append(f"| leverage AUC, {label} | " + " | ".join(vals) + " |")
    for key, label in (("teacher", "the teacher's own fit"), ("pipeline", "the leverage stage's")):
        vals = [f"{f['hyperparameters'][key]['noise']:.3f}" for f in feats]
        rows.append(f"| noise σ_w, {label} | " + " | ".join(vals) + " |")
    return "\n".join(rows) + "\n"


def _kernels() -> str:
    """The base kernel at paper scale (examples/kernel_study.py)."""
    return tables.kernel_table(_load("kernels/kernels.json"))


TABLES = {
    "demo": _demo,
    "paper": _paper,
    "paper-policies": _paper_policies,
    "sweep-demo": _sweep,
    "sweep-paper": lambda: _sweep("sweep-paper"),
    "curve": _curve,
    "cost": lambda: _curve("cost/curve.json", costs=True),
    "cost-4d": lambda: _curve("cost-4d/curve.json"),
    "lunar": _lunar,
    "diagnosis": _diagnosis,
    "inits": _inits,
    "kernels": _kernels,
    "sweep-diagnosis": _sweep_diagnosis,
}

_BLOCK = re.compile(r"(<!-- table: ([\w-]+) -->\n)(.*?)(<!-- end table -->)", re.S)


def update(text: str) -> tuple[str, list[str]]:
    """``text`` with every table block regenerated, and the names of those that changed."""
    changed = []

    def fill(m):
        name = m.group(2)
        if name not in TABLES:
            raise ValueError(f"README names an unknown table {name!r}; known: {sorted(TABLES)}")
        body = TABLES[name]().rstrip() + "\n"
        if body != m.group(3):
            changed.append(name)
        return m.group(1) + body + m.group(4)

    return _BLOCK.sub(fill, text), changed


#: the files whose table blocks this script keeps current
FILES = (
    "README.md",
    "docs/results.md",
    "docs/beyond.md",
    "docs/studies.md",
    "docs/diagnosis.md",
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(HERE.parent.parent), help="the repository")
    ap.add_argument("--check", action="store_true", help="only report stale tables")
    args = ap.parse_args(argv)
    stale = 0
    for name in FILES:
        path = Path(args.root) / name
        new, changed = update(path.read_text())
        if args.check:
            if changed:
                print(f"{path}: stale tables {changed}; run make tables", file=sys.stderr)
                stale += 1
            continue
        path.write_text(new)
        print(f"{path}: regenerated {changed or 'nothing (all current)'}")
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
