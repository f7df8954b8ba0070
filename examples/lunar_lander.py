"""Leverages on a task levjax did not write: Gymnasium's LunarLander with Gymnasium's expert.

The good demonstrators fly ``LunarLander-v3`` (continuous: main and side engine throttles
in [-1, 1]) with Gymnasium's own ``heuristic`` controller; three bad kinds fly beside
them: *noisy* (the heuristic plus heavy Gaussian noise), *sluggish* (half the heuristic's
throttle, three steps late), *negated* (the side engine reversed: it tilts, falls and
crashes — a demonstrator that mostly visits its own states), and two kinds added after
the study's first results, so never used in developing the learners: *biased* (the
heuristic with a constant +0.5 on the side engine: smooth, consistent and wrong) and
*hovering* (the heuristic with the main engine never below 0.6: it climbs instead of
landing). Every flight is recorded as
a Minari dataset (``minari.DataCollector``, the demonstrator in ``infos``), read back
with :func:`levjax.data.from_minari`, rated by :func:`levjax.recipes.estimate_leverages`
with no labels, and every learner is trained on the same data and flown on held-out
episode seeds:

* the leveraged DNN of eq. 10 (``leveraged_dnn``), its deep ensemble of five
  (``leveraged_dnn_ensemble``), the two-head leveraged network (``leveraged_dnn_heads``:
  the leveraged kernel's structure, :mod:`levjax.nn`), the network taught by the
  leveraged GP (``leveraged_dnn_distilled``) and ``levjax train``'s default, an ensemble
  of five of them (``leveraged_dnn_distilled_ensemble``);
* the leveraged GP (exact), plain BC on the mixture, BC on the demonstrators the
  leverages rate ``>= 0.75`` (thresholded), BC weighted by ``max(γ, 0)``, ILEED
  (demonstrator ids, no labels), BCND (no ids, no labels), and two oracles that know the
  labels: BC on the good ones only and DWBC.

``python examples/lunar_lander.py --out out/lunar`` runs seeds 1-3 at 15 %, 30 % and 40 %
bad demonstrators (the bad ones dealt over the five bad kinds in turn; 1 h 55 min on 2
cores shared with two other jobs) and writes ``lunar.json``, ``lunar.md`` and
``lunar.png``; ``--quick`` one seed at 15 %. Needs the ``box2d`` and ``minari`` extras.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import jax
import numpy as np

from levjax import baselines, data, recipes
from levjax.experiment.report import auc

KINDS = ("good", "noisy", "sluggish", "negated", "biased", "hovering")
#: the learners flown, with what they train on
LEARNERS = (
    "bc_oracle",
    "bc_threshold",
    "weighted_bc",
    "bc",
    "leveraged_dnn",
    "leveraged_dnn_ensemble",
    "leveraged_dnn_heads",
    "leveraged_dnn_distilled",
    "leveraged_dnn_distilled_ensemble",
    "leveraged_gp",
    "ileed",
    "bcnd",
    "dwbc_oracle",
)
LABELS = {
    "bc_oracle": "BC on the good ones (oracle: labels)",
    "bc_threshold": "BC on the demonstrators with γ ≥ 0.75",
    "weighted_bc": "BC weighted by max(γ, 0)",
    "bc": "BC on the mixture",
    "leveraged_dnn": "Leveraged DNN (eq. 10)",
    "leveraged_dnn_ensemble": "Leveraged DNN (eq. 10, ensemble of 5)",
    "leveraged_dnn_heads": "Leveraged DNN (two heads)",
    "leveraged_dnn_distilled": "Leveraged DNN (taught by the leveraged GP)",
    "leveraged_dnn_distilled_ensemble": "Leveraged DNN (taught, ensemble of 5; levjax's default)",
    "leveraged_gp": "Leveraged GP",
    "ileed": "ILEED (ids, no labels)",
    "bcnd": "BCND (no ids, no labels)",
    "dwbc_oracle": "DWBC (oracle: labels)",
}
SOLVED = 200.0
NET = dict(hidden=(128, 128), epochs=200, batch_size=256, learning_rate=3e-3, schedule="cosine")


class Demonstrator(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Flies the env with one demonstrator kind; its id and kind go into ``infos``."""

    def __init__(self, env, who: int = 0, kind: str = "good", seed: int = 0):
        gym.utils.RecordConstructorArgs.__init__(self, who=who, kind=kind, seed=seed)
        gym.Wrapper.__init__(self, env)
        self.set(who, kind, seed)

    def set(self, who: int, kind: str, seed: int):
        self.who, self.kind = who, kind
        self.rng = np.random.default_rng(seed)
        self.queue = []

    def act(self, obs):
        from gymnasium.envs.box2d.lunar_lander import heuristic

        a = np.asarray(heuristic(self.env.unwrapped, obs), np.float64)
        if self.kind == "noisy":
            a = a + self.rng.normal(0.0, 0.8, 2)
        elif self.kind == "sluggish":
            self.queue.append(0.5 * a)
            a = self.queue.pop(0) if len(self.queue) > 3 else np.zeros(2)
        elif self.kind == "negated":
            a = a * np.array([1.0, -1.0])
        elif self.kind == "biased":
            a = a + np.array([0.0, 0.5])
        elif self.kind == "hovering":
            a[0] = max(a[0], 0.6)
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def reset(self, **kw):
        self.queue = []
        obs, info = self.env.reset(**kw)
        return obs, info | {"demonstrator": self.who}

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        return obs, r, term, trunc, info | {"demonstrator": self.who}


def mix(bad_share: float, total: int = 20) -> list[str]:
    """The kind of every demonstrator: ``round(bad_share * total)`` bad ones dealt over
    the bad kinds in turn (:data:`KINDS` after ``"good"``), the rest good."""
    bad = round(bad_share * total)
    kinds = ["good"] * (total - bad) + [KINDS[1 + i % (len(KINDS) - 1)] for i in range(bad)]
    return kinds


def collect(seed: int, kinds, per_demonstrator: int = 150, folder=None):
    """Fly every demonstrator (episode seeds drawn from ``seed``) until it has
    ``per_demonstrator`` steps, recorded as a Minari dataset (``infos["demonstrator"]``
    holds the index into ``kinds``); returns the dataset. A dataset of the same seed and
    kinds recorded before (Minari's local folder) is read instead."""
    import minari

    os.environ.setdefault("MINARI_DATASETS_PATH", folder or tempfile.mkdtemp())
    name = f"levjax/lunarlander-mixed-s{seed}-b{sum(k != 'good' for k in kinds)}-v0"
    if name in minari.list_local_datasets():  # the same seed and kinds fly the same data
        print(f"reading the dataset {name} recorded before", flush=True)
        return minari.load_dataset(name)
    wrapper = Demonstrator(gym.make("LunarLander-v3", continuous=True))
    env = minari.DataCollector(wrapper, record_infos=True)
    rng = np.random.default_rng(seed)
    for who, kind in enumerate(kinds):
        wrapper.set(who, kind, int(rng.integers(2**31)))
        steps = 0
        while steps < per_demonstrator:
            obs, _ = env.reset(seed=int(rng.integers(2**31)))
            done = False
            while not done:
                obs, _, term, trunc, _ = env.step(wrapper.act(obs))
                steps += 1
                done = term or trunc
    ds = env.create_dataset(
        name,
        algorithm_name="gymnasium heuristic + bad kinds (examples/lunar_lander.py)",
        ref_min_score=-600.0,
        ref_max_score=300.0,
        description="LunarLander-v3 demonstrations of mixed quality for levjax",
    )
    return ds


def subsample(table, n: int, seed: int):
    """``n`` steps of every demonstrator, drawn without replacement."""
    rng = np.random.default_rng(seed)
    keep = np.concatenate(
        [
            rng.choice(np.flatnonzero(table.groups == g), n, replace=False)
            for g in range(len(table.labels))
        ]
    )
    keep.sort()
    return table._replace(x=table.x[keep], y=table.y[keep], groups=table.groups[keep])


def train(name, x, y, groups, gamma_per_demo, good_mask, key):
    """``(policy_fn, params)`` of learner ``name``."""
    g = gamma_per_demo[groups]
    if name == "bc_oracle":
        keep = good_mask[groups]
        return baselines.make_policy("bc", x[keep], y[keep], key=key, **NET)
    if name == "bc_threshold":
        keep = gamma_per_demo[groups] >= 0.75
        return baselines.make_policy("bc", x[keep], y[keep], key=key, **NET)
    if name == "bc":
        return baselines.make_policy("bc", x, y, key=key, **NET)
    if baselines.get_learner(name).leverages:  # the networks; the GP on its own
        if name != "leveraged_gp":
            return baselines.make_policy(name, x, y, g, key=key, groups=groups, **NET)
        return baselines.make_policy("leveraged_gp", x, y, g)
    if name == "bcnd":
        return baselines.make_policy("bcnd", x, y, key=key, **NET)
    if name == "ileed":  # box actions: a diagonal Gaussian, the random action uniform
        return baselines.make_policy("ileed", x, y, key=key, groups=groups, actions="box", **NET)
    if name == "dwbc_oracle":
        return baselines.make_policy(
            "dwbc_oracle", x, y, key=key, expert=good_mask[groups], actions="box", **NET
        )
    raise ValueError(f"unknown learner {name!r}")


def fly(fn, params, seeds) -> dict:
    """Fly the policy once per episode seed (all episodes stepped together, one batched
    policy call per step); returns and whether each was solved. An action that is NaN
    or inf fails its episode (counted in ``non_finite``)."""
    apply = jax.jit(fn)
    envs = [gym.make("LunarLander-v3", continuous=True) for _ in seeds]
    obs = np.stack([e.reset(seed=int(s))[0] for e, s in zip(envs, seeds, strict=True)])
    ret = np.zeros(len(seeds))
    active = np.ones(len(seeds), bool)
    bad = np.zeros(len(seeds), bool)
    while active.any():
        act = np.asarray(apply(params, obs.astype(np.float64)))
        for i in np.flatnonzero(active):
            if not np.all(np.isfinite(act[i])):
                bad[i], active[i], ret[i] = True, False, -np.inf
                continue
            o, r, term, trunc, _ = envs[i].step(np.clip(act[i], -1, 1).astype(np.float32))
            obs[i], ret[i] = o, ret[i] + r
            active[i] = not (term or trunc)
    return {
        "returns": ret.tolist(),
        "solved": float(np.mean(ret >= SOLVED)),
        "mean_return": float(np.mean(np.where(bad, np.nan, ret))) if not bad.all() else None,
        "non_finite": int(bad.sum()),
    }


def without(table, kind_of, drop):
    """``table`` without the steps of the demonstrators whose kind is in ``drop`` (an
    ablation: the leverages are still those estimated on every demonstrator; the ids
    keep their values, so ``gamma[groups]`` still picks each step's leverage)."""
    keep = ~np.isin(np.asarray(kind_of)[table.groups], list(drop))
    return table._replace(x=table.x[keep], y=table.y[keep], groups=table.groups[keep])


def run_cell(
    seed: int,
    bad_share: float,
    episodes: int,
    per_demonstrator: int,
    learners=None,
    drop=(),
) -> dict:
    learners = LEARNERS if learners is None else learners
    kinds = mix(bad_share)
    t0 = time.perf_counter()
    ds = collect(seed, kinds, per_demonstrator)
    table = subsample(data.from_minari(ds, demonstrator="demonstrator"), per_demonstrator, seed)
    kind_of = np.array([kinds[int(v)] for v in table.labels])
    est = recipes.estimate_leverages(table.x, table.y, table.groups)
    gamma = np.asarray(est.gamma, np.float64).ravel()
    good = kind_of == "good"
    cell = {
        "seed": seed,
        "bad_share": bad_share,
        "kinds": kind_of.tolist(),
        "leverage": gamma.tolist(),
        "auc_good_vs_rest": auc(gamma, good),
        "per_kind": {k: float(gamma[kind_of == k].mean()) for k in KINDS if (kind_of == k).any()},
        "support": np.asarray(est.support, np.float64).ravel().tolist(),
        "support_per_kind": {
            k: float(np.asarray(est.support)[kind_of == k].mean())
            for k in KINDS
            if (kind_of == k).any()
        },
        "auc_per_kind": {
            k: auc(gamma[good | (kind_of == k)], good[good | (kind_of == k)])
            for k in KINDS[1:]
            if (kind_of == k).any()
        },
        "steps": int(table.x.shape[0]),
        "dropped": list(drop),
        "scores": {},
    }
    flights = [10_000 + 1000 * seed + e for e in range(episodes)]  # never used for data
    used = without(table, kind_of, drop)
    for name in learners:
        key = jax.random.fold_in(jax.random.PRNGKey(seed), LEARNERS.index(name))
        fn, params = train(name, used.x, used.y, used.groups, gamma, good, key)
        cell["scores"][name] = fly(fn, params, flights)
    cell["seconds"] = time.perf_counter() - t0
    return cell


def render(result: dict) -> str:
    cells = result["cells"]
    shares = sorted({c["bad_share"] for c in cells})
    lines = [
        "# LunarLander-v3: Gymnasium's heuristic among bad demonstrators",
        "",
        f"Seeds {result['seeds']}; {result['episodes']} held-out episodes per policy; "
        f"{result['per_demonstrator']} steps per demonstrator, 20 demonstrators. Each cell: "
        "mean over seeds [min–max].",
        "",
        "| | " + " | ".join(f"{s:.0%} bad" for s in shares) + " |",
        "|---|" + "---|" * len(shares),
    ]

    def cell(vals):
        v = np.asarray([x for x in vals if x is not None], float)
        return "—" if v.size == 0 else f"{v.mean():.2f} [{v.min():.2f}–{v.max():.2f}]"

    def row(label, get):
        per = [[get(c) for c in cells if c["bad_share"] == s] for s in shares]
        lines.append(f"| {label} | " + " | ".join(cell(v) for v in per) + " |")

    row("leverage AUC, good vs the rest", lambda c: c["auc_good_vs_rest"])
    for k in KINDS:
        row(f"mean leverage, {k}", lambda c, k=k: c["per_kind"].get(k))
    for k in KINDS[1:]:
        row(f"AUC good vs {k}", lambda c, k=k: c["auc_per_kind"].get(k))
    for k in KINDS:
        row(f"support (others visit its states), {k}", lambda c, k=k: c["support_per_kind"].get(k))
    lines += ["", "Solved ratio (return ≥ 200) and mean return:", ""]
    lines += [
        "| learner | "
        + " | ".join(f"solved, {s:.0%} bad | return, {s:.0%} bad" for s in shares)
        + " |"
    ]
    lines += ["|---|" + "---|---|" * len(shares)]
    for name in result.get("learners", LEARNERS):
        parts = []
        for s in shares:
            cs = [c for c in cells if c["bad_share"] == s]
            parts += [cell([c["scores"][name]["solved"] for c in cs])]
            parts += [cell([c["scores"][name]["mean_return"] for c in cs]).replace(".00", "")]
        lines.append(f"| {LABELS[name]} | " + " | ".join(parts) + " |")
    return "\n".join(lines) + "\n"


def figure(result: dict, path: Path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    cells = result["cells"]
    shares = sorted({c["bad_share"] for c in cells})
    fig, axes = plt.subplots(1, len(shares), figsize=(6 * len(shares), 3.8), squeeze=False)
    for ax, s in zip(axes[0], shares, strict=True):
        cs = [c for c in cells if c["bad_share"] == s]
        names = result.get("learners", LEARNERS)
        vals = [[c["scores"][n]["solved"] for c in cs] for n in names]
        ax.bar(range(len(names)), [np.mean(v) for v in vals], color="tab:blue", alpha=0.6)
        for i, v in enumerate(vals):
            ax.plot([i] * len(v), v, "k.", ms=5)
        ax.set_xticks(
            range(len(names)), [LABELS[n] for n in names], rotation=35, ha="right", fontsize=7
        )
        ax.set_ylim(0, 1.05)
        ax.set_title(f"{s:.0%} bad demonstrators")
        ax.set_ylabel("solved ratio (seed mean; dots: seeds)")
    fig.suptitle(
        "LunarLander-v3 with Gymnasium's heuristic among " + ", ".join(KINDS[1:]) + " demonstrators"
    )
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/lunar")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--shares", type=float, nargs="+", default=[0.15, 0.3, 0.4])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--per-demonstrator", type=int, default=150)
    ap.add_argument("--quick", action="store_true", help="one seed at 15 %%, 20 episodes")
    ap.add_argument("--learners", nargs="+", choices=LEARNERS, default=list(LEARNERS))
    ap.add_argument(
        "--drop",
        nargs="+",
        choices=KINDS[1:],
        default=[],
        help="train every learner without these kinds' demonstrators (an ablation; the "
        "leverages are still estimated on all of them)",
    )
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    if args.quick:
        args.seeds, args.shares, args.episodes = [1], [0.15], 20
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # the recorded datasets live beside the results unless MINARI_DATASETS_PATH says where
    os.environ.setdefault("MINARI_DATASETS_PATH", str(out / "minari"))
    result = {
        "seeds": args.seeds,
        "episodes": args.episodes,
        "per_demonstrator": args.per_demonstrator,
        "network": {k: list(v) if isinstance(v, tuple) else v for k, v in NET.items()},
        "labels": LABELS,  # what the tables call each learner (examples/results/tables.py)
        "learners": args.learners,
        "drop": args.drop,
        "cells": [],
    }
    for s in args.seeds:
        for b in args.shares:
            cell = run_cell(s, b, args.episodes, args.per_demonstrator, args.learners, args.drop)
            result["cells"].append(cell)
            solved = {k: v["solved"] for k, v in cell["scores"].items()}
            print(
                f"seed {s}, {b:.0%} bad: AUC {cell['auc_good_vs_rest']:.2f}, solved {solved}",
                flush=True,
            )
    (out / "lunar.json").write_text(json.dumps(result, indent=1))
    (out / "lunar.md").write_text(render(result))
    figure(result, out / "lunar.png")
    print(render(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
