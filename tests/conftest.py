"""Shared test fixtures. Real inputs written by others live in tests/data/ (origins and licences in
its README.md), so a clone with nothing beside it passes its tests."""

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
TEST_DATA = REPO / "tests" / "data"


def pytest_configure(config):
    """Stale kernel caches dropped (`printserver.kernels.drop_stale`) once, in the run's first
    process, not in its xdist workers: `make test` does it too, this covers pytest run by hand."""
    if not hasattr(config, "workerinput"):
        from printserver.kernels import drop_stale

        drop_stale()


@pytest.fixture(scope="session")
def test_data() -> Path:
    return TEST_DATA


@pytest.fixture
def c(server):
    """An HTTP client of the module's live `server` fixture (tests/live.py)."""
    with server.client() as client:
        yield client


def pytest_collection_modifyitems(config, items):
    """The tests marked slow go first, dealt in turn to the start of each xdist worker's share.

    pytest-xdist's worksteal scheduler hands each worker a contiguous share of the collection and
    balances the ends by stealing. Left where they are collected, the whole CAM programs (minutes
    each) ran last, one worker still busy with them long after the other had run out of tests."""
    workers = int(getattr(config, "workerinput", {}).get("workercount", 1))
    slow = [it for it in items if it.get_closest_marker("slow") is not None]
    rest = [it for it in items if it.get_closest_marker("slow") is None]
    # The shares as worksteal cuts them: each idle worker in turn gets the pending count divided
    # by the number of workers still to serve.
    shares, left = [], len(items)
    for w in range(workers):
        shares.append(left // (workers - w))
        left -= shares[-1]
    ordered: list = []
    it_rest = iter(rest)
    for w, size in enumerate(shares):
        mine = slow[w::workers]
        ordered += mine + [next(it_rest) for _ in range(max(0, size - len(mine)))]
    ordered += list(it_rest)
    items[:] = ordered
