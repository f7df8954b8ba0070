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
    opts = dict(hidden=(256, 256), epochs=60, batch_size=256, learning_rate=3e-3, schedule="cosine")
    fn, params = baselines.make_policy("bc", x, y, key=jax.random.PRNGKey(0), **opts)
    card = policies.make_card("bc", "custom", params, x=x, y=y, extra={"source": "good only"})
    target = Path(args.out) / f"bc-good-{args.obs}.npz"
    policies.save(target, fn, params, card)
    print(f"wrote {target}")


def fly(args) -> None:
    """Held-out episodes with a policy file (or the expert): crash share, speed, lane changes."""
    env = make_env(args.obs, args.duration)
    if args.expert:
        driver = Driver("good", np.random.default_rng(0))
    else:
        from levjax import policies

        fn, params, _ = policies.load(args.policy)
    crashes, speeds, changes = [], [], []
    for ep in range(args.episodes):
        obs, _ = env.reset(seed=10_000_000 + ep)
        if args.expert:
            driver.reset()
        done, crashed, lanes, v = False, False, [], []
        while not done:
            if args.expert:
                a = driver.act(env)
            else:
                a = np.clip(np.asarray(fn(params, np.asarray(obs, np.float64).ravel())), -1, 1)
            obs, _, term, trunc, info = env.step(a)
            done, crashed = term or trunc, bool(info["crashed"])
            lanes.append(env.unwrapped.vehicle.lane_index[2])
            v.append(env.unwrapped.vehicle.speed)
        crashes.append(crashed)
        speeds.append(float(np.mean(v)))
        changes.append(int(np.sum(np.diff(lanes) != 0)))
    print(
        json.dumps(
            {
                "episodes": args.episodes,
                "crash_share": float(np.mean(crashes)),
                "mean_speed": float(np.mean(speeds)),
                "lane_changes_per_episode": float(np.mean(changes)),
            }
        )
    )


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
    args = ap.parse_args(argv)
    if args.command == "fly" and not (args.expert or args.policy):
        ap.error("fly needs a policy file or --expert")
    {"record": record, "bc-good": good_bc, "fly": fly}[args.command](args)


if __name__ == "__main__":
    main()
