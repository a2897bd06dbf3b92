"""/jobs: submit (or validate), list, read, delete, and the job operations of IPP."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Header, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from printserver.api.deps import Operator, SpoolerDep
from printserver.contract import JOB_DOCUMENT_SCHEMA, Error, HistoryEntry, Job, JobState, Report
from printserver.errors import Refused

router = APIRouter(prefix="/jobs", tags=["jobs"])
_STATES = ", ".join(s.value for s in JobState)

_MAX_ID = 2**63 - 1  # SQLite's integer range
JobId = Annotated[int, Path(ge=1, le=_MAX_ID)]
_ERRORS = {404: {"model": Error}, 409: {"model": Error}}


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
        report = await run_in_threadpool(spooler.validate, raw, printer=printer)
        return JSONResponse(report.model_dump(mode="json"), status_code=200)
    job, created = await run_in_threadpool(
        spooler.accept, raw, printer=printer, priority=priority, hold=hold, key=idempotency_key
    )
    return JSONResponse(
        job.model_dump(mode="json"), status_code=201 if created else 200, headers={"Location": f"/jobs/{job.id}"}
    )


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


@router.delete(
    "/{job_id}",
    status_code=204,
    dependencies=[Operator],
    responses=_ERRORS,
    summary="Delete an ended job from the history",
)
def delete_job(job_id: JobId, spooler: SpoolerDep) -> Response:
    spooler.delete_job(job_id)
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
