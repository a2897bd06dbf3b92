"""/jobs: submit (or validate), list, read, delete, and the job operations of IPP."""

from __future__ import annotations

import asyncio
from pathlib import Path as PathType
from typing import Annotated, Any

from fastapi import APIRouter, Header, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse

from printserver.api.deps import Operator, SpoolerDep
from printserver.contract import JOB_DOCUMENT_SCHEMA, Error, HistoryEntry, Job, JobState, Report, ValidationState
from printserver.errors import RETRY_AFTER_T, Conflict, NotFound, Refused
from printserver.spooler import Spooler

router = APIRouter(prefix="/jobs", tags=["jobs"])
_STATES = ", ".join(s.value for s in JobState)

_MAX_ID = 2**63 - 1  # SQLite's integer range
JobId = Annotated[int, Path(ge=1, le=_MAX_ID)]
_ERRORS = {404: {"model": Error}, 409: {"model": Error}}
VALIDATE_POLL_T = 0.1  # s between looks at the validation a ?validate=true request waits for


@router.post(
    "",
    status_code=201,
    dependencies=[Operator],
    responses={
        201: {"model": Job},
        200: {
            "model": Report,
            "description": "the simulate report (with ?validate=true), or the job a retried Idempotency-Key names",
        },
        401: {"model": Error},
        403: {"model": Error},
        413: {"model": Error},
        422: {"model": Error},
    },
    openapi_extra={"requestBody": {"required": True, "content": {"application/json": {"schema": JOB_DOCUMENT_SCHEMA}}}},
    summary="Submit a job document (or dry-run it with ?validate=true)",
)
async def submit(
    request: Request,
    spooler: SpoolerDep,
    validate: bool = False,
    priority: Annotated[int | None, Query(ge=1, le=100)] = None,
    hold: bool | None = None,
    printer: str | None = None,
    idempotency_key: Annotated[
        str | None,
        Header(
            min_length=1,
            max_length=200,
            pattern=r"^[^\x00-\x1f\x7f]+$",
            description="a retried submission with the same key (and document) returns the same job, 200 instead of 201",
        ),
    ] = None,
) -> JSONResponse:
    raw = await request.body()
    if validate:
        return await _validate(request, spooler, raw, printer)
    job, created = await run_in_threadpool(
        spooler.accept, raw, printer=printer, priority=priority, hold=hold, key=idempotency_key
    )
    return JSONResponse(
        job.model_dump(mode="json"), status_code=201 if created else 200, headers={"Location": f"/jobs/{job.id}"}
    )


async def _validate(request: Request, spooler: Spooler, raw: bytes, printer: str | None) -> JSONResponse:
    """`?validate=true`: a validation (printserver.validations) followed to its end while the
    client waits; a client that leaves stops its dry run."""
    v = await run_in_threadpool(spooler.start_validation, raw, printer=printer)
    while not v.state.ended:
        await asyncio.sleep(VALIDATE_POLL_T)
        if await request.is_disconnected():
            spooler.validations.cancel(v.id, "the client of POST /jobs?validate=true left")
            return JSONResponse({"detail": "the client left"}, status_code=499)
        v = spooler.validations.get(v.id)
    if v.state is ValidationState.DONE:
        return JSONResponse(v.report, status_code=200)
    body = {"detail": v.detail, "validation": v.model_dump(mode="json")}
    if v.state is ValidationState.REFUSED:
        return JSONResponse(body, status_code=422)
    # The dry run could not finish (its helper died or was down): the server's trouble, for now.
    return JSONResponse(body, status_code=503, headers={"Retry-After": str(RETRY_AFTER_T)})


@router.get("", response_model=list[Job], responses={404: {"model": Error}, 422: {"model": Error}})
def list_jobs(
    spooler: SpoolerDep,
    state: Annotated[list[str] | None, Query(description=f"repeat or comma-separate: {_STATES}")] = None,
    printer: str | None = None,
    limit: Annotated[int | None, Query(ge=1, le=100_000)] = None,
    offset: Annotated[int, Query(ge=0, le=_MAX_ID)] = 0,
) -> list[Job]:
    states = []
    for s in (x.strip() for item in state or () for x in item.split(",")):
        if s:
            try:
                states.append(JobState(s))
            except ValueError:
                raise Refused(f"state: unknown job state {s!r}; the states are {_STATES}", where="state") from None
    return spooler.list_jobs(state=states, printer=printer, limit=limit, offset=offset)


@router.get("/{job_id}", response_model=Job, responses=_ERRORS)
def get_job(job_id: JobId, spooler: SpoolerDep) -> Job:
    return spooler.get_job(job_id)


@router.get("/{job_id}/document", responses=_ERRORS, summary="The job document as submitted")
def get_document(job_id: JobId, spooler: SpoolerDep) -> dict[str, Any]:
    return spooler.job_document(job_id)


@router.get(
    "/{job_id}/history",
    response_model=list[HistoryEntry],
    responses=_ERRORS,
    summary="The job's state changes and events, oldest first",
)
def get_history(job_id: JobId, spooler: SpoolerDep) -> list[HistoryEntry]:
    return spooler.job_history(job_id)


@router.get(
    "/{job_id}/trace",
    response_class=FileResponse,
    responses={200: {"content": {"text/csv": {}}, "description": "the trace CSV (contract 3.4)"}, **_ERRORS},
    summary="The job's run on its machine, one CSV row per step (written by the worker)",
)
def get_trace(job_id: JobId, request: Request, spooler: SpoolerDep) -> FileResponse:
    job = spooler.get_job(job_id)
    path = _trace_path(request, job_id)
    if not path.is_file():
        if not job.state.ended and path.with_name(path.name + ".part").is_file():
            raise Conflict(
                f"job {job_id} is {job.state.value}: its trace is complete when its run on the machine ends",
                state=job.state.value,
            )
        raise NotFound(f"job {job_id} has no trace: it did not run to an end on a machine ({job.state.value})")
    return FileResponse(path, media_type="text/csv", filename=f"job-{job_id}-trace.csv")


def _trace_path(request: Request, job_id: int) -> PathType:
    return request.app.state.settings.trace_dir / f"{job_id}.csv"


@router.delete(
    "/{job_id}",
    status_code=204,
    dependencies=[Operator],
    responses=_ERRORS,
    summary="Delete an ended job from the history",
)
def delete_job(job_id: JobId, request: Request, spooler: SpoolerDep) -> Response:
    spooler.delete_job(job_id)
    _trace_path(request, job_id).unlink(missing_ok=True)
    return Response(status_code=204)


def _operation(op: str, summary: str) -> None:
    def route(job_id: JobId, spooler: SpoolerDep) -> Job:
        return getattr(spooler, op)(job_id)

    route.__name__ = f"{op}_job"
    router.add_api_route(
        f"/{{job_id}}/{op}",
        route,
        methods=["POST"],
        response_model=Job,
        dependencies=[Operator],
        responses=_ERRORS,
        summary=summary,
    )


_operation("cancel", "Cancel a job that has not ended")
_operation("hold", "Hold a pending job")
_operation("release", "Release a held job")
_operation("pause", "Pause the processing job (feed hold): it becomes stopped, paused")
_operation("resume", "Resume a paused job")
