"""The docstring examples of every module run and give what they show."""
import doctest
import importlib
import pkgutil

import pytest

import texrelief

MODULES = sorted(m.name for m in pkgutil.iter_modules(texrelief.__path__, "texrelief.") if not m.name.endswith("__main__"))


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    mod = importlib.import_module(name)
    res = doctest.testmod(mod, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert res.failed == 0, f"{res.failed} of {res.attempted} doctest examples failed in {name}"
