"""What a collection returns (:class:`Demonstrations`, :class:`Episodes`) and what a user
adds to it (:class:`Demonstrator`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from levjax import _checks, sim

__all__ = [
    "BUILTIN_NAMES",
    "OUTCOMES",
    "Demonstrations",
    "Demonstrator",
    "Episodes",
    "mode_names",
]

#: The names of the built-in modes, by id.
BUILTIN_NAMES = tuple(sim.MODE_NAMES[i] for i in sorted(sim.MODE_NAMES))


@flax.struct.dataclass
class Demonstrations:
    """Demonstrations (optionally with a leading partition axis ``P``).

    Attributes:
        x: ``(n, d)`` features.
        y: ``(n, 2)`` ``(cos, sin)`` of the demonstrator's intended heading.
        demonstrator: ``(n,)`` int demonstrator id (the group for leverage optimisation).
        mode: ``(n,)`` int true mode, an index into ``mode_names``: for evaluation only;
            no learning code reads it.
        mode_names: static; the name of every mode id: the built-in ``("safe",
            "inexperienced", "aggressive")`` followed by the labels of any user-defined
            :class:`Demonstrator` types.
    """

    x: jax.Array
    y: jax.Array
    demonstrator: jax.Array
    mode: jax.Array
    mode_names: tuple = flax.struct.field(pytree_node=False, default=BUILTIN_NAMES)

    @property
    def num_demonstrations(self) -> int:
        return int(self.x.shape[-2])


#: How a collection episode ended (:attr:`Episodes.outcome`).
OUTCOMES = ("drove", "collision", "off_road")


@flax.struct.dataclass
class Episodes:
    """How every collection episode ended (optionally with a leading partition axis).

    Attributes:
        outcome: ``(D, E)`` int: 0 the demonstrator drove until the horizon (the end of
            the track), 1 a collision, 2 off the road (an index into :data:`OUTCOMES`).
        steps: ``(D, E)`` int: active steps of the episode (when it drove: the horizon,
            or a step less when the end of the track came on its last step).
        progress: ``(D, E)`` ``steps`` over the horizon: 1 drove the whole track (the
            ego's speed is constant, so this is the share of the track driven).
        mode: ``(D,)`` int mode of every demonstrator (as :attr:`Demonstrations.mode`).
        mode_names: static, as :attr:`Demonstrations.mode_names`.

    ``D`` counts every demonstrator in the order of the :class:`Demonstrations` ids,
    ``E`` the episodes each drove.
    """

    outcome: jax.Array
    steps: jax.Array
    progress: jax.Array
    mode: jax.Array
    mode_names: tuple = flax.struct.field(pytree_node=False, default=BUILTIN_NAMES)

    def summary(self) -> dict:
        """Per mode (over every partition and episode): ``episodes``, the shares ending
        in a ``collision``, ``off_road`` and either (``crashed``), and the
        ``median_steps`` and ``median_progress`` of an episode.

        Example:
            >>> import jax
            >>> from levjax import data, sim
            >>> _, ep = data.collect(jax.random.PRNGKey(0), sim.straight(300.0),
            ...                      {"safe": 2, "aggressive": 1}, per_demonstrator=10,
            ...                      num_cars=4, return_episodes=True)
            >>> s = ep.summary()
            >>> s["safe"]["crashed"], s["aggressive"]["crashed"], s["safe"]["median_progress"]
            (0.0, 1.0, 1.0)
        """
        outcome = np.asarray(self.outcome)
        mode = np.broadcast_to(np.asarray(self.mode)[..., None], outcome.shape).reshape(-1)
        outcome = outcome.reshape(-1)
        steps = np.asarray(self.steps).reshape(-1)
        progress = np.asarray(self.progress).reshape(-1)
        out = {}
        for k, name in enumerate(self.mode_names):
            m = mode == k
            if not m.any():
                continue
            out[name] = {
                "episodes": int(m.sum()),
                "collision": float(np.mean(outcome[m] == 1)),
                "off_road": float(np.mean(outcome[m] == 2)),
                "crashed": float(np.mean(outcome[m] != 0)),
                "median_steps": float(np.median(steps[m])),
                "median_progress": float(np.median(progress[m])),
            }
        return out


@dataclasses.dataclass(frozen=True, eq=False)
class Demonstrator:
    """A user-defined demonstrator type, collected beside the built-in ones.

    Attributes:
        mode: its label (a new name gets the next mode id; a built-in name shares that
            mode's id).
        policy_fn: ``policy_fn(params, features) -> (cos θ, sin θ)`` as for
            :func:`levjax.sim.rollout`, or with ``step_info=True``
            ``policy_fn(params, features, key=..., step=...)``: a fresh PRNG key and the
            step index every step (for random or time-dependent drivers); a
            ``policy_fn`` that also takes ``episode_key`` and ``episode`` gets the
            episode's own key and its index among this demonstrator's episodes (for a
            choice that holds for a stretch of an episode; :func:`levjax.sim.rollout`).
        params: a pytree whose leaves have a leading axis ``D``: one entry per
            demonstrator of this type (the same ``D`` demonstrators drive in every
            partition, each in its own scenarios).
        noise: execution-noise standard deviation (rad), a scalar or ``(D,)``; it is
            multiplied by ``noise_scale`` like the built-in drivers' own levels.
        noise_gate: its distance (m), a scalar or ``(D,)``, for
            ``collect_partitions(noise_gate="own")``: the perturbation stops while a car
            is that close ahead or beside (0: always perturbed; see
            :func:`levjax.sim.rollout`).
        step_info: pass ``key`` and ``step`` (and ``episode_key``, ``episode``) to
            ``policy_fn``.

    Checked by :meth:`check` before anything is collected (``ValueError`` naming the
    demonstrator): ``mode`` a non-empty string, ``policy_fn`` callable, ``params`` leaves
    sharing their leading axis ``D`` with no NaN or inf in a floating leaf, ``noise``
    and ``noise_gate`` finite, ``>= 0``, of shape ``()`` or ``(D,)``. What
    ``policy_fn`` returns is checked while collecting: a ``(2,)`` array, finite at every
    step.
    """

    mode: str
    policy_fn: Callable
    params: Any
    noise: Any = 0.0
    noise_gate: Any = 0.0
    step_info: bool = False

    def check(self) -> None:
        """The checks above (:func:`levjax.data.collect_partitions` runs them first)."""
        if not isinstance(self.mode, str) or not self.mode:
            raise ValueError(f"Demonstrator mode must be a non-empty string, got {self.mode!r}")
        who = f"Demonstrator {self.mode!r}"
        if not callable(self.policy_fn):
            raise ValueError(f"{who}: policy_fn must be callable, got {self.policy_fn!r:.60}")
        if not isinstance(self.step_info, (bool, np.bool_)):
            raise ValueError(f"{who}: step_info must be True or False, got {self.step_info!r}")
        D = self.count
        for leaf in jax.tree_util.tree_leaves(self.params):
            if jnp.issubdtype(jnp.result_type(leaf), jnp.floating):
                _checks.check_finite(f"{who}: params", leaf)
        for name in ("noise", "noise_gate"):
            v = getattr(self, name)
            if np.shape(v) not in ((), (D,)):
                raise ValueError(
                    f"{who}: {name} must be a number or have shape ({D},) (one per "
                    f"demonstrator), got shape {np.shape(v)}"
                )
            _checks.check_values(f"{who}: {name}", v, 0.0)

    @property
    def count(self) -> int:
        return _checks.stack_size(f"Demonstrator {self.mode!r}: params", self.params)


def mode_names(demonstrators: Sequence[Demonstrator] = ()) -> tuple:
    """The ``mode_names`` of data collected with these user-defined demonstrators."""
    names = list(BUILTIN_NAMES)
    for dm in demonstrators:
        if not isinstance(dm, Demonstrator):
            raise ValueError(f"demonstrators must be Demonstrator objects, got {type(dm).__name__}")
        if not isinstance(dm.mode, str) or not dm.mode:
            raise ValueError(f"Demonstrator mode must be a non-empty string, got {dm.mode!r}")
        if dm.mode not in names:
            names.append(dm.mode)
    return tuple(names)
