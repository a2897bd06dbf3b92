"""The Docker files, without a Docker engine (none runs here): the Dockerfile installs the project
the way pyproject.toml defines it, from exactly the files it copies, and compose.yaml keeps the
spool on a volume with a health check against the server."""

from __future__ import annotations

import re
import shlex
import tomllib
from pathlib import Path

import yaml
from setuptools import find_packages

REPO = Path(__file__).resolve().parent.parent
DOCKER = REPO / "docker"
SPOOL = "/var/spool/partprinter"


def instructions() -> list[tuple[str, str]]:
    text = re.sub(r"\\\n", " ", (DOCKER / "Dockerfile").read_text())
    return [
        (line.split(None, 1)[0].upper(), line.split(None, 1)[1] if " " in line.strip() else "")
        for line in (x.strip() for x in text.splitlines())
        if line and not line.startswith("#")
    ]


def pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def copied() -> list[str]:
    return [src for op, arg in instructions() if op == "COPY" for src in shlex.split(arg)[:-1]]


def pip_installs() -> list[list[str]]:
    runs = " && ".join(arg for op, arg in instructions() if op == "RUN")
    return [shlex.split(cmd) for cmd in runs.split("&&") if shlex.split(cmd)[:2] == ["pip", "install"]]


def test_dockerfile_base_user_volume_healthcheck_and_command():
    ins = instructions()
    ops = [op for op, _ in ins]
    assert ins[0] == ("FROM", "python:3.11-slim")
    user = [arg for op, arg in ins if op == "USER"]
    assert user and user[-1] not in ("root", "0")
    assert ops.index("USER") > max(i for i, op in enumerate(ops) if op == "RUN")  # installed as root, run as not
    assert any(op == "VOLUME" and SPOOL in arg for op, arg in ins)
    health = [arg for op, arg in ins if op == "HEALTHCHECK"]
    assert len(health) == 1 and "/printers" in health[0] and "httpx" in health[0]
    cmd = [arg for op, arg in ins if op == "CMD"][-1]
    assert "printserver" in cmd and '"serve"' in cmd and SPOOL in cmd and '"8600"' in cmd


def test_dockerfile_installs_the_project_from_pyproject_with_extras_that_exist():
    installs = pip_installs()
    assert len(installs) == 1, installs
    targets = [a for a in installs[0][2:] if not a.startswith("-")]
    extras = set(pyproject()["project"].get("optional-dependencies", {}))
    for t in targets:
        m = re.fullmatch(r"\.(?:\[([\w,-]+)\])?", t)
        assert m, f"the Dockerfile installs {t!r}, not the project"
        assert set(filter(None, (m.group(1) or "").split(","))) <= extras


def test_the_copied_files_hold_every_package_module_and_data_file_of_pyproject():
    """What setuptools finds with pyproject's patterns, the console scripts' modules and the
    package data all lie inside what the Dockerfile copies."""
    project = pyproject()
    src = copied()
    assert "pyproject.toml" in src and project["project"]["readme"] in src

    def inside(path: Path) -> bool:
        rel = path.relative_to(REPO).as_posix()
        return any(rel == s or rel.startswith(s.rstrip("/") + "/") for s in src)

    packages = find_packages(str(REPO), include=project["tool"]["setuptools"]["packages"]["find"]["include"])
    assert {"printserver", "printserver.drivers", "clients", "gcode"} <= set(packages)
    for pkg in packages:
        assert inside(REPO / pkg.replace(".", "/")), f"package {pkg} is not copied into the image"
    for target in project["project"]["scripts"].values():
        module = REPO / (target.split(":")[0].replace(".", "/") + ".py")
        assert module.is_file() and inside(module), target
    for pkg, globs in project["tool"]["setuptools"]["package-data"].items():
        for g in globs:
            for f in (REPO / pkg).glob(g):
                assert inside(f), f


def test_compose_builds_the_dockerfile_with_the_spool_volume_and_a_healthcheck():
    doc = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    svc = doc["services"]["printserver"]
    assert (DOCKER / svc["build"]["context"] / svc["build"]["dockerfile"]).resolve() == (
        DOCKER / "Dockerfile"
    ).resolve()
    volume, _, target = svc["volumes"][0].partition(":")
    assert target == SPOOL and volume in doc["volumes"]
    test = svc["healthcheck"]["test"]
    assert test[0] == "CMD" and "/printers" in " ".join(test)
    assert "PRINTSERVER_TOKENS" in svc["environment"]
    assert any(str(p).endswith(":8600") for p in svc["ports"])
