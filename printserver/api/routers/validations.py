"""/validations: IPP's Validate-Job as a resource (printserver.validations): start a job
document's dry run, follow its progress, read its report, stop it."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from printserver.api.deps import Operator, SpoolerDep
from printserver.contract import JOB_DOCUMENT_SCHEMA, Error, Validation

router = APIRouter(prefix="/validations", tags=["jobs"])
ValidationId = Annotated[str, Path(min_length=1, max_length=64, pattern=r"^[0-9a-f]+$")]
_ERRORS = {404: {"model": Error}, 422: {"model": Error}}


@router.post(
    "",
    status_code=202,
    dependencies=[Operator],
    responses={
        202: {"model": Validation},
        401: {"model": Error},
        403: {"model": Error},
        413: {"model": Error},
        422: {"model": Error},
    },
    openapi_extra={"requestBody": {"required": True, "content": {"application/json": {"schema": JOB_DOCUMENT_SCHEMA}}}},
    summary="Start a dry run of a job document (nothing is queued); follow it with GET",
)
async def start(request: Request, spooler: SpoolerDep, printer: str | None = None) -> JSONResponse:
    raw = await request.body()
    v = await run_in_threadpool(spooler.start_validation, raw, printer=printer)
    return JSONResponse(v.model_dump(mode="json"), status_code=202, headers={"Location": f"/validations/{v.id}"})


@router.get(
    "/{validation_id}",
    response_model=Validation,
    responses=_ERRORS,
    summary="The validation: its progress, then its report; asking keeps its dry run going",
)
def get(validation_id: ValidationId, spooler: SpoolerDep) -> Validation:
    return spooler.validations.get(validation_id)


@router.delete(
    "/{validation_id}",
    response_model=Validation,
    dependencies=[Operator],
    responses=_ERRORS,
    summary="Stop the validation's dry run (it ends canceled)",
)
def cancel(validation_id: ValidationId, spooler: SpoolerDep) -> Validation:
    return spooler.validations.cancel(validation_id)
