"""The examples in the public docstrings run and print what they say."""

import doctest

import pytest

from levjax import baselines, data, evaluate, gp, kernels, leverage, nn, preprocessing, selection
from levjax.leverage import _ascent
from levjax.sim import drivers, rollouts


@pytest.mark.parametrize(
    "module",
    [
        kernels,
        gp,
        leverage,
        _ascent,
        selection,
        preprocessing,
        nn,
        baselines,
        rollouts,
        drivers,
        data,
        evaluate,
    ],
    ids=lambda m: m.__name__,
)
def test_docstring_examples(module):
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
