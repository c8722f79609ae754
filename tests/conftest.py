import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest

from msd_casadi import BENCHMARK_THETA, benchmark_record

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def bench_1s():
    """Noise-free 6-DOF benchmark record, 1 s at h = 1e-4 s."""
    return benchmark_record(duration=1.0)


def max_rel(a, b):
    return float(np.max(np.abs(np.asarray(a) / np.asarray(b) - 1)))


@pytest.fixture(scope="session")
def theta6():
    return BENCHMARK_THETA.copy()


def _docs_build():
    """docs/build.py as a module (it is a script, not part of the package)."""
    spec = importlib.util.spec_from_file_location("msd_docs_build", ROOT / "docs" / "build.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


#: Set in the notebooks' kernels by the tests: a notebook may then run a smaller
#: case of a heavy cell, as its text says (``make docs`` runs the full cases).
QUICK_ENV = "MSD_NOTEBOOK_QUICK"


def _quick_executor(base):
    class QuickExecutor(base):
        def env(self, work: Path) -> dict:
            return {**super().env(work), QUICK_ENV: "1"}

    return QuickExecutor


class ExecutedNotebooks:
    """Each notebook executed at most once per session, by the docs build's
    executor (a private kernelspec for this interpreter, a fresh temporary
    folder per notebook), in the main thread when a test asks: the notebook
    tests and the docs test share the runs.  (Running them on a background
    thread beside the other tests was tried; notebook runs then hung in three
    of five sessions here, a kernel idle and its client waiting, so it went.)"""

    def __init__(self, base: Path):
        self.build = _docs_build()
        self.dir = base / "executed"
        self.dir.mkdir()
        self._executor = _quick_executor(self.build.NotebookExecutor)(base / "scratch")
        self._done: dict = {}

    def run(self, path: Path):
        """The executed notebook of ``path``; re-raises its execution error."""
        import nbformat

        if path.name not in self._done:
            try:
                nb = self._executor.execute(path)
            except Exception as exc:  # kept for the other test that asks
                self._done[path.name] = exc
            else:
                nbformat.write(nb, self.dir / path.name)
                self._done[path.name] = nb
        out = self._done[path.name]
        if isinstance(out, Exception):
            raise out
        return out


@pytest.fixture(scope="session")
def executed_notebooks(tmp_path_factory) -> ExecutedNotebooks:
    return ExecutedNotebooks(tmp_path_factory.mktemp("notebooks"))


def pytest_collection_modifyitems(config, items):
    """The docs test last: it renders the notebooks the notebook tests executed."""
    items.sort(key=lambda item: item.get_closest_marker("docs") is not None)


class GeneratedModules:
    """``generate(out_dir=..., **kw)`` with each set of keywords generated once
    per session: the first call generates into a cache folder, every call gets
    its own copy of that folder at ``out_dir`` (the files ``generate`` writes do
    not depend on the folder: tests/test_codegen.py regenerates elsewhere and
    compares them byte for byte).  Only plain keywords (numbers, strings,
    booleans) are cached; a test that checks generation itself calls
    ``generate``."""

    def __init__(self, base: Path):
        self.base = base
        self._done: dict = {}

    def __call__(self, out_dir, **kw):
        import shutil
        from dataclasses import replace

        from msd_casadi.codegen import generate

        if not all(isinstance(v, (bool, int, float, str)) for v in kw.values()):
            raise TypeError(f"not a cacheable generate() call: {kw}")
        key = tuple(sorted(kw.items()))
        if key not in self._done:
            folder = self.base / f"m{len(self._done)}"
            self._done[key] = generate(out_dir=str(folder), **kw)
        mod = self._done[key]
        out = Path(os.path.abspath(out_dir))  # as generate() records it
        shutil.copytree(mod.directory, out, dirs_exist_ok=True)
        files = [str(out / Path(f).relative_to(mod.directory)) for f in mod.files]
        return replace(mod, directory=str(out), files=files)


@pytest.fixture(scope="session")
def generated(tmp_path_factory) -> GeneratedModules:
    """Generated C modules shared by the C tests (:class:`GeneratedModules`)."""
    return GeneratedModules(tmp_path_factory.mktemp("generated"))
