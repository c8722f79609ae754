"""Execute every notebook in notebooks/ and fail on any cell error.

Each notebook is copied into a fresh temporary directory and run there, so
nothing (figures, caches, executed copies) is written into the working tree.
The kernel is the interpreter running the tests: the executor of
``docs/build.py`` gives the kernel manager a private ``python3`` kernelspec
whose argv starts with ``sys.executable``, so a ``python3`` kernelspec
installed elsewhere (user, system, another environment) cannot be picked up.
The executed copies are kept for the session: ``tests/test_docs.py`` renders
them.  The kernels see ``MSD_NOTEBOOK_QUICK=1`` (conftest.py): notebooks 04 and
06 then skip work their text names (a repeated timing run, two windows of a
plot that no check uses).
"""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))


@pytest.mark.notebook
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, executed_notebooks):
    nb = executed_notebooks.run(path)  # raises CellExecutionError on the first failing cell
    errors = [
        (i, out.get("ename"), out.get("evalue"))
        for i, cell in enumerate(nb.cells)
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
        if out.get("output_type") == "error"
    ]
    assert not errors, f"{path.name}: cells with errors {errors}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_saved_without_outputs(path):
    """Notebooks are committed with outputs cleared (the test above executes them)."""
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    dirty = [
        i
        for i, cell in enumerate(nb.cells)
        if cell.cell_type == "code"
        and (cell.get("outputs") or cell.get("execution_count") is not None)
    ]
    assert not dirty, (
        f"{path.name}: code cells {dirty} have saved outputs; clear them before committing"
    )
