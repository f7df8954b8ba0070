"""Demonstrations from highway-env's own drivers, into a Minari dataset, for levjax.

``record`` drives highway-env's ``highway-v0`` (three lanes, 20 vehicles, continuous
actions at 5 Hz, 30 s episodes) with demonstrators of three kinds and records every step
with ``minari.DataCollector``, the demonstrator's id in the step infos (``"who"``):

* ``good``: highway-env's own rule-based driver — IDM for speed, MOBIL for lane changes —
  its action read from an ``IDMVehicle`` at the ego's state, exactly as its ``act()``
  computes it (acceleration / 5 m/s², steering / (π/4): the continuous action's scale);
* ``reckless``: the same model with a short headway (0.3 s, 2 m), no politeness, no
  minimum gain or delay for a lane change and a target speed of 35 m/s;
* ``sloppy``: the good driver's action two steps late, with Gaussian steering noise
  (standard deviation 0.3 of the range).

Then, from the shell::

    python examples/highway_demos.py record --out out/highway --obs kinematics
    levjax leverages minari:out/highway/kinematics --demonstrator who --out out/highway/lev.json
    levjax train minari:out/highway/kinematics --demonstrator who \\
        --leverages out/highway/lev.json --out out/highway/policy.npz
    python examples/highway_demos.py fly out/highway/policy.npz --obs kinematics

``study`` does all of it over several recording seeds (14 good drivers, 3 reckless and 3
sloppy by default: 30 % bad) and writes one table, ``OUT/study-{obs}.md``::

    python examples/highway_demos.py study --out out/highway-study --seeds 0 1 2

``bc-good`` trains BC on the good demonstrators alone (the reference: what a learner
that knew the labels would do); ``fly`` drives a levjax policy file (or highway-env's
own driver, ``--expert``) in the same environment on held-out seeds and prints its
collision share, mean speed and lane changes. ``--obs lidar`` records highway-env's
``LidarObservation`` (16 cells) instead of its kinematics (5 vehicles x 5 features).
Needs the ``highway`` and ``minari`` extras.
"""

from __future__ import annotations

import argparse
import json
import os
from collections import deque
from pathlib import Path

import numpy as np

#: highway-env's continuous action scale (ContinuousAction's defaults)
ACC_RANGE, STEER_RANGE = 5.0, np.pi / 4
#: kind -> IDMVehicle attributes the driver changes, and its sloppiness (delay, noise)
KINDS = {
    "good": ({}, 0, 0.0),
    "reckless": (
        dict(
            TIME_WANTED=0.3,
            DISTANCE_WANTED=2.0,
            POLITENESS=0.0,
            LANE_CHANGE_MIN_ACC_GAIN=0.0,
            LANE_CHANGE_DELAY=0.0,
            LANE_CHANGE_MAX_BRAKING_IMPOSED=20.0,
            target_speed=35.0,
        ),
        0,
        0.0,
    ),
    "sloppy": ({}, 2, 0.3),
}
OBS = {
    "kinematics": {"type": "Kinematics"},
    "lidar": {"type": "LidarObservation", "cells": 16, "maximum_range": 60.0},
}


def make_env(obs: str, duration: float = 30.0):
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    config = {
        "observation": OBS[obs],
        "action": {"type": "ContinuousAction"},
        "lanes_count": 3,
        "vehicles_count": 20,
        "duration": duration,
        "policy_frequency": 5,
    }
    return gym.make("highway-v0", config=config)


class Driver:
    """highway-env's IDM/MOBIL driver at the ego's state (``KINDS[kind]``)."""

    def __init__(self, kind: str, rng: np.random.Generator):
        self.changes, self.delay, self.noise = KINDS[kind]
        self.rng = rng

    def reset(self):
        self.expert = None
        self.queue: deque = deque()

    def act(self, env) -> np.ndarray:
        from highway_env.vehicle.behavior import IDMVehicle

        u = env.unwrapped
        ego = u.vehicle
        if self.expert is None:
            self.expert = IDMVehicle(u.road, ego.position, ego.heading, ego.speed)
            self.expert.target_lane_index = ego.lane_index
            for name, value in self.changes.items():
                setattr(self.expert, name, value)
        e = self.expert
        e.position, e.heading, e.speed = ego.position.copy(), ego.heading, ego.speed
        e.on_state_update()  # its lane from its position
        e.timer += 1.0 / u.config["policy_frequency"]
        # its neighbours are the road's vehicles without the ego (it stands in for it)
        i = u.road.vehicles.index(ego)
        u.road.vehicles[i] = e
        try:
            e.act()
        finally:
            u.road.vehicles[i] = ego
        a = np.array([e.action["acceleration"] / ACC_RANGE, e.action["steering"] / STEER_RANGE])
        self.queue.append(a)
        a = self.queue[0] if len(self.queue) > self.delay else self.queue[-1]
        if len(self.queue) > self.delay:
            self.queue.popleft()
        a = a + np.array([0.0, self.noise]) * self.rng.normal(size=2)
        return np.clip(a, -1.0, 1.0).astype(np.float32)


class _Who:
    """Adds the demonstrator's id to every step's infos."""

    def __init__(self, env):
        import gymnasium as gym

        class Wrapper(gym.Wrapper):
            who = 0

            def reset(self, **kw):
                obs, _ = self.env.reset(**kw)
                return obs, {"who": self.who, "crashed": False}  # the same keys every step

            def step(self, action):
                obs, r, term, trunc, info = self.env.step(action)
                return obs, r, term, trunc, {"who": self.who, "crashed": bool(info["crashed"])}

        self.env = Wrapper(env)


def record(args) -> None:
    from minari import DataCollector

    os.environ["MINARI_DATASETS_PATH"] = str(Path(args.out).resolve())
    who = _Who(make_env(args.obs, args.duration)).env
    collector = DataCollector(who, record_infos=True)
    rng = np.random.default_rng(args.seed)
    plan = [
        k
        for k, n in (("good", args.good), ("reckless", args.reckless), ("sloppy", args.sloppy))
        for _ in range(n)
    ]
    ended = {k: [] for k in KINDS}
    for d, kind in enumerate(plan):
        who.who = d
        driver = Driver(kind, rng)
        for ep in range(args.episodes):
            driver.reset()
            collector.reset(seed=args.seed * 100_000 + d * 100 + ep)
            done, crashed = False, False
            while not done:
                _, _, term, trunc, info = collector.step(driver.act(collector))
                done, crashed = term or trunc, bool(info["crashed"])
            ended[kind].append(crashed)
    collector.create_dataset(
        dataset_id=f"levjax/highway-{args.obs}-v0",
        algorithm_name="highway-env IDM/MOBIL, reckless and sloppy drivers",
        description=f"demonstrators {plan} (infos['who'] is the index)",
    )
    summary = {
        "kinds": plan,
        "crash_share": {k: float(np.mean(v)) for k, v in ended.items() if v},
        "dataset": str(Path(args.out) / "levjax" / f"highway-{args.obs}-v0"),
    }
    (Path(args.out) / f"plan-{args.obs}.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))


def good_bc(args) -> None:
    """BC trained on the good demonstrators alone (the kinds ``record`` wrote beside the
    dataset): the reference a leveraged learner should match."""
    import jax

    from levjax import baselines, data, policies

    jax.config.update("jax_enable_x64", True)
    plan = json.loads((Path(args.out) / f"plan-{args.obs}.json").read_text())
    table = data.from_minari(plan["dataset"], demonstrator="who")
    good = np.isin(
        table.labels[table.groups], [i for i, k in enumerate(plan["kinds"]) if k == "good"]
    )
    x, y = table.x[good], table.y[good]
    opts = dict(
        hidden=(256, 256),
        epochs=60,
        batch_size=min(256, len(x)),
        learning_rate=3e-3,
        schedule="cosine",
    )
    fn, params = baselines.make_policy("bc", x, y, key=jax.random.PRNGKey(0), **opts)
    card = policies.make_card("bc", "custom", params, x=x, y=y, extra={"source": "good only"})
    target = Path(args.out) / f"bc-good-{args.obs}.npz"
    policies.save(target, fn, params, card)
    print(f"wrote {target}")


def flight(policy, obs: str, episodes: int = 30, duration: float = 30.0) -> dict:
    """Held-out episodes (seeds 10,000,000 + i, never recorded) with a policy file, or
    highway-env's own driver for ``policy=None``: crash share, speed, lane changes."""
    expert = policy is None
    env = make_env(obs, duration)
    if expert:
        driver = Driver("good", np.random.default_rng(0))
    else:
        import jax

        from levjax import policies

        fn, params, _ = policies.load(policy)
        act = jax.jit(fn)  # one compiled program for every step
    crashes, speeds, changes = [], [], []
    for ep in range(episodes):
        obs_, _ = env.reset(seed=10_000_000 + ep)
        if expert:
            driver.reset()
        done, crashed, lanes, v = False, False, [], []
        while not done:
            if expert:
                a = driver.act(env)
            else:
                a = np.clip(np.asarray(act(params, np.asarray(obs_, np.float64).ravel())), -1, 1)
            obs_, _, term, trunc, info = env.step(a)
            done, crashed = term or trunc, bool(info["crashed"])
            lanes.append(env.unwrapped.vehicle.lane_index[2])
            v.append(env.unwrapped.vehicle.speed)
        crashes.append(crashed)
        speeds.append(float(np.mean(v)))
        changes.append(int(np.sum(np.diff(lanes) != 0)))
    return {
        "episodes": episodes,
        "crash_share": float(np.mean(crashes)),
        "mean_speed": float(np.mean(speeds)),
        "lane_changes_per_episode": float(np.mean(changes)),
    }


def fly(args) -> None:
    """Held-out episodes with a policy file (or the expert): crash share, speed, lane changes."""
    print(
        json.dumps(
            flight(None if args.expert else args.policy, args.obs, args.episodes, args.duration)
        )
    )


def _levjax(*argv: str) -> float:
    """Run the levjax command line (as a user would) and return its seconds."""
    import subprocess
    import sys
    import time

    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "levjax.cli", *argv], check=True)
    return time.perf_counter() - t0


def study(args) -> None:
    """The whole path on ``--seeds`` recordings: record each (unless its folder has one),
    ``levjax leverages`` (AUC of the good drivers against the rest, mean leverage per
    kind), ``levjax train --leverages`` with every ``--learners`` and BC on the good
    drivers alone, each flown on the same held-out episodes, and highway-env's own
    driver; writes ``OUT/study-{obs}.json`` and ``.md`` (mean [min-max] over seeds)."""
    from levjax.experiment import auc

    root = Path(args.out)
    runs = []
    for seed in args.seeds:
        d = root / f"seed-{seed}"
        plan_file = d / f"plan-{args.obs}.json"
        if not plan_file.exists():
            record(argparse.Namespace(**{**vars(args), "out": str(d), "seed": seed}))
        plan = json.loads(plan_file.read_text())
        dataset = f"minari:{plan['dataset']}"
        lev_file = d / f"leverages-{args.obs}.json"
        lev_s = _levjax(
            "leverages", dataset, "--demonstrator", "who", "--out", str(lev_file), "--no-plot"
        )
        lev = json.loads(lev_file.read_text())
        gamma = dict(zip(lev["demonstrator"], lev["leverage"], strict=True))
        kinds = plan["kinds"]
        g = np.array([gamma[i] for i in range(len(kinds))])
        good = np.array([k == "good" for k in kinds])
        run = {
            "seed": seed,
            "kinds": kinds,
            "recorded_crash_share": plan["crash_share"],
            "leverage_s": lev_s,
            "auc": auc(g, good),
            "leverage_by_kind": {k: g[np.array(kinds) == k].tolist() for k in KINDS if k in kinds},
            "flights": {},
        }
        for learner in args.learners:
            pol = d / f"{learner}-{args.obs}.npz"
            train_s = _levjax(
                "train",
                dataset,
                "--demonstrator",
                "who",
                "--leverages",
                str(lev_file),
                "--learner",
                learner,
                "--out",
                str(pol),
            )
            run["flights"][learner] = {
                "train_s": train_s,
                **flight(str(pol), args.obs, args.flights, args.duration),
            }
        good_bc(argparse.Namespace(out=str(d), obs=args.obs))
        run["flights"]["bc-good"] = flight(
            str(d / f"bc-good-{args.obs}.npz"), args.obs, args.flights
        )
        runs.append(run)
        print(json.dumps(run), flush=True)
    expert = flight(None, args.obs, args.flights, args.duration)
    out = {"obs": args.obs, "episodes": args.flights, "runs": runs, "expert": expert}
    (root / f"study-{args.obs}.json").write_text(json.dumps(out, indent=1))
    (root / f"study-{args.obs}.md").write_text(study_table(out))
    print((root / f"study-{args.obs}.md").read_text())


def overlap(table, kinds, lengthscale=None, chunk: int = 2048) -> dict:
    """Where each kind of demonstrator can be told from the good ones, from the recording
    alone (no learner): in the inputs standardised over every step (as levjax's learners
    see them), each step's nearest step of a *good* demonstrator other than its own.

    ``lengthscale`` (the leverage GP's, for standardised inputs, as ``levjax leverages``
    writes it) divides the standardised inputs: distances in that kernel's own metric.
    ``radius`` is the 95th percentile of the good drivers' own nearest-other-good
    distances. Per kind: ``unseen``, its share of steps farther than ``radius`` from every
    good step (states no good driver showed: a leverage cannot be identified there), and
    ``action_gap`` / ``action_gap_unseen``, the mean distance between its action and that
    nearest good step's action among its steps within / beyond ``radius`` (for ``good``
    itself, the gap between two good drivers: the noise floor).

    Examples:
        >>> import numpy as np
        >>> from types import SimpleNamespace
        >>> x = np.r_[np.zeros((4, 1)), np.ones((4, 1)) * 0.1, np.ones((2, 1)) * 5]
        >>> y = np.r_[np.zeros((8, 1)), np.ones((2, 1))]
        >>> who = np.repeat([0, 1, 2], [4, 4, 2])
        >>> t = SimpleNamespace(x=x, y=y, labels=np.arange(3), groups=who)
        >>> o = overlap(t, ["good", "good", "reckless"])
        >>> o["reckless"]["unseen"], o["good"]["unseen"]
        (1.0, 0.0)
    """
    x = np.asarray(table.x, np.float64)
    x = (x - x.mean(0)) / np.where(x.std(0) > 0, x.std(0), 1.0)
    if lengthscale is not None:
        x = x / np.asarray(lengthscale, np.float64)
    y = np.asarray(table.y, np.float64)
    who = np.asarray(table.labels)[np.asarray(table.groups)].astype(int)
    kind = np.asarray(kinds)[who]
    g = np.flatnonzero(kind == "good")
    xg, sq_g = x[g], (x[g] ** 2).sum(1)
    near = np.empty(len(x), np.int64)
    dist = np.empty(len(x))
    for lo in range(0, len(x), chunk):
        rows = slice(lo, lo + chunk)
        d2 = (x[rows] ** 2).sum(1)[:, None] - 2 * x[rows] @ xg.T + sq_g[None]
        d2[who[rows, None] == who[g][None]] = np.inf  # never the demonstrator itself
        j = d2.argmin(1)
        near[rows], dist[rows] = g[j], np.sqrt(np.maximum(d2[np.arange(len(j)), j], 0.0))
    radius = float(np.percentile(dist[g], 95))
    gap = np.linalg.norm(y - y[near], axis=1)
    out = {"radius": radius}
    for k in dict.fromkeys(kinds):
        m = kind == k
        seen = m & (dist <= radius)
        out[k] = {
            "steps": int(m.sum()),
            "unseen": float(np.mean(dist[m] > radius)),
            "action_gap": _mean(gap[seen]),
            "action_gap_unseen": _mean(gap[m & ~seen]),
        }
    return out


def _mean(a) -> float:
    return float(a.mean()) if a.size else float("nan")


def overlaps(args) -> None:
    """:func:`overlap` for each seed's recording under ``OUT/seed-N`` (as ``study``
    wrote them): ``OUT/overlap-{obs}.json`` and a markdown table beside it."""
    from levjax import data

    root, runs = Path(args.out), []
    for seed in args.seeds:
        plan = json.loads((root / f"seed-{seed}" / f"plan-{args.obs}.json").read_text())
        table = data.from_minari(plan["dataset"], demonstrator="who")
        run = {"seed": seed, **overlap(table, plan["kinds"])}
        lev = root / f"seed-{seed}" / f"leverages-{args.obs}.json"
        if lev.exists():  # the same in the leverage GP's metric
            ls = json.loads(lev.read_text())["hyperparameters"]["lengthscale"]
            run["kernel"] = overlap(table, plan["kinds"], lengthscale=ls)
        runs.append(run)
    kinds = [k for k in KINDS if k in runs[0]]
    lines = [
        f"# Where the kinds differ from the good drivers: {args.obs}, seeds {args.seeds}",
        "",
        "Per kind, mean over seeds [min–max]: the share of its steps farther from every "
        "good step than the good drivers' own 95th-percentile nearest-neighbour distance "
        "(standardised inputs; then again with them divided by the leverage GP's "
        "lengthscales, the kernel's own metric), and the action distance to the nearest "
        "good step within and beyond that radius (good: between two good drivers).",
        "",
        "| kind | steps | unseen by good drivers | action gap, shared states | "
        "action gap, unseen states |",
        "|---|---|---|---|---|",
    ]
    metrics = [("standardised", lambda r: r)]
    if all("kernel" in r for r in runs):
        metrics.append(("leverage GP's lengthscales", lambda r: r["kernel"]))
    for metric, pick in metrics:
        for k in kinds:
            got = [pick(r)[k] for r in runs]
            col = [_spread([g[f] for g in got]) for f in ("unseen", "action_gap")]
            col.append(_spread([g["action_gap_unseen"] for g in got]))
            steps = _spread([g["steps"] for g in got], "{:.0f}")
            lines.append(f"| {k} ({metric}) | {steps} | " + " | ".join(col) + " |")
    (root / f"overlap-{args.obs}.json").write_text(json.dumps(runs, indent=1))
    (root / f"overlap-{args.obs}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def _spread(values, fmt="{:.2f}") -> str:
    """``mean [min–max]`` of the finite ``values`` (one value: itself; none: —)."""
    a = np.asarray(values, np.float64)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return "—"
    if a.size == 1:
        return fmt.format(a[0])
    return f"{fmt.format(a.mean())} [{fmt.format(a.min())}–{fmt.format(a.max())}]"


def study_table(out: dict) -> str:
    """The study's markdown: leverages, then every driver's flights (mean [min-max])."""
    spread = _spread
    runs = out["runs"]
    seeds = [r["seed"] for r in runs]
    kinds = runs[0]["leverage_by_kind"]
    lines = [
        f"# highway-env's drivers through levjax: {out['obs']} observations, seeds {seeds}",
        "",
        f"Demonstrators {dict((k, runs[0]['kinds'].count(k)) for k in kinds)}, "
        f"{out['episodes']} held-out episodes per driver; mean over seeds [min–max].",
        "",
        "| | "
        + " | ".join(f"mean leverage: {k}" for k in kinds)
        + " | AUC (good vs the rest) | seconds |",
        "|---|" + "---|" * (len(kinds) + 2),
        "| leverages | "
        + " | ".join(spread([np.mean(r["leverage_by_kind"][k]) for r in runs]) for k in kinds)
        + f" | {spread([r['auc'] for r in runs])} | "
        + f"{spread([r['leverage_s'] for r in runs], '{:.0f}')} |",
        "",
        "| driver | crash share | mean speed (m/s) | lane changes per episode | train (s) |",
        "|---|---|---|---|---|",
    ]
    for name in runs[0]["flights"]:
        f = [r["flights"][name] for r in runs]
        train = spread([x["train_s"] for x in f], "{:.0f}") if "train_s" in f[0] else "—"
        lines.append(
            f"| {name} | {spread([x['crash_share'] for x in f])} | "
            f"{spread([x['mean_speed'] for x in f], '{:.1f}')} | "
            f"{spread([x['lane_changes_per_episode'] for x in f], '{:.1f}')} | {train} |"
        )
    e = out["expert"]
    lines.append(
        f"| highway-env's IDM/MOBIL | {e['crash_share']:.2f} | {e['mean_speed']:.1f} | "
        f"{e['lane_changes_per_episode']:.1f} | — |"
    )
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record", help="record the demonstrators into a Minari dataset")
    r.add_argument("--out", default="out/highway")
    r.add_argument("--obs", choices=list(OBS), default="kinematics")
    r.add_argument("--good", type=int, default=10)
    r.add_argument("--reckless", type=int, default=3)
    r.add_argument("--sloppy", type=int, default=3)
    r.add_argument("--episodes", type=int, default=4)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--duration", type=float, default=30.0, help="seconds per episode")
    b = sub.add_parser("bc-good", help="BC on the good demonstrators alone (a reference)")
    b.add_argument("--out", default="out/highway")
    b.add_argument("--obs", choices=list(OBS), default="kinematics")
    f = sub.add_parser("fly", help="drive a policy file on held-out seeds")
    f.add_argument("policy", nargs="?")
    f.add_argument("--obs", choices=list(OBS), default="kinematics")
    f.add_argument("--episodes", type=int, default=30)
    f.add_argument("--expert", action="store_true", help="highway-env's own driver instead")
    f.add_argument("--duration", type=float, default=30.0, help="seconds per episode")
    st = sub.add_parser("study", help="record seeds, estimate, train, fly: one table")
    st.add_argument("--out", default="out/highway-study")
    st.add_argument("--obs", choices=list(OBS), default="kinematics")
    st.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    st.add_argument("--good", type=int, default=14)
    st.add_argument("--reckless", type=int, default=3)
    st.add_argument("--sloppy", type=int, default=3)
    st.add_argument("--episodes", type=int, default=4, help="recorded per demonstrator")
    st.add_argument("--duration", type=float, default=30.0, help="seconds per episode")
    st.add_argument("--flights", type=int, default=30, help="held-out episodes per driver")
    st.add_argument(
        "--learners",
        nargs="+",
        default=["leveraged_dnn_distilled", "leveraged_dnn_distilled_ensemble", "bc"],
    )
    o = sub.add_parser("overlap", help="where each kind's states and actions differ")
    o.add_argument("--out", default="out/highway-study", help="the study's folder")
    o.add_argument("--obs", choices=list(OBS), default="kinematics")
    o.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args(argv)
    if args.command == "fly" and not (args.expert or args.policy):
        ap.error("fly needs a policy file or --expert")
    commands = {"record": record, "bc-good": good_bc, "fly": fly, "study": study}
    commands["overlap"] = overlaps
    commands[args.command](args)


if __name__ == "__main__":
    main()
