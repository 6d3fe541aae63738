"""The docstring examples of every module run and give what they show."""
import doctest
import importlib
import pathlib
import pkgutil
import warnings

import pytest

import texrelief

MODULES = sorted(m.name for m in pkgutil.iter_modules(texrelief.__path__, "texrelief.") if not m.name.endswith("__main__"))


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    mod = importlib.import_module(name)
    res = doctest.testmod(mod, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert res.failed == 0, f"{res.failed} of {res.attempted} doctest examples failed in {name}"


SOURCES = sorted(p for d in ("texrelief", "tests", "benchmarks", "examples")
                 for p in (pathlib.Path(texrelief.__file__).parents[1] / d).glob("*.py"))


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_sources_compile_without_warnings(path):
    """Every source file compiles with warnings as errors: an invalid escape sequence in a
    docstring is a SyntaxWarning on Python >= 3.12 (a DeprecationWarning before, which a cached
    .pyc hides) and will be an error."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        compile(path.read_text(encoding="utf-8"), str(path), "exec")
