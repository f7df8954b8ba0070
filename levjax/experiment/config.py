"""The pipeline's configuration: :class:`Config`, the built-in :data:`SCALES`."""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from levjax import baselines, sim
from levjax import evaluate as ev
from levjax.experiment.names import DEFAULT_POLICIES, PAPER_RECIPE_POLICIES

__all__ = ["SCALES", "Config", "config_for"]


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything the pipeline depends on (all JSON-able)."""

    scale: str = "paper"
    seed: int = 0
    feature_sets: tuple = ("front", "front_back")
    policies: tuple = DEFAULT_POLICIES
    mix: tuple = (("safe", 14), ("inexperienced", 3), ("aggressive", 3))
    per_demonstrator: int = 100
    # traffic densities every demonstrator's episodes cycle through: dense, so that the
    # policies see traffic (why: docs/results.md, "Why the pipeline's defaults")
    collect_cars: tuple = (30,)
    # DART-style execution noise (x each driver's own level; correlation time in s, 0 =
    # white) and random start poses (m, rad): state coverage (why: docs/results.md)
    noise_scale: float = 2.0
    noise_time: float = 1.0
    # ... switched off near cars and the road edge ("own", data.collect_partitions), so
    # the safe drivers drive the whole track (why: docs/results.md)
    noise_gate: float | str = "own"
    start_offset: float = 0.0
    start_heading: float = 0.0
    inexperienced_offset: tuple = sim.INEXPERIENCED_OFFSET
    # every demonstrator overtakes on the left when both neighbours are free: one label
    # per state (why: docs/results.md)
    tie_break: str = "left"
    gp_partitions: int = 2
    dnn_partitions: int = 10
    track_length: float = 1000.0
    grid: int = 21
    fit_points: int = 1000
    fit_steps: int = 200
    # Hyperparameters of the leverage ascent: "cv" = the robust leave-one-demonstrator-
    # out rule (levjax.selection.select_hyperparameters) on the first partition, "fit" =
    # the LML fit at γ = 1 itself. Outputs are centred (their mean over all partitions
    # removed) for the ascent: a leverage scales and flips the GP's function, so with
    # the zero-mean prior and cos θ ≈ 1 any γ < 1 paid for the cos channel's mean.
    leverage_rule: str = "cv"
    # 0: the paper's divide and conquer (exact GP per partition). D > 0 (even): all
    # demonstrators of all partitions in one random-feature leveraged GP with D features
    # (levjax.approx), every demonstrator judged against all the others.
    leverage_features: int = 0
    # The base kernel of the leverage ascent and of the GP policies (a name of
    # levjax.kernels.STATIONARY_KERNELS) and whether it has one lengthscale per feature
    # (ard) or one for all.
    kernel: str = "squared_exponential"
    ard: bool = True
    # "" : every feature set's leverages are estimated on its own features. A feature
    # set's name: they are estimated on that set's features of the same drives (the
    # same demonstrators, noise and steps, recorded through it), e.g. "front" for the
    # "lidar" policies; the GP policies' hyperparameters are still each set's own.
    leverages_from: str = ""
    hidden_front: tuple = (256, 256)
    hidden_front_back: tuple = (512, 512)
    # The networks' training recipe: minibatches with a cosine decay and early stopping
    # on held-out demonstrators (holdout: their fraction; patience: epochs without a
    # better validation loss). It reaches the paper recipe's held-out loss (names.
    # PAPER_RECIPE: full batch, Adam 0.01, 1,000 epochs; still trained as
    # "leveraged_dnn_paper") in ~10 s instead of ~320 s at 20,000 x 7-d, 512².
    epochs: int = 60
    learning_rate: float = 3e-3
    batch_size: int | None = 512
    schedule: str = "cosine"
    holdout: float = 0.2
    patience: int | None = 10
    # Initialisations of every network learner, trained in one vmapped call: the scores
    # are those of the first (the network a single initialisation trains), and the report
    # gives the spread over all of them and their ensemble (the mean output). One
    # initialisation moved a 7-d network's max collision ratio from 0.03 to 0.27 on the
    # same data (docs/results.md): one draw is not a result.
    inits: int = 1
    knn_k: int = baselines.DEFAULT_K
    robust_iters: int = 10
    car_counts: tuple = ev.DEFAULT_CAR_COUNTS
    runs: int = 30
    # the example trajectory of each policy and track (report, fig. 7): the first
    # evaluation run with this many cars (one of car_counts)
    trajectory_cars: int = 20

    def hidden(self, features: str) -> tuple:
        return tuple(self.hidden_front if features == "front" else self.hidden_front_back)

    @property
    def num_partitions(self) -> int:
        return max(self.gp_partitions, self.dnn_partitions)

    def as_dict(self) -> dict:
        """The config as JSON-able values (tuples become lists); :meth:`from_dict` inverts it."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> Config:
        """The config of :meth:`as_dict` (e.g. ``results.json``'s ``"config"``).

        Lists become tuples again; ``"kinds"`` (the name of ``feature_sets`` before
        0.2) is accepted; an unknown field is a ``ValueError``.

        Examples:
            >>> from levjax.experiment import Config, config_for
            >>> cfg = config_for("demo", seed=3)
            >>> Config.from_dict(cfg.as_dict()) == cfg
            True
        """
        d = dict(d)
        if "kinds" in d:
            d["feature_sets"] = d.pop("kinds")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown Config fields {unknown}")
        # results written before early stopping existed trained on every demonstrator,
        # and those before the noise gate perturbed every step
        d = {"holdout": 0.0, "patience": None, "noise_gate": 0.0, **d}
        return cls(**{k: _tuples(v) for k, v in d.items()})


def _tuples(v):
    return tuple(_tuples(e) for e in v) if isinstance(v, list) else v


#: The built-in scales. ``demo`` is a reduced run (fewer and smaller partitions, fewer
#: epochs and runs) that finishes in a few minutes on 2 CPU cores; ``paper`` is §IV.
SCALES = {
    "paper": Config(),
    "demo": Config(
        scale="demo",
        per_demonstrator=50,
        gp_partitions=2,
        dnn_partitions=4,
        fit_points=500,
        fit_steps=100,
        policies=tuple(p for p in DEFAULT_POLICIES if p not in PAPER_RECIPE_POLICIES),
        hidden_front=(64, 64),
        hidden_front_back=(64, 64),
        # the small demo networks keep their own recipe (why: docs/results.md)
        epochs=200,
        learning_rate=1e-2,
        batch_size=256,
        holdout=0.0,
        patience=None,
        robust_iters=5,
        inits=5,
        car_counts=(5, 15, 30),
        runs=10,
        trajectory_cars=15,
    ),
}


def config_for(scale: str, **overrides: Any) -> Config:
    """The :data:`SCALES` entry ``scale`` with fields replaced by ``overrides``."""
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}; use one of {sorted(SCALES)}")
    return dataclasses.replace(SCALES[scale], **overrides)
