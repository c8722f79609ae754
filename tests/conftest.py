import concurrent.futures as cf
import importlib.util
import os
import subprocess
import sys
import threading
import time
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
    folder per notebook): the notebook tests and the docs test share the runs.

    When the session selects notebook or docs tests, :meth:`start` queues
    every notebook on one background thread at the session's first test, so
    the kernels (separate processes) run on the second core while the other
    tests run on the first; :meth:`run` waits for its notebook's run (or
    executes it itself if it was not queued).  Same runs, same checks: only
    when they happen changes.
    """

    def __init__(self, base: Path):
        self.build = _docs_build()
        self.dir = base / "executed"
        self.dir.mkdir()
        self._executor = _quick_executor(self.build.NotebookExecutor)(base / "scratch")
        self._pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="notebooks")
        self._futures: dict = {}
        self._lock = threading.Lock()
        self.seconds: dict = {}  # notebook name -> wall time of its run
        self._docs = None  # (folder, future) of the docs build

    def _execute(self, path: Path):
        import nbformat

        t0 = time.perf_counter()
        try:
            nb = self._executor.execute(path)
        except Exception as exc:  # kept for the other test that asks
            return exc
        finally:
            self.seconds[path.name] = time.perf_counter() - t0
        nbformat.write(nb, self.dir / path.name)
        return nb

    def _future(self, path: Path) -> cf.Future:
        with self._lock:
            if path.name not in self._futures:
                self._futures[path.name] = self._pool.submit(self._execute, path)
            return self._futures[path.name]

    def start(self, paths) -> None:
        """Queue ``paths`` for execution in the background, in this order."""
        for path in paths:
            self._future(Path(path))

    def run(self, path: Path):
        """The executed notebook of ``path``; re-raises its execution error."""
        out = self._future(Path(path)).result()
        if isinstance(out, Exception):
            raise out
        return out

    def _build_docs(self, out: Path) -> subprocess.CompletedProcess:
        t0 = time.perf_counter()
        try:
            return subprocess.run(
                [sys.executable, str(ROOT / "docs" / "build.py"), str(out)]
                + ["--executed", str(self.dir)],
                capture_output=True,
                text=True,
                timeout=600,
            )
        finally:
            self.seconds["docs build"] = time.perf_counter() - t0

    def queue_docs(self, out: Path) -> None:
        """Queue ``docs/build.py`` into ``out`` on these executed notebooks
        (after the notebooks queued so far); once per session."""
        with self._lock:
            if self._docs is None:
                self._docs = (out, self._pool.submit(self._build_docs, out))

    def docs(self, out: Path):
        """The docs build, queued into ``out`` if it was not yet:
        ``(its folder, CompletedProcess)``."""
        self.queue_docs(out)
        folder, future = self._docs
        return folder, future.result()

    def close(self) -> None:
        """Drop the runs not started yet; wait for the one in progress."""
        self._pool.shutdown(wait=True, cancel_futures=True)


@pytest.fixture(scope="session")
def executed_notebooks(tmp_path_factory):
    runs = ExecutedNotebooks(tmp_path_factory.mktemp("notebooks"))
    yield runs
    runs.close()


_RUNS = pytest.StashKey()


@pytest.fixture(scope="session", autouse=True)
def _notebooks_in_background(request):
    """At the session's first test, queue the notebooks the selected tests
    execute (every notebook when the docs build is selected), then the docs
    build."""
    items = request.session.items
    docs = any(item.get_closest_marker("docs") for item in items)
    notebooks = sorted((ROOT / "notebooks").glob("*.ipynb"))
    if not docs:
        chosen = {
            Path(item.callspec.params["path"]).name
            for item in items
            if item.get_closest_marker("notebook") and hasattr(item, "callspec")
        }
        notebooks = [p for p in notebooks if p.name in chosen]
    if notebooks:
        runs = request.getfixturevalue("executed_notebooks")
        runs.start(notebooks)
        if docs:
            runs.queue_docs(request.getfixturevalue("tmp_path_factory").mktemp("docs"))
        request.config.stash[_RUNS] = runs


def pytest_terminal_summary(terminalreporter, config):
    """The notebooks' run times (they run in the background, so the notebook
    tests' own durations do not show them)."""
    runs = config.stash.get(_RUNS, None)
    if runs is not None and runs.seconds:
        terminalreporter.section("notebook run times")
        for name, sec in sorted(runs.seconds.items(), key=lambda kv: -kv[1]):
            terminalreporter.write_line(f"{sec:7.1f}s  {name}")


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
