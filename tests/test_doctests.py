"""Every ``>>>`` example in the package's docstrings runs, and prints what it shows.

One test per module of ``msd_casadi`` (``pytest -k doctest`` runs them all,
``pytest --doctest-modules msd_casadi`` is the same check without this file).
Only the examples of objects defined in the module are collected, so a
re-exported name is run once.  Examples that write files do so in a
temporary folder.
"""

from __future__ import annotations

import doctest
import importlib
import io
import pkgutil

import matplotlib
import pytest

import msd_casadi

MODULES = sorted(
    [msd_casadi.__name__]
    + [m.name for m in pkgutil.walk_packages(msd_casadi.__path__, msd_casadi.__name__ + ".")]
)
FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    matplotlib.use("Agg")  # examples that draw need no display
    module = importlib.import_module(name)
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    out = io.StringIO()
    for test in doctest.DocTestFinder().find(module, name):
        runner.run(test, out=out.write)
    assert runner.failures == 0, out.getvalue()
