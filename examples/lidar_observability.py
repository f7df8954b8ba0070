"""Does the lidar say what the safe drivers do? Their actions predicted from each
observation of the same drives, by their nearest neighbours.

The lidar study (``examples/lidar_study.py --features lidar --leverages-from front``)
trains every learner on highway-env's 16-cell lidar alone, with leverages estimated on
the four features the demonstrators drive by, and all of them collide, the DWBC oracle
(told who is safe) included. This asks whether any learner could do better from that
observation: on the safe demonstrators' states of one pipeline collection (the paper
scale: 14 safe drivers of 20 per partition, 10 partitions), each state's action is
predicted by the mean action of its ``k`` nearest other safe states, in the
standardised front features (4-d) and in the lidar (32-d) of the same states. An
observation that determines the drivers' decision gives a small leave-one-out heading
error; one that does not, a large one where the decision is made. It also counts how
often the lidar's forward cell (22.5 degrees wide, centred on the lane direction) sees a
car within the drivers' lane-change distance while the ego's own lane is free that far:
at 30 m that cell spans more than the three lanes.

Reads (or makes) the two collections with the pipeline's stages in
``RUN/seed-S/cache`` (the lidar study's output: nothing is recomputed there) and writes
``OUT/observability.{json,md}``. Run::

    python examples/lidar_observability.py --run examples/results/lidar-only \\
        --out examples/results/lidar-only --seeds 0 1 2

(under a minute per seed from a finished study's cache.)
"""

from __future__ import annotations

import argparse
import json
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

#: the built-in drivers change lanes when the car ahead is nearer than their own
#: threshold, drawn from 30-36 m (levjax.sim.RANGES)
THRESHOLD = (30.0, 36.0)
#: a demonstrated heading beyond this (rad) is a lane change under way
TURNING = 0.1


def heading(a) -> np.ndarray:
    """The angle of ``(cos θ, sin θ)``-like rows."""
    a = np.asarray(a)
    return np.arctan2(a[..., 1], a[..., 0])


def standardise(x) -> np.ndarray:
    """``x`` z-scored per column; columns that never change are dropped."""
    x = np.asarray(x, np.float64)
    std = x.std(axis=0)
    keep = std > 0
    return (x[:, keep] - x[:, keep].mean(axis=0)) / std[keep]


@partial(jax.jit, static_argnames=("k", "chunk"))
def _neighbours(x, *, k: int, chunk: int):
    n = x.shape[0]
    pad = -n % chunk
    q = jnp.concatenate([jnp.arange(n), jnp.zeros(pad, int)]).reshape(-1, chunk)
    sq = jnp.sum(x * x, axis=1)

    def one(idx):
        d = sq[idx, None] + sq[None, :] - 2.0 * x[idx] @ x.T
        d = d.at[jnp.arange(chunk), idx].set(jnp.inf)  # leave the state itself out
        return jax.lax.top_k(-d, k)[1]

    return jax.lax.map(one, q).reshape(-1, k)[:n]


def neighbours(x, k: int = 10, chunk: int = 512) -> np.ndarray:
    """``(n, k)``: the indices of every row's ``k`` nearest other rows of ``x``
    (``(n, d)``, Euclidean; the row itself left out).

    Examples:
        >>> import numpy as np
        >>> neighbours(np.array([[0.0], [1.0], [3.0], [10.0]]), k=2).tolist()
        [[1, 2], [0, 2], [1, 0], [2, 1]]
    """
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or not 1 <= k < x.shape[0]:
        raise ValueError(f"x must be (n, d) with n > k >= 1, got {x.shape} and k={k}")
    return np.asarray(_neighbours(jnp.asarray(x), k=k, chunk=chunk))


def observability(front, lidar, y, k: int = 10) -> dict:
    """The safe drivers' actions ``y`` predicted from their ``front`` (``(n, 4)``) and
    ``lidar`` (``(n, 32)``) observations of the same states: per observation the median
    and 90th percentile of the leave-one-out heading error, its mean where a lane change
    is under way (``|θ| > TURNING``) and there the share predicted turning the wrong way
    or not at all; and the forward lidar cell's view where the own lane is free beyond
    the largest threshold."""
    theta = heading(y)
    turning = np.abs(theta) > TURNING
    out: dict = {"points": int(len(y)), "turning": int(turning.sum()), "k": k}
    d_c = np.asarray(front)[:, 1]
    blocked, free = d_c < THRESHOLD[0], d_c > THRESHOLD[1]
    for name, x in (("front", front), ("lidar", lidar)):
        nb = neighbours(standardise(x), k)
        pred = heading(np.asarray(y)[nb].mean(axis=1))
        err = np.abs(np.angle(np.exp(1j * (pred - theta))))
        # missed: not turning the driver's way by at least half the threshold
        missed = pred[turning] * np.sign(theta[turning]) < TURNING / 2
        out[name] = {
            "median": float(np.median(err)),
            "p90": float(np.quantile(err, 0.9)),
            "turning_mean": float(err[turning].mean()),
            "turning_missed": float(missed.mean()),
            # own lane blocked nearer than every threshold: the share of the state's
            # neighbours whose own lane is free beyond every threshold
            "blocked_neighbours_free": float(free[nb[blocked]].mean()),
        }
    cell0 = np.asarray(lidar)[:, 0] * 60.0  # highway-env's 60 m range
    own_free = np.asarray(front)[:, 1] > THRESHOLD[1]
    sees = cell0 < THRESHOLD[1]
    out["free_lane"] = {
        "states": int(own_free.sum()),
        "forward_cell_sees_a_car": float(sees[own_free].mean()) if own_free.any() else None,
    }
    return out


def seed_data(run: Path, seed: int):
    """The safe drivers' ``(front, lidar, y)`` of the lidar study's seed ``seed``."""
    from levjax import experiment, sim
    from levjax.experiment import stages

    cfg = experiment.config_for("paper", seed=seed, feature_sets=("lidar",), leverages_from="front")
    cache = experiment.Cache(run / f"seed-{seed}" / "cache")
    tracks = experiment.make_tracks(cfg.track_length)
    lid, _, _ = stages.collect_stage(cfg, "lidar", tracks, cache, True)
    salt = sim.get_feature_set("lidar").key_salt
    fr, _, _ = stages.collect_stage(cfg, "front", tracks, cache, True, salt=salt)
    if not np.array_equal(np.asarray(fr.y), np.asarray(lid.y)):
        raise ValueError(f"seed {seed}: the two collections are not the same drives")
    safe = np.asarray(lid.mode).ravel() == 0
    flat = lambda a: np.asarray(a).reshape(-1, np.shape(a)[-1])[safe]  # noqa: E731
    return flat(fr.x), flat(lid.x), flat(lid.y)


def render(result: dict) -> str:
    lines = [
        "# Does the lidar say what the safe drivers do?",
        "",
        f"Safe demonstrators' states of the paper-scale collection, seeds {result['seeds']}; "
        f"each action predicted by the mean action of its {result['k']} nearest other safe "
        "states (standardised features). Heading error in rad; 'turning': states where "
        f"the driver's heading exceeds {TURNING} rad (a lane change under way); 'missed': "
        "predicted turning the other way or not at all; last column: over the states whose "
        f"own lane is blocked nearer than {THRESHOLD[0]:g} m, the share of their neighbours "
        f"whose own lane is free beyond {THRESHOLD[1]:g} m.",
        "",
        "| seed | observation | median | 90th pct | turning: mean | turning: missed | "
        "own lane blocked: neighbours' own lane free |",
        "|---|---|---|---|---|---|---|",
    ]
    for s, r in result["per_seed"].items():
        for name in ("front", "lidar"):
            v = r[name]
            lines.append(
                f"| {s} | {name} | {v['median']:.3f} | {v['p90']:.3f} | "
                f"{v['turning_mean']:.3f} | {v['turning_missed']:.2f} | "
                f"{v['blocked_neighbours_free']:.2f} |"
            )
    lines += [
        "",
        f"Where the own lane is free beyond {THRESHOLD[1]:g} m, the share of states whose "
        f"forward lidar cell reports a car nearer than {THRESHOLD[1]:g} m:",
        "",
        "| seed | safe states | turning | own lane free | forward cell sees a car |",
        "|---|---|---|---|---|",
    ]
    for s, r in result["per_seed"].items():
        fl = r["free_lane"]
        share = (
            "-" if fl["forward_cell_sees_a_car"] is None else f"{fl['forward_cell_sees_a_car']:.2f}"
        )
        lines.append(f"| {s} | {r['points']} | {r['turning']} | {fl['states']} | {share} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="the lidar study's output folder")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--k", type=int, default=10)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    t0 = time.perf_counter()
    per_seed = {}
    for s in args.seeds:
        per_seed[str(s)] = observability(*seed_data(Path(args.run), s), k=args.k)
    result = {"seeds": args.seeds, "k": args.k, "per_seed": per_seed}
    result["seconds"] = time.perf_counter() - t0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "observability.json").write_text(json.dumps(result, indent=1) + "\n")
    text = render(result)
    (out / "observability.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
