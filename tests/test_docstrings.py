"""numpydoc structure of the public API's docstrings.

Every class and function exported (``__all__``) by ``msd_casadi``, its
subpackages and its public top-level modules, and every public method and
property of those classes, is checked with ``numpydoc.validate`` for a small
set of rules (:data:`CHECKS`): a docstring with a one-line summary ending in a
period, a Parameters section that documents exactly the real parameters,
each with a description, and a Returns section when something is returned.
numpydoc's own warnings (an unknown section, a wrong underline) fail too.
"""

from __future__ import annotations

import enum
import importlib
import inspect
import warnings

import pytest
from numpydoc.validate import validate

MODULES = [
    "msd_casadi",
    "msd_casadi.model",
    "msd_casadi.plant",
    "msd_casadi.identification",
    "msd_casadi.control",
    "msd_casadi.analysis",
    "msd_casadi.monitoring",
    "msd_casadi.codegen",
    "msd_casadi.io",
    "msd_casadi.plots",
    "msd_casadi.status",
    "msd_casadi.errors",
    "msd_casadi.toolchain",
]

CHECKS = {
    "GL08": "no docstring",
    "SS01": "no summary",
    "SS03": "summary does not end with a period",
    "SS06": "summary longer than one line",
    "PR01": "parameter not documented",
    "PR02": "documented parameter that does not exist",
    "PR07": "parameter without a description",
    "RT01": "no Returns section",
}
#: Parameter checks make no sense for an enum's constructor.
ENUM_SKIP = {"PR01", "PR02"}


def _public_api():
    seen: dict[int, str] = {}
    for mod_name in MODULES:
        mod = importlib.import_module(mod_name)
        for name in mod.__all__:
            obj = getattr(mod, name)
            if not (inspect.isclass(obj) or inspect.isfunction(obj)) or id(obj) in seen:
                continue
            path = f"{obj.__module__}.{obj.__qualname__}"
            seen[id(obj)] = path
            yield path, obj
            if inspect.isclass(obj):
                for attr, value in vars(obj).items():
                    if attr.startswith("_"):
                        continue
                    if inspect.isfunction(value) or isinstance(
                        value, (property, classmethod, staticmethod)
                    ):
                        yield f"{path}.{attr}", value


API = dict(_public_api())


def test_public_api_found():
    assert "msd_casadi.model._topology.chain" in API
    assert "msd_casadi.model._model.Model.state_space" in API
    assert len(API) > 100


@pytest.mark.parametrize("path", sorted(API))
def test_numpydoc_sections(path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = validate(path)
    owner = API[path]
    skip = ENUM_SKIP if inspect.isclass(owner) and issubclass(owner, enum.Enum) else set()
    errors = [
        f"{code} ({CHECKS[code]}): {msg}"
        for code, msg in result["errors"]
        if code in CHECKS and code not in skip
    ]
    errors += [f"numpydoc: {w.message}" for w in caught if "numpydoc" in w.filename]
    assert not errors, f"{path} ({result['file']}:{result['file_line']}):\n" + "\n".join(errors)
