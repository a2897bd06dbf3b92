"""/printers: state, queue, feed override, pause and resume (IPP's Pause-/Resume-Printer), estop."""

from __future__ import annotations

from fastapi import APIRouter

from printserver.api.deps import Operator, SpoolerDep
from printserver.contract import Error, Job, OverrideIn, Printer

router = APIRouter(prefix="/printers", tags=["printers"])
_ERRORS = {404: {"model": Error}, 409: {"model": Error}}


@router.get("", response_model=list[Printer])
def list_printers(spooler: SpoolerDep) -> list[Printer]:
    return [spooler.printer_view(n) for n in spooler.printer_names()]


@router.get("/{name}", response_model=Printer, responses=_ERRORS)
def get_printer(name: str, spooler: SpoolerDep) -> Printer:
    return spooler.printer_view(name)


@router.get(
    "/{name}/queue", response_model=list[Job], responses=_ERRORS, summary="The pending jobs in the order they will run"
)
def get_queue(name: str, spooler: SpoolerDep) -> list[Job]:
    return spooler.queue(name)


@router.put(
    "/{name}/override",
    response_model=Printer,
    dependencies=[Operator],
    responses=_ERRORS,
    summary="Set the operator's feed override (0 to 2); it reaches the worker at once",
)
def put_override(name: str, body: OverrideIn, spooler: SpoolerDep) -> Printer:
    return spooler.set_override(name, body.feed)


def _operation(op: str, method: str, summary: str) -> None:
    def route(name: str, spooler: SpoolerDep) -> Printer:
        return getattr(spooler, method)(name)

    route.__name__ = f"{op}_printer"
    router.add_api_route(
        f"/{{name}}/{op}",
        route,
        methods=["POST"],
        response_model=Printer,
        dependencies=[Operator],
        responses=_ERRORS,
        summary=summary,
    )


_operation("pause", "pause_printer", "Pause the printer: no new job starts (IPP printer state stopped)")
_operation("resume", "resume_printer", "Resume the printer (also the operator's go between jobs)")
_operation("estop", "estop", "Emergency stop: quick-stop the drives; the job is left stopped")
