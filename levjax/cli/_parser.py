"""The ``levjax`` command line: one ``argparse`` parser, built one command group at a time."""

from __future__ import annotations

import argparse

__all__ = ["KERNEL_NAMES", "build_parser"]

#: ``--kernel``'s choices: the names of levjax.kernels.STATIONARY_KERNELS (spelled out so
#: that building the parser imports no jax; a test checks they agree)
KERNEL_NAMES = ("squared_exponential", "matern12", "matern32", "matern52", "rational_quadratic")


def _kernel_options(p) -> None:
    p.add_argument(
        "--kernel",
        choices=KERNEL_NAMES,
        default="squared_exponential",
        help="the base kernel of the leveraged GP (default: squared_exponential)",
    )
    p.add_argument(
        "--isotropic",
        action="store_true",
        help="one lengthscale for all features (default: one per feature)",
    )


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors (an unknown option, a value that is not an
    integer) are one line on stderr and exit status 2, like every other error of the
    command; the commands check the values' ranges themselves."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The parser of every ``levjax`` command."""
    ap = Parser(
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
        "else $XDG_CACHE_HOME/levjax/xla (~/.cache/levjax/xla), one folder in it per "
        "processor; 'none' turns it off",
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="command")
    _pipeline_commands(sub)
    _study_commands(sub)
    _evaluate_command(sub)
    _leverages_command(sub)
    _train_command(sub)
    return ap


def _output_options(p, default_out) -> None:
    """Where a pipeline command writes and what it shows (every pipeline and study command)."""
    p.add_argument(
        "--out",
        default=default_out,
        help=f"output directory (default: {default_out}); it must be new, empty, or one "
        "levjax wrote before (it holds the marker file .levjax-output, or an earlier run's "
        "results.json, summary.json, sweep.json or curve.json), so that no file levjax "
        "did not write is replaced",
    )
    p.add_argument(
        "--fresh", action="store_true", help="ignore cached stages and recompute everything"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")


def _run_options(p, default_out) -> None:
    """The options of ``demo`` and ``reproduce``."""
    _output_options(p, default_out)
    p.add_argument(
        "--seed", type=int, default=0, help="master PRNG seed, in [-2**63, 2**63) (default: 0)"
    )
    p.add_argument(
        "--policies",
        nargs="+",
        default=None,
        metavar="NAME",
        help="train and score only these pipeline policies (levjax.experiment.POLICIES; "
        "e.g. leveraged_dnn leveraged_dnn_heads, which is not in the default list)",
    )
    _kernel_options(p)


def _study_options(p, default_out) -> None:
    """The options of ``sweep`` and ``curve``."""
    p.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=[0, 1, 2],
        help="distinct seeds in [-2**63, 2**63), at most 1000 (default: 0 1 2)",
    )
    _output_options(p, default_out)


def _policies_option(p, default) -> None:
    p.add_argument(
        "--policies",
        nargs="+",
        default=None,
        metavar="NAME",
        help=f"train and score only these pipeline policies (default: {default})",
    )


def _pipeline_commands(sub) -> None:
    demo = sub.add_parser(
        "demo",
        help="the quick end-to-end run (the reduced 'demo' scale, a few minutes on 2 cores)",
        description="Collect demonstrations, optimise leverages, train every policy and "
        "score it on both tracks at the reduced 'demo' scale; writes results.json, "
        "report.md and the figures into --out.",
    )
    _run_options(demo, "out/demo")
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
        help="run these seeds (distinct, in [-2**63, 2**63), at most 1000; each into "
        "OUT/seed-N) and write OUT/summary.{json,md} with the mean and spread; replaces --seed",
    )
    _run_options(rep, "out/paper")


def _study_commands(sub) -> None:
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
    _study_options(sw, "out/sweep")
    _policies_option(sw, "the sweep's learners, levjax.experiment.SWEEP_POLICIES")

    cu = sub.add_parser(
        "curve",
        help="learning curve: the leveraged GP (exact, random features), the leveraged "
        "networks and BC against the number of demonstrations",
        description="Collect partitions of 1,000 demonstrations (the --scale's mix), "
        "optimise their leverages partition by partition and train the exact and the "
        "random-feature leveraged GP, the leveraged DNN (eq. 10 and taught by the GP) and "
        "BC on the first n / 1,000 partitions for every size n (the exact GP up to "
        "20,000), timing each policy's training and its prediction (one state, 8,192 "
        "states) and weighing its arrays; writes OUT/curve.json, OUT/curve.md and "
        "OUT/curve.png. Finished stages are cached in OUT/cache.",
    )
    cu.add_argument("--scale", default="paper", help="'paper' (default) or 'demo'")
    cu.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=None,
        help="training-set sizes, multiples of 1,000 up to 1,000,000 (default: 1000 2000 4000 "
        "8000 20000 50000)",
    )
    _study_options(cu, "out/curve")
    _policies_option(cu, "levjax.experiment.CURVE_POLICIES")
    cu.add_argument(
        "--features",
        nargs="+",
        default=None,
        metavar="NAME",
        help="these feature sets only (default: the scale's, front and front_back)",
    )
    cu.add_argument(
        "--leverages-from",
        default="",
        metavar="NAME",
        help="estimate the leverages on this feature set's features of the same drives "
        "(e.g. front for --features lidar; default: each feature set's own)",
    )


def _evaluate_command(sub) -> None:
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
    ev.add_argument(
        "--runs",
        type=int,
        default=None,
        help="scenarios per car count, 1 to 100,000 (default: the card's, else 30); car "
        "counts x runs x steps per episode may not exceed 10,000,000",
    )
    ev.add_argument(
        "--seed",
        type=int,
        default=None,
        help="scenario seed in [-2**63, 2**63) (default: the card's)",
    )
    ev.add_argument(
        "--length",
        type=float,
        default=None,
        help="track length in m, up to 100,000 (default: the card's); the card's simulator "
        "may take at most 100,000 steps (length / (speed x dt)) per episode",
    )
    ev.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _leverages_command(sub) -> None:
    lv = sub.add_parser(
        "leverages",
        help="estimate per-demonstrator leverages of your own demonstrations",
        description="DATA is a .npz with arrays x (n, d), y (n, p) and demonstrator (n,), "
        "or a .csv with a 'demonstrator' column, inputs x0, x1, ... and outputs y0, y1, "
        "... . Writes --out as JSON (demonstrator, leverage, hyperparameters, rule) and a "
        "histogram PNG beside it (if matplotlib is installed): OUT.png, replaced only when "
        "an earlier run with the same --out wrote it (the JSON records it). --out may not "
        "be DATA (nor a link to it, nor inside a Minari dataset folder). The exact GP "
        "estimates a table of up to 2,000 steps as it is; a larger one is dealt into "
        "partitions of about 2,000 (each demonstrator's steps to them in turn), all "
        "estimated in one call, a demonstrator's leverage the mean over them, unless "
        "--random-features says otherwise (the command says which it chose).",
    )
    lv.add_argument(
        "data",
        help="the demonstrations (.npz or .csv), or minari:ID-OR-FOLDER for a local Minari "
        "dataset (the minari extra)",
    )
    lv.add_argument("--out", required=True, help="the JSON file to write")
    lv.add_argument("--rule", choices=("cv", "fit"), default="cv", help="hyperparameter rule")
    _kernel_options(lv)
    lv.add_argument(
        "--max-points", type=int, default=1000, help="points for the rule (1 to 10,000,000)"
    )
    lv.add_argument("--steps", type=int, default=200, help="likelihood-fit steps (1 to 100,000)")
    lv.add_argument(
        "--grid", type=int, default=21, help="leverage grid size (odd, 3 to 1,001; default 21)"
    )
    lv.add_argument(
        "--random-features",
        type=int,
        default=None,
        metavar="D",
        help="estimate every demonstrator (all partitions) in one random-feature model with "
        "D features (levjax.approx; even, 2 to 100,000) instead of the exact GP per "
        "partition; 0: the exact GP on every step (at most 20,000 per partition); default: "
        "the exact GP on the table as it is up to 2,000 steps, on dealt partitions of about "
        "2,000 beyond",
    )
    lv.add_argument("--no-plot", action="store_true", help="skip the histogram")
    _demonstrator_option(lv)


def _train_command(sub) -> None:
    tr = sub.add_parser(
        "train",
        help="train and save a policy of any learner on your own demonstrations",
        description="Estimate every demonstrator's leverage of DATA (as levjax leverages "
        "does, or read them from --leverages), train --learner on all of it and save the "
        "policy as a .npz with its card (the data source, e.g. the Minari dataset and its "
        "spaces, and every demonstrator's leverage); levjax.policies.load reads it. "
        "--out may not be DATA or --leverages (nor a link to either). A --leverages file "
        "must give every demonstrator of DATA exactly one finite leverage in [-1, 1] and "
        "no demonstrator DATA does not have; with it nothing is estimated, nor for a "
        "learner that does not read leverages (e.g. knn, bc: its card then holds those "
        "of --leverages only).",
    )
    tr.add_argument("data", help="as for levjax leverages (.npz, .csv or minari:ID-OR-FOLDER)")
    tr.add_argument("--out", required=True, help="the policy file to write (.npz)")
    tr.add_argument(
        "--learner",
        default="leveraged_dnn_distilled_ensemble",
        help="a levjax.baselines.LEARNERS name (default: leveraged_dnn_distilled_ensemble, "
        "five networks taught by one leveraged GP, their mean output)",
    )
    tr.add_argument(
        "--leverages", default=None, metavar="LEV.json", help="leverages from levjax leverages"
    )
    tr.add_argument(
        "--hidden",
        type=int,
        nargs="+",
        default=[128, 128],
        help="network widths, 1 to 65,536 each, at most 64 layers and 100,000,000 "
        "parameters (128 128)",
    )
    tr.add_argument("--epochs", type=int, default=200, help="network epochs, 1 to 100,000 (200)")
    tr.add_argument(
        "--seed", type=int, default=0, help="initialisation seed in [-2**63, 2**63) (0)"
    )
    _demonstrator_option(tr)


def _demonstrator_option(p) -> None:
    p.add_argument(
        "--demonstrator",
        default=None,
        metavar="KEY",
        help="for minari: data, who demonstrated each step: 'episode' (default: every "
        "episode its own demonstrator) or an infos key the dataset recorded",
    )
