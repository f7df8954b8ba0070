"""Minari datasets in (Farama's offline-data format, D4RL's successor; the ``minari`` extra)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from levjax.data._files import Table, check_ids

__all__ = ["from_minari", "minari_summary", "open_minari"]

# the optional extras the examples below need (the repository's conftest.py skips them without)
__doctest_requires__ = ("minari", "gymnasium")


def open_minari(dataset: Any) -> Any:
    """A ``minari.MinariDataset`` from a dataset object, a local dataset id (in Minari's
    local folder, ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``; nothing is
    downloaded) or the path of a dataset's folder (the one holding ``data/``, or
    ``data/`` itself)."""
    try:
        import minari
    except ImportError:
        raise ImportError(
            "reading Minari datasets needs minari: pip install 'levjax[minari]'"
        ) from None
    if isinstance(dataset, minari.MinariDataset):
        return dataset
    if not isinstance(dataset, (str, Path)):
        kind = type(dataset).__name__
        raise ValueError(f"dataset must be a MinariDataset, a dataset id or a folder, got {kind}")
    path = Path(dataset)
    if path.is_dir():
        data = path / "data" if (path / "data").is_dir() else path
        try:
            return minari.MinariDataset(str(data))
        except Exception as err:  # minari raises several types for a folder it cannot read
            raise ValueError(f"{path}: not a Minari dataset folder ({err})") from None
    try:
        return minari.load_dataset(str(dataset))
    except (FileNotFoundError, ValueError) as err:
        raise ValueError(f"no local Minari dataset {str(dataset)!r}: {err}") from None


def _box(space, what: str) -> int:
    """The flat size of a ``Box`` space (the only kind a regression policy can use)."""
    shape = getattr(space, "shape", None)
    if type(space).__name__ != "Box" or not shape:
        raise ValueError(
            f"the dataset's {what} space must be a gymnasium Box (continuous), got {space}"
        )
    return int(np.prod(shape))


def _steps(values, rows: int, width: int, what: str, ds) -> np.ndarray:
    """``values`` as ``(rows, width)`` float64, or a ``ValueError`` naming ``what`` and the
    dataset's space when they do not fit it (a recorder that wrote other shapes)."""
    v = np.asarray(values, np.float64)
    if v.size != rows * width or v.shape[:1] != (rows,):
        space = ds.observation_space if "observation" in what else ds.action_space
        raise ValueError(
            f"{what} have shape {v.shape}, which does not fit the dataset's space {space} "
            f"({rows} steps of {width} values expected)"
        )
    return v.reshape(rows, width)


def from_minari(dataset: Any, *, demonstrator: str = "episode") -> Table:
    """The demonstrations of a Minari dataset as the arrays levjax's learners take.

    Args:
        dataset: a ``minari.MinariDataset``, a local dataset id or a dataset folder
            (:func:`open_minari`).
        demonstrator: who demonstrated each step: ``"episode"`` (every episode its own
            demonstrator), the name of an ``infos`` key the collector recorded (the value
            returned with each step: ``infos[key][1:]``), or a callable
            ``episode -> label`` (one label per episode) or ``-> (T,)`` labels per step.

    Returns:
        a :class:`Table`: ``x`` ``(n, d)`` observations (flattened) before every action,
        ``y`` ``(n, p)`` the actions, ``groups`` ``(n,)`` demonstrator indices and
        ``labels`` ``(G,)`` the demonstrator of each index (sorted) — what
        :func:`levjax.recipes.estimate_leverages` (``x, y, groups``) and
        :func:`levjax.baselines.make_policy` take.

    Labels are integers or strings (bytes, as ``infos`` store text, come back decoded
    as ``str``; an integral number like ``2.0`` is ``2``), the same kind in every
    episode. Raises ``ValueError`` naming the problem for a dataset that is not
    continuous (``Box``) in both spaces, observations or actions that do not fit those
    spaces (an episode recorded with other shapes), an unknown ``infos`` key (a dataset
    recorded without the ids, or with them under another key), labels of the wrong
    length, labels that are NaN, non-integral numbers (``0.5``) or blank, NaN or inf in
    the data, or fewer than two demonstrators.

    Examples:
        >>> import tempfile, gymnasium as gym
        >>> from minari import DataCollector
        >>> env = DataCollector(gym.make("Pendulum-v1"), record_infos=True)
        >>> for ep in range(3):
        ...     _ = env.reset(seed=ep)
        ...     for _ in range(4):
        ...         _ = env.step(env.action_space.sample())
        >>> import os; os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()
        >>> ds = env.create_dataset("doc/pendulum-v0", algorithm_name="random",
        ...                         ref_min_score=0.0, ref_max_score=1.0, description="d")
        >>> from levjax import data
        >>> table = data.from_minari(ds)
        >>> table.x.shape, table.y.shape, table.labels.tolist()
        ((12, 3), (12, 1), [0, 1, 2])
    """
    ds = open_minari(dataset)
    d = _box(ds.observation_space, "observation")
    p = _box(ds.action_space, "action")
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    who: list[np.ndarray] = []
    for ep in ds.iterate_episodes():
        T = len(ep)
        if T == 0:
            continue
        obs = _steps(ep.observations, T + 1, d, f"episode {ep.id}'s observations", ds)[:T]
        act = _steps(ep.actions, T, p, f"episode {ep.id}'s actions", ds)
        if demonstrator == "episode":
            lab = np.full(T, ep.id)
        elif isinstance(demonstrator, str):
            if demonstrator not in ep.infos:
                raise ValueError(
                    f"demonstrator={demonstrator!r}: episode {ep.id} has no such infos key "
                    f"(recorded: {sorted(ep.infos)}); use 'episode', an infos key or a callable"
                )
            lab = np.asarray(ep.infos[demonstrator])[1:]
        elif callable(demonstrator):
            lab = np.asarray(demonstrator(ep))
            if lab.ndim == 0:
                lab = np.full(T, lab)
        else:
            raise ValueError(
                f"demonstrator must be 'episode', an infos key or a callable, got {demonstrator!r}"
            )
        if lab.shape != (T,):
            raise ValueError(
                f"demonstrator labels of episode {ep.id}: one per step ({T},) expected, got "
                f"shape {lab.shape}"
            )
        lab = check_ids(f"demonstrator={demonstrator!r}, episode {ep.id}", lab)
        if who and lab.dtype.kind != who[0].dtype.kind:
            raise ValueError(
                f"demonstrator={demonstrator!r}: episode {ep.id} has "
                f"{'string' if lab.dtype.kind == 'U' else 'integer'} ids, an earlier "
                "episode the other kind; use one kind for every episode"
            )
        xs.append(obs)
        ys.append(act)
        who.append(lab)
        for what, v in (("observations", obs), ("actions", act)):
            if not np.all(np.isfinite(v)):
                step = int(np.argwhere(~np.isfinite(v))[0, 0])
                raise ValueError(
                    f"episode {ep.id}'s {what} hold NaN or inf (first at step {step}): "
                    "non-finite data from the environment or its recorder"
                )
    if not xs:
        raise ValueError("the dataset holds no steps")
    x, y, labels_per_step = np.concatenate(xs), np.concatenate(ys), np.concatenate(who)
    labels, groups = np.unique(labels_per_step, return_inverse=True)
    if labels.size < 2:
        raise ValueError(
            f"leverages need at least two demonstrators, got {labels.size} "
            f"(demonstrator={demonstrator!r})"
        )
    return Table(x, y, groups.reshape(-1).astype(np.int32), labels)


def minari_summary(dataset: Any) -> dict:
    """What a policy card records of a dataset: its id, spaces, episodes and steps."""
    ds = open_minari(dataset)
    return {
        "dataset": str(ds.id),
        "observation_space": str(ds.observation_space),
        "action_space": str(ds.action_space),
        "episodes": int(ds.total_episodes),
        "steps": int(ds.total_steps),
        "env": None if ds.env_spec is None else str(ds.env_spec.id),
    }
