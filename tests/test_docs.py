"""The ``>>>`` examples in the public docstrings run and give what they show."""

import doctest
import importlib

import pytest

MODULES = [
    "isojax.volume",
    "isojax.surface",
    "isojax.sampling",
    "isojax.integrate",
    "isojax.examples",
    "isojax.sizing",
    "isojax.poisson",
    "isojax.delaunay",
    "isojax.quality",
    "isojax.sdf",
    "isojax._atomic",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
