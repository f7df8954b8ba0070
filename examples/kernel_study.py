"""The base kernel at paper scale: leverage AUC and the leveraged GP's safety with the
squared exponential (one lengthscale per feature: the pipeline's default; and one for
all) and Matérn 3/2 (one per feature), over seeds.

Each variant is the paper-scale pipeline (``levjax reproduce --scale paper``) with only
the leveraged GP as a policy and ``Config.kernel`` / ``Config.ard`` set; finished stages
are cached in ``OUT/<variant>/seed-S/cache`` and reused, so the same command with the
same ``--out`` only rewrites the table. Writes ``OUT/kernels.json``: per variant and
seed, the leverages with the true modes, the fitted hyperparameters, the leveraged GP's
scores and the stages' seconds. Run::

    python examples/kernel_study.py --out examples/results/kernels --seeds 0 1 2

(~20 min per variant and seed on 2 cores; the three variants may run at once, e.g.
``levjax reproduce --scale paper --policies leveraged_gp --kernel matern32 --seeds 0 1 2
--out OUT/matern32_ard`` in three shells, then this script to gather them.)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from levjax import experiment
from levjax.experiment import tables

#: variant -> (Config.kernel, Config.ard, label)
VARIANTS = {
    "se_ard": ("squared_exponential", True, "SE, one lengthscale per feature (default)"),
    "se_iso": ("squared_exponential", False, "SE, one lengthscale"),
    "matern32_ard": ("matern32", True, "Matérn 3/2, one lengthscale per feature"),
}


def trimmed(results: dict) -> dict:
    """What the table reads of one run's results."""
    lev = {
        f: {k: v[k] for k in ("gamma", "mode", "mode_names", "params", "leverage_params")}
        for f, v in results["leverage"].items()
    }
    keep = ("collision_ratio", "lane_deviation")  # per car count

    def scores_of(v):
        return {t: (s if isinstance(s, float) else {k: s[k] for k in keep}) for t, s in v.items()}

    scores = {
        f: {"leveraged_gp": scores_of(v["leveraged_gp"])} for f, v in results["scores"].items()
    }
    return {"leverage": lev, "scores": scores, "timings": results["timings"]}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/kernels")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    out = Path(args.out)
    study = {"seeds": args.seeds, "labels": {v: VARIANTS[v][2] for v in args.variants}}
    study["variants"] = {}
    for name in args.variants:
        kernel, ard, _ = VARIANTS[name]
        cfg = experiment.config_for("paper", policies=("leveraged_gp",), kernel=kernel, ard=ard)
        per_seed = {}
        for s in args.seeds:
            folder = out / name / f"seed-{s}"
            experiment.run(dataclasses.replace(cfg, seed=s), folder, plots=False)
            per_seed[str(s)] = trimmed(json.loads((folder / "results.json").read_text()))
        study["variants"][name] = per_seed
    (out / "kernels.json").write_text(json.dumps(study))
    print(tables.kernel_table(study))


if __name__ == "__main__":
    main()
