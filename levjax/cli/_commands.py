"""What each ``levjax`` command does (the parser is :mod:`levjax.cli._parser`)."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

from levjax.cli._paths import (
    check_output_file,
    check_output_folder,
    file_digest,
    may_replace_histogram,
    minari_folder,
)

__all__ = ["LIMITS", "evaluate", "fail", "leverages", "run_pipeline", "study", "train"]

#: The largest value of each size option (beyond them a run would exhaust memory or
#: never end); ``levjax <command> --help`` shows them.
LIMITS = {
    "--runs": 100_000,
    "--cars": 10_000,
    "--max-points": 10_000_000,
    "--steps": 100_000,
    "--grid": 1_001,
    "--random-features": 100_000,
    "--epochs": 100_000,
    "--hidden": 65_536,
    "--sizes": 1_000_000,
    "--seeds": 1_000,
}
#: at most this many simulator steps (runs x car counts x steps per episode) in one
#: ``levjax evaluate``: every step of every run is held in memory (~100 bytes each)
MAX_RUN_STEPS = 10_000_000
#: the exact GP of ``levjax leverages`` holds an n x n matrix per partition
MAX_EXACT_POINTS = 20_000
#: without ``--random-features``, ``levjax leverages`` (and ``levjax train`` when it
#: estimates) use the exact GP on one flat table of at most this many steps; a larger
#: one is dealt into partitions of about PARTITION_POINTS steps (each demonstrator's
#: steps to the partitions in turn, so every partition holds every demonstrator), the
#: exact GP estimates every partition in one vmapped call, and a demonstrator's leverage
#: is its mean over them (the paper's divide and conquer). A partition is as large as the
#: largest table estimated whole. Measured on 25-d highway-env recordings (2 cores): 8,806
#: steps in one exact GP 894 s and 8.7 GB; 200 random features over all 61 s, 2.5 GB, AUC
#: 0.50. Three recordings of 11,200-11,400 steps at 30 % bad: partitions of about 1,900
#: AUC 0.95 / 0.90 / 0.95 (1.0 GB, 137 s beside two other jobs), of about 950 AUC 1.00 /
#: 0.75 / 1.00 (docs/beyond.md)
AUTO_EXACT_POINTS = PARTITION_POINTS = 2_000
#: the random-feature model holds an n x D matrix (float64)
MAX_FEATURE_ENTRIES = 500_000_000
#: network sizes ``levjax train`` builds (parameters; layers)
MAX_NETWORK_PARAMS, MAX_LAYERS = 100_000_000, 64


def fail(msg: str) -> int:
    print(f"levjax: error: {msg}", file=sys.stderr)
    return 2


def check_count(option: str, value: int, lo: int, hi: int | None = None) -> None:
    """``value`` of ``option`` is an integer in ``[lo, hi]`` (``hi``: its :data:`LIMITS`)."""
    hi = LIMITS[option] if hi is None else hi
    ok = isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi
    if not ok:
        raise ValueError(f"{option} must be an integer in [{lo}, {hi}], got {value!r}")


def check_seed(option: str, value: int) -> None:
    """A seed ``jax.random.PRNGKey`` takes: a 64-bit integer."""
    from levjax.policies import check_seed as seed

    seed(option, value)


def _check_seeds(option: str, seeds) -> None:
    if seeds is None:
        return
    if len(seeds) > LIMITS["--seeds"]:
        raise ValueError(f"{option} takes at most {LIMITS['--seeds']} seeds, got {len(seeds)}")
    for s in seeds:
        check_seed(option, s)


def run_pipeline(scale: str, args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from levjax import experiment

    opts = dict(fresh=args.fresh, progress=not args.no_progress, plots=not args.no_plots)
    seeds = getattr(args, "seeds", None)
    try:
        check_seed("--seed", args.seed)
        _check_seeds("--seeds", seeds)
        check_output_folder(Path(args.out))
        cfg = experiment.config_for(
            scale, seed=args.seed, kernel=args.kernel, ard=not args.isotropic
        )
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
        _check_seeds("--seeds", args.seeds)
        for n in getattr(args, "sizes", None) or ():
            check_count("--sizes", n, 1)
        check_output_folder(Path(args.out))
        only = {"policies": tuple(args.policies)} if args.policies else {}
        if getattr(args, "features", None):
            only["feature_sets"] = tuple(args.features)
        if getattr(args, "leverages_from", ""):
            only["leverages_from"] = args.leverages_from
        if args.command == "sweep":
            cfg = experiment.sweep_config(args.scale, **only)
            result = experiment.run_sweep(
                cfg, args.out, studies=args.studies, plots=not args.no_plots, **opts
            )
            text, files = experiment.render_sweep(result), ["sweep.json", "sweep.md"]
        else:
            cfg = experiment.curve_config(args.scale, **only)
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
        _evaluate_options(args)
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
        _check_run_steps(args.policy, card, length, len(cars), runs)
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


def _evaluate_options(args) -> None:
    """``levjax evaluate``'s options, before the policy file is read."""
    from levjax.policies import MAX_TRACK_LENGTH

    if args.runs is not None:
        check_count("--runs", args.runs, 1)
    for c in args.cars or ():
        check_count("--cars", c, 0)
    if args.seed is not None:
        check_seed("--seed", args.seed)
    if args.length is not None and not (
        math.isfinite(args.length) and 0 < args.length <= MAX_TRACK_LENGTH
    ):
        raise ValueError(
            f"--length must be a track length in (0, {MAX_TRACK_LENGTH:.0f}] m, got {args.length}"
        )


def _check_run_steps(policy, card, length: float, cars: int, runs: int) -> None:
    """The evaluation fits in memory: its card's simulator at ``length`` m takes at most
    :data:`levjax.policies.MAX_EPISODE_STEPS` steps per episode, and all runs together
    at most :data:`MAX_RUN_STEPS`."""
    from levjax.policies import episode_steps

    try:
        steps = episode_steps(card.sim_params, length)
    except ValueError as err:
        raise ValueError(f"{policy}: its card's {err}") from None
    total = cars * runs * steps
    if total > MAX_RUN_STEPS:
        raise ValueError(
            f"{cars} car counts x {runs} runs x {steps} steps per episode = {total:,} "
            f"simulator steps, more than the {MAX_RUN_STEPS:,} one evaluation holds in "
            "memory; use fewer --runs or --cars, or a shorter --length"
        )


def _data_inputs(source: str) -> dict[str, Path | None]:
    """The input a DATA argument reads (a file, or a Minari dataset's folder)."""
    if source.startswith("minari:"):
        return {"DATA": minari_folder(source[len("minari:") :])}
    return {"DATA": Path(source)}


def label_list(labels) -> list:
    """A table's demonstrator labels as JSON values: ints, or strings."""
    values = np.asarray(labels)
    if values.dtype.kind in "iu":
        return [int(v) for v in values.tolist()]
    return [str(v) for v in values.tolist()]


def leverages(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)

    from levjax import kernels, recipes
    from levjax._io import dumps_json, write_json

    out = Path(args.out)
    png = out.with_suffix(".png")
    files = [str(out)]
    try:
        D = _leverages_arguments(args, out, png)
        table = read_demonstrations(args.data, args.demonstrator)
        rf, parts = _leverage_model(args.data, table, D)
        used = dealt(table, parts)
        est = recipes.estimate_leverages(
            used.x,
            used.y,
            used.groups,
            num_groups=len(table.labels) // (table.x.shape[0] if table.x.ndim == 3 else 1),
            rule=args.rule,
            max_points=args.max_points,
            steps=args.steps,
            grid=args.grid,
            approx=rf,
            kernel=kernels.STATIONARY_KERNELS[args.kernel](),
            ard=not args.isotropic,
        )
        labels = label_list(table.labels)
        result = _leverages_record(args, table, est, labels, rf, parts)
        dumps_json(result)  # a value JSON cannot hold fails here, before any file is written
        if not args.no_plot:
            from levjax.experiment.figures import leverage_histogram

            drawn = leverage_histogram(result["leverage"], png)
            if drawn is None:
                print("matplotlib is not installed (pip install 'levjax[plot]'): no histogram")
            else:
                files.append(str(drawn))
                result["histogram"] = {"file": png.name, "sha256": file_digest(png)}
        elif png.exists() and may_replace_histogram(out, png):
            # an earlier run's figure stays levjax's (a later run may replace it)
            result["histogram"] = json.loads(out.read_text())["histogram"]
        write_json(out, result)
    except (ValueError, OSError, RuntimeError, ImportError) as err:
        return fail(str(err))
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


def _leverages_arguments(args, out: Path, png: Path) -> int:
    """Every option and output path of ``levjax leverages``, checked before anything
    is read, computed or written; the random features ``D`` asked for (0: none)."""
    if out.suffix != ".json":
        raise ValueError(f"--out must be a .json file, got {out.name!r}")
    inputs = _data_inputs(args.data)
    check_output_file(out, "--out", inputs)
    if not args.no_plot:
        what = "the histogram (--out with .png)"
        check_output_file(png, what, inputs)
        if not may_replace_histogram(out, png):
            raise ValueError(
                f"{what} {png} exists and is not the figure an earlier levjax leverages "
                f"--out {out} wrote; move it away, choose another --out, or pass --no-plot"
            )
    check_count("--max-points", args.max_points, 1)
    check_count("--steps", args.steps, 1)
    if args.grid < 3 or args.grid % 2 == 0:
        raise ValueError(f"--grid must be an odd number >= 3 (to hold -1, 0, +1), got {args.grid}")
    check_count("--grid", args.grid, 3)
    D = args.random_features
    if D:  # None: chosen by the data's size (leverage_model); 0: the exact GP
        if D < 2 or D % 2:
            raise ValueError(f"--random-features must be an even D >= 2, got {D}")
        check_count("--random-features", D, 2)
    return D


def _leverage_model(source: str, table, D: int | None):
    """``(rf, parts)``: the :class:`levjax.approx.RandomFeatures` of ``--random-features
    D`` (None: the exact GP), once the data's size shows the model fits in memory, and
    the number of partitions a flat table is dealt into (1: as it is). ``D`` None
    chooses by size (:data:`AUTO_EXACT_POINTS`; said on stderr)."""
    import jax
    import numpy as np

    from levjax import approx

    n = table.x.shape[-2]
    if D is None:
        if table.x.ndim == 3 or n <= AUTO_EXACT_POINTS:
            return _leverage_model(source, table, 0)
        fewest = int(np.bincount(np.asarray(table.groups)).min())
        parts = max(1, min(-(-n // PARTITION_POINTS), fewest))
        print(
            f"levjax: {source}: {n:,} steps; estimating with the exact GP on {parts} "
            f"partitions of about {n // parts:,} (each demonstrator's steps dealt to them in "
            "turn), each demonstrator's leverage the mean over them (--random-features 0: "
            "one exact GP of every step; D: D random features)",
            file=sys.stderr,
        )
        return None, parts
    if not D:
        if n > MAX_EXACT_POINTS:
            raise ValueError(
                f"{source}: {n:,} steps in one partition; the exact GP holds an n x n "
                f"matrix and takes at most {MAX_EXACT_POINTS:,}: use --random-features D "
                "(e.g. 1000), or leave it out (the exact GP on partitions)"
            )
        return None, 1
    N = table.x.size // table.x.shape[-1]
    if N * D > MAX_FEATURE_ENTRIES:
        raise ValueError(
            f"--random-features {D} on {N:,} steps holds {N * D:,} features, more than "
            f"{MAX_FEATURE_ENTRIES:,} (about 4 GB); use a smaller D"
        )
    return approx.RandomFeatures(jax.random.key(0), num_features=D), 1


def dealt(table, parts: int):
    """The flat ``table`` as ``parts`` partitions ``(parts, m, ...)``: each demonstrator's
    steps, in recorded order, dealt to the partitions in turn (its last ``n_j mod parts``
    steps left out, so that every partition holds ``n_j // parts`` of each demonstrator
    ``j``); itself for one."""
    import numpy as np

    if parts == 1:
        return table
    g = np.asarray(table.groups)
    order = np.argsort(g, kind="stable")  # by demonstrator, recorded order within
    counts = np.bincount(g)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(g.size) - np.repeat(first, counts)  # place among its own steps
    usable = rank < (counts // parts * parts)[g[order]]
    take = order[usable]
    part = rank[usable] % parts
    idx = np.stack([take[part == p] for p in range(parts)])
    return table._replace(x=table.x[idx], y=table.y[idx], groups=g[idx])


def _leverages_record(args, table, est, labels, rf, parts: int = 1) -> dict:
    """The JSON ``levjax leverages`` writes."""
    import numpy as np

    G = est.gamma.shape[-1]
    gamma, support = np.asarray(est.gamma, np.float64), np.asarray(est.support, np.float64)
    if parts > 1:  # dealt partitions of one table: a demonstrator's mean over them
        gamma, support = gamma.mean(axis=0), support.mean(axis=0)
    g = table.groups.reshape(-1, table.groups.shape[-1])
    points = np.stack([np.bincount(r, minlength=G) for r in g]).ravel()
    result = {
        "demonstrator": labels,
        "leverage": gamma.ravel().tolist(),
        "points": points.tolist(),
        "rule": args.rule,
        "model": (
            f"random features, D = {rf.num_features}"
            if rf
            else "exact GP"
            + (f" on {parts} dealt partitions, leverages their mean" if parts > 1 else "")
        ),
        "hyperparameters": {
            "kernel": args.kernel,
            "amplitude": float(est.params.amplitude),
            "lengthscale": np.atleast_1d(np.asarray(est.params.lengthscale)).tolist(),
            "noise": float(est.params.noise),
            **{  # every other field of the kernel (the rational quadratic's alpha)
                k: np.asarray(v).tolist()
                for k, v in est.params.kernel.fields().items()
                if k not in ("amplitude", "lengthscale")
            },
            "note": "for standardised inputs and centred outputs",
        },
        "support": support.ravel().tolist(),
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
        dataset = source[len("minari:") :]
        if not dataset.strip():
            raise ValueError("DATA minari: needs a dataset id or folder (minari:ID-OR-FOLDER)")
        return data.from_minari(dataset, demonstrator=demonstrator or "episode")
    if demonstrator is not None:
        raise ValueError("--demonstrator applies to minari: data only")
    return data.load_table(source)


def read_leverages(path: Path) -> dict:
    """The ``{demonstrator: leverage}`` of a ``--leverages`` file (the JSON ``levjax
    leverages`` writes: lists ``demonstrator`` and ``leverage`` of equal length): ids
    integers (an integral number like ``2.0`` is 2) or non-blank strings, each once;
    leverages finite numbers in [-1, 1]. A ``ValueError`` naming the first problem."""
    what = f"--leverages {path}"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"{what}: no such file") from None
    except IsADirectoryError:
        raise ValueError(f"{what}: is a directory, not a file") from None
    except UnicodeDecodeError:
        raise ValueError(f"{what}: not a UTF-8 text (JSON) file") from None
    try:
        record = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as err:
        raise ValueError(f"{what}: not JSON ({err})") from None
    if not (isinstance(record, dict) and {"demonstrator", "leverage"} <= set(record)):
        kind = sorted(record) if isinstance(record, dict) else type(record).__name__
        raise ValueError(
            f"{what}: a JSON object with the lists 'demonstrator' and 'leverage' expected "
            f"(as levjax leverages writes), got {kind}"
        )
    ids, values = record["demonstrator"], record["leverage"]
    if not (isinstance(ids, list) and isinstance(values, list)):
        raise ValueError(f"{what}: 'demonstrator' and 'leverage' must be lists")
    if len(ids) != len(values) or not ids:
        raise ValueError(
            f"{what}: 'demonstrator' has {len(ids)} ids and 'leverage' {len(values)} values; "
            "one leverage per demonstrator expected"
        )
    out: dict = {}
    for i, (v, g) in enumerate(zip(ids, values, strict=True)):
        if isinstance(v, float) and math.isfinite(v) and v == int(v):
            v = int(v)
        elif isinstance(v, str):
            v = v.strip()  # as the CSV and .npz readers take ids
        if not (
            (isinstance(v, int) and not isinstance(v, bool)) or (isinstance(v, str) and v.strip())
        ):
            raise ValueError(
                f"{what}: demonstrator[{i}] must be an integer or a non-blank string, got {v!r:.40}"
            )
        number = isinstance(g, (int, float)) and not isinstance(g, bool)
        if not (number and math.isfinite(g) and -1.0 <= g <= 1.0):
            raise ValueError(
                f"{what}: leverage[{i}] (demonstrator {v!r}) must be a finite number in "
                f"[-1, 1], got {g!r:.40}"
            )
        if v in out:
            raise ValueError(f"{what}: demonstrator {v!r} appears more than once")
        out[v] = float(g)
    return out


def _leverages_for(path: Path, by_label: dict, labels: list):
    """Each of ``labels``' leverage from a :func:`read_leverages` dict: every one present,
    and no leverage of a demonstrator the data does not have (a file of other data)."""
    known = set(labels)
    missing = [v for v in labels if v not in by_label]
    unknown = [v for v in by_label if v not in known]
    if missing or unknown:
        parts = []
        if missing:
            parts.append(f"no leverage for the data's demonstrators {missing[:5]}")
        if unknown:
            parts.append(f"leverages of demonstrators the data does not have {unknown[:5]}")
        kinds = {type(v).__name__ for v in labels} | {type(v).__name__ for v in by_label}
        hint = "; the data's ids and the file's differ in type" if len(kinds) > 1 else ""
        raise ValueError(f"--leverages {path}: " + " and ".join(parts) + hint)
    return np.array([by_label[v] for v in labels], np.float64)


def train(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)

    from levjax import baselines, data, policies, recipes

    out = Path(args.out)
    try:
        if out.suffix != ".npz":
            raise ValueError(f"--out must be a .npz file, got {out.name!r}")
        lev_path = None if args.leverages is None else Path(args.leverages)
        check_output_file(out, "--out", _data_inputs(args.data) | {"--leverages": lev_path})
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
        check_count("--epochs", args.epochs, 1)
        if len(args.hidden) > MAX_LAYERS:
            raise ValueError(f"--hidden takes at most {MAX_LAYERS} widths, got {len(args.hidden)}")
        for h in args.hidden:
            check_count("--hidden", h, 1)
        check_seed("--seed", args.seed)
        by_label = None if lev_path is None else read_leverages(lev_path)
        table = read_demonstrations(args.data, args.demonstrator)
        if table.x.ndim != 2:
            raise ValueError(f"{args.data}: a partitioned file; train on a flat table")
        if spec.network:
            _check_network_size(table.x.shape[1], args.hidden, table.y.shape[1])
        exact = []
        if any(t.__name__ == "GPPosterior" for t in spec.types):
            exact.append(f"--learner {args.learner} (an exact GP)")
        D = spec.options.get("num_features")
        if any(t.__name__ == "FeaturePosterior" for t in spec.types) and isinstance(D, int):
            if table.x.shape[0] * D > MAX_FEATURE_ENTRIES:
                raise ValueError(
                    f"{args.data}: --learner {args.learner} holds {table.x.shape[0]:,} x {D} "
                    f"random features, more than {MAX_FEATURE_ENTRIES:,} (about 4 GB)"
                )
        if exact and table.x.shape[0] > MAX_EXACT_POINTS:
            raise ValueError(
                f"{args.data}: {table.x.shape[0]:,} steps; {' and '.join(exact)} holds an "
                f"n x n matrix and takes at most {MAX_EXACT_POINTS:,} (pass --leverages from "
                "levjax leverages --random-features, and a learner whose GP subsamples, such "
                "as the default)"
            )
        labels = label_list(table.labels)
        uses = spec.leverages
        per_demo = None
        if lev_path is not None and by_label is not None:
            per_demo = _leverages_for(lev_path, by_label, labels)
        elif not uses:  # nothing to estimate for a learner that does not read them
            print(f"levjax: --learner {args.learner} does not read leverages; none estimated")
        else:
            rf, parts = _leverage_model(args.data, table, None)  # as levjax leverages does
            G = len(table.labels)
            model = f"rf={rf.num_features if rf else 0}, parts={parts}"
            cached = leverage_cache(table, model)
            per_demo = read_cached_leverages(cached, G)
            if per_demo is None:
                used = dealt(table, parts)
                est = recipes.estimate_leverages(
                    used.x, used.y, used.groups, num_groups=G, approx=rf
                )
                per_demo = np.asarray(est.gamma, np.float64).reshape(-1, G).mean(axis=0)
                write_cached_leverages(cached, per_demo)
            else:
                print(f"levjax: reusing the leverages estimated before for this data ({cached})")
        gamma = None if per_demo is None else per_demo[table.groups]
        key = jax.random.PRNGKey(args.seed)
        opts = {}
        if spec.network:
            opts = dict(hidden=tuple(args.hidden), epochs=args.epochs, batch_size=256,
                        learning_rate=3e-3, schedule="cosine")  # fmt: skip
            opts["batch_size"] = min(256, table.x.shape[0])
        fn, params = baselines.make_policy(
            args.learner, table.x, table.y, gamma if uses else None, key=key, **opts
        )
        extra: dict = {"source": args.data}
        if per_demo is not None:
            extra["leverages"] = dict(zip(map(str, labels), per_demo.tolist(), strict=True))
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


#: what the leverage cache's key hashes beyond the data: levjax leverages' defaults (rule,
#: points, steps, grid, kernel) and the format; a change here is a new key
_CACHE_SETTINGS = {"rule": "cv", "max_points": 1000, "steps": 200, "grid": 21,
                   "kernel": "squared_exponential", "ard": True, "format": 1}  # fmt: skip


def leverage_cache(table, model: str) -> Path | None:
    """Where ``levjax train`` keeps the leverages it estimated for ``table`` (with the
    estimation ``model``): a file named by a hash of the data and the settings, in
    ``$LEVJAX_LEVERAGE_CACHE`` (``none``: no cache), else the user's cache folder
    (``$XDG_CACHE_HOME`` or ``~/.cache``) under ``levjax/leverages``."""
    import hashlib
    import os

    value = os.environ.get("LEVJAX_LEVERAGE_CACHE")
    if value is not None and value.strip().lower() in ("", "none", "off"):
        return None
    if value:
        root = Path(value)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        try:
            root = (Path(xdg) if xdg else Path.home() / ".cache") / "levjax" / "leverages"
        except RuntimeError:  # no home folder
            return None
    h = hashlib.sha256()
    for a in (table.x, table.y, table.groups):
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    h.update(json.dumps([label_list(table.labels), _CACHE_SETTINGS, model]).encode())
    return root / f"{h.hexdigest()[:40]}.json"


def read_cached_leverages(path: Path | None, G: int):
    """The ``(G,)`` leverages cached at ``path``, or ``None`` (none there, or not a
    valid entry: then they are estimated again)."""
    if path is None or not path.is_file():
        return None
    try:
        values = np.asarray(json.loads(path.read_text())["leverage"], np.float64)
    except (OSError, ValueError, KeyError, TypeError):
        return None
    ok = values.shape == (G,) and np.all(np.isfinite(values)) and np.all(np.abs(values) <= 1)
    return values if ok else None


def write_cached_leverages(path: Path | None, values) -> None:
    """Keep ``values`` at ``path`` for the next ``levjax train`` of the same data (a
    folder that cannot be written only costs the reuse: one line on stderr)."""
    if path is None:
        return
    from levjax._io import write_json

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json(path, {"leverage": np.asarray(values, np.float64).tolist()})
    except OSError as err:
        print(f"levjax: could not keep the leverages in {path.parent}: {err}", file=sys.stderr)


def _check_network_size(inputs: int, hidden, outputs: int) -> None:
    """The network ``--hidden`` asks for has at most :data:`MAX_NETWORK_PARAMS`
    parameters (two output heads counted)."""
    widths = [inputs, *hidden, 2 * outputs]
    size = sum((a + 1) * b for a, b in zip(widths[:-1], widths[1:], strict=True))
    if size > MAX_NETWORK_PARAMS:
        raise ValueError(
            f"--hidden {' '.join(map(str, hidden))} makes a network of {size:,} parameters, "
            f"more than {MAX_NETWORK_PARAMS:,}; use smaller widths"
        )
