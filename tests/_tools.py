"""Helpers of the tests that need tools outside Python (compilers, CMake, QEMU).

A missing tool skips the test with a message naming the packages to install,
unless the environment variable ``CI`` is set: CI installs them (``.ci/run``),
so there a missing tool fails the test instead.
"""

from __future__ import annotations

import os
import shutil

import pytest


def require(ok: bool, what: str, packages: str):
    """Skip (fail when ``CI`` is set) unless ``ok``."""
    if ok:
        return
    msg = f"{what}; to run this test install {packages} (Debian/Ubuntu package names)"
    if os.environ.get("CI"):
        pytest.fail(f"{msg} -- CI is set, so this test must run, not skip", pytrace=False)
    pytest.skip(msg)


def require_tools(*tools: str, packages: str):
    missing = [t for t in tools if shutil.which(t) is None]
    require(not missing, f"{', '.join(missing)} not found", packages)
