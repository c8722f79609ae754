"""Sphinx configuration of the msd_casadi reference (built by docs/build.py)."""

import sys
from pathlib import Path

import msd_casadi

sys.path.insert(0, str(Path(__file__).parent / "_ext"))  # the local extension below

project = "msd_casadi"
author = "msd_casadi maintainers"
release = version = msd_casadi.__version__
copyright = "msd_casadi maintainers"

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "numpydoc",
    "myst_nb",
    "sphinxarg.ext",
    "msd_api",  # _ext/msd_api.py: the API pages from each subpackage's __all__
]

# the build stages executed notebooks (docs/build.py); Sphinx never runs them
nb_execution_mode = "off"
nb_merge_streams = True
myst_enable_extensions = ["dollarmath", "amsmath"]
myst_heading_anchors = 3

autodoc_member_order = "bysource"
autodoc_typehints = "none"  # the numpydoc sections give the types
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False

exclude_patterns = ["_readme.md"]  # README.md, included piecewise
html_theme = "alabaster"
html_theme_options = {"description": "Algebraic identification of mass-spring-damper systems"}
html_static_path: list = []
