"""K initialisations of the leveraged networks on the diagnosis runs' own data.

The diagnosis (``examples/diagnose_networks.py``) drives one network per learner; this
trains ``K`` initialisations of each network learner named, with the pipeline's recipe
(:func:`levjax.experiment.keys.net_options`, its early stopping on held-out
demonstrators) on the pipeline's training set of a diagnosis run (its demonstrations and
leverages, ``OUT/seed-S``), and scores every initialisation and their ensemble on the
pipeline's evaluation scenarios, beside the run's leveraged GP:

- ``eq10``: the paper's leveraged network (eq. 10, ``leveraged_dnn``);
- ``weighted``: behaviour cloning weighted by ``max(γ, 0)`` (``weighted_bc``);
- ``distilled``: the network taught by the leveraged GP (``leveraged_dnn_distilled``);
- ``ensemble`` / ``distilled_ensemble``: deep ensembles of ``--members`` of those
  networks (``leveraged_dnn_ensemble`` / ``leveraged_dnn_distilled_ensemble``): each of
  the ``K`` initialisations is then a whole ensemble, and "their ensemble" is the mean of
  all ``K x members`` networks.

Writes ``OUT/inits/k{K}-s{seed}-{features}.json`` (one file per seed and feature set,
one entry per learner). Run, after the diagnosis::

    python examples/network_inits.py --out examples/results/diagnosis --seeds 0 1 2 \
        --features front_back --learners distilled eq10

(~3-7 min per learner, seed and 7-d feature set with K = 5 on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

from levjax import baselines, data, evaluate, experiment, policies
from levjax.experiment import stages
from levjax.experiment.keys import net_options, stopping_options

LEARNERS = {
    "eq10": "leveraged_dnn",
    "weighted": "weighted_bc",
    "distilled": "leveraged_dnn_distilled",
    "ensemble": "leveraged_dnn_ensemble",
    "distilled_ensemble": "leveraged_dnn_distilled_ensemble",
}


def run(
    root: Path,
    seed: int,
    features: str,
    K: int,
    learners,
    radius=None,
    teacher=None,
    members=5,
    start=0,
):
    run_dir = root / f"seed-{seed}"
    res = json.loads((run_dir / "results.json").read_text())
    cfg = experiment.Config.from_dict(res["config"])
    demos = data.load(run_dir / "demonstrations" / f"{features}.npz")
    lev = {"gamma": np.asarray(res["leverage"][features]["gamma"])}
    x, y, g = stages.training_set(demos, lev, "dnn", cfg)
    ids = stages.global_ids(demos, cfg, "dnn")
    tracks = experiment.make_tracks(cfg.track_length)
    opts = net_options(cfg, features, "leveraged_dnn")
    stop = stopping_options(cfg, "leveraged_dnn")
    gp_scores = res["scores"][features]["leveraged_gp"]

    def score(fn, params, members):
        out = {}
        for t in experiment.TRACKS:
            s = evaluate.evaluate(
                fn,
                params,
                tracks[t],
                num_cars=cfg.car_counts,
                runs=cfg.runs,
                key=experiment.evaluation_key(cfg.seed, t),
                features=features,
                members=members,
            )
            cr, ld = np.asarray(s.collision_ratio), np.asarray(s.lane_deviation)
            out[t] = (cr.max(axis=-1), ld.mean(axis=-1))
        return out

    # split() is prefix-stable (threefry's partitionable counters): the first S of K keys
    # are the K = S run's keys, so --start S measures only initialisations S .. K-1
    keys = jax.random.split(jax.random.PRNGKey(2000 + seed), K)[start:]
    rows = {}
    for name in learners:
        t0 = time.perf_counter()
        mk = LEARNERS[name]
        extra, row = {}, name
        taught = name.startswith("distilled")
        if taught and radius is not None:
            extra["radius"], row = radius, f"{row}-r{radius:g}"
        if "members" in baselines.get_learner(mk).options:
            extra["members"], row = members, f"{row}-m{members}"
        if taught and teacher == "pipeline":  # the run's own leveraged GP
            gp_file = run_dir / "policies" / f"{features}-leveraged_gp.npz"
            extra["teacher"], row = policies.load(gp_file)[1], f"{row}-gp"
        _, net = baselines.make_policy(mk, x, y, g, key=keys, groups=ids, **opts, **stop, **extra)
        seconds = time.perf_counter() - t0
        apply = baselines.get_learner(mk).apply
        each = score(apply, net, True)
        ens = score(baselines.ensemble(apply), net, False)
        rows[row] = {
            "learner": mk,
            "inits": [start, K],
            **{k: v for k, v in extra.items() if k != "teacher"},
            **({"teacher": "the run's leveraged GP"} if "teacher" in extra else {}),
            "train_s": seconds,
            **{
                t: {
                    "member_max": np.round(each[t][0], 4).tolist(),
                    "worst": float(each[t][0].max()),
                    "median": float(np.median(each[t][0])),
                    "ensemble": float(ens[t][0]),
                    "lane": float(np.mean(each[t][1])),
                    "gp_max": float(max(gp_scores[t]["collision_ratio"])),
                    "gp_lane": float(np.mean(gp_scores[t]["lane_deviation"])),
                }
                for t in experiment.TRACKS
            },
        }
        print(seed, features, row, f"train {seconds:.0f}s", json.dumps(rows[row]), flush=True)
    return rows


def merge(first: dict, rest: dict) -> dict:
    """One row of K initialisations from the row of the first S (an earlier run with
    ``--inits S``) and the row of the others (``--start S``): every initialisation's
    scores, their worst, median and mean lane deviation over all K. "Their ensemble" of
    all K would need every network at once; the merged row keeps none (``None``)."""
    S = first.get("inits", [0, len(first["straight"]["member_max"])])[1]
    K = rest["inits"][1]
    if rest["inits"][0] != S:
        raise ValueError(
            f"the earlier row has {S} initialisations, this run starts at {rest['inits'][0]}"
        )
    out = {**rest, "inits": [0, K], "train_s": first["train_s"] + rest["train_s"]}
    for t in experiment.TRACKS:
        a, b = first[t], rest[t]
        each = a["member_max"] + b["member_max"]
        out[t] = {
            **b,
            "member_max": each,
            "worst": max(each),
            "median": float(np.median(each)),
            "ensemble": None,
            "lane": (S * a["lane"] + (K - S) * b["lane"]) / K,
        }
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="the diagnosis folder")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--features", nargs="+", default=["front", "front_back"])
    ap.add_argument("--learners", nargs="+", default=list(LEARNERS), choices=list(LEARNERS))
    ap.add_argument("--inits", type=int, default=5)
    ap.add_argument(
        "--start",
        type=int,
        default=0,
        help="measure only initialisations START .. INITS-1 and merge them with the first "
        "START (OUT/inits/kSTART-*.json, an earlier run's) into the rows of kINITS-*.json",
    )
    ap.add_argument(
        "--members",
        type=int,
        default=5,
        help="networks in each ensemble of the ensemble learners (their rows are named -mM)",
    )
    ap.add_argument(
        "--radius",
        type=float,
        default=None,
        help="the taught network's cloud radius (its rows are then named distilled-rR)",
    )
    ap.add_argument(
        "--teacher",
        choices=("fit", "pipeline"),
        default="fit",
        help="the taught network's teacher: fitted by the learner (default) or the run's "
        "own leveraged GP (OUT/seed-S/policies; its rows are then named distilled-gp)",
    )
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    (args.out / "inits").mkdir(exist_ok=True)
    for seed in args.seeds:
        for features in args.features:
            path = args.out / "inits" / f"k{args.inits}-s{seed}-{features}.json"
            rows = json.loads(path.read_text()) if path.exists() else {}
            new = run(
                args.out,
                seed,
                features,
                args.inits,
                args.learners,
                args.radius,
                args.teacher,
                args.members,
                args.start,
            )
            if args.start:
                first = args.out / "inits" / f"k{args.start}-s{seed}-{features}.json"
                earlier = json.loads(first.read_text())
                new = {name: merge(earlier[name], row) for name, row in new.items()}
            rows |= new
            path.write_text(json.dumps(rows, indent=1))
            print("wrote", path, flush=True)


if __name__ == "__main__":
    main()
