"""Issue 14, item 8: live clients cost the server a bounded amount.

A real uvicorn server on 127.0.0.1 (tests/live.py) and real websocket clients. Beyond the
configured number of clients a new one is closed at once with 1013 (try again later), and a place
freed is taken again; many clients connecting and leaving leave no memory behind.
"""

from __future__ import annotations

import asyncio
import json
import time

import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from printserver.api.serve import max_ws_from_env

from live import LiveServer

LIMIT = 3
ROUNDS, PER_ROUND = 10, 500
GROWTH_BOUND = 20 * 1024 * 1024  # bytes, after the first round (the bound)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with LiveServer(
        tmp_path_factory.mktemp("wslimit"), ("cartesian",), workers=False, settings={"max_ws_clients": LIMIT}
    ) as s:
        yield s


async def _snapshot(ws) -> dict:
    return json.loads(await asyncio.wait_for(ws.recv(), 20.0))


def test_clients_beyond_the_limit_are_told_to_try_later(server):
    async def go():
        first = [await connect(server.ws_url) for _ in range(LIMIT)]
        for ws in first:
            assert (await _snapshot(ws))["type"] == "snapshot"
        extra = await connect(server.ws_url)
        with pytest.raises(ConnectionClosed):
            await asyncio.wait_for(extra.recv(), 20.0)
        assert extra.close_code == 1013 and "try again later" in extra.close_reason
        await first[0].close()
        await asyncio.sleep(0.2)
        again = await connect(server.ws_url)
        assert (await _snapshot(again))["type"] == "snapshot"
        for ws in [*first[1:], again]:
            await ws.close()

    asyncio.run(go())


def _rss() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS")


def test_connect_and_close_cycles_leave_no_memory_behind(server):
    # The server runs in this process (tests/live.py): its memory is this process's.
    async def round_trip():
        for _ in range(PER_ROUND):
            async with connect(server.ws_url) as ws:
                await _snapshot(ws)

    after = []
    for _ in range(ROUNDS):
        asyncio.run(round_trip())
        after.append(_rss())
    growth = max(after) - after[0]
    print(
        f"\nRSS after each round of {PER_ROUND} connect-and-close cycles (MB): {[round(x / 2**20, 1) for x in after]}"
    )
    assert growth < GROWTH_BOUND, after
    # The server's handler of the last client ends a moment after that client's close returns.
    deadline = time.monotonic() + 5.0
    while (server.hub.connections or server.hub.clients) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert server.hub.connections == 0 and not server.hub.clients


def test_the_limit_comes_from_the_environment():
    assert max_ws_from_env({}) == 200
    assert max_ws_from_env({"PRINTSERVER_MAX_WS_CLIENTS": "5"}) == 5
    for bad in ("0", "-1", "many", "2.5"):
        with pytest.raises(ValueError, match="PRINTSERVER_MAX_WS_CLIENTS"):
            max_ws_from_env({"PRINTSERVER_MAX_WS_CLIENTS": bad})
