"""FastAPI dependencies: the spooler of the app, and the operator check of every changing request."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, Request

from printserver.api.auth import require_operator
from printserver.spooler import Spooler


async def get_spooler(request: Request) -> Spooler:
    return request.app.state.spooler


async def operator(
    request: Request, authorization: Annotated[str | None, Header(description="Bearer TOKEN (an operator's)")] = None
) -> None:
    require_operator(request.app.state.settings.tokens, authorization)


SpoolerDep = Annotated[Spooler, Depends(get_spooler)]
Operator = Depends(operator)
