"""Simulator throughput: ego steps per second of batched rollouts, against plain NumPy.

    python benchmarks/simulator.py           # batches of 1,024 and 8,192 rollouts
    python benchmarks/simulator.py --quick   # batch 1,024 only

Every rollout drives a safe demonstrator (``sim.driver_policy``) over a 1,000 m track
with 30 static cars for the whole episode (501 steps at 10 Hz), float32, once on one CPU
device and once spread over one CPU device per core (``make_batched_rollout(devices=)``;
the script asks XLA for ``os.cpu_count()`` host devices before JAX starts). The baseline is
the same simulator on the straight track written as a plain NumPy loop over rollouts
and time steps (vectorised over cars only), timed on a few rollouts and scaled; its
trajectories are checked against the JAX ones. Run times are the best of 3; compile time
is printed apart.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

# one CPU device per core, for the spread rows (must be set before JAX starts)
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")

import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from _util import table  # noqa: E402

from levjax import sim  # noqa: E402

P = sim.SimParams()


def numpy_rollout(dp, car_s, car_lane, car_valid, start_lane, T, length):
    """The straight-track simulator, one rollout, in NumPy (the baseline)."""
    s, d, psi = 0.0, (start_lane - 1) * 3.5, 0.0
    rel_lanes = np.array([1, 0, -1])
    out = np.zeros((T, 3))
    for t in range(T):  # the baseline's time loop
        out[t] = s, d, psi
        lane = int(np.clip(np.round(d / 3.5 + 1), 0, 2))
        dev = d - (lane - 1) * 3.5
        gap = car_s - s
        front = np.full(3, P.sensor_range)
        for j, r in enumerate(rel_lanes):
            m = car_valid & (car_lane == lane + r) & (gap > 0)
            if m.any():
                front[j] = min(max((gap[m] - P.car_length).min(), 0.0), P.sensor_range)
            if not 0 <= lane + r < 3:
                front[j] = 0.0
        fl, fc, fr = front
        blocked = fc < dp["threshold"]
        left_better = fl > fr or (fl == fr and dp["prefer_left"])
        target = 0.0
        if blocked and left_better and fl > fc:
            target = 3.5
        elif blocked and not left_better and fr > fc:
            target = -3.5
        target -= dp["offset"]
        theta = np.clip(
            np.arctan2(target - dev, dp["lookahead"]), -dp["max_angle"], dp["max_angle"]
        )
        err = np.arctan2(np.sin(theta - psi), np.cos(theta - psi))
        w = np.clip(P.heading_gain * err, -P.max_omega, P.max_omega)
        h, v = P.dt, P.speed
        if abs(w) < 1e-9:
            s, d = s + v * h * np.cos(psi), d + v * h * np.sin(psi)
        else:
            s, d = (
                s + v / w * (np.sin(psi + w * h) - np.sin(psi)),
                d - v / w * (np.cos(psi + w * h) - np.cos(psi)),
            )
        psi = psi + w * h
        ext_s = 0.5 * P.car_length * abs(np.cos(psi)) + 0.5 * P.car_width * abs(np.sin(psi))
        ext_d = 0.5 * P.car_length * abs(np.sin(psi)) + 0.5 * P.car_width * abs(np.cos(psi))
        hit = (
            car_valid
            & (np.abs(car_s - s) < ext_s + P.car_length / 2)
            & (np.abs((car_lane - 1) * 3.5 - d) < ext_d + P.car_width / 2)
        )
        if hit.any() or abs(d) > 5.25 or s >= length:
            out[t + 1 :] = s, d, psi
            break
    return out


def every_car_rollout(policy_fn, pp, scenario, track, T):
    """The rollout before per-lane sorted stations (features and collisions from every
    car each step, env.features / env.step): the in-run baseline of the JAX rows."""
    from jax import lax

    from levjax.sim import env

    def body(state, _):
        feat = env.features(state, scenario, P, "front")
        act = policy_fn(pp, feat)
        theta = jax.numpy.arctan2(act[1], act[0])
        executed = jax.numpy.stack([jax.numpy.cos(theta), jax.numpy.sin(theta)])
        new = env.step(state, executed, scenario, track, P)
        return new, (jax.numpy.stack([state.s, state.d, state.psi]), feat, act)

    return lax.scan(body, env.reset(scenario), None, length=T)[1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="batch 1,024 only")
    args = ap.parse_args(argv)
    batches = [1024] if args.quick else [1024, 8192]
    driver = sim.sample_demonstrators(jax.random.PRNGKey(0), {"safe": 1})
    runs = {1: sim.make_batched_rollout(sim.driver_policy)}
    if len(jax.devices()) > 1:
        runs[len(jax.devices())] = sim.make_batched_rollout(
            sim.driver_policy, devices=jax.devices()
        )
    dp1 = jax.tree_util.tree_map(lambda a: a[0], driver)
    rows = []
    base_rate = None
    for name, track in (("straight", sim.straight(1000.0)), ("curved", sim.curved(1000.0))):
        T = sim.num_steps(track, P)
        for B, (ndev, run) in [(B, r) for B in batches for r in runs.items()]:
            sc = sim.sample_scenarios(jax.random.PRNGKey(B), B, 30, track)
            t0 = time.perf_counter()
            jax.block_until_ready(run(dp1, sc, track))
            first = time.perf_counter() - t0
            dt = float("inf")
            for _ in range(3):  # best of 3: the machine's speed drifts between runs
                t0 = time.perf_counter()
                tr = jax.block_until_ready(run(dp1, sc, track))
                dt = min(dt, time.perf_counter() - t0)
            rate = B * T / dt
            note = ""
            if ndev == 1:
                old = jax.jit(
                    jax.vmap(
                        lambda sc, track=track, T=T: every_car_rollout(
                            sim.driver_policy, dp1, sc, track, T
                        )
                    )
                )
                jax.block_until_ready(old(sc))
                t0 = time.perf_counter()
                jax.block_until_ready(old(sc))
                old_dt = time.perf_counter() - t0
                note = f"{old_dt / dt:.2f}x the every-car rollout; "
            if name == "straight" and base_rate is None:
                k = 4
                npd = {
                    f: np.asarray(getattr(dp1, f))
                    for f in ("threshold", "offset", "lookahead", "max_angle", "prefer_left")
                }
                t0 = time.perf_counter()
                ref = [
                    numpy_rollout(
                        npd,
                        *(
                            np.asarray(getattr(sc, f)[i])
                            for f in ("car_s", "car_lane", "car_valid")
                        ),
                        int(sc.start_lane[i]),
                        T,
                        1000.0,
                    )
                    for i in range(k)
                ]
                base_rate = k * T / (time.perf_counter() - t0)
                diffs = np.concatenate(
                    [np.abs(np.asarray(tr.states[i]) - ref[i]).ravel() for i in range(k)]
                )
                note += (
                    f"vs NumPy: median |diff| {np.median(diffs):.0e}, max {diffs.max():.2f} "
                    "(float32 vs float64 can start a lane change one step apart)"
                )
            rows.append(
                [
                    name,
                    f"{B:,}",
                    str(ndev),
                    f"{first - dt:.1f}",
                    f"{dt:.2f}",
                    f"{rate / 1e6:.2f} M",
                    f"{base_rate / 1e3:.1f} k",
                    f"{rate / base_rate:.0f}x",
                    note,
                ]
            )
    print(
        f"simulator, float32, 30 cars, {T} steps per rollout, jax {jax.__version__}, "
        f"{os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}"
    )
    print(
        table(
            [
                "track",
                "batch",
                "devices",
                "compile s",
                "run s",
                "ego-steps/s",
                "NumPy loop steps/s",
                "ratio",
                "note",
            ],
            rows,
        )
    )


if __name__ == "__main__":
    main()
