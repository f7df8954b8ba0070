"""Where and why the leveraged networks fail: a closed-loop diagnosis at paper scale.

For every seed and feature set it runs the pipeline (cached in ``OUT/seed-S``) with the
leveraged GP, the leveraged network (eq. 10) and the DWBC oracle's network, drives each
of them on the pipeline's evaluation scenarios, and looks at every state a network
visited:

- its **departure**: the angle between the network's heading and the leveraged GP's and
  a typical safe driver's at the same state;
- its **distance to the training data** in the network's own input scaling (the
  standardised features it sees), as a multiple of the training points' own spacing
  (the median distance from a training point to its nearest point of *another*
  demonstrator);
- the **leverages and true modes of its nearest training points** (the mode only for the
  diagnosis: no learner reads it);
- where it is: track position, lateral offset, and the free distances ahead.

It also records the leverages per partition and true mode (the GPs train on the first
``gp_partitions`` partitions, the networks on all of them), and a control: eq. 10's
network and the random-feature leveraged GP, each trained by the pipeline's recipe on the
GP's partitions and on the networks', so that a learner and a training set are told apart.

States are *failing* when they lie in the last ``--window`` seconds before a collision,
*safe* when their episode drove the whole track. Writes ``OUT/diagnosis.json``,
``OUT/diagnosis.md`` and figures (``diagnosis_track.png``: where each learner collides;
``diagnosis_distance.png``: distance-to-data histograms, safe vs failing;
``diagnosis_departure.png``: departure from the GP against distance).

Run: ``python examples/diagnose_networks.py --out examples/results/diagnosis``
(``--scale demo`` for a quick look; paper scale takes ~15 min per seed on 2 cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from levjax import data, experiment, policies, sim
from levjax import evaluate as ev
from levjax.experiment import stages
from levjax.experiment.cache import Cache
from levjax.experiment.keys import num_inits

LEARNERS = ("leveraged_gp", "leveraged_dnn", "dwbc_oracle")
NETWORKS = ("leveraged_dnn", "dwbc_oracle")
K_NEAR = 10  # nearest training points whose leverages and modes are read
SAFE_SAMPLE = 20_000  # safe states looked at per learner and track (all failing ones)


def heading(a):
    """Angle (rad) of ``(cos, sin)`` actions ``(..., 2)``."""
    a = np.asarray(a, np.float64)
    return np.arctan2(a[..., 1], a[..., 0])


@jax.jit
def _nearest(z_query, z_train):
    """``(distances (q, K), indices (q, K))`` of each query's ``K_NEAR`` nearest
    training points (Euclidean), in chunks of 256 queries (``K_NEAR`` masked arg-mins:
    a full sort of every row is far slower on CPU)."""
    sq_train = jnp.sum(z_train**2, axis=1)

    def one(zq):
        d2 = jnp.sum(zq**2, axis=1)[:, None] - 2.0 * zq @ z_train.T + sq_train[None, :]

        def pick(d2, _):
            i = jnp.argmin(d2, axis=1)
            best = jnp.take_along_axis(d2, i[:, None], axis=1)[:, 0]
            return d2.at[jnp.arange(d2.shape[0]), i].set(jnp.inf), (best, i)

        _, (best, idx) = jax.lax.scan(pick, d2, None, length=K_NEAR)
        return jnp.sqrt(jnp.maximum(best.T, 0.0)), idx.T

    q = z_query.shape[0]
    pad = (-q) % 256
    zq = jnp.concatenate([z_query, jnp.zeros((pad, z_query.shape[1]), z_query.dtype)])
    d, i = jax.lax.map(one, zq.reshape(-1, 256, z_query.shape[1]))
    return d.reshape(-1, K_NEAR)[:q], i.reshape(-1, K_NEAR)[:q]


def sample_states(failing, safe, rng, most):
    """Every failing state and at most ``most`` of the safe ones (a uniform sample):
    ``(keep mask over the active states)``."""
    keep = failing.copy()
    idx = np.flatnonzero(safe & ~failing)
    keep[rng.choice(idx, size=min(most, idx.size), replace=False)] = True
    return keep


def spacing(z, demonstrator, rng, sample=4000):
    """The median distance from a training point to the nearest point of another
    demonstrator (a sample of ``sample`` points): the data's own scale of "near"."""
    pick = rng.choice(len(z), size=min(sample, len(z)), replace=False)
    zq = z[pick]
    d2 = np.sum(zq**2, 1)[:, None] - 2 * zq @ z.T + np.sum(z**2, 1)[None, :]
    d2[demonstrator[pick][:, None] == demonstrator[None, :]] = np.inf
    return float(np.median(np.sqrt(np.maximum(d2.min(1), 0.0))))


def training_set(demos, gamma, partitions):
    """Features, per-point leverages, true modes and global demonstrator ids of the
    networks' training set (the first ``partitions`` partitions)."""
    x = np.asarray(demos.x[:partitions], np.float64)
    ids = np.asarray(demos.demonstrator[:partitions])
    g = np.take_along_axis(np.asarray(gamma)[:partitions], ids, axis=1)
    mode = np.asarray(demos.mode[:partitions])
    glob = ids + (ids.max() + 1) * np.arange(partitions)[:, None]
    d = x.shape[-1]
    return x.reshape(-1, d), g.reshape(-1), mode.reshape(-1), glob.reshape(-1)


def drive(fn, params, cfg, features, t_name, track):
    """``(scores, trajectories)`` of a policy on the pipeline's evaluation scenarios of
    ``track`` (every learner drives the same ones)."""
    key = experiment.evaluation_key(cfg.seed, t_name)
    grid = dict(num_cars=cfg.car_counts, runs=cfg.runs, features=features)
    return ev.evaluate(fn, params, track, key=key, return_trajectories=True, **grid)


def episode_masks(traj, window_steps):
    """``(active, failing, safe)`` masks ``(C, R, T)`` over a learner's rollouts."""
    active = np.asarray(traj.active)
    hit = np.asarray(traj.collision) & active
    collided = hit.any(-1)
    t_hit = np.where(collided, hit.argmax(-1), -1)
    t = np.arange(active.shape[-1])
    failing = collided[..., None] & (t >= t_hit[..., None] - window_steps) & (t <= t_hit[..., None])
    ended_badly = (np.asarray(traj.off_road) & active).any(-1) | collided
    safe = active & ~ended_badly[..., None]
    return active, failing & active, safe


def diagnose_feature_set(run_dir, res, cfg, features, window_s, rng):
    demos = data.load(run_dir / "demonstrations" / f"{features}.npz")
    gamma = np.asarray(res["leverage"][features]["gamma"])
    X, G, M, IDS = training_set(demos, gamma, cfg.dnn_partitions)
    loaded = {n: policies.load(run_dir / "policies" / f"{features}-{n}.npz")[:2] for n in LEARNERS}
    tracks = experiment.make_tracks(cfg.track_length)
    safe_driver = sim.DriverParams.typical("safe")
    window = int(round(window_s / float(sim.DEFAULT_PARAMS.dt)))
    out = {"training": {"points": int(len(X))}, "learners": {}}
    # the leverages the learners train with, per partition and true mode: the GPs use
    # the first gp_partitions partitions, the networks all dnn_partitions of them
    modes = np.asarray(demos.mode[: cfg.dnn_partitions, :: cfg.per_demonstrator])
    out["leverage"] = {
        "gp_partitions": cfg.gp_partitions,
        "per_partition": {
            name: [np.round(gamma[p][modes[p] == i], 3).tolist() for p in range(cfg.dnn_partitions)]
            for i, name in enumerate(demos.mode_names)
        },
    }
    for name in NETWORKS:
        fn, params = loaded[name]
        scaler = params.scaler
        z_train = np.asarray(scaler(jnp.asarray(X)), np.float64)
        unit = spacing(z_train, IDS, rng)
        rec = {"spacing": unit, "tracks": {}}
        for t_name, track in tracks.items():
            scores, traj = drive(fn, params, cfg, features, t_name, track)
            active, failing, safe = episode_masks(traj, window)
            keep = sample_states(failing[active], safe[active], rng, SAFE_SAMPLE)
            feats = np.asarray(traj.features)[active][keep]
            states = np.asarray(traj.states)[active][keep]
            a_net = np.asarray(traj.actions)[active][keep]
            gp_fn, gp_params = loaded["leveraged_gp"]
            a_gp = np.asarray(jax.jit(gp_fn)(gp_params, jnp.asarray(feats)))
            a_safe = np.asarray(
                jax.jit(jax.vmap(lambda f: sim.driver_policy(safe_driver, f)))(jnp.asarray(feats))
            )
            z = scaler(jnp.asarray(feats))
            dist, idx = (np.asarray(v) for v in _nearest(z, jnp.asarray(z_train)))
            z_np = np.asarray(z, np.float64)
            gap = np.abs(z_np - z_train[idx[:, 0]])  # per feature, to the nearest point
            lo, hi = z_train.min(0), z_train.max(0)
            dep_gp = np.abs(np.angle(np.exp(1j * (heading(a_net) - heading(a_gp)))))
            dep_safe = np.abs(np.angle(np.exp(1j * (heading(a_net) - heading(a_safe)))))
            per_state = {
                "failing": failing[active][keep],
                "safe": safe[active][keep],
                "distance": dist[:, 0] / unit,
                "near_gamma": G[idx].mean(1),
                "near_aggressive": (M[idx] == sim.AGGRESSIVE).mean(1),
                "near_inexperienced": (M[idx] == sim.INEXPERIENCED).mean(1),
                "departure_gp": dep_gp,
                "departure_safe": dep_safe,
                "norm": np.linalg.norm(a_net, axis=-1),
                "gp_norm": np.linalg.norm(a_gp, axis=-1),
                "outside": np.any((z_np < lo) | (z_np > hi), axis=1).astype(float),
                "worst_feature": np.argmax(gap, axis=1),
                "s": states[:, 0],
                "d": states[:, 1],
                "front": feats[:, 1],
            }
            per_state["gap_dims"] = z_train.shape[1]
            rec["tracks"][t_name] = summarise(per_state, scores)
            rec["tracks"][t_name]["_states"] = per_state  # for the figures; not written
        out["learners"][name] = rec
    gp_fn, gp_params = loaded["leveraged_gp"]
    out["learners"]["leveraged_gp"] = {"tracks": {}}
    for t_name, track in tracks.items():
        scores, traj = drive(gp_fn, gp_params, cfg, features, t_name, track)
        active, failing, safe = episode_masks(traj, window)
        states = np.asarray(traj.states)[active]
        out["learners"]["leveraged_gp"]["tracks"][t_name] = {
            "collision_ratio": np.asarray(scores.collision_ratio).tolist(),
            "_states": {"failing": failing[active], "s": states[:, 0], "d": states[:, 1]},
        }
    return out


def control(run_dir, cfg, features):
    """The same learners on the same training set: eq. 10's network and the
    random-feature leveraged GP, each trained by the pipeline's own recipe on the GP's
    partitions (the first ``gp_partitions``) and on the networks' (all
    ``dnn_partitions``), scored on the pipeline's scenarios: ``{partitions: {learner:
    {track: collision ratio per car count}}}``."""
    tracks = experiment.make_tracks(cfg.track_length)
    cache = Cache(run_dir / "cache")
    demos, _, demos_key = stages.collect_stage(cfg, features, tracks, cache, False)
    lev, lev_key = stages.leverage_stage(cfg, features, demos, demos_key, cache)
    out = {}
    for parts in (cfg.gp_partitions, cfg.dnn_partitions):
        sub = dataclasses.replace(cfg, dnn_partitions=parts)  # the training set's size only
        out[str(parts)] = {}
        for name in ("leveraged_dnn", "leveraged_gp_rf"):
            trained = stages.train_policy(sub, features, name, demos, lev, lev_key, cache, False)
            fn = trained[0]  # the first initialisation, as the pipeline scores
            policy = stages.first_member(trained[1], num_inits(sub, name))
            out[str(parts)][name] = {
                t: np.asarray(
                    drive(fn, policy, cfg, features, t, track)[0].collision_ratio
                ).tolist()
                for t, track in tracks.items()
            }
    return out


def _stat(v):
    v = np.asarray(v, np.float64)
    if v.size == 0:
        return None
    q = np.quantile(v, [0.1, 0.5, 0.9])
    return {
        "n": int(v.size),
        "mean": float(v.mean()),
        "p10": float(q[0]),
        "median": float(q[1]),
        "p90": float(q[2]),
    }


def summarise(st, scores):
    rows = {}
    for group in ("failing", "safe"):
        m = st[group]
        rows[group] = {
            k: _stat(st[k][m])
            for k in (
                "distance",
                "near_gamma",
                "near_aggressive",
                "near_inexperienced",
                "departure_gp",
                "departure_safe",
                "norm",
                "gp_norm",
                "outside",
                "front",
            )
        }
        # which feature is farthest from the nearest training point (its share of states)
        worst = np.bincount(st["worst_feature"][m], minlength=st["gap_dims"])
        rows[group]["worst_feature_share"] = (worst / max(worst.sum(), 1)).round(3).tolist()
    return {"collision_ratio": np.asarray(scores.collision_ratio).tolist(), "states": rows}


def render(report) -> str:
    lines = ["# Where the leveraged networks fail (closed-loop diagnosis)", ""]
    lines += [
        "Per seed, feature set, learner and track: medians [10th–90th percentile] over the",
        "states in the last second before a collision (failing) and over the states of",
        "episodes that drove the whole track (safe). Distance: to the nearest training",
        "point in the network's standardised inputs, in units of the data's own spacing.",
        "",
        "| seed | features | learner | track | max CR (GP) | states | distance | near γ | "
        "near aggressive | outside the data's range | departure from GP (rad) | "
        "departure from safe (rad) | GP's action norm |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def share(s):
        return "—" if s is None else f"{s['mean']:.2f}"

    def cell(s):
        return "—" if s is None else f"{s['median']:.2f} [{s['p10']:.2f}–{s['p90']:.2f}]"

    for seed, per_features in report["seeds"].items():
        for features, rec in per_features.items():
            gp = rec["learners"]["leveraged_gp"]["tracks"]
            for name in NETWORKS:
                for t_name, tr in rec["learners"][name]["tracks"].items():
                    gp_cr = max(gp[t_name]["collision_ratio"])
                    cr = f"{max(tr['collision_ratio']):.2f} ({gp_cr:.2f})"
                    for group in ("failing", "safe"):
                        s = tr["states"][group]
                        n = 0 if s["distance"] is None else s["distance"]["n"]
                        lines.append(
                            f"| {seed} | {features} | {name} | {t_name} | {cr} | {group} {n} | "
                            f"{cell(s['distance'])} | {cell(s['near_gamma'])} | "
                            f"{cell(s['near_aggressive'])} | {share(s['outside'])} | "
                            f"{cell(s['departure_gp'])} | {cell(s['departure_safe'])} | "
                            f"{cell(s['gp_norm'])} |"
                        )
    return "\n".join(lines) + "\n"


def figures(report, out: Path) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed: no figures (pip install levjax[plot])")
        return []
    paths = []
    cells = [(s, f, rec) for s, pf in report["seeds"].items() for f, rec in pf.items()]
    # where each learner collides, on the track
    fig, axes = plt.subplots(len(cells), 2, figsize=(12, 2.4 * len(cells)), squeeze=False)
    for row, (seed, features, rec) in enumerate(cells):
        for col, t_name in enumerate(experiment.TRACKS):
            ax = axes[row, col]
            for name, colour in zip(LEARNERS, ("C0", "C3", "C2"), strict=True):
                st = rec["learners"][name]["tracks"][t_name]["_states"]
                f = st["failing"]
                ax.scatter(st["s"][f], st["d"][f], s=4, c=colour, label=name, alpha=0.6)
            ax.set_title(f"seed {seed}, {features}, {t_name}: last second before a collision")
            ax.set_xlabel("s (m)")
            ax.set_ylabel("d (m)")
    axes[0, 0].legend(markerscale=3, fontsize=8)
    fig.tight_layout()
    paths.append(_save(fig, plt, out / "diagnosis_track.png"))

    # distance to the data, safe vs failing
    def distances(ax, st, t_name):
        bins = np.linspace(0, max(4.0, np.quantile(st["distance"], 0.99)), 60)
        for group, ls in (("safe", "-"), ("failing", "--")):
            v = st["distance"][st[group]]
            if v.size:
                label = f"{t_name} {group} ({v.size})"
                ax.hist(v, bins=bins, density=True, histtype="step", ls=ls, label=label)
        ax.set_xlabel("distance to the nearest training point (x data spacing)")

    fig = _network_panels(plt, cells, distances)
    paths.append(_save(fig, plt, out / "diagnosis_distance.png"))

    # departure from the GP against distance
    def departures(ax, st, t_name):
        for group, colour in (("safe", "C0"), ("failing", "C3")):
            m = st[group]
            label = group if t_name == "straight" else None
            ax.scatter(
                st["distance"][m], st["departure_gp"][m], s=2, c=colour, alpha=0.3, label=label
            )
        ax.set_xlabel("distance to data (x spacing)")
        ax.set_ylabel("|θ_net − θ_GP| (rad)")

    fig = _network_panels(plt, cells, departures)
    paths.append(_save(fig, plt, out / "diagnosis_departure.png"))
    return paths


def _network_panels(plt, cells, draw):
    """A figure with a row per (seed, feature set) and a panel per network, where
    ``draw(ax, states, track)`` adds each track's states."""
    fig, axes = plt.subplots(len(cells), 2, figsize=(10, 2.6 * len(cells)), squeeze=False)
    for row, (seed, features, rec) in enumerate(cells):
        for col, name in enumerate(NETWORKS):
            ax = axes[row, col]
            for t_name in experiment.TRACKS:
                draw(ax, rec["learners"][name]["tracks"][t_name]["_states"], t_name)
            ax.set_title(f"seed {seed}, {features}, {name}")
            ax.legend(fontsize=7, markerscale=4)
    fig.tight_layout()
    return fig


def _save(fig, plt, path: Path) -> str:
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return str(path)


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if not k.startswith("_")}
    return obj


def write(report, out: Path) -> None:
    written = figures(report, out)
    (out / "diagnosis.json").write_text(json.dumps(_strip(report), indent=1))
    (out / "diagnosis.md").write_text(render(report))
    print("wrote", ", ".join([str(out / "diagnosis.json"), *written]), flush=True)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--scale", default="paper", choices=sorted(experiment.SCALES))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--features", nargs="+", default=["front", "front_back"])
    ap.add_argument(
        "--control", nargs="*", default=["front_back"], help="feature sets of the control"
    )
    ap.add_argument("--window", type=float, default=1.0, help="seconds before a collision")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # the pipeline computes in float64
    args.out = experiment.check_output_dir(args.out)  # created, writable, marked
    rng = np.random.default_rng(0)
    report = {"scale": args.scale, "window_s": args.window, "seeds": {}}
    for seed in args.seeds:
        cfg = experiment.config_for(
            args.scale, seed=seed, policies=LEARNERS, feature_sets=tuple(args.features)
        )
        run_dir = args.out / f"seed-{seed}"
        res = experiment.run(cfg, run_dir, plots=False)
        report["seeds"][str(seed)] = {
            f: diagnose_feature_set(run_dir, res, cfg, f, args.window, rng) for f in args.features
        }
        for f in args.control:
            report["seeds"][str(seed)][f]["control"] = control(run_dir, cfg, f)
        write(report, args.out)  # after every seed: a long run shows what it has so far
    print(render(report))
    return report


if __name__ == "__main__":
    main()
