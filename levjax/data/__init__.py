"""Demonstration data sets: collect them in the simulator, partition them, save and load.

Collection (DART-style): every demonstrator drives its own random scenarios while its
*executed* heading carries small random perturbations (its ``noise``); what is recorded
is its *intended* heading in the states it actually visited, so the data include
recovery states. An episode ends at a collision or when leaving the road (as in
:mod:`levjax.sim.rollouts`), and the demonstrator then starts a fresh episode in a new random
scenario: each demonstrator drives ``episodes`` episodes and contributes
``per_demonstrator`` samples drawn uniformly from all the steps it drove before those
ends. (So an aggressive driver's samples are its approaches to the cars it then hits.)

Modules: collection (:func:`collect`, :func:`collect_partitions`, user-defined
:class:`Demonstrator` types, :class:`Episodes`: how every collection episode ended),
files (:func:`save`/:func:`load` of collected data, :func:`load_table` of a user's own
``.npz``/``.csv``), Minari datasets (:func:`from_minari`; the ``minari`` extra), and
:func:`partition` (divide a data set by demonstrator for
:func:`levjax.leverage.optimize_partitions`)."""

from levjax.data._collect import collect, collect_partitions
from levjax.data._files import SCHEMA_VERSION, Table, load, load_table, save
from levjax.data._minari import from_minari, minari_summary, open_minari
from levjax.data._partition import partition
from levjax.data._types import (
    BUILTIN_NAMES,
    OUTCOMES,
    Demonstrations,
    Demonstrator,
    Episodes,
    mode_names,
)

__all__ = [
    "BUILTIN_NAMES",
    "OUTCOMES",
    "SCHEMA_VERSION",
    "Demonstrations",
    "Demonstrator",
    "Episodes",
    "Table",
    "collect",
    "collect_partitions",
    "from_minari",
    "load",
    "load_table",
    "minari_summary",
    "mode_names",
    "open_minari",
    "partition",
    "save",
]
