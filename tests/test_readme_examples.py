"""The examples in README.md are the documented formats: each one must be accepted as written."""

import re

from printserver.config import parse_printer
from printserver.drivers.registry import make_driver
from printserver.jobdoc import parse_job
from printserver.motion.path import build_path

from conftest import REPO

_BLOCK = re.compile(r"<!-- example: (\w[\w-]*) -->\s*```\w*\n(.*?)```", re.S)


def examples(kind):
    text = (REPO / "README.md").read_text()
    found = [body for k, body in _BLOCK.findall(text) if k == kind]
    assert found, f"README.md has no example of kind {kind!r}"
    return found


def test_printer_examples_parse():
    for body in examples("printer"):
        cfg = parse_printer(body, source="README printer example")
        assert cfg.name == "two-link" and len(cfg.joints) == 2


def test_job_examples_parse_and_build_on_the_printer_example():
    printer = parse_printer(examples("printer")[0])
    driver = make_driver(printer)
    for body in examples("job"):
        job = parse_job(body)
        start = driver.forward(job.start.joints if job.start else printer.printer.home)
        path = build_path(job, start, printer.cartesian, planar=driver.planar)
        assert path.length_d > 0
        assert [d for _, d in path.dwells] == [0.5]


def _shape(value):
    """The keys of a JSON value, recursively (lists by their first element)."""
    if isinstance(value, dict):
        return {k: _shape(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_shape(value[0])] if value else []
    return None


def test_the_documented_report_has_the_shape_of_a_real_dry_run():
    import json

    from printserver.simulate import dry_run

    printer = parse_printer(examples("printer")[0])
    job = parse_job(examples("job")[0])
    report = dry_run(printer, job)
    documented = json.loads(examples("report")[0])
    assert _shape(report) == _shape(documented)
    assert report["completed"] is True and report["violations"] == {"position": 0, "velocity": 0, "acceleration": 0}
