"""The ``levjax`` command: ``demo``, ``reproduce``, ``evaluate`` and ``leverages``.

* ``levjax demo`` / ``levjax reproduce``: the paper's pipeline (:mod:`levjax.experiment`);
* ``levjax evaluate POLICY_FILE``: score a saved policy (:mod:`levjax.policies`) on a
  track; with the pipeline's ``--seed``, ``--cars`` and ``--runs`` the numbers are the
  pipeline's own;
* ``levjax leverages DATA --out FILE``: per-demonstrator leverages of your own
  demonstrations (:func:`levjax.recipes.estimate_leverages`).

The benchmarks are scripts in the source checkout (``benchmarks/``, ``make bench``), not
part of the installed package, so they have no subcommand.

Run ``levjax <command> --help`` for the options. Errors a user can cause (an output
directory that cannot be written, an unknown scale, a damaged cache file) print one
line on stderr and exit with status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="levjax",
        description="Robust learning from demonstrations of mixed quality (leveraged GPs and "
        "DNNs, IROS 2017): run the paper's driving experiments.",
    )
    ap.add_argument(
        "--blas-threads",
        type=int,
        default=1,
        metavar="N",
        help="threads of the BLAS/LAPACK library behind jaxlib's CPU linear algebra "
        "(default: 1; XLA already uses every core, see levjax.linalg.blas_threads); "
        "0 leaves the library's own setting",
    )
    ap.add_argument(
        "--compile-cache",
        default=None,
        metavar="DIR",
        help="folder of XLA programs compiled by earlier runs (JAX's persistent compilation "
        "cache), so a second run skips most compilation; default: $LEVJAX_COMPILE_CACHE, "
        "else $XDG_CACHE_HOME/levjax/xla (~/.cache/levjax/xla); 'none' turns it off",
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="command")

    def common(p, default_out):
        p.add_argument(
            "--out", default=default_out, help=f"output directory (default: {default_out})"
        )
        p.add_argument("--seed", type=int, default=0, help="master PRNG seed (default: 0)")
        p.add_argument(
            "--fresh", action="store_true", help="ignore cached stages and recompute everything"
        )
        p.add_argument("--no-progress", action="store_true", help="no progress bars")
        p.add_argument("--no-plots", action="store_true", help="skip the figures")
        p.add_argument(
            "--policies",
            nargs="+",
            default=None,
            metavar="NAME",
            help="train and score only these pipeline policies (levjax.experiment.POLICIES; "
            "e.g. leveraged_dnn leveraged_dnn_heads, which is not in the default list)",
        )

    demo = sub.add_parser(
        "demo",
        help="the quick end-to-end run (the reduced 'demo' scale, a few minutes on 2 cores)",
        description="Collect demonstrations, optimise leverages, train every policy and "
        "score it on both tracks at the reduced 'demo' scale; writes results.json, "
        "report.md and the figures into --out.",
    )
    common(demo, "out/demo")
    rep = sub.add_parser(
        "reproduce",
        help="the paper's experiments at a chosen scale",
        description="The whole §IV pipeline at --scale: 'paper' (20 x 2,000 "
        "demonstrations, paper network sizes, minibatch training with early stopping and "
        "one network with the paper's 1,000 full-batch epochs, 30 runs per car count) or "
        "'demo' (reduced). Finished stages are cached in OUT/cache and reused.",
    )
    rep.add_argument("--scale", default="paper", help="'paper' (default) or 'demo'")
    rep.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        help="run these seeds (each into OUT/seed-N) and write OUT/summary.{json,md} with "
        "the mean and spread; replaces --seed",
    )
    common(rep, "out/paper")

    def study_common(p, default_out):
        p.add_argument(
            "--seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds (default: 0 1 2)"
        )
        p.add_argument(
            "--out", default=default_out, help=f"output directory (default: {default_out})"
        )
        p.add_argument(
            "--fresh", action="store_true", help="ignore cached stages and recompute everything"
        )
        p.add_argument("--no-progress", action="store_true", help="no progress bar")
        p.add_argument("--no-plots", action="store_true", help="skip the figures")

    sw = sub.add_parser(
        "sweep",
        help="contamination sweeps: every learner as bad demonstrators become more common",
        description="The pipeline for every mix of the chosen studies and every seed "
        "(study 'aggressive': 0, 2, ..., 10 aggressive of 20 demonstrators, 3 "
        "inexperienced; 'inexperienced': 0, 3, ..., 12 inexperienced, 3 aggressive); "
        "writes OUT/sweep.json, OUT/sweep.md (each learner's scores against the share "
        "and its breakdown point) and OUT/sweep_<study>.png. Finished cells are cached "
        "in OUT/cache and reused.",
    )
    sw.add_argument("--scale", default="demo", help="'demo' (default) or 'paper'")
    sw.add_argument(
        "--studies",
        nargs="+",
        default=["aggressive", "inexperienced"],
        help="which studies (default: both)",
    )
    study_common(sw, "out/sweep")
    sw.add_argument(
        "--policies",
        nargs="+",
        default=None,
        metavar="NAME",
        help="train and score only these pipeline policies (default: the sweep's eight "
        "learners, levjax.experiment.SWEEP_POLICIES)",
    )

    cu = sub.add_parser(
        "curve",
        help="learning curve: the leveraged GP (exact, random features), DNN and BC "
        "against the number of demonstrations",
        description="Collect partitions of 1,000 demonstrations (the --scale's mix), "
        "optimise their leverages partition by partition and train the exact and the "
        "random-feature leveraged GP, the leveraged DNN and BC on the first n / 1,000 "
        "partitions for every size n (the exact GP up to 20,000); writes OUT/curve.json, "
        "OUT/curve.md and OUT/curve.png. Finished stages are cached in OUT/cache.",
    )
    cu.add_argument("--scale", default="paper", help="'paper' (default) or 'demo'")
    cu.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=None,
        help="training-set sizes, multiples of 1,000 (default: 1000 2000 4000 8000 20000 50000)",
    )
    study_common(cu, "out/curve")

    ev = sub.add_parser(
        "evaluate",
        help="score a saved policy file on a track",
        description="Collision ratio and lane deviation of a policy saved by the pipeline "
        "(OUT/policies/*.npz) or by levjax.policies.save, over --runs random scenarios "
        "per car count. The scenarios depend only on --seed and the track, so the "
        "pipeline's --seed, --cars and --runs reproduce its scores exactly.",
    )
    ev.add_argument("policy", help="the policy file (.npz)")
    ev.add_argument("--track", choices=("straight", "curved"), default="straight")
    ev.add_argument(
        "--cars",
        type=int,
        nargs="+",
        default=None,
        help="car counts (default: the pipeline's, from the policy's card, else 5 10 ... 30); "
        "at most 2 per 55 m row: 34 on the 1,000 m track",
    )
    ev.add_argument("--runs", type=int, default=None, help="scenarios per car count")
    ev.add_argument("--seed", type=int, default=None, help="scenario seed (default: the card's)")
    ev.add_argument(
        "--length", type=float, default=None, help="track length in m (default: the card's)"
    )
    ev.add_argument("--json", action="store_true", help="print JSON instead of a table")

    lv = sub.add_parser(
        "leverages",
        help="estimate per-demonstrator leverages of your own demonstrations",
        description="DATA is a .npz with arrays x (n, d), y (n, p) and demonstrator (n,), "
        "or a .csv with a 'demonstrator' column, inputs x0, x1, ... and outputs y0, y1, "
        "... . Writes --out as JSON (demonstrator, leverage, hyperparameters, rule) and a "
        "histogram PNG beside it (if matplotlib is installed).",
    )
    lv.add_argument(
        "data",
        help="the demonstrations (.npz or .csv), or minari:ID-OR-FOLDER for a local Minari "
        "dataset (the minari extra)",
    )
    lv.add_argument("--out", required=True, help="the JSON file to write")
    lv.add_argument("--rule", choices=("cv", "fit"), default="cv", help="hyperparameter rule")
    lv.add_argument("--max-points", type=int, default=1000, help="points for the rule")
    lv.add_argument("--steps", type=int, default=200, help="likelihood-fit steps")
    lv.add_argument("--grid", type=int, default=21, help="leverage grid size")
    lv.add_argument(
        "--random-features",
        type=int,
        default=0,
        metavar="D",
        help="estimate every demonstrator (all partitions) in one random-feature model with "
        "D features (levjax.approx) instead of the exact GP per partition",
    )
    lv.add_argument("--no-plot", action="store_true", help="skip the histogram")
    _demonstrator_option(lv)

    tr = sub.add_parser(
        "train",
        help="train and save a policy of any learner on your own demonstrations",
        description="Estimate every demonstrator's leverage of DATA (as levjax leverages "
        "does, or read them from --leverages), train --learner on all of it and save the "
        "policy as a .npz with its card (the data source, e.g. the Minari dataset and its "
        "spaces, and every demonstrator's leverage); levjax.policies.load reads it.",
    )
    tr.add_argument("data", help="as for levjax leverages (.npz, .csv or minari:ID-OR-FOLDER)")
    tr.add_argument("--out", required=True, help="the policy file to write (.npz)")
    tr.add_argument(
        "--learner",
        default="leveraged_dnn_heads",
        help="a levjax.baselines.LEARNERS name (default: leveraged_dnn_heads)",
    )
    tr.add_argument(
        "--leverages", default=None, metavar="LEV.json", help="leverages from levjax leverages"
    )
    tr.add_argument(
        "--hidden", type=int, nargs="+", default=[128, 128], help="network widths (128 128)"
    )
    tr.add_argument("--epochs", type=int, default=200, help="network epochs (200)")
    tr.add_argument("--seed", type=int, default=0, help="initialisation seed (0)")
    _demonstrator_option(tr)
    return ap


def _demonstrator_option(p) -> None:
    p.add_argument(
        "--demonstrator",
        default=None,
        metavar="KEY",
        help="for minari: data, who demonstrated each step: 'episode' (default: every "
        "episode its own demonstrator) or an infos key the dataset recorded",
    )


def _fail(msg: str) -> int:
    print(f"levjax: error: {msg}", file=sys.stderr)
    return 2


def _run_pipeline(scale: str, args) -> int:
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
        return _fail(str(err))
    out = Path(args.out)
    print(experiment.render_report(results))
    files = ["results.json", "report.md", *results["figures"]]
    print("wrote " + ", ".join(str(out / f) for f in files))
    return 0


def _study(args) -> int:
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
        return _fail(str(err))
    print(text)
    print("wrote " + ", ".join(str(Path(args.out) / f) for f in files + result["figures"]))
    return 0


def _evaluate(args) -> int:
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
        return _fail(str(err))
    out = scores.as_dict() | {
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
        out["num_cars"],
        out["collision_ratio"],
        out["lane_deviation"],
        out["non_finite_runs"],
        strict=True,
    ):
        print(f"| {c} | {cr:.2f} | {ld:.3f} | {nf} |")
    bad = sum(out["non_finite_runs"])
    if bad:
        print(
            f"warning: the policy output NaN or inf in {bad} of {runs * len(out['num_cars'])} "
            "runs; each counts as a collision",
            file=sys.stderr,
        )
    return 0


def _leverages(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)

    import numpy as np

    from levjax import approx, recipes
    from levjax._io import write_json

    out = Path(args.out)
    png = out.with_suffix(".png")
    try:
        # every argument and output path first: nothing is computed or written for a
        # command that would fail at its end
        if out.suffix != ".json":
            raise ValueError(f"--out must be a .json file, got {out.name!r}")
        _check_writable_file(out, "--out")
        if not args.no_plot:
            _check_writable_file(png, "the histogram (--out with .png)")
        if min(args.max_points, args.steps) < 1:
            raise ValueError("--max-points and --steps must be >= 1")
        if args.grid < 3 or args.grid % 2 == 0:
            raise ValueError(
                f"--grid must be an odd number >= 3 (to hold -1, 0, +1), got {args.grid}"
            )
        rf = None
        if args.random_features:
            if args.random_features < 2 or args.random_features % 2:
                raise ValueError(
                    f"--random-features must be an even D >= 2, got {args.random_features}"
                )
            rf = approx.RandomFeatures(jax.random.key(0), num_features=args.random_features)
        table = _read_demonstrations(args.data, args.demonstrator)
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
        write_json(out, result)
    except (ValueError, OSError, RuntimeError) as err:
        return _fail(str(err))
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


def _read_demonstrations(source: str, demonstrator: str | None):
    """The :class:`levjax.data.Table` of a ``levjax leverages`` / ``train`` DATA argument."""
    from levjax import data

    if source.startswith("minari:"):
        return data.from_minari(source[len("minari:") :], demonstrator=demonstrator or "episode")
    if demonstrator is not None:
        raise ValueError("--demonstrator applies to minari: data only")
    return data.load_table(source)


def _train(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import json

    import numpy as np

    from levjax import baselines, data, policies, recipes

    out = Path(args.out)
    try:
        if out.suffix != ".npz":
            raise ValueError(f"--out must be a .npz file, got {out.name!r}")
        _check_writable_file(out, "--out")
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
        table = _read_demonstrations(args.data, args.demonstrator)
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
        return _fail(str(err))
    print(f"{args.learner} on {table.x.shape[0]} steps of {len(labels)} demonstrators")
    print(f"wrote {out}")
    return 0


def _check_writable_file(path: Path, what: str) -> None:
    """``path`` can be written as a file: not a folder, and its nearest existing parent is
    a writable folder (checked without creating anything)."""
    if path.is_dir():
        raise ValueError(f"{what} {path} is a directory")
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {path} cannot be written ({parent} is not a writable folder)")


def main(argv=None) -> int:
    # XLA's C++ warnings (a warm compilation cache logs "Assume version compatibility"
    # for every program it reads back) are not the user's business; set before jaxlib
    # loads, and a user's own TF_CPP_MIN_LOG_LEVEL wins
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    parser = _parser()
    args = parser.parse_args(argv)
    if args.blas_threads < 0:
        parser.error(f"--blas-threads must be >= 0, got {args.blas_threads}")
    from levjax import linalg

    _use_compile_cache(_compile_cache_dir(args.compile_cache))
    with linalg.blas_threads(args.blas_threads or None):
        return _command(args)


def _compile_cache_dir(option: str | None) -> Path | None:
    """The compilation cache folder ``--compile-cache`` names (``None``: off)."""
    value = option if option is not None else os.environ.get("LEVJAX_COMPILE_CACHE")
    if value is not None:
        return None if value.strip().lower() in ("", "none", "off") else Path(value)
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg:
        return Path(xdg) / "levjax" / "xla"
    try:
        return Path.home() / ".cache" / "levjax" / "xla"
    except RuntimeError:  # no home folder to find: no cache
        return None


def _use_compile_cache(path: Path | None) -> None:
    """Point JAX's persistent compilation cache at ``path`` for this process (a process
    setting, like x64, so only the command sets it). A folder that cannot be created or
    written only costs the speed-up: one line on stderr, and the run goes on."""
    if path is None:
        return
    from levjax.experiment.cache import check_output_dir

    try:
        check_output_dir(path, what="compile cache")
    except OSError as err:
        print(f"levjax: {err}; running without it", file=sys.stderr)
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    # every program: most of a run's ~220 compilations take 0.1-4 s, and reading one back
    # costs milliseconds (the demo's cache is ~5 MB). The folder is never pruned (a new
    # jax version writes new entries beside the old ones): delete it at any time.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _command(args) -> int:
    if args.command == "demo":
        return _run_pipeline("demo", args)
    if args.command == "evaluate":
        return _evaluate(args)
    if args.command == "leverages":
        return _leverages(args)
    if args.command == "train":
        return _train(args)
    if args.command in ("sweep", "curve"):
        return _study(args)
    return _run_pipeline(args.scale, args)


if __name__ == "__main__":
    sys.exit(main())
