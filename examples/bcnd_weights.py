"""How BCND weighs each kind of demonstrator, on a pipeline run's own training set.

BCND (:func:`levjax.expertise.train_bcnd`; Sasaki & Yamashina, ICLR 2021) learns without
demonstrator ids: every round after the first weights each demonstrated action by the
previous round's ensemble's likelihood of it. This trains it with the options the
pipeline trains it with (:func:`levjax.experiment.keys.policy_options`: hidden sizes,
epochs, learning rate, batch size, schedule) on the training set of a finished pipeline
run (``RUN/seed-S``: its demonstrations and leverages) and reports, per true mode, the
mean weight of its points in every round beside the mean leverage the pipeline gave them,
and the final ensemble's mean heading error on them (rad). Writes
``OUT/bcnd-weights.{json,md}``. Run::

    python examples/bcnd_weights.py --run examples/results/paper --seeds 0 1 2 \
        --out examples/results/paper

(~2 min per seed for the 4-d features and ~5 min for the 7-d ones on 2 cores.)
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

from levjax import data, experiment, expertise
from levjax.experiment import stages
from levjax.experiment.keys import policy_options


def by_mode(weights, gamma, gap, mode, names) -> dict:
    """Per mode name: its points' count, mean weight in each round, mean leverage and
    mean heading error (``weights`` ``(rounds, n)``; the rest ``(n,)``)."""
    weights = np.asarray(weights)
    out = {}
    for i, name in enumerate(names):
        m = np.asarray(mode) == i
        if not m.any():
            continue
        out[str(name)] = {
            "points": int(m.sum()),
            "weight": [round(float(w[m].mean()), 4) for w in weights],
            "leverage": round(float(np.asarray(gamma)[m].mean()), 4),
            "heading_error": round(float(np.asarray(gap)[m].mean()), 4),
        }
    return out


def heading_error(a, y) -> np.ndarray:
    """``|θ(a) - θ(y)|`` wrapped to ``[0, π]`` for ``(cos θ, sin θ)``-like rows."""
    d = np.arctan2(a[:, 1], a[:, 0]) - np.arctan2(y[:, 1], y[:, 0])
    return np.abs(np.angle(np.exp(1j * d)))


def run(run_dir: Path, features: str, members: int, rounds: int, key: int) -> dict:
    res = json.loads((run_dir / "results.json").read_text())
    cfg = experiment.Config.from_dict(res["config"])
    demos = data.load(run_dir / "demonstrations" / f"{features}.npz")
    lev = {"gamma": np.asarray(res["leverage"][features]["gamma"])}
    x, y, gamma = stages.training_set(demos, lev, "dnn", cfg)
    mode = np.asarray(demos.mode[: cfg.dnn_partitions]).reshape(-1)
    opts = policy_options(cfg, features, "bcnd")  # what the pipeline trains it with
    t0 = time.perf_counter()
    opts = opts | {"members": members, "rounds": rounds}
    fit = expertise.train_bcnd(jax.random.PRNGKey(key), x, y, **opts)
    seconds = time.perf_counter() - t0
    gap = heading_error(np.asarray(expertise.apply_bcnd(fit.policy, x)), y)
    return {
        "options": {k: list(v) if isinstance(v, tuple) else v for k, v in opts.items()},
        "train_s": round(seconds, 1),
        "sigma": [float(s) for s in np.asarray(fit.sigma)],
        "modes": by_mode(fit.weights, gamma, gap, mode, demos.mode_names),
    }


def table(rows: dict) -> str:
    """Markdown: one row per seed, feature set and mode."""
    lines = [
        "| seed | features | mode | points | weight per round | mean leverage "
        "| heading error (rad) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, row in rows.items():
        seed, features = name.split("/")
        for mode, m in row["modes"].items():
            w = " / ".join(f"{v:.2f}" for v in m["weight"])
            lines.append(
                f"| {seed} | {features} | {mode} | {m['points']} | {w} | "
                f"{m['leverage']:.2f} | {m['heading_error']:.3f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, type=Path, help="a pipeline run (holds seed-S/)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--features", nargs="+", default=["front", "front_back"])
    ap.add_argument("--members", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--key", type=int, default=0, help="BCND's PRNG seed")
    ap.add_argument("--out", required=True, type=Path, help="folder for bcnd-weights.*")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    rows = {}
    for seed in args.seeds:
        for features in args.features:
            row = run(args.run / f"seed-{seed}", features, args.members, args.rounds, args.key)
            rows[f"{seed}/{features}"] = row
            print(seed, features, json.dumps(row["modes"]), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bcnd-weights.json").write_text(json.dumps(rows, indent=1) + "\n")
    (args.out / "bcnd-weights.md").write_text(
        "# BCND's weights per true mode (the pipeline's training set)\n\n" + table(rows)
    )
    print("wrote", args.out / "bcnd-weights.md")


if __name__ == "__main__":
    main()
