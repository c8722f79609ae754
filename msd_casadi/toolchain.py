"""The system C compiler, for the just-in-time batch path and the C builds."""

from __future__ import annotations

import functools
import os
import shutil

__all__ = ["c_compiler"]


@functools.cache
def _which(name: str) -> str | None:
    return shutil.which(name)


def c_compiler() -> str | None:
    """Path of the host C compiler.

    Returns
    -------
    str or None
        ``$CC`` if set and found, else the first of ``cc``, ``gcc``,
        ``clang`` on the PATH; None if there is none.
    """
    for cc in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if cc and _which(cc):
            return _which(cc)
    return None
