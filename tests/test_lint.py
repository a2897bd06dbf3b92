"""Lint and types, as configured in pyproject.toml: `ruff check` (lint), `ruff format --check` (the
formatter's layout) and `mypy` on the motion core ([tool.mypy] files). Each says what it found."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO


def _run(tool: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(Path(sys.executable).with_name(tool)), *args], cwd=REPO, capture_output=True, text=True, timeout=300
    )


@pytest.mark.parametrize("args", [("check", "."), ("format", "--check", ".")], ids=["check", "format"])
def test_ruff_is_clean(args):
    r = _run("ruff", *args)
    assert r.returncode == 0, r.stdout + r.stderr


def test_mypy_is_clean_on_the_motion_core():
    r = _run("mypy")
    assert r.returncode == 0 and "Success" in r.stdout, r.stdout + r.stderr
