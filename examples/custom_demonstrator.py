"""A fourth demonstrator type beside the built-in ones, and its leverages.

"Drowsy" drivers make the safe driver's decisions but sway across their lane with their
own period and amplitude (time-dependent: the policy reads the step index) and, with a
small probability every step, lapse and drift to the right (random: the policy reads its
per-step key). They are collected with :class:`levjax.data.Demonstrator` next to safe,
inexperienced and aggressive drivers, and the pipeline's leverage recipe
(:func:`levjax.recipes.estimate_leverages`) rates all of them with no labels.

    python examples/custom_demonstrator.py --out out/custom      # ~1 min on 2 cores
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from levjax import data, recipes, sim
from levjax.experiment.figures import leverage_histogram
from levjax.experiment.metrics import leverage_summary


def drowsy_policy(params, features, key=None, step=None):
    """The safe driver's heading plus a sway ``amp sin(2π t / period)`` and, with
    probability ``lapse`` each step, a drift of 0.3 rad to the right."""
    base = sim.driver_policy(params["driver"], features)
    theta = jnp.arctan2(base[1], base[0])
    t = step * sim.DEFAULT_PARAMS.dt
    sway = params["amp"] * jnp.sin(2 * jnp.pi * t / params["period"])
    lapse = jax.random.bernoulli(key, params["lapse"])
    theta = theta + sway - 0.3 * lapse
    return jnp.stack([jnp.cos(theta), jnp.sin(theta)])


def drowsy_drivers(key, n: int) -> data.Demonstrator:
    k1, k2 = jax.random.split(key)
    safe = sim.DriverParams.typical("safe")
    driver = jax.tree_util.tree_map(lambda a: jnp.repeat(jnp.asarray(a)[None], n, 0), safe)
    params = {
        "driver": driver,
        "amp": jax.random.uniform(k1, (n,), minval=0.15, maxval=0.25),
        "period": jax.random.uniform(k2, (n,), minval=3.0, maxval=5.0),
        "lapse": jnp.full((n,), 0.05),
    }
    return data.Demonstrator("drowsy", drowsy_policy, params, noise=0.04, step_info=True)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/custom", help="output directory")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--partitions", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="tiny sizes (a smoke test)")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    mix = (
        {"safe": 3, "inexperienced": 1, "aggressive": 1}
        if args.quick
        else {"safe": 12, "inexperienced": 3, "aggressive": 3}
    )
    n_drowsy = 1 if args.quick else 3
    per = 20 if args.quick else 100
    key = jax.random.PRNGKey(args.seed)
    demos = data.collect_partitions(
        jax.random.fold_in(key, 1),
        args.partitions,
        sim.curved(400.0 if args.quick else 1000.0),
        mix,
        demonstrators=[drowsy_drivers(jax.random.fold_in(key, 2), n_drowsy)],
        per_demonstrator=per,
        num_cars=(6, 3) if args.quick else (30,),
        noise_scale=2.0,
        noise_time=1.0,
    )
    est = recipes.estimate_leverages(
        demos.x,
        demos.y,
        demos.demonstrator,
        max_points=100 if args.quick else 1000,
        steps=10 if args.quick else 200,
    )
    modes = np.asarray(demos.mode[:, ::per])
    summary = leverage_summary(est.gamma, modes, demos.mode_names)
    result = {
        "mode_names": list(demos.mode_names),
        "gamma": np.asarray(est.gamma).tolist(),
        "mode": modes.tolist(),
        "summary": summary,
    }
    (out / "custom_demonstrator.json").write_text(json.dumps(result, indent=1))
    names = np.asarray(demos.mode_names)[modes]
    leverage_histogram(est.gamma, out / "custom_demonstrator.png", labels=names)
    for name, st in summary["per_mode"].items():
        print(
            f"{name:<14} mean γ {st['mean']:+.2f}  [{st['min']:+.2f}, {st['max']:+.2f}]"
            f"  ({st['count']} demonstrators)"
        )
    return result


if __name__ == "__main__":
    main()
