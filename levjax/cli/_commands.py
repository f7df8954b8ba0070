"""What each ``levjax`` command does (the parser is :mod:`levjax.cli._parser`)."""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

__all__ = ["evaluate", "fail", "leverages", "run_pipeline", "study", "train"]


def fail(msg: str) -> int:
    print(f"levjax: error: {msg}", file=sys.stderr)
    return 2


def run_pipeline(scale: str, args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from levjax import experiment

    opts = dict(fresh=args.fresh, progress=not args.no_progress, plots=not args.no_plots)
    seeds = getattr(args, "seeds", None)
    try:
        cfg = experiment.config_for(scale, seed=args.seed)
        if args.policies:
            cfg = dataclasses.replace(cfg, policies=tuple(args.policies))
        if seeds:
            summary = experiment.run_seeds(cfg, seeds, args.out, **opts)
            print(experiment.render_seed_summary(summary))
            print(f"wrote {Path(args.out) / 'summary.json'}, {Path(args.out) / 'summary.md'}")
            return 0
        results = experiment.run(
            cfg,
            args.out,
            fresh=args.fresh,
            progress=not args.no_progress,
            plots=not args.no_plots,
        )
    except (ValueError, OSError, RuntimeError, experiment.CacheError) as err:
        return fail(str(err))
    out = Path(args.out)
    print(experiment.render_report(results))
    files = ["results.json", "report.md", *results["figures"]]
    print("wrote " + ", ".join(str(out / f) for f in files))
    return 0


def study(args) -> int:
    """``levjax sweep`` and ``levjax curve``."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from levjax import experiment

    opts = dict(seeds=args.seeds, fresh=args.fresh, progress=not args.no_progress)
    try:
        if args.command == "sweep":
            only = {"policies": tuple(args.policies)} if args.policies else {}
            cfg = experiment.sweep_config(args.scale, **only)
            result = experiment.run_sweep(
                cfg, args.out, studies=args.studies, plots=not args.no_plots, **opts
            )
            text, files = experiment.render_sweep(result), ["sweep.json", "sweep.md"]
        else:
            cfg = experiment.curve_config(args.scale)
            sizes = args.sizes or experiment.CURVE_SIZES
            result = experiment.run_curve(
                cfg, args.out, sizes=sizes, plots=not args.no_plots, **opts
            )
            text, files = experiment.render_curve(result), ["curve.json", "curve.md"]
    except (ValueError, OSError, RuntimeError, experiment.CacheError) as err:
        return fail(str(err))
    print(text)
    print("wrote " + ", ".join(str(Path(args.out) / f) for f in files + result["figures"]))
    return 0


def evaluate(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)

    from levjax import evaluate, experiment, policies, sim
    from levjax._io import dumps_json

    try:
        fn, params, card = policies.load(args.policy)
        if card.features not in sim.FEATURE_SETS:
            raise ValueError(
                f"{args.policy}: its features {card.features!r} are not the simulator's"
            )
        ex = card.extra
        seed = args.seed if args.seed is not None else int(ex.get("seed", 0))
        cars = args.cars or ex.get("car_counts") or list(evaluate.DEFAULT_CAR_COUNTS)
        runs = args.runs if args.runs is not None else int(ex.get("runs", 30))
        length = args.length if args.length is not None else float(ex.get("track_length", 1000.0))
        try:
            track = experiment.make_tracks(length)[args.track]
        except ValueError as err:
            raise ValueError(f"--length {length}: {err}") from None
        scores = evaluate.evaluate(
            fn,
            params,
            track,
            num_cars=cars,
            runs=runs,
            key=experiment.evaluation_key(seed, args.track),
            features=card.features,
            sim_params=sim.SimParams(**card.sim_params),
        )
    except (ValueError, OSError) as err:
        return fail(str(err))
    table = scores.as_dict()
    out = table | {
        "policy": str(args.policy),
        "learner": card.learner,
        "features": card.features,
        "track": args.track,
        "seed": seed,
        "runs": runs,
    }
    if args.json:
        print(dumps_json(out))
        return 0
    print(
        f"{args.policy}: {card.learner} on {card.features} features, {args.track} track, "
        f"seed {seed}, {runs} runs per car count"
    )
    print(
        "| cars | collision ratio | lane deviation (m) | non-finite outputs (runs) |\n"
        "|---:|---:|---:|---:|"
    )
    for c, cr, ld, nf in zip(
        table["num_cars"],
        table["collision_ratio"],
        table["lane_deviation"],
        table["non_finite_runs"],
        strict=True,
    ):
        print(f"| {c} | {cr:.2f} | {ld:.3f} | {nf} |")
    bad = sum(table["non_finite_runs"])
    if bad:
        print(
            f"warning: the policy output NaN or inf in {bad} of {runs * len(table['num_cars'])} "
            "runs; each counts as a collision",
            file=sys.stderr,
        )
    return 0


def leverages(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)

    from levjax import recipes
    from levjax._io import write_json

    out = Path(args.out)
    png = out.with_suffix(".png")
    try:
        rf = _leverages_arguments(args, out, png)
        table = read_demonstrations(args.data, args.demonstrator)
        est = recipes.estimate_leverages(
            table.x,
            table.y,
            table.groups,
            num_groups=len(table.labels) // (table.x.shape[0] if table.x.ndim == 3 else 1),
            rule=args.rule,
            max_points=args.max_points,
            steps=args.steps,
            grid=args.grid,
            approx=rf,
        )
        labels = [v.item() for v in table.labels]
        result = _leverages_record(args, table, est, labels, rf)
        write_json(out, result)
    except (ValueError, OSError, RuntimeError) as err:
        return fail(str(err))
    files = [str(out)]
    if not args.no_plot:
        from levjax.experiment.figures import leverage_histogram

        drawn = leverage_histogram(result["leverage"], png)
        if drawn is None:
            print("matplotlib is not installed (pip install 'levjax[plot]'): no histogram")
        else:
            files.append(str(drawn))
    print("demonstrator\tleverage\tsupport")
    for label, g, sup in zip(labels, result["leverage"], result["support"], strict=True):
        print(f"{label}\t{g:+.3f}\t{sup:.2f}")
    low = [str(v) for v, sup in zip(labels, result["support"], strict=True) if sup < 0.5]
    if low:
        names = ", ".join(low[:5]) + (", ..." if len(low) > 5 else "")
        print(
            f"note: {len(low)} demonstrator(s) ({names}) visit states nobody else does "
            "(support < 0.5): their leverage is not identified by the data",
            file=sys.stderr,
        )
    print("wrote " + ", ".join(files))
    return 0


def _leverages_arguments(args, out: Path, png: Path):
    """Every argument and output path of ``levjax leverages``, checked before anything
    is computed or written; the :class:`levjax.approx.RandomFeatures` asked for, or None."""
    import jax

    from levjax import approx

    if out.suffix != ".json":
        raise ValueError(f"--out must be a .json file, got {out.name!r}")
    check_writable_file(out, "--out")
    if not args.no_plot:
        check_writable_file(png, "the histogram (--out with .png)")
    if min(args.max_points, args.steps) < 1:
        raise ValueError("--max-points and --steps must be >= 1")
    if args.grid < 3 or args.grid % 2 == 0:
        raise ValueError(f"--grid must be an odd number >= 3 (to hold -1, 0, +1), got {args.grid}")
    rf = None
    if args.random_features:
        if args.random_features < 2 or args.random_features % 2:
            raise ValueError(
                f"--random-features must be an even D >= 2, got {args.random_features}"
            )
        rf = approx.RandomFeatures(jax.random.key(0), num_features=args.random_features)
    return rf


def _leverages_record(args, table, est, labels, rf) -> dict:
    """The JSON ``levjax leverages`` writes."""
    import numpy as np

    G = est.gamma.shape[-1]
    g = table.groups.reshape(-1, table.groups.shape[-1])
    points = np.stack([np.bincount(r, minlength=G) for r in g]).ravel()
    result = {
        "demonstrator": labels,
        "leverage": np.asarray(est.gamma, np.float64).ravel().tolist(),
        "points": points.tolist(),
        "rule": args.rule,
        "model": f"random features, D = {args.random_features}" if rf else "exact GP",
        "hyperparameters": {
            "amplitude": float(est.params.amplitude),
            "lengthscale": np.atleast_1d(np.asarray(est.params.lengthscale)).tolist(),
            "noise": float(est.params.noise),
            "note": "for standardised inputs and centred outputs",
        },
        "support": np.asarray(est.support, np.float64).ravel().tolist(),
        "lml": np.asarray(est.lml).tolist(),
        "num_iters": np.asarray(est.num_iters).tolist(),
        "source": str(args.data),
        "seconds": est.seconds,
    }
    return result


def read_demonstrations(source: str, demonstrator: str | None):
    """The :class:`levjax.data.Table` of a ``levjax leverages`` / ``train`` DATA argument."""
    from levjax import data

    if source.startswith("minari:"):
        return data.from_minari(source[len("minari:") :], demonstrator=demonstrator or "episode")
    if demonstrator is not None:
        raise ValueError("--demonstrator applies to minari: data only")
    return data.load_table(source)


def train(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import json

    import numpy as np

    from levjax import baselines, data, policies, recipes

    out = Path(args.out)
    try:
        if out.suffix != ".npz":
            raise ValueError(f"--out must be a .npz file, got {out.name!r}")
        check_writable_file(out, "--out")
        if args.learner not in baselines.LEARNERS:
            raise ValueError(
                f"--learner {args.learner!r} is not one of {sorted(baselines.LEARNERS)}"
            )
        spec = baselines.get_learner(args.learner)
        if spec.requires is not None:
            raise ValueError(
                f"--learner {args.learner} needs {spec.requires}= (labels or ids); "
                "use the Python API"
            )
        if args.epochs < 1 or min(args.hidden) < 1:
            raise ValueError("--epochs and --hidden must be >= 1")
        table = read_demonstrations(args.data, args.demonstrator)
        if table.x.ndim != 2:
            raise ValueError(f"{args.data}: a partitioned file; train on a flat table")
        labels = [v.item() for v in table.labels]
        if args.leverages is not None:
            lev = json.loads(Path(args.leverages).read_text())
            by_label = dict(zip(lev["demonstrator"], lev["leverage"], strict=True))
            missing = [v for v in labels if v not in by_label]
            if missing:
                raise ValueError(f"--leverages {args.leverages} has no leverage for {missing[:5]}")
            per_demo = np.array([by_label[v] for v in labels], np.float64)
        else:
            est = recipes.estimate_leverages(table.x, table.y, table.groups)
            per_demo = np.asarray(est.gamma, np.float64).ravel()
        gamma = per_demo[table.groups]
        key = jax.random.PRNGKey(args.seed)
        opts = {}
        if spec.network:
            opts = dict(hidden=tuple(args.hidden), epochs=args.epochs, batch_size=256,
                        learning_rate=3e-3, schedule="cosine")  # fmt: skip
            opts["batch_size"] = min(256, table.x.shape[0])
        uses = spec.leverages
        fn, params = baselines.make_policy(
            args.learner, table.x, table.y, gamma if uses else None, key=key, **opts
        )
        per_label = dict(zip(map(str, labels), per_demo.tolist(), strict=True))
        extra = {"source": args.data, "leverages": per_label}
        if args.data.startswith("minari:"):
            extra["minari"] = data.minari_summary(args.data[len("minari:") :])
        card = policies.make_card(
            args.learner, "custom", params, x=table.x, y=table.y,
            gamma=gamma if uses else None, extra=extra,
        )  # fmt: skip
        policies.save(out, fn, params, card)
    except (ValueError, OSError, RuntimeError, ImportError, KeyError) as err:
        return fail(str(err))
    print(f"{args.learner} on {table.x.shape[0]} steps of {len(labels)} demonstrators")
    print(f"wrote {out}")
    return 0


def check_writable_file(path: Path, what: str) -> None:
    """``path`` can be written as a file: not a folder, and its nearest existing parent is
    a writable folder (checked without creating anything)."""
    if path.is_dir():
        raise ValueError(f"{what} {path} is a directory")
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {path} cannot be written ({parent} is not a writable folder)")
