"""Sphinx directive ``msd-api``: the reference of one public module, from its ``__all__``.

``.. msd-api:: msd_casadi.model`` documents every name the module exports,
in the order of ``__all__``: classes and functions through autodoc (their
numpydoc docstrings), constants from the ``#:`` comment at their
definition.  A name the module re-exports from another documented module
(``msd_casadi.plots.unit_of`` is ``msd_casadi.model.unit_of``) gets a link to
that entry instead of a second copy; ``:index:`` lists every name with a
link only (the top-level ``msd_casadi`` namespace).

The pages therefore follow the code: a name added to an ``__all__`` appears
in the reference at the next build, one removed disappears.
"""

from __future__ import annotations

import enum
import importlib
import inspect
import sys

from docutils import nodes
from docutils.statemachine import StringList
from sphinx.pycode import ModuleAnalyzer
from sphinx.util.docutils import SphinxDirective
from sphinx.util.nodes import nested_parse_with_titles

#: The modules with a reference page, each object documented in the first
#: one (in this order) that exports it and contains its definition.
DOCUMENTED = [
    "msd_casadi.model",
    "msd_casadi.plant",
    "msd_casadi.identification",
    "msd_casadi.control",
    "msd_casadi.analysis",
    "msd_casadi.codegen",
    "msd_casadi.io",
    "msd_casadi.plots",
    "msd_casadi.status",
    "msd_casadi.errors",
    "msd_casadi.toolchain",
]


def _defined_in(module_name: str, name: str, obj) -> str:
    """Module that defines ``obj`` exported as ``name`` by ``module_name``."""
    home = getattr(obj, "__module__", None)
    if isinstance(home, str) and (inspect.isclass(obj) or inspect.isroutine(obj)):
        return home
    # data: the submodule of the package (or the module itself) holding the same object
    for mod_name, mod in sorted(sys.modules.items()):
        if mod_name == module_name or mod_name.startswith(module_name + "."):
            if getattr(mod, name, None) is obj and name in getattr(mod, "__all__", ()):
                if mod_name != module_name:
                    return mod_name
    return module_name


def home_of(name: str, obj) -> str | None:
    """The documented module whose page holds the entry of ``obj``."""
    for mod_name in DOCUMENTED:
        mod = importlib.import_module(mod_name)
        if name in getattr(mod, "__all__", ()) and getattr(mod, name) is obj:
            where = _defined_in(mod_name, name, obj)
            if where == mod_name or where.startswith(mod_name + "."):
                return mod_name
    return None


def _role(obj) -> str:
    if inspect.isclass(obj):
        return "exc" if issubclass(obj, BaseException) else "class"
    if inspect.isroutine(obj):
        return "func"
    return "data"


def _attr_docs(module_name: str, name: str, obj) -> list[str]:
    """Lines of the ``#:`` comment at the definition of a constant."""
    where = _defined_in(module_name, name, obj)
    return list(ModuleAnalyzer.for_module(where).find_attr_docs().get(("", name), []))


def _summary(module_name: str, name: str, obj) -> str:
    """First sentence of the docstring (of the ``#:`` comment for a constant;
    the value of an undocumented short constant)."""
    if inspect.isclass(obj) or inspect.isroutine(obj):
        text = (inspect.getdoc(obj) or "").split("\n\n")[0]
    else:
        text = " ".join(_attr_docs(module_name, name, obj)).strip()
        if not text and len(repr(obj)) <= 60:
            return f"``{obj!r}``"
    text = " ".join(text.split())
    end = text.find(". ")
    return text if end < 0 else text[: end + 1]


def _data_lines(module_name: str, name: str, obj) -> list[str]:
    """``py:data`` entry with the ``#:`` comment of the definition."""
    docs = _attr_docs(module_name, name, obj)
    text = repr(obj)
    lines = [f".. py:data:: {name}", f"   :module: {module_name}"]
    if len(text) <= 60 and "\n" not in text:
        lines.append(f"   :value: {text}")
    lines.append("")
    lines += ["   " + ln if ln else "" for ln in docs]
    if not docs:
        lines.append(f"   ``{type(obj).__name__}``")
    return lines + [""]


class MsdApi(SphinxDirective):
    """``.. msd-api:: module`` (option ``:index:``: links only)."""

    required_arguments = 1
    option_spec = {"index": lambda arg: True}

    def run(self):
        module_name = self.arguments[0]
        mod = importlib.import_module(module_name)
        self.env.note_dependency(mod.__file__)
        lines: list[str] = []
        index = "index" in self.options
        if index:
            lines += [".. list-table::", "   :header-rows: 1", "   :widths: 25 20 55", ""]
            lines += ["   * - Name", "     - Documented in", "     - Summary"]
        for name in mod.__all__:
            if name.startswith("__"):
                continue
            obj = getattr(mod, name)
            home = home_of(name, obj)
            link = f":py:{_role(obj)}:`~{home or module_name}.{name}`"
            if index:
                lines += [f"   * - {link}", f"     - :mod:`{home}`"]
                lines += [f"     - {_summary(home or module_name, name, obj)}"]
                continue
            if home is not None and home != module_name:
                lines += [f"* {link} (from :mod:`{home}`)", ""]
                continue
            if inspect.isclass(obj):
                kind = "autoexception" if issubclass(obj, BaseException) else "autoclass"
                lines += [f".. {kind}:: {module_name}.{name}", "   :members:"]
                if issubclass(obj, enum.Enum):
                    lines.append("   :undoc-members:")
                lines.append("")
            elif inspect.isroutine(obj):
                lines += [f".. autofunction:: {module_name}.{name}", ""]
            else:
                lines += _data_lines(module_name, name, obj)
        lines.append("")
        node = nodes.container()
        nested_parse_with_titles(self.state, StringList(lines, source=module_name), node)
        return node.children


def setup(app):
    app.add_directive("msd-api", MsdApi)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
