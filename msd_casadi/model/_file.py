"""Model files: any topology, its known values and where the forces act, as JSON.

::

    {"carriages": 2,
     "elements": [{"name": "m1", "kind": "mass", "at": 1},
                  {"name": "m2", "kind": "mass", "at": 2},
                  {"name": "c1", "kind": "damper", "between": [1, 0]},
                  {"name": "k1", "kind": "spring", "between": [1, 0]},
                  {"name": "k2", "kind": "spring", "between": [1, 2]},
                  {"name": "q1", "kind": "cubic_spring", "between": [1, 2]},
                  {"name": "fc1", "kind": "coulomb", "between": [2, 0]},
                  {"name": "fo1", "kind": "offset", "at": 2}],
     "forces": [1],
     "known": {"m1": 1.0}}

Carriages are numbered from 1, 0 is the ground.  Every carriage has one
``mass``; the other kinds are those of :class:`~msd_casadi.model.Element`
(``offset`` takes ``at``, the rest ``between``).  ``forces`` lists the
carriages with a measured force, in the order of the record's ``u``
columns (default: one on every carriage).  ``known`` gives the values of
elements that are not to be identified (or an element's own ``"value"``).
A name must start with its kind's prefix (``m``, ``c``, ``k``, ``q``,
``fc``, ``fo``); without one the element is numbered by kind.
"""

from __future__ import annotations

import json
import os

from ..errors import InputError, is_number
from ._elements import ELEMENT_KINDS, GROUND, Element
from ._kinds import KIND_OF_ELEMENT
from ._model import Model
from ._topology import Topology

__all__ = ["load_model", "model_from_dict"]

_TOP_KEYS = {"carriages", "elements", "forces", "known", "description"}
_ELEMENT_KEYS = {"name", "kind", "at", "between", "value"}


def load_model(source) -> Model:
    """Build a model from a model file (JSON) or its dictionary.

    Parameters
    ----------
    source : str, os.PathLike or dict
        Path of a JSON model file, or the dictionary it holds (see the
        module's description of the format).

    Returns
    -------
    Model
        The model; its ``kind`` is ``"file"``.

    Raises
    ------
    InputError
        A file that cannot be read or is not JSON, an unknown key or kind, a
        carriage that does not exist or has no mass (or two), a name used
        twice, a known value for a name no element has, or a value that is
        not a finite number.  The message names the element.

    Examples
    --------
    >>> from msd_casadi.model import load_model
    >>> model = load_model({
    ...     "carriages": 1,
    ...     "elements": [
    ...         {"name": "m1", "kind": "mass", "at": 1},
    ...         {"name": "c1", "kind": "damper", "between": [1, 0]},
    ...         {"name": "fc1", "kind": "coulomb", "between": [1, 0]},
    ...         {"name": "fo1", "kind": "offset", "at": 1},
    ...     ],
    ... })
    >>> model.names, model.signal_kinds
    (['m1', 'c1', 'fc1', 'fo1'], (('coulomb', 0, -1), ('offset', 0, -1)))
    """
    if isinstance(source, dict):
        return model_from_dict(source, "the model")
    path = os.fspath(source)
    try:
        with open(path, encoding="utf-8-sig") as fh:
            doc = json.load(fh)
    except OSError as exc:
        raise InputError(f"cannot read the model file {path}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise InputError(
            f"{path}: not JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})"
        ) from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: a model file holds one JSON object, got {type(doc).__name__}")
    return model_from_dict(doc, path)


def model_from_dict(doc: dict, where: str = "the model") -> Model:
    """The model a model file's dictionary describes (see :func:`load_model`).

    Parameters
    ----------
    doc : dict
        The parsed JSON object.
    where : str
        How error messages name the source (the file's path).

    Returns
    -------
    Model
        The model; its ``kind`` is ``"file"``.
    """
    _known_keys(doc, _TOP_KEYS, where, "the keys are")
    n = doc.get("carriages")
    if not (is_number(n) and not isinstance(n, bool) and int(n) == n and n >= 1):
        raise InputError(f"{where}: 'carriages' must be an integer >= 1, got {n!r}")
    n = int(n)
    items = doc.get("elements")
    if not isinstance(items, list) or not items:
        raise InputError(f"{where}: 'elements' must be a non-empty list of element objects")
    known = doc.get("known", {})
    if not isinstance(known, dict):
        raise InputError(f"{where}: 'known' must be an object {{name: value}}")

    masses: list = [None] * n
    mass_names: list = [None] * n
    elements = []
    names_seen: dict = {}
    for idx, item in enumerate(items):
        kind, label, name, value, ends = _element(item, idx, where, n, known, names_seen)
        if kind == "mass":
            i = ends
            if mass_names[i] is not None or masses[i] is not None:
                raise InputError(f"{label}: carriage {i + 1} has a mass already")
            mass_names[i] = name or f"m{i + 1}"
            if not mass_names[i].startswith(KIND_OF_ELEMENT["mass"]):
                raise InputError(f"{label}: the name of a mass must start with 'm' (e.g. m1)")
            masses[i] = None if value is None else float(value)
            if value is not None and not value > 0:
                raise InputError(f"{label}: a mass must be > 0 kg, got {value!r}")
            continue
        a, b = (ends, GROUND) if kind == "offset" else ends
        try:
            elements.append(Element(kind, a, b, value=value, name=name))
        except InputError as exc:
            raise InputError(f"{label}: {exc}") from None
    missing = [i + 1 for i in range(n) if mass_names[i] is None]
    if missing:
        raise InputError(
            f"{where}: carriage(s) {', '.join(map(str, missing))} have no mass: add "
            f'{{"kind": "mass", "at": {missing[0]}}} (with a "name" and, if known, a "value")'
        )
    stray = sorted(set(known) - set(names_seen))
    if stray:
        raise InputError(f"{where}: 'known' names {', '.join(stray)}, which no element has")
    forces = doc.get("forces", list(range(1, n + 1)))
    if not isinstance(forces, list):
        raise InputError(f"{where}: 'forces' must be a list of carriages (1..{n})")
    inputs = [
        _carriage(f"{where}: forces[{j}]", f, n, ground_ok=False) for j, f in enumerate(forces)
    ]
    model = Topology(n, masses=masses, elements=elements, inputs=inputs, mass_names=mass_names)
    try:
        built = model.build()
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None
    built.kind = "file"
    return built


def _known_keys(obj, allowed, label, listing):
    """InputError naming the keys of ``obj`` that are not ``allowed``."""
    unknown = sorted(set(obj) - allowed)
    if unknown:
        raise InputError(
            f"{label}: unknown key(s) {', '.join(unknown)}; {listing} {', '.join(sorted(allowed))}"
        )


def _carriage(label, v, n, ground_ok):
    """0-based carriage of a file's 1-based number (0: the ground, GROUND)."""
    lo = 0 if ground_ok else 1
    if not (is_number(v) and not isinstance(v, bool) and int(v) == v and lo <= v <= n):
        valid = f"1..{n}" + (" or 0 for the ground" if ground_ok else "")
        raise InputError(f"{label}: carriage {v!r} does not exist (valid: {valid})")
    return int(v) - 1 if v else GROUND


def _element(item, idx, where, n, known, names_seen):
    """One entry of ``elements``, checked: ``(kind, label, name, value, ends)``
    with ``ends`` the carriage of a mass or an offset, else the pair."""
    label = f"{where}: elements[{idx}]"
    if not isinstance(item, dict):
        raise InputError(f"{label} is not an object")
    if "name" in item:
        label += f" ({item['name']})"
    _known_keys(item, _ELEMENT_KEYS, label, "an element has")
    kind = item.get("kind")
    if kind not in ("mass", *ELEMENT_KINDS):
        raise InputError(f"{label}: kind {kind!r} is not one of mass, {', '.join(ELEMENT_KINDS)}")
    name = item.get("name")
    if name is not None:
        if not isinstance(name, str) or not name:
            raise InputError(f"{label}: 'name' must be a non-empty string")
        if name in names_seen:
            raise InputError(f"{label}: the name {name!r} is used twice")
        names_seen[name] = idx
    value = item.get("value")
    if name is not None and name in known:
        if value is not None:
            raise InputError(f"{label}: a value both in the element and in 'known'")
        value = known[name]
    if value is not None and not (is_number(value) and not isinstance(value, bool)):
        raise InputError(f"{label}: the value {value!r} is not a finite number")
    if kind in ("mass", "offset"):
        if "at" not in item or "between" in item:
            raise InputError(f"{label}: a {kind} takes 'at': the carriage it acts on")
        return kind, label, name, value, _carriage(label, item["at"], n, ground_ok=False)
    ends = item.get("between")
    if "at" in item or not (isinstance(ends, list) and len(ends) == 2):
        raise InputError(f"{label}: a {kind} takes 'between': [carriage, carriage or 0 for ground]")
    a, b = (_carriage(label, e, n, ground_ok=True) for e in ends)
    if a == b:
        raise InputError(f"{label}: both ends on {'the ground' if a < 0 else a + 1}")
    return kind, label, name, value, (a, b)
