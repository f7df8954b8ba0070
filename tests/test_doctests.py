"""The examples in the public docstrings run and print what they say."""

import doctest
import importlib

import pytest

MODULES = [
    "levjax.kernels",
    "levjax.gp",
    "levjax.leverage",
    "levjax.leverage._ascent",
    "levjax.selection",
    "levjax.preprocessing",
    "levjax.nn",
    "levjax.baselines",
    "levjax.sim.rollouts",
    "levjax.sim.drivers",
    "levjax.data._collect",
    "levjax.data._files",
    "levjax.evaluate",
    "levjax.policies",
    "levjax.recipes",
    "levjax.experiment.config",
    "levjax.expertise._ileed",
    "levjax.expertise._dwbc",
    "levjax.gym",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    if name == "levjax.gym":
        pytest.importorskip("gymnasium")
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
