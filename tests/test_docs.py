"""The HTML reference builds with warnings as errors and documents the public API.

The build is ``docs/build.py`` as ``make docs`` runs it, into ``tmp_path``,
on the notebooks the notebook tests executed in this session (run here if
those tests were deselected), so the suite executes every notebook once.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


@pytest.fixture(scope="module")
def html(executed_notebooks, tmp_path_factory) -> Path:
    for path in NOTEBOOKS:
        executed_notebooks.run(path)
    out = tmp_path_factory.mktemp("docs")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "docs" / "build.py"), str(out)]
        + ["--executed", str(executed_notebooks.dir)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    warnings = out / "warnings.txt"
    report = warnings.read_text() if warnings.exists() else ""
    assert proc.returncode == 0, f"docs build failed:\n{report}\n{proc.stdout}\n{proc.stderr}"
    assert not report.strip(), report
    return out / "html"


def page(html: Path, name: str) -> str:
    path = html / name
    assert path.is_file(), f"{name} missing; built: {sorted(p.name for p in html.iterdir())}"
    return path.read_text(encoding="utf-8")


def anchors(text: str) -> set[str]:
    return set(re.findall(r'id="(msd_casadi\.[\w.]+)"', text))


@pytest.mark.docs
def test_docs_pages_exist(html):
    for name in ("index.html", "dataflow.html", "layout.html", "cli.html", "notebooks.html"):
        page(html, name)
    for sub in ("model", "plant", "identification", "control", "analysis", "codegen", "modules"):
        page(html, f"api/{sub}.html")


@pytest.mark.docs
def test_docs_api_from_docstrings(html):
    model = page(html, "api/model.html")
    assert {"msd_casadi.model.chain", "msd_casadi.model.Model", "msd_casadi.model.Topology"} <= (
        anchors(model)
    )
    assert "msd_casadi.model.Model.state_space" in anchors(model)  # members too
    assert "The n-carriage chain of the seed paper" in model  # the docstring's summary
    ident = page(html, "api/identification.html")
    assert {
        "msd_casadi.identification.AlgebraicEstimator",
        "msd_casadi.identification.AlgebraicEstimator.fit",
        "msd_casadi.identification.AlgebraicEstimator.update",
    } <= anchors(ident)
    control = page(html, "api/control.html")
    assert "msd_casadi.control.gpi_gains" in anchors(control)
    assert "[1000.0, 300.0, 30.0]" in control  # its example
    plant = page(html, "api/plant.html")
    assert {"msd_casadi.plant.simulate", "msd_casadi.plant.BENCHMARK_THETA"} <= anchors(plant)
    modules = page(html, "api/modules.html")
    assert {"msd_casadi.io.read_record", "msd_casadi.status.Status"} <= anchors(modules)
    # the top-level namespace links to the entries instead of repeating them
    top = page(html, "api/index.html")
    assert 'href="model.html#msd_casadi.model.chain"' in top


@pytest.mark.docs
def test_docs_cli_and_maps(html):
    cli = page(html, "cli.html")
    for option in ("identify", "--window", "--noise-y", "codegen", "--precision"):
        assert option in cli, option
    flow = page(html, "dataflow.html")
    for name in ("Regressors", "AlgebraicEstimator", "generate", "window_estimate_function"):
        assert name in flow, name
    layout = page(html, "layout.html")
    assert "identification/" in layout and "codegen/" in layout  # from README.md


@pytest.mark.docs
def test_docs_notebooks_rendered_with_outputs(html):
    for path in NOTEBOOKS:
        text = page(html, f"notebooks/{path.stem}.html")
        assert "cell_output" in text, f"{path.name}: no outputs rendered"
    # figures are images produced by this session's run
    assert re.search(r"<img[^>]+\.png", page(html, "notebooks/02_gpi_control.html"))
