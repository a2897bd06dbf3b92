"""The browser monitor: `/` and its static files (printserver/monitor), and the two routes it needs
besides the contract's: a job's path preview and G-code conversion.

- `GET /` the monitor page; `GET /monitor/{file}` its scripts, styles and vendored uPlot.
- `GET /jobs/{id}/path?points=N`: `{"job", "printer", "length_d", "points": [[x, y, z], ...],
  "s": [...], "rapids": [[s0, s1], ...]}`, at most N points along the job's path (`Path.polyline`),
  `s` the path length at each point (mm, chord lengths scaled to the path's length), `rapids` the
  stretches run as rapids (lines and curves at the printer's feed_max: G0). The path starts where the dry
  run starts it: at the job's `start`, else at the printer's `home`.
- `POST /gcode?printer=NAME&name=NAME` with a G-code program as the body, or as the part `file`
  of a multipart upload (`curl -F file=@part.ngc`, the name then defaults to the file's): `{"job": document,
  "diagnostics": [{"line", "text", "message", "severity"}]}` (gcode.convert with the
  printer's `feed_max` and `[gcode] tolerance`; A/C words become tool axes on an xyzac printer). Nothing is queued:
  the monitor submits the document with `POST /jobs` like any client. Like every POST, it needs
  an operator's token when tokens are configured.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse

from printserver.api.deps import Operator
from printserver.api.routers.jobs import JobId
from printserver.config import PrinterConfig
from printserver.contract import Converted, Diagnostic, Error, JobPath
from printserver.errors import NotFound, Refused
from printserver.jobdoc import JobDoc, JobError, parse_job
from printserver.spooler import Spooler

STATIC = Path(__file__).resolve().parents[2] / "monitor"
_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
}
PATH_POINTS = 2000
PATH_POINTS_MAX = 20_000

router = APIRouter(tags=["monitor"])


@router.get("/", include_in_schema=False)
def index() -> FileResponse:
    return _static("index.html")


@router.get("/monitor/{name:path}", include_in_schema=False)
def static(name: str) -> FileResponse:
    return _static(name)


def _static(name: str) -> FileResponse:
    try:
        path = (STATIC / name).resolve()
        found = path.is_relative_to(STATIC) and path.is_file() and path.suffix in _TYPES
    except (ValueError, OSError):  # a NUL byte, a name too long for the file system
        found = False
    if not found:
        raise NotFound(f"no monitor file {name!r}")
    # The monitor changes with the server: a browser must not run yesterday's script.
    return FileResponse(path, media_type=_TYPES[path.suffix], headers={"Cache-Control": "no-cache"})


def _printer(request: Request, name: str) -> PrinterConfig:
    for cfg in request.app.state.settings.printers:
        if cfg.name == name:
            return cfg
    raise NotFound(f"no printer named {name!r}")


@router.get(
    "/jobs/{job_id}/path",
    response_model=JobPath,
    responses={404: {"model": Error}, 422: {"model": Error}},
    tags=["jobs"],
    summary="Points along the job's path, for a preview",
)
def job_path(
    job_id: JobId, request: Request, points: Annotated[int, Query(ge=2, le=PATH_POINTS_MAX)] = PATH_POINTS
) -> JobPath:
    from printserver.drivers.registry import make_driver
    from printserver.motion.feed_plan import start_joints
    from printserver.motion.path import build_path

    spooler: Spooler = request.app.state.spooler
    job = spooler.get_job(job_id)
    cfg = _printer(request, job.printer)
    try:
        doc = parse_job(spooler.job_document(job_id))
        driver = make_driver(cfg)
        path = build_path(doc, driver.forward(start_joints(cfg, doc)), cfg.cartesian, planar=driver.planar)
    except JobError as e:
        raise Refused(
            f"job {job_id}: its path cannot be built: " + "; ".join(f"{w}: {r}" for w, r in e.errors), where=e.where
        ) from None
    xyz = path.polyline(points)
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])
    s = chord * (path.length_d / chord[-1]) if chord[-1] > 0 else chord
    return JobPath(
        job=job_id,
        printer=job.printer,
        length_d=float(path.length_d),
        points=np.round(xyz, 4).tolist(),
        s=np.round(s, 4).tolist(),
        rapids=_rapids(doc, path, cfg.cartesian.feed_max),
    )


def _rapids(doc: JobDoc, path: Any, feed_max: float) -> list[list[float]]:
    """The path's rapid stretches, neighbours joined. The document has no G0: the conversion makes
    it a line at feed_max (5.1), and the half of its corner's blend a curve at feed_max (5.3), so
    a line or curve that fast is a rapid wherever it came from."""
    out: list[list[float]] = []
    for i, s0, s1 in path.move_bounds():
        m = doc.moves[i] if i >= 0 else None  # -1: the approach from the start, at the job's feed
        if m is None or m.type not in ("line", "nurbs") or (m.feed if m.feed is not None else doc.feed) < feed_max:
            continue
        if out and abs(out[-1][1] - s0) < 1e-3:
            out[-1][1] = round(s1, 4)
        else:
            out.append([round(s0, 4), round(s1, 4)])
    return out


@router.post(
    "/gcode",
    response_model=Converted,
    dependencies=[Operator],
    responses={401: {"model": Error}, 403: {"model": Error}, 404: {"model": Error}, 422: {"model": Error}},
    tags=["jobs"],
    summary="Convert a G-code program to a job document (nothing is queued)",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "text/plain": {"schema": {"type": "string"}},
                "multipart/form-data": {
                    "schema": {
                        "type": "object",
                        "required": ["file"],
                        "properties": {
                            "file": {"type": "string", "format": "binary"},
                            "printer": {"type": "string"},
                            "name": {"type": "string"},
                        },
                    }
                },
            },
        }
    },
)
async def gcode(request: Request, printer: str | None = None, name: str | None = None) -> Converted:
    spooler: Spooler = request.app.state.spooler
    where = "body"
    if request.headers.get("content-type", "").startswith("multipart/form-data"):
        # An upload (`curl -F file=@part.ngc`): the program is the part named `file`; `printer`
        # and `name` may come as parts too, and the name defaults to the file's.
        form = await request.form()
        upload = form.get("file")
        if upload is None or isinstance(upload, str):
            raise Refused(
                "file: a multipart upload needs the program as a file part named 'file' (curl -F file=@part.ngc)",
                where="file",
            )
        data, where = await upload.read(), "file"
        printer = printer or _form_text(form, "printer")
        name = name or _form_text(form, "name") or Path(upload.filename or "gcode").stem
    else:
        data = await request.body()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise Refused(f"{where}: a G-code program must be UTF-8 text (byte {e.start} is not)", where=where) from None
    cfg = _printer(request, printer) if printer else spooler.printer_config(None)
    # At the door, as a job document is: a long program is converted off the server process.
    job, diagnostics = await run_in_threadpool(
        spooler.door.run,
        "printserver.spooler:door_gcode",
        text,
        name or "gcode",
        cfg.name,
        cfg.cartesian.feed_max,
        cfg.printer.driver == "xyzac",
        cfg.gcode.tolerance,
        cfg.cartesian.accel,
        cfg.cartesian.jerk,
        what="the G-code program",
    )
    return Converted(job=job, diagnostics=[Diagnostic(**d) for d in diagnostics])


def _form_text(form: Any, key: str) -> str | None:
    value = form.get(key)
    return value if isinstance(value, str) and value else None


@router.get(
    "/log",
    tags=["printers"],
    summary="The server's log: one JSON line per job state change and fault",
    responses={200: {"content": {"application/x-ndjson": {}}}, 404: {"model": Error}},
)
def server_log(request: Request) -> FileResponse:
    path = request.app.state.settings.log_file
    if not path.is_file():
        raise NotFound(f"no log yet: {path} is written from the first job on")
    return FileResponse(
        path, media_type="application/x-ndjson", filename="printserver.log", headers={"Cache-Control": "no-cache"}
    )
