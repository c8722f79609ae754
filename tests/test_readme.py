"""The README's snippets run, and print what the README shows.

Python blocks run in order in one namespace (later ones use names of
earlier ones, as a reader would type them); a block followed by the word
"prints" and a plain block must print exactly that block.  Shell blocks made
of ``msd-casadi`` commands run in a temporary folder and must succeed.
"""

from __future__ import annotations

import contextlib
import io
import re
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```$", re.M | re.S)


def blocks():
    """``(language, code, line, expected output or None)`` of every fenced block."""
    text = README.read_text(encoding="utf-8")
    found = list(FENCE.finditer(text))
    out = []
    for i, m in enumerate(found):
        expected = None
        if i + 1 < len(found):
            nxt = found[i + 1]
            if text[m.end() : nxt.start()].strip() == "prints" and nxt.group(1) == "":
                expected = nxt.group(2)
        out.append((m.group(1), m.group(2), text.count("\n", 0, m.start()) + 1, expected))
    return out


def test_readme_has_snippets_with_outputs():
    python = [b for b in blocks() if b[0] == "python"]
    assert len(python) >= 3 and sum(b[3] is not None for b in python) >= 2


def test_readme_python_snippets_print_what_readme_shows(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__readme__"}
    for lang, code, line, expected in blocks():
        if lang != "python":
            continue
        printed = io.StringIO()
        with contextlib.redirect_stdout(printed):
            exec(compile(code, f"README.md:{line}", "exec"), namespace)
        if expected is not None:
            assert printed.getvalue() == expected, (
                f"README.md line {line}: the snippet prints\n{printed.getvalue()}"
                f"but the README shows\n{expected}"
            )


def test_readme_command_lines_run(tmp_path):
    exe = Path(sys.executable).with_name("msd-casadi")
    ran = 0
    for lang, code, line, _ in blocks():
        commands = [c for c in code.splitlines() if c.strip()]
        if lang != "sh" or not all(c.startswith("msd-casadi ") for c in commands):
            continue
        for command in commands:
            argv = [str(exe)] + shlex.split(command)[1:]
            proc = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=300)
            assert proc.returncode == 0, f"README.md line {line}: {command}\n{proc.stderr}"
            ran += 1
    assert ran >= 2
