"""The fleet's wire: the broker URL, topic names and the payloads servers accept (issue 17).

Payloads are JSON (UTF-8). What a server accepts is checked here with pydantic, unknown fields
refused, so that a refusal names the field. What it publishes is the HTTP resources (the printer
and job resources of the contract) plus `site` (and `key`, `pools`), built in `node`.
"""

from __future__ import annotations

import os
import re
import socket
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Literal
from urllib.parse import unquote, urlsplit

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, ValidationError, model_validator

from printserver.config import NAME_PATTERN

ROOT = "partprinter/v1"
SHARE_GROUP = "partprinter"  # every server of every site is in the one group of a pool
DEFAULT_PORTS = {"mqtt": 1883, "mqtts": 8883}
RESERVED_LEVELS = ("jobs", "dispatch", "replies")  # under ROOT beside the sites
KEY_PATTERN = r"^[A-Za-z0-9_.:-]{1,128}$"  # one topic level: no / + # and no leading $


class FleetError(ValueError):
    """A broker URL or site name that cannot be used; the message says which and why."""


@dataclass(frozen=True, slots=True)
class FleetSettings:
    host: str
    port: int
    tls: bool
    site: str
    username: str | None = None
    password: str | None = None
    ca_file: str | None = None  # PEM of the CAs that sign the broker's certificate (mqtts)

    @classmethod
    def from_cli(cls, url: str, site: str | None, environ: Mapping[str, str] = os.environ) -> FleetSettings:
        """`--mqtt URL --site NAME`; credentials from PRINTSERVER_MQTT_USER / _PASSWORD, or the URL;
        for mqtts, the broker's CA from PRINTSERVER_MQTT_CA (default: the system's)."""
        parts = urlsplit(url)
        if parts.scheme not in DEFAULT_PORTS or not parts.hostname:
            raise FleetError(f"--mqtt {url}: give mqtt://HOST[:PORT] or mqtts://HOST[:PORT] (TLS)")
        try:
            port = parts.port or DEFAULT_PORTS[parts.scheme]
        except ValueError:
            raise FleetError(f"--mqtt {url}: the port is not a number from 1 to 65535") from None
        if parts.path not in ("", "/"):
            raise FleetError(f"--mqtt {url}: a broker URL has no path")
        site = site or re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())
        if not re.match(NAME_PATTERN, site) or len(site) > 64:
            raise FleetError(f"--site {site!r}: letters, digits, '_', '.', '-' only (one topic level), at most 64")
        if site in RESERVED_LEVELS:
            raise FleetError(f"--site {site}: {' and '.join(RESERVED_LEVELS)} are topics of the fleet, not sites")
        user = environ.get("PRINTSERVER_MQTT_USER") or (unquote(parts.username) if parts.username else None)
        password = environ.get("PRINTSERVER_MQTT_PASSWORD") or (unquote(parts.password) if parts.password else None)
        ca_file = environ.get("PRINTSERVER_MQTT_CA") or None
        if ca_file is not None and not os.path.isfile(ca_file):
            raise FleetError(f"PRINTSERVER_MQTT_CA={ca_file}: no such file")
        return cls(
            host=parts.hostname,
            port=port,
            tls=parts.scheme == "mqtts",
            site=site,
            username=user,
            password=password,
            ca_file=ca_file,
        )

    @property
    def client_id(self) -> str:
        # One session per site: a second server started with the same --site takes the first's
        # connection over, as MQTT does, rather than both answering for one name.
        return f"partprinter-{self.site}"


# --- topics ------------------------------------------------------------------------------------


def online_topic(site: str) -> str:
    return f"{ROOT}/{site}/online"


def printer_topic(site: str, printer: str, leaf: Literal["status", "job", "events", "cmd"]) -> str:
    return f"{ROOT}/{site}/{printer}/{leaf}"


def dispatch_topic(pool: str) -> str:
    return f"{ROOT}/dispatch/{pool}"


def shared_dispatch_topic(pool: str) -> str:
    return f"$share/{SHARE_GROUP}/{dispatch_topic(pool)}"


def job_topic(key: str) -> str:
    return f"{ROOT}/jobs/{key}"


JOBS_FILTER = f"{ROOT}/jobs/+"
CMD_FILTER = f"{ROOT}/{{site}}/+/cmd"
STATUS_FILTER = f"{ROOT}/+/+/status"
ONLINE_FILTER = f"{ROOT}/+/online"


def usable_key(key: Any) -> bool:
    return isinstance(key, str) and re.match(KEY_PATTERN, key) is not None


def key_of_job_topic(topic: str) -> str | None:
    head, _, key = topic.rpartition("/")
    return key if head == f"{ROOT}/jobs" and key else None


# --- what a server accepts ---------------------------------------------------------------------


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


Key = Annotated[str, Field(pattern=KEY_PATTERN, description="client-chosen; the same key is queued once")]


class Dispatch(_Message):
    """`dispatch/<pool>`: a job document (`job`) or a G-code program (`gcode` with `name`)."""

    key: Key
    job: dict[str, Any] | None = None
    gcode: str | None = Field(None, max_length=64 * 1024 * 1024)
    name: str | None = Field(None, min_length=1, max_length=200)
    token: str | None = Field(None, description="an operator's token, when the server has tokens")
    priority: StrictInt | None = Field(None, ge=1, le=100)
    hold: StrictBool | None = None

    @model_validator(mode="after")
    def _one_document(self) -> Dispatch:
        if (self.job is None) == (self.gcode is None):
            raise ValueError("give either job (a job document) or gcode (a program, with name)")
        if self.gcode is not None and self.name is None:
            raise ValueError("a gcode program needs a name")
        if self.job is not None and self.name is not None:
            raise ValueError("name goes with gcode; a job document carries its own name")
        return self


COMMANDS = ("pause", "resume", "cancel", "override", "estop", "pause-printer", "resume-printer")


class Command(_Message):
    """`<site>/<printer>/cmd`. pause, resume and cancel act on `job`, by default the printer's
    job on the machine; pause-printer and resume-printer are the printer's own (IPP's)."""

    command: Literal["pause", "resume", "cancel", "override", "estop", "pause-printer", "resume-printer"]
    token: str | None = None
    job: StrictInt | None = Field(None, ge=1)
    feed: float | None = Field(None, ge=0.0, le=2.0)

    @model_validator(mode="after")
    def _feed(self) -> Command:
        if (self.command == "override") != (self.feed is not None):
            raise ValueError("override takes feed (0 to 2), and only override does")
        return self


def problem(e: ValidationError) -> str:
    """Every problem of a payload, each named by its field."""
    return "; ".join(
        f"{'.'.join(str(x) for x in err['loc']) or '(payload)'}: {err['msg']}" for err in e.errors(include_url=False)
    )
