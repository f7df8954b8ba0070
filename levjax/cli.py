"""The ``levjax`` command: ``levjax demo`` and ``levjax reproduce``.

The benchmarks are scripts in the source checkout (``benchmarks/``, ``make bench``), not
part of the installed package, so they have no subcommand.

Run ``levjax <command> --help`` for the options. Errors a user can cause (an output
directory that cannot be written, an unknown scale, a damaged cache file) print one
line on stderr and exit with status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="levjax",
        description="Robust learning from demonstrations of mixed quality (leveraged GPs and "
        "DNNs, IROS 2017): run the paper's driving experiments.",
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
        "demonstrations, paper network sizes, 1,000 epochs, 30 runs per car count) or "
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
    return ap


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


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "demo":
        return _run_pipeline("demo", args)
    return _run_pipeline(args.scale, args)


if __name__ == "__main__":
    sys.exit(main())
