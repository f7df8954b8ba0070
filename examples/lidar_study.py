"""The paper-scale pipeline on highway-env's lidar (levjax.sim.lidar), three seeds,
both tracks: ``--features front_lidar`` (36-d: the four features the demonstrators
drive by, then 16 lidar cells of distance and closing speed) or ``--features lidar``
(the 32 lidar values alone; the demonstrators still drive by the front four, which are
not recorded).

Every learner that matters for the question "where is a network needed": the leveraged
GP exact and with random features, eq. 10's leveraged network, levjax's default (the
ensemble of five networks taught by the leveraged GP), plain BC and the DWBC oracle
(which reads the labels). ``--leverages-from front`` estimates the leverages on the
front four features of the same drives instead of on the lidar (the policies still see
only ``--features``): it separates what the leverages get wrong from what the learners
get wrong. Finished stages are cached in ``OUT/seed-S/cache``. Run::

    python examples/lidar_study.py --out examples/results/lidar --seeds 0 1 2 \
        --policies leveraged_gp leveraged_gp_rf leveraged_dnn leveraged_dnn_distilled \
        bc dwbc_oracle
    python examples/lidar_study.py --features lidar --leverages-from front \\
        --out examples/results/lidar-only --seeds 0 1 2

(10-25 min per seed on 2 cores). ``--kernel`` (a name of
``levjax.kernels.STATIONARY_KERNELS``) and ``--isotropic`` choose the leveraged GP's
kernel, for the leverages and the GP policies. Writes ``OUT/seed-S/`` (each run's results and
report) and ``OUT/summary.{json,md}`` (mean and spread over seeds).
"""

from __future__ import annotations

import argparse

POLICIES = (
    "leveraged_gp",
    "leveraged_gp_rf",
    "leveraged_dnn",
    "leveraged_dnn_distilled_ensemble",
    "bc",
    "dwbc_oracle",
)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/lidar")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--features", choices=("front_lidar", "lidar"), default="front_lidar")
    ap.add_argument("--leverages-from", default="", metavar="FEATURES")
    ap.add_argument("--policies", nargs="+", default=list(POLICIES), metavar="NAME")
    ap.add_argument("--kernel", default="squared_exponential", help="the GP's base kernel")
    ap.add_argument("--isotropic", action="store_true", help="one lengthscale for all")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    from levjax import experiment

    cfg = experiment.config_for(
        "paper",
        feature_sets=(args.features,),
        policies=tuple(args.policies),
        leverages_from=args.leverages_from,
        kernel=args.kernel,
        ard=not args.isotropic,
    )
    experiment.run_seeds(cfg, args.seeds, args.out)


if __name__ == "__main__":
    main()
