"""The examples in the aggregators' docstrings are what a user copies first: they must run as shown."""
import doctest
import importlib
import pkgutil

import pytest

import consolidation

MODULES = sorted(m.name for m in pkgutil.iter_modules(consolidation.__path__, "consolidation."))


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_print_what_they_show(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
