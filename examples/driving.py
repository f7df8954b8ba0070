"""One rollout per demonstrator mode on the curved track, plotted over the track and cars
(the paper's Fig. 4 style): safe (blue), inexperienced (green), aggressive (red).

    python examples/driving.py --out out
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from levjax import sim


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", help="output directory (default: out/)")
    ap.add_argument("--cars", type=int, default=20, help="number of static cars")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    track = sim.curved(1000.0)
    key = jax.random.PRNGKey(args.seed)
    k_sc, k_drv = jax.random.split(key)
    scenario = jax.tree_util.tree_map(
        lambda a: jnp.repeat(a[:1], 3, 0), sim.sample_scenarios(k_sc, 1, args.cars, track)
    )
    drivers = sim.sample_demonstrators(k_drv, {"safe": 1, "inexperienced": 1, "aggressive": 1})
    run = sim.make_batched_rollout(sim.driver_policy, policy_axis=0)
    traj = run(drivers, scenario, track)
    summary = {}
    for mode, name in enumerate(("safe", "inexperienced", "aggressive")):
        act = np.asarray(traj.active[mode])
        summary[name] = {
            "collided": bool(np.asarray(traj.collision[mode]).any()),
            "distance_m": float(np.asarray(traj.states[mode, :, 0])[act].max()),
            "mean_abs_lane_deviation_m": float(np.abs(np.asarray(traj.lane_dev[mode]))[act].mean()),
        }
    (out / "driving.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed (pip install 'levjax[plot]'): figure skipped")
        return summary
    fig, ax = plt.subplots(figsize=(11, 5))
    s = jnp.linspace(0.0, float(track.length), 800)
    edges, dividers = sim.lane_lines()
    for d, style in [(d, "k-") for d in edges] + [(d, "k--") for d in dividers]:
        x, y, _ = sim.to_cartesian(track, s, jnp.full_like(s, d), jnp.zeros_like(s))
        ax.plot(x, y, style, lw=0.8 if style == "k--" else 1.2)
    sc0 = jax.tree_util.tree_map(lambda a: np.asarray(a[0]), scenario)
    for cs, cl in zip(sc0.car_s[sc0.car_valid], sc0.car_lane[sc0.car_valid], strict=True):
        x, y, th = (float(v) for v in sim.to_cartesian(track, cs, sim.lane_centre(cl), 0.0))
        corner_x, corner_y, length, width = sim.car_box(x, y)
        rect = matplotlib.patches.Rectangle(
            (corner_x, corner_y),
            length,
            width,
            angle=np.degrees(th),
            rotation_point="center",
            color="0.4",
        )
        ax.add_patch(rect)
    for mode, color in enumerate(("tab:blue", "tab:green", "tab:red")):
        act = np.asarray(traj.active[mode])
        st = np.asarray(traj.states[mode])[act]
        x, y, _ = sim.to_cartesian(track, st[:, 0], st[:, 1], st[:, 2])
        name = ("safe", "inexperienced", "aggressive")[mode]
        ax.plot(x, y, color=color, lw=1.5, ls=":" if summary[name]["collided"] else "-", label=name)
    ax.set_aspect("equal")
    ax.legend(loc="upper left")
    ax.set_title(f"Demonstrators on the curved track, {args.cars} cars (dotted: collided)")
    fig.tight_layout()
    path = out / "driving.png"
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")
    return summary


if __name__ == "__main__":
    main()
