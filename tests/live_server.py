"""A real `printserver serve` subprocess on 127.0.0.1 for the client tests: a free port, its own
spool folder, the demo cartesian and two-link printers (a worker process each), two tokens."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import httpx

from live import free_port

REPO = Path(__file__).resolve().parent.parent
PRINTERS = ("cartesian", "two-link")
OPERATOR_TOKEN = "op-secret-1"
VIEWER_TOKEN = "view-secret-2"
START_TIMEOUT_T = 60.0


class LiveServer:
    def __init__(
        self,
        data: Path,
        *,
        printer_files: list[Path] | None = None,
        extra_args: tuple[str, ...] = (),
        extra_env: dict[str, str] | None = None,
    ) -> None:
        """`printer_files`: printer TOMLs (default: the demo PRINTERS); `extra_args` go to serve."""
        printer_files = printer_files or [REPO / "printserver" / "demo_printers" / f"{name}.toml" for name in PRINTERS]
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = data / "server.log"
        env = {
            **os.environ,
            "PYTHONPATH": str(REPO),
            "PRINTSERVER_TOKENS": f"operator:{OPERATOR_TOKEN},viewer:{VIEWER_TOKEN}",
            **(extra_env or {}),
        }
        env.pop("PRINTSERVER_TOKENS_FILE", None)
        with open(self.log, "wb") as log:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "printserver.cli",
                    "serve",
                    *(a for f in printer_files for a in ("--printer", str(f))),
                    "--host",
                    "127.0.0.1",
                    "--port",
                    str(self.port),
                    "--data",
                    str(data / "spool"),
                    *extra_args,
                ],
                cwd=data,
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        self._wait_ready()

    def _wait_ready(self) -> None:
        end = time.monotonic() + START_TIMEOUT_T
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"printserver serve exited with {self.proc.returncode}:\n{self.log.read_text()}")
            try:
                printers = httpx.get(f"{self.url}/printers", timeout=2.0).json()
                if all(p.get("worker", {}).get("running", True) for p in printers):
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"printserver serve did not answer in {START_TIMEOUT_T} s:\n{self.log.read_text()}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
