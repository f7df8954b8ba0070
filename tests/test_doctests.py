"""The examples in the public docstrings run and print what they say."""

import doctest

import pytest

from levjax import data, leverage, selection
from levjax.leverage import _ascent


@pytest.mark.parametrize("module", [selection, data, leverage, _ascent], ids=lambda m: m.__name__)
def test_docstring_examples(module):
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
