"""Why a learner fails in a contamination-sweep cell, read from the sweep's own cache.

For every cell (one share of the study's varied mode, one seed) and feature set:

- **the leverages**: the AUC (safe against the rest) in every partition, over the GP
  family's partitions (the first ``gp_partitions``) and over all of them (the networks');
- **the default's teacher** (:func:`levjax.baselines.distillation_teacher`: the leveraged
  GP on 4,000 points spread evenly over the networks' training set, hyperparameters
  fitted there) against the pipeline's leveraged GP (the first ``gp_partitions``
  partitions' whole trajectories, the leverage stage's hyperparameters): lengthscales in
  the features' own units, noise, and the leveraged log marginal likelihood of each set
  of hyperparameters on the teacher's points;
- **the max collision ratio and lane deviation** (worst car count, per track) of the
  pipeline's leveraged GP, levjax's default (both as the sweep trained them), the teacher
  alone, the random-feature leveraged GP on *all* the networks' partitions with the
  pipeline's hyperparameters (the GP on the networks' data), and with ``--pupils`` the
  default taught by that GP instead (``distilled_dnn_policy(teacher=...)``);
- **where the default fails**: its states in the last second before a collision
  ("failing") and on runs without one ("safe"), their distance to the nearest training
  state in the teacher's lengthscales, the length of the teacher's action there (its
  posterior mean shrinks towards the prior's zero away from the data) and the default's
  departure from the teacher's heading.

Run: ``python examples/sweep_diagnosis.py --sweep SWEEP --shares 0 0.2 0.3 --out DIR``
on a directory ``levjax sweep --out SWEEP`` wrote (it reads ``sweep.json`` and
``cache/``; the default must be in the cache, as the sweep trained it), or ``--run
RUN`` on one pipeline run (``levjax reproduce --out OUT``: ``RUN`` = ``OUT/seed-0``);
writes ``DIR/sweep-diagnosis.{json,md}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from levjax import baselines, experiment, gp, sim
from levjax import evaluate as ev
from levjax.experiment import stages
from levjax.experiment.cache import Cache
from levjax.experiment.keys import net_options, num_inits, policy_key, stopping_options
from levjax.experiment.report import auc
from levjax.experiment.studies import Study

DEFAULT = "leveraged_dnn_distilled_ensemble"
SAFE_SAMPLE = 3000  # safe states looked at per track (all failing ones)


def heading(a):
    a = np.asarray(a, np.float64)
    return np.arctan2(a[..., 1], a[..., 0])


def nearest_distance(q, train, chunk=512):
    """Distance from every row of ``q`` to its nearest row of ``train``."""
    sq = np.sum(train**2, 1)
    out = [
        np.sqrt(np.maximum((np.sum(b**2, 1)[:, None] - 2 * b @ train.T + sq).min(1), 0.0))
        for b in (q[i : i + chunk] for i in range(0, len(q), chunk))
    ]
    return np.concatenate(out) if out else np.zeros(0)


def gp_points(policy):
    """``(z, y, gamma)``: the standardised points an exact GP policy was trained on, its
    outputs recovered from the factor and the weights (``y = L Lᵀ alpha``)."""
    post = policy.posterior
    chol = np.asarray(post.chol)
    return np.asarray(post.x), chol @ (chol.T @ np.asarray(post.alpha)), np.asarray(post.gamma)


def leverage_aucs(demos, gamma, gp_partitions):
    """AUC of safe against the rest: per partition, on the GP's partitions, on all."""
    ids, mode = np.asarray(demos.demonstrator), np.asarray(demos.mode)
    P, D = gamma.shape
    safe = np.zeros((P, D), bool)
    for p in range(P):  # a demonstrator's mode (the diagnosis reads the labels)
        safe[p, ids[p]] = mode[p] == sim.SAFE

    def one(g, s):
        return float(auc(g, s)) if 0 < s.sum() < s.size else None

    return {
        "per_partition": [one(gamma[p], safe[p]) for p in range(P)],
        "gp_partitions": one(gamma[:gp_partitions].ravel(), safe[:gp_partitions].ravel()),
        "all": one(gamma.ravel(), safe.ravel()),
    }


def scores(cfg, features, fn, policy, tracks):
    """Max collision ratio over the car counts and mean lane deviation, per track."""
    s = stages.evaluate_stage(cfg, features, fn, policy, tracks)
    return {
        t: {
            "max_collision": float(np.max(s[t]["collision_ratio"])),
            "lane_deviation": float(np.mean(s[t]["lane_deviation"])),
        }
        for t in tracks
    }


def failing_states(cfg, features, fn, policy, teacher, x_ell, ell, tracks, rng):
    """Along ``fn``'s rollouts: failing vs safe states' distance to the data (teacher
    lengthscales), the teacher's action length and the departure from its heading."""
    window = int(round(1.0 / float(sim.DEFAULT_PARAMS.dt)))
    out = {}
    for t_name, track in tracks.items():
        key = experiment.evaluation_key(cfg.seed, t_name)
        grid = dict(num_cars=cfg.car_counts, runs=cfg.runs, features=features)
        _, traj = ev.evaluate(fn, policy, track, key=key, return_trajectories=True, **grid)
        active = np.asarray(traj.active)
        hit = np.asarray(traj.collision) & active
        collided = hit.any(-1)
        t_hit = np.where(collided, hit.argmax(-1), -1)
        t = np.arange(active.shape[-1])
        near = (t >= t_hit[..., None] - window) & (t <= t_hit[..., None])
        masks = {
            "failing": collided[..., None] & near & active,
            "safe": active & ~collided[..., None],
        }
        feats = np.asarray(traj.features)
        out[t_name] = {}
        for label, m in masks.items():
            fs = feats[m]
            if label == "safe" and len(fs) > SAFE_SAMPLE:
                fs = fs[rng.choice(len(fs), SAFE_SAMPLE, replace=False)]
            if len(fs) == 0:
                out[t_name][label] = {"states": 0}
                continue
            a_net = np.asarray(fn(policy, jnp.asarray(fs)))
            a_t = np.asarray(baselines.apply_gp(teacher, jnp.asarray(fs)))
            dep = np.abs(np.angle(np.exp(1j * (heading(a_net) - heading(a_t)))))
            dist = nearest_distance(fs / ell, x_ell)
            out[t_name][label] = {
                "states": int(len(fs)),
                "distance_median": float(np.median(dist)),
                "distance_p90": float(np.quantile(dist, 0.9)),
                "teacher_length_median": float(np.median(np.linalg.norm(a_t, axis=-1))),
                "departure_median": float(np.median(dep)),
                "departure_p90": float(np.quantile(dep, 0.9)),
            }
    return out


def diagnose_cell(cfg, features, cache, pupils, rng) -> dict:
    tracks = stages.make_tracks(cfg.track_length)
    demos, _, dkey = stages.collect_stage(cfg, features, tracks, cache, False)
    lev, lkey, _ = stages.policy_leverages(cfg, features, demos, dkey, tracks, cache, False)
    if not cache.path("policy", policy_key(cfg, features, DEFAULT, lkey), ".msgpack").exists():
        raise SystemExit(
            f"the sweep's cache holds no {DEFAULT!r} for {dict(cfg.mix)}, seed {cfg.seed}, "
            f"{features}: run the sweep with it first"
        )
    x, y, g = stages.training_set(demos, lev, "dnn", cfg)
    stop = stopping_options(cfg, DEFAULT)
    # the pipeline passes the demonstrator ids only with early stopping (train_policy):
    # with them the teacher's points are spread over the demonstrators too
    groups = stages.global_ids(demos, cfg, "dnn") if stop["holdout"] else None
    gp_fn, gp_pol, _ = stages.train_policy(
        cfg, features, "leveraged_gp", demos, lev, lkey, cache, False
    )
    fn, default, _ = stages.train_policy(cfg, features, DEFAULT, demos, lev, lkey, cache, False)
    default = stages.first_member(default, num_inits(cfg, DEFAULT))  # as the pipeline scores
    teacher = baselines.distillation_teacher(x, y, g, groups=groups)
    # the hyperparameters of both GPs, in the teacher's standardised inputs
    z, zy, zg = gp_points(teacher)
    std = np.asarray(teacher.scaler.std)
    pipeline = stages.policy_params(lev, z * std + np.asarray(teacher.scaler.mean))
    hyper = {}
    for name, p in (("teacher", teacher.posterior.params), ("pipeline", pipeline)):
        hyper[name] = {
            "lengthscale": (np.asarray(p.lengthscale) * std).round(4).tolist(),
            "noise": float(p.noise),
            "lml_on_teacher_points": float(gp.log_marginal_likelihood(p, z, zy, zg)),
        }
    rf = baselines.leveraged_gp_rf_policy(
        x, y, g, key=jax.random.PRNGKey(cfg.seed), params=stages.policy_params(lev, x)
    )
    learners = {
        "leveraged_gp": scores(cfg, features, gp_fn, gp_pol, tracks),
        DEFAULT: scores(cfg, features, fn, default, tracks),
        "teacher": scores(cfg, features, baselines.apply_gp, teacher, tracks),
        "rf_gp_all_partitions": scores(cfg, features, baselines.apply_feature_gp, rf, tracks),
    }
    if pupils:
        opts = net_options(cfg, features, DEFAULT)
        if stop["holdout"]:  # as train_policy passes them
            opts |= stop | {"groups": groups}
        pfn, pupil = baselines.make_policy(
            DEFAULT, x, y, g, key=jax.random.PRNGKey(cfg.seed), teacher=rf, **opts
        )
        learners["taught_by_rf_gp"] = scores(cfg, features, pfn, pupil, tracks)
    ell = np.asarray(teacher.posterior.params.lengthscale) * std
    return {
        "leverage_auc": leverage_aucs(demos, np.asarray(lev["gamma"]), cfg.gp_partitions),
        "hyperparameters": hyper,
        "learners": learners,
        "default_states": failing_states(
            cfg, features, fn, default, teacher, x / ell, ell, tracks, rng
        ),
    }


def render(report) -> str:
    lines = ["# Sweep diagnosis: levjax's default in the sweep's cells", ""]
    for cell in report["cells"]:
        for f, r in cell["features"].items():
            a = r["leverage_auc"]
            per = ", ".join("—" if v is None else f"{v:.2f}" for v in a["per_partition"])
            where = "" if cell["study"] is None else f"{cell['study']} {cell['share']:.2f}, "
            lines += [
                f"## {where}seed {cell['seed']}, {f} (mix {cell['mix']})",
                "",
                f"Leverage AUC per partition: {per}; the GP's partitions "
                f"{a['gp_partitions']:.2f}, all {a['all']:.2f}.",
                "",
                "| learner | max collision (straight / curved) | lane deviation (m) |",
                "|---|---|---|",
            ]
            for name, s in r["learners"].items():
                mc = " / ".join(f"{v['max_collision']:.2f}" for v in s.values())
                ld = " / ".join(f"{v['lane_deviation']:.3f}" for v in s.values())
                lines.append(f"| {name} | {mc} | {ld} |")
            lines += ["", "| hyperparameters | lengthscales (feature units) | noise | LML |"]
            lines.append("|---|---|---|---|")
            for name, h in r["hyperparameters"].items():
                ls = ", ".join(f"{v:.3g}" for v in h["lengthscale"])
                lines.append(
                    f"| {name} | {ls} | {h['noise']:.4f} | {h['lml_on_teacher_points']:.0f} |"
                )
            lines += [
                "",
                "| default's states | track | states | distance (teacher ℓ), median / p90 "
                "| teacher's action length | departure from teacher (rad), median / p90 |",
                "|---|---|---|---|---|---|",
            ]
            for t, by in r["default_states"].items():
                for label, s in by.items():
                    if not s["states"]:
                        lines.append(f"| {label} | {t} | 0 | | | |")
                        continue
                    lines.append(
                        f"| {label} | {t} | {s['states']} | {s['distance_median']:.2f} / "
                        f"{s['distance_p90']:.2f} | {s['teacher_length_median']:.2f} | "
                        f"{s['departure_median']:.3f} / {s['departure_p90']:.3f} |"
                    )
            lines.append("")
    return "\n".join(lines)


def cells_of(args):
    """``[(label, Config, Cache)]``: the chosen cells of a sweep (its ``sweep.json``
    holds the base configuration and every study's definition), or a pipeline run."""
    if args.run is not None:
        found = args.run / "results.json"
        if not found.is_file():
            raise SystemExit(f"--run {args.run}: no results.json (a pipeline run's --out dir)")
        cfg = experiment.Config.from_dict(json.loads(found.read_text())["config"])
        label = {"study": None, "share": None, "seed": cfg.seed, "mix": dict(cfg.mix)}
        return [(label, cfg, Cache(args.run / "cache"))]
    found = args.sweep / "sweep.json"
    if not found.is_file():
        raise SystemExit(f"--sweep {args.sweep}: no sweep.json (a `levjax sweep --out` dir)")
    sweep = json.loads(found.read_text())
    base = experiment.Config.from_dict(sweep["config"])
    if args.study not in sweep["studies"]:
        raise SystemExit(f"--study {args.study!r}: the sweep has {sorted(sweep['studies'])}")
    st = sweep["studies"][args.study]
    study = Study(st["mode"], tuple(st["counts"]), tuple(st["fixed"].items()), st["total"])
    shares, mixes = study.shares(), study.mixes()
    cache, out = Cache(args.sweep / "cache"), []
    for share in args.shares or []:
        near = [i for i, v in enumerate(shares) if abs(v - share) < 1e-9]
        if not near:
            raise SystemExit(f"--shares {share}: the {args.study} study has {shares}")
        for seed in args.seeds:
            label = {"study": args.study, "share": share, "seed": seed, "mix": dict(mixes[near[0]])}
            out.append((label, dataclasses.replace(base, mix=mixes[near[0]], seed=seed), cache))
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    where = ap.add_mutually_exclusive_group(required=True)
    where.add_argument("--sweep", type=Path, help="a levjax sweep's --out (with --shares)")
    where.add_argument("--run", type=Path, help="or one pipeline run's --out (a seed's dir)")
    ap.add_argument("--study", default="aggressive")
    ap.add_argument("--shares", type=float, nargs="+", help="the cells' shares (--sweep)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="the cells' seeds")
    ap.add_argument("--features", nargs="+", default=["front_back"])
    ap.add_argument("--pupils", action="store_true", help="also train the RF-taught default")
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args(argv)
    if args.sweep is not None and not args.shares:
        ap.error("--sweep needs --shares")
    jax.config.update("jax_enable_x64", True)  # the pipeline computes in float64
    cells = cells_of(args)
    out = experiment.check_output_dir(args.out)
    rng = np.random.default_rng(0)
    report: dict = {"source": str(args.sweep or args.run), "cells": []}
    for label, cfg, cache in cells:
        cell = dict(label)
        cell["features"] = {
            f: diagnose_cell(cfg, f, cache, args.pupils, rng) for f in args.features
        }
        report["cells"].append(cell)
        (out / "sweep-diagnosis.json").write_text(json.dumps(report, indent=1))
        (out / "sweep-diagnosis.md").write_text(render(report))
        print(render({"cells": [cell]}), flush=True)
    return report


if __name__ == "__main__":
    main()
