"""The worker's telemetry queues against a server that does not read: the producer never blocks,
progress frames are dropped oldest first, events are never dropped and stay in order."""

from __future__ import annotations

import multiprocessing as mp

from printserver.worker import protocol as P
from printserver.worker.process import Outbox

BIG = tuple(float(i) for i in range(4000))  # ~40 kB per frame: a few fill the pipe


def frame(k: int) -> P.Progress:
    return P.Progress(
        "j", P.RunState.PROCESSING, k / 1000, float(k), 1.0, 1.0, 1.0, 1.0, BIG, (0.0, 0.0, 0.0), float(k)
    )


def test_a_stalled_server_never_blocks_the_producer_and_loses_only_old_progress():
    server, worker = mp.Pipe(duplex=True)
    out = Outbox(worker, progress_limit=8)
    n = 400
    for k in range(n):
        out.progress(frame(k))
        if k % 50 == 0:
            out.put(P.Event("bus", f"event {k}", "j"))
    out.put(P.JobEnded("j", P.JobOutcome.COMPLETED, None, {}))
    # the server has read nothing yet: the sender is stuck in the full pipe, the producer was not
    # (were it waiting for the pipe, this test would hang here)
    assert out.dropped > 0
    got = []
    while True:
        m = server.recv()
        got.append(m)
        if isinstance(m, P.JobEnded):
            break
    out.close()
    events = [m.message for m in got if isinstance(m, P.Event)]
    assert events == [f"event {k}" for k in range(0, n, 50)]
    frames = [int(m.t) for m in got if isinstance(m, P.Progress)]
    assert frames == sorted(frames) and frames[-1] == n - 1
    assert len(frames) + out.dropped == n
    # merged in production order: every event comes after the frames produced before it
    for i, m in enumerate(got):
        if isinstance(m, P.Event):
            k = int(m.message.split()[1])
            assert all(int(f.t) <= k for f in got[:i] if isinstance(f, P.Progress))
