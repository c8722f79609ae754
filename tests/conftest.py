import importlib.util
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


class ExecutedNotebooks:
    """Each notebook executed at most once per session, by the docs build's
    executor (a private kernelspec for this interpreter, a fresh temporary
    folder per notebook): the notebook tests and the docs test share the runs."""

    def __init__(self, base: Path):
        self.build = _docs_build()
        self.dir = base / "executed"
        self.dir.mkdir()
        self._executor = self.build.NotebookExecutor(base / "scratch")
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
