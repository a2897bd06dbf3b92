"""The import contract of pyproject.toml ([tool.importlinter]): the layers of the server point
down, the client package and the server import nothing of each other, and the G-code converter
imports neither. An import that points up fails here, with import-linter's account of the chain."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from conftest import REPO


def _lint(*args: str, cwd: Path = REPO, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(Path(sys.executable).with_name("lint-imports")), "--no-cache", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_every_import_contract_is_kept():
    r = _lint()
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout


def test_an_import_that_points_up_breaks_the_contract(tmp_path):
    """The contract is no formality: the same layers, with a module of the motion core that imports
    the spooler, are broken."""
    pkg = tmp_path / "layered"
    for name, text in {
        "__init__.py": "",
        "spooler.py": "import layered.motion\n",
        "motion.py": "import layered.spooler\n",
    }.items():
        pkg.mkdir(exist_ok=True)
        (pkg / name).write_text(text)
    config = tmp_path / "contract.toml"
    config.write_text(
        '[tool.importlinter]\nroot_packages = ["layered"]\n\n'
        '[[tool.importlinter.contracts]]\nname = "layers"\ntype = "layers"\n'
        'containers = ["layered"]\nlayers = ["spooler", "motion"]\n'
    )
    r = _lint("--config", str(config), cwd=tmp_path, env={"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 1 and "layered.motion -> layered.spooler" in r.stdout, r.stdout + r.stderr
