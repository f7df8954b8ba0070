"""The paper-scale pipeline on highway-env's lidar: the ``"front_lidar"`` feature set
(36-d: the four features the demonstrators drive by, then 16 lidar cells of distance
and closing speed; levjax.sim.lidar), three seeds, both tracks.

Every learner that matters for the question "where is a network needed": the leveraged
GP exact and with random features, eq. 10's leveraged network, the network taught by the
leveraged GP (levjax's default), plain BC and the DWBC oracle (which reads the labels).
Finished stages are cached in ``OUT/seed-S/cache``. Run::

    python examples/lidar_study.py --out examples/results/lidar --seeds 0 1 2

(about 10 min per seed on 2 cores). Writes ``OUT/seed-S/`` (each run's results and
report) and ``OUT/summary.{json,md}`` (mean and spread over seeds).
"""

from __future__ import annotations

import argparse

POLICIES = (
    "leveraged_gp",
    "leveraged_gp_rf",
    "leveraged_dnn",
    "leveraged_dnn_distilled",
    "bc",
    "dwbc_oracle",
)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/lidar")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    from levjax import experiment

    cfg = experiment.config_for("paper", feature_sets=("front_lidar",), policies=POLICIES)
    experiment.run_seeds(cfg, args.seeds, args.out)


if __name__ == "__main__":
    main()
