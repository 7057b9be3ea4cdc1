"""FastAPI dependencies as ``Annotated`` aliases: the routes declare what they need, nothing more."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.auth import Principal, Scope, require
from service.state import Services


def get_services(request: Request) -> Services:
    return request.app.state.services


ServicesDep = Annotated[Services, Depends(get_services)]
ReadPrincipal = Annotated[Principal, Depends(require(Scope.READ))]
WritePrincipal = Annotated[Principal, Depends(require(Scope.WRITE))]
AdminPrincipal = Annotated[Principal, Depends(require(Scope.ADMIN))]
