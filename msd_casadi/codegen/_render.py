"""The renderer of the C templates in ``templates/`` (package data).

A template is C text with three kinds of marks, nothing else is special:

``@name@``
    Replaced by ``values[name]`` (a string or an integer), anywhere in a
    line.  A line that holds nothing but ``@name@`` takes the value as whole
    lines: an empty value removes the line, any other value ends with a
    newline.
``@if name`` / ``@if not name`` / ``@else`` / ``@end``
    On lines of their own: the lines between are kept when
    ``flags[name]`` is true (false for ``not``).  Blocks nest.
``@#``
    At the start of a line: a comment of the template, not written.

An unknown name, an unbalanced block or an ``@`` left after substitution is
an error: a typo in a template cannot silently produce different C.
"""

from __future__ import annotations

import re
from functools import cache
from importlib import resources

__all__ = ["render", "render_text", "template"]

_NAME = re.compile(r"@([A-Za-z_]\w*)@")
_DIRECTIVE = re.compile(r"@(if|else|end)\b\s*(not\s+)?(\w*)\s*$")


@cache
def template(name: str) -> str:
    """Text of ``templates/<name>`` (package data)."""
    return resources.files(__package__).joinpath("templates", name).read_text(encoding="utf-8")


def render(name: str, values: dict | None = None, flags: dict | None = None) -> str:
    """Render the template ``name`` with ``values`` (placeholders) and ``flags``
    (optional blocks)."""
    return render_text(template(name), values, flags, f"templates/{name}")


def render_text(text: str, values: dict | None = None, flags: dict | None = None, source="") -> str:
    """Render template ``text`` (``source`` names it in error messages)."""
    values, flags = values or {}, flags or {}
    out, keep = [], [True]  # keep: one entry per open block, and the file itself
    for number, line in enumerate(text.splitlines(keepends=True), 1):
        where = f"{source}:{number}"
        if line.startswith("@#"):
            continue
        m = _DIRECTIVE.fullmatch(line.rstrip("\n"))
        if m:
            _directive(m, keep, flags, where)
            continue
        if not all(keep):
            continue
        whole = _NAME.fullmatch(line.rstrip("\n"))
        if whole:
            text = str(_value(values, whole.group(1), where))
            out.append(text if not text or text.endswith("\n") else text + "\n")
            continue
        text = _NAME.sub(lambda mm, w=where: str(_value(values, mm.group(1), w)), line)
        if "@" in _NAME.sub("", line):
            raise ValueError(f"{where}: stray '@' in {line!r}")
        out.append(text)
    if len(keep) != 1:
        raise ValueError(f"{source}: {len(keep) - 1} @if block(s) not closed")
    return "".join(out)


def _value(values: dict, key: str, where: str):
    if key not in values:
        raise KeyError(f"{where}: no value for @{key}@")
    return values[key]


def _directive(m: re.Match, keep: list, flags: dict, where: str) -> None:
    word, negate, key = m.group(1), bool(m.group(2)), m.group(3)
    if word == "if":
        if key not in flags:
            raise KeyError(f"{where}: no flag {key!r}")
        keep.append(bool(flags[key]) != negate)
    elif len(keep) == 1 or key or negate:
        raise ValueError(f"{where}: @{word} {key} without an open @if (or with a name)")
    elif word == "else":
        keep[-1] = not keep[-1]
    else:
        keep.pop()
