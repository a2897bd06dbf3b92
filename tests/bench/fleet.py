"""The fleet over a real mosquitto: dispatch latency, and the status one server sustains.

Run: `python tests/bench/fleet.py [--dispatches N] [--run-t SECONDS]` (about a minute).

- Dispatch latency: from publishing a job to `dispatch/<pool>` to its claim arriving on the
  retained `jobs/<key>` topic at the sender, one job after the other (held, so that the
  printers stay free and no motion loads the machine): the broker both ways, the server's
  parse, plan and commit, and its claim. Median and p99.
- Status: one `printserver serve` with 8 printers (the demo cartesian, 8 times), all 8 running a
  job at once: status messages per second over all printers (at most 5 a second each by design,
  so 40 is the ceiling), and the job-topic updates beside them.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))
from fleet_live import Mosquitto, Watcher, site_server  # noqa: E402
from live import line_job  # noqa: E402
from live_server import OPERATOR_TOKEN  # noqa: E402

ROOT = "partprinter/v1"
PRINTERS = 8
POOL = "bench"


def printers(tmp: Path) -> list[Path]:
    text = (REPO / "printserver" / "demo_printers" / "cartesian.toml").read_text()
    out = []
    for i in range(PRINTERS):
        path = tmp / f"c{i}.toml"
        path.write_text(text.replace('name = "cartesian"', f'name = "c{i}"', 1) + f'\n[spool]\npools = ["{POOL}"]\n')
        out.append(path)
    return out


def percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def dispatch_latency(watcher: Watcher, n: int, warmup: int = 3) -> list[float]:
    """The first few are not counted: they import the motion pipeline."""
    out = []
    for _ in range(n + warmup):
        key = f"bench-{uuid.uuid4().hex}"
        topic = f"{ROOT}/jobs/{key}"
        body = {"key": key, "token": OPERATOR_TOKEN, "hold": True, "job": line_job(key)}
        t0 = time.perf_counter()
        watcher.publish(f"{ROOT}/dispatch/{POOL}", body)
        watcher.wait(lambda: any("id" in p for p in watcher.on(topic)), 30.0, f"the claim of {key}")
        out.append(time.perf_counter() - t0)
    return out[warmup:]


def back_and_forth(name: str, run_t: float, feed: float = 100.0) -> dict:
    """Out and back along x inside the cartesian printer's envelope, for longer than `run_t`."""
    job = line_job(name, length_d=200.0, feed=feed)
    laps = int(run_t * feed / 400.0) + 2
    job["moves"] = job["moves"] * laps
    return job


def status_rate(watcher: Watcher, site: str, run_t: float) -> tuple[float, float, int]:
    """(status messages/s, job-topic messages/s, printers busy) while every printer runs a job."""
    keys = []
    for _ in range(PRINTERS):
        key = f"run-{uuid.uuid4().hex}"
        keys.append(key)
        watcher.publish(
            f"{ROOT}/dispatch/{POOL}", {"key": key, "token": OPERATOR_TOKEN, "job": back_and_forth(key, run_t + 5.0)}
        )

    def busy() -> int:
        return sum(
            1
            for i in range(PRINTERS)
            if (watcher.retained.get(f"{ROOT}/{site}/c{i}/status") or {}).get("state") == "processing"
        )

    watcher.wait(lambda: busy() == PRINTERS, 120.0, "all 8 printers to run")
    n0 = len(watcher.messages)
    t0 = time.monotonic()
    time.sleep(run_t)  # the measuring window
    t1 = time.monotonic()
    with watcher.cond:
        window = watcher.messages[n0:]
    status = sum(1 for t, *_ in window if t.startswith(f"{ROOT}/{site}/") and t.endswith("/status"))
    jobs = sum(1 for t, *_ in window if t.startswith(f"{ROOT}/jobs/"))
    for i in range(PRINTERS):
        st = watcher.retained.get(f"{ROOT}/{site}/c{i}/status") or {}
        if st.get("state") != "processing":
            print(f"  c{i} left the window {st.get('state')}: {st.get('state_reason')}")
    return status / (t1 - t0), jobs / (t1 - t0), busy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dispatches", type=int, default=100)
    ap.add_argument("--run-t", type=float, default=10.0, help="s of the status window")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        broker = Mosquitto(tmp).start()
        watcher = Watcher(broker)
        server = site_server(tmp, broker, "bench", printers(tmp))
        try:
            watcher.wait(lambda: watcher.retained.get(f"{ROOT}/bench/online") is True, 30.0, "the server online")
            lat = dispatch_latency(watcher, args.dispatches)
            print(
                f"dispatch latency (publish to claim at the sender, {len(lat)} jobs, 8 printers): "
                f"median {statistics.median(lat) * 1000:.1f} ms, p99 {percentile(lat, 0.99) * 1000:.1f} ms, "
                f"max {max(lat) * 1000:.1f} ms"
            )
            status, jobs, busy = status_rate(watcher, "bench", args.run_t)
            print(
                f"status with {PRINTERS} printers running ({busy} still running at the end of the "
                f"{args.run_t:g} s window): {status:.1f} status messages/s ({status / PRINTERS:.2f} per "
                f"printer, ceiling 5), {jobs:.1f} job-topic messages/s"
            )
            print(
                json.dumps(
                    {
                        "dispatch_median_ms": statistics.median(lat) * 1000,
                        "dispatch_p99_ms": percentile(lat, 0.99) * 1000,
                        "status_per_s": status,
                        "job_topic_per_s": jobs,
                    }
                )
            )
        finally:
            server.stop()
            watcher.close()
            broker.stop()


if __name__ == "__main__":
    main()
