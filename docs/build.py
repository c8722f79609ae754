"""Build the HTML reference into a folder outside the sources.

``python docs/build.py OUT [--executed DIR] [--jobs N]`` (``make docs`` runs
it with ``OUT = docs/_build``):

1. stage the sources in ``OUT/src``: the pages of ``docs/``, ``README.md``
   (pages include sections of it) and the notebooks of ``notebooks/``,
   executed here (each in a fresh folder under ``OUT/scratch``, by a kernel of this
   interpreter, with this checkout first on ``PYTHONPATH``) or taken from
   ``--executed DIR``, a folder of already executed copies (the test suite
   passes the ones its notebook tests executed);
2. run Sphinx on the stage with warnings as errors: ``OUT/html``.

The build writes into ``OUT`` only (the notebooks may use the system's
temporary folder, as in the tests).  The notebooks are stored without
outputs; every output the pages show (figures included) comes from this
execution.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
#: What of docs/ goes into the stage (the rest, e.g. this script, stays out).
PAGES = ("conf.py", "*.md", "api/*.md", "_ext/*.py")
KERNEL_NAME = "python3"
CELL_TIMEOUT = 300  # s, per cell


class NotebookExecutor:
    """Runs notebooks with a private ``python3`` kernelspec for ``sys.executable``.

    Parameters
    ----------
    base : pathlib.Path
        Scratch folder: the kernelspec, one working folder per notebook (the
        notebook's own outputs, e.g. figures it saves, land there) and the
        IPython and matplotlib configuration folders.

    Notes
    -----
    The kernelspec is the only one the kernel manager sees, so a ``python3``
    kernel installed elsewhere (user, system, another environment) cannot
    be picked up; the environment is passed to the kernel process, not set
    in this one.
    """

    def __init__(self, base: Path):
        self.base = Path(base)
        spec_dir = self.base / "kernels" / KERNEL_NAME
        spec_dir.mkdir(parents=True, exist_ok=True)
        spec = {
            "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
            "display_name": f"Python 3 ({sys.executable})",
            "language": "python",
        }
        (spec_dir / "kernel.json").write_text(json.dumps(spec, indent=1))

    def env(self, work: Path) -> dict:
        """Environment of the kernel that runs a notebook in ``work``."""
        env = dict(os.environ)
        path = [str(ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])
        env["PYTHONPATH"] = os.pathsep.join(path)  # this checkout, whatever else is installed
        env["IPYTHONDIR"] = str(work / ".ipython")
        env["MPLCONFIGDIR"] = str(work / ".matplotlib")
        env["PYDEVD_DISABLE_FILE_VALIDATION"] = "1"  # debugpy's frozen-modules warning
        return env

    def execute(self, path: Path):
        """Execute a copy of the notebook ``path``; returns the executed notebook.

        Raises ``nbclient.exceptions.CellExecutionError`` at the first failing
        cell.
        """
        import nbformat
        from jupyter_client.kernelspec import KernelSpecManager
        from jupyter_client.manager import KernelManager
        from nbclient import NotebookClient

        path = Path(path)
        work = Path(tempfile.mkdtemp(prefix=path.stem + "-", dir=self.base))
        shutil.copy2(path, work / path.name)
        nb = nbformat.read(work / path.name, as_version=4)
        ksm = KernelSpecManager(kernel_dirs=[str(self.base / "kernels")])
        argv = ksm.get_kernel_spec(KERNEL_NAME).argv
        if argv[0] != sys.executable:
            raise RuntimeError(f"kernel {KERNEL_NAME!r} resolves to {argv}")
        # connection file and IPC sockets in the notebook's folder: no TCP port,
        # nothing in the working directory or the user's Jupyter runtime folder
        # (TCP on localhost if the socket paths would exceed the 107 bytes allowed)
        sockets = str(work / "kernel")
        ipc = len(sockets.encode()) + 8 <= 107
        km = KernelManager(
            kernel_name=KERNEL_NAME,
            kernel_spec_manager=ksm,
            connection_file=str(work / "kernel.json"),
            **(dict(transport="ipc", ip=sockets) if ipc else {}),
        )
        client = NotebookClient(
            nb,
            km=km,
            kernel_name=KERNEL_NAME,
            timeout=CELL_TIMEOUT,
            allow_errors=False,
            resources={"metadata": {"path": str(work)}},
        )
        client.execute(env=self.env(work))
        return nb


def execute_notebooks(out: Path, jobs: int = 1) -> Path:
    """Execute every notebook into ``out/executed``; returns that folder."""
    import nbformat

    dest = out / "executed"
    dest.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(out / "scratch", ignore_errors=True)  # the previous build's runs
    runner = NotebookExecutor(out / "scratch")

    def one(path):
        t0 = time.perf_counter()
        nbformat.write(runner.execute(path), dest / path.name)
        return path.name, time.perf_counter() - t0

    with cf.ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        for name, sec in pool.map(one, NOTEBOOKS):
            print(f"executed {name} in {sec:.1f} s", flush=True)
    return dest


def stage(out: Path, executed: Path) -> Path:
    """Copy the pages, README.md and the executed notebooks into ``out/src``."""
    src = out / "src"
    if src.exists():
        shutil.rmtree(src)
    src.mkdir(parents=True)
    for pattern in PAGES:
        for f in DOCS.glob(pattern):
            (src / f.relative_to(DOCS)).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, src / f.relative_to(DOCS))
    shutil.copy2(ROOT / "README.md", src / "_readme.md")
    (src / "notebooks").mkdir()
    missing = [p.name for p in NOTEBOOKS if not (executed / p.name).is_file()]
    if missing:
        raise FileNotFoundError(f"no executed copy of {', '.join(missing)} in {executed}")
    for p in NOTEBOOKS:
        shutil.copy2(executed / p.name, src / "notebooks" / p.name)
    return src


def sphinx(src: Path, out: Path, jobs: int = 1) -> int:
    """Sphinx HTML build of ``src`` into ``out/html``, warnings as errors
    (all of them reported, in ``out/warnings.txt`` too); returns the exit status."""
    from sphinx.cmd.build import build_main

    args = ["-W", "--keep-going", "-q", "-E", "-b", "html", "-d", str(out / "doctrees")]
    args += ["-w", str(out / "warnings.txt"), "-j", str(jobs), str(src), str(out / "html")]
    return build_main(args)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path, help="output folder (html/ and the staged sources)")
    p.add_argument(
        "--executed",
        type=Path,
        default=None,
        help="folder of executed copies of the notebooks (default: execute them)",
    )
    p.add_argument("--jobs", type=int, default=1, help="notebooks executed at once")
    args = p.parse_args(argv)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    executed = args.executed or execute_notebooks(out, args.jobs)
    src = stage(out, executed.resolve())
    t1 = time.perf_counter()
    status = sphinx(src, out)
    print(
        f"docs: {out / 'html' / 'index.html'} (notebooks {t1 - t0:.1f} s, "
        f"sphinx {time.perf_counter() - t1:.1f} s, status {status})"
    )
    return status


if __name__ == "__main__":
    sys.exit(main())
