"""The service's error responses: domain errors to HTTP statuses by their kind (one table), and the
exception handlers that send every error as ``{"detail": "..."}`` (request validation adds ``errors``),
its text without server paths (:func:`service.errors_text.client_text`)."""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.auth import www_authenticate
from service.errors_text import client_text
from trajcast.errors import (
    AuthError,
    ForbiddenError,
    NotFoundError,
    StateError,
    StorageError,
    TooLargeError,
    TrajcastError,
    UnavailableError,
)

log = logging.getLogger(__name__)

# kind -> HTTP status; an error's status is that of the first kind in its method resolution order
STATUS_BY_KIND: dict[type[TrajcastError], int] = {
    TrajcastError: 422,
    NotFoundError: 404,
    StateError: 409,
    TooLargeError: 413,
    UnavailableError: 503,
    StorageError: 500,
    AuthError: 401,
    ForbiddenError: 403,
}


def error_kind(cls: type[TrajcastError]) -> type[TrajcastError]:
    """The kind of a domain error class: the first class of :data:`STATUS_BY_KIND` in its MRO."""
    return next(k for k in cls.__mro__ if k in STATUS_BY_KIND)  # type: ignore[misc]


def http_status(exc: TrajcastError) -> tuple[int, dict[str, str]]:
    """The HTTP status of a domain error and the headers that go with it: ``Retry-After`` for 503,
    ``WWW-Authenticate`` (RFC 6750) for 401 and 403."""
    kind = error_kind(type(exc))
    headers: dict[str, str] = {}
    if kind is UnavailableError:
        assert isinstance(exc, UnavailableError)
        headers["Retry-After"] = str(exc.retry_after_s)
    elif kind is AuthError or kind is ForbiddenError:
        assert isinstance(exc, AuthError | ForbiddenError)
        headers["WWW-Authenticate"] = www_authenticate(exc)
    return STATUS_BY_KIND[kind], headers


def _field(loc: tuple[Any, ...]) -> str:
    parts = [str(p) for p in loc if p not in ("body", "query", "path")]
    return ".".join(parts) if parts else "body"


async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
    errors = exc.errors()
    text = "; ".join(f"{_field(tuple(e.get('loc', ())))}: {e.get('msg', 'invalid')}" for e in errors[:5])
    fields = [{"field": _field(tuple(e.get("loc", ()))), "message": e.get("msg")} for e in errors[:20]]
    return JSONResponse(status_code=422, content={"detail": text, "errors": fields})


async def _domain(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, TrajcastError)
    status, headers = http_status(exc)
    if status >= 500:
        log.error("%s %s: %d %s", request.method, request.url.path, status, exc)
    else:
        log.info("%s %s: %d %s", request.method, request.url.path, status, exc)
    return JSONResponse(status_code=status, content={"detail": client_text(str(exc))}, headers=headers or None)


async def _http(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    if isinstance(exc.detail, str) and client_text(exc.detail) != exc.detail:  # a message naming a server path: logged, not sent
        log.info("%s %s: %d %s", request.method, request.url.path, exc.status_code, exc.detail)
        exc = StarletteHTTPException(exc.status_code, client_text(exc.detail), exc.headers)
    return await http_exception_handler(request, exc)


def add_error_handlers(app: FastAPI) -> None:
    """Domain errors by their kind, HTTPException (from routes) and request validation, all as ``{"detail": ...}``."""
    app.add_exception_handler(RequestValidationError, _validation)
    app.add_exception_handler(TrajcastError, _domain)
    app.add_exception_handler(StarletteHTTPException, _http)
